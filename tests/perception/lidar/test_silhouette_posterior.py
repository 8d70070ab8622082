"""The silhouette posterior: the reported cylinder is the posterior mean of (centre,
radius) under the exact range likelihood of its readings and its silhouette."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.config import LidarConfig, MeanShiftConfig
from perception.lidar import extract_landmarks
from perception.lidar._scan import prepare
from perception.lidar.cylinders import extract_cylinders
from perception.lidar.extract import scan_rng
from perception.lidar.walls import extract_walls
from semslam.core.se2 import Pose2
from tests.perception.scenes import Scene, random_pose, random_scene, simulate_scan

#: the posterior is off by default (perception/config.py says why): these tests turn it on
POSTERIOR = 256


def _single_cylinder_errors(cfg: LidarConfig, seeds: range) -> tuple[int, list[float], list[float]]:
    """Centre errors and signed radius errors of lone cylinders (r 10-35 cm, 2.5-5.5 m
    away: 4-16 returns), and how many were reported."""
    errors: list[float] = []
    radius: list[float] = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        d, r, a = rng.uniform(2.5, 5.5), rng.uniform(0.1, 0.35), rng.uniform(-3.0, 3.0)
        scene = Scene(np.zeros((0, 2, 2)), np.array([[d * math.cos(a), d * math.sin(a), r]]))
        scan, _ = simulate_scan(scene, Pose2(), rng)
        p = extract_landmarks(scan, cfg).points
        for i in np.flatnonzero(p.kind == 0):
            errors.append(float(np.hypot(*(p.xy()[i] - scene.circles[0, :2]))))
            radius.append(float(p.radius[i]) - r)
    return len(errors), errors, radius


def test_the_posterior_removes_the_short_arc_radius_bias_and_tightens_the_centres() -> None:
    """150 lone trunks: the truncated-normal update alone (posterior_samples = 0) leaves
    the radius ~3 mm small on average; the posterior's bias is within 1.5 mm, its centres
    are closer (RMS) and it reports at least as many."""
    seeds = range(150)
    on = LidarConfig(mean_shift=MeanShiftConfig(posterior_samples=POSTERIOR))
    n_post, e_post, r_post = _single_cylinder_errors(on, seeds)
    off = LidarConfig(mean_shift=MeanShiftConfig(posterior_samples=0))
    n_off, e_off, r_off = _single_cylinder_errors(off, seeds)
    assert n_post >= n_off >= 100
    assert abs(float(np.mean(r_post))) <= 0.0015
    assert float(np.mean(r_off)) < -0.0015
    assert math.sqrt(float(np.mean(np.square(e_post)))) < math.sqrt(
        float(np.mean(np.square(e_off)))
    )


def _miss_beams(
    ranges: np.ndarray, beams: np.ndarray, margin: float, range_max: float
) -> list[int]:
    """Beyond each outermost reading, the first beam that is not a dropout, when it saw
    something farther than the arc (by ``margin``) or nothing while the arc is in range."""
    n = ranges.shape[0]
    far = float(ranges[beams].max()) + margin
    out = []
    lo, hi = int(beams.min()), int(beams.max())
    if hi - lo > n // 2:  # across the end of the full circle
        b = np.where(beams < n // 2, beams + n, beams)
        lo, hi = int(b.min()), int(b.max())
    for edge, side in ((lo, -1), (hi, 1)):
        b = (edge + side) % n
        while np.isnan(ranges[b]):
            b = (b + side) % n
        if (np.isinf(ranges[b]) and far < range_max) or (
            np.isfinite(ranges[b]) and ranges[b] > far
        ):
            out.append(b)
    return out


@pytest.mark.parametrize("seed", range(3100, 3106))
def test_every_reported_circle_meets_its_readings_beams_and_passes_the_beams_beside(
    seed: int,
) -> None:
    """The posterior lives on the circles the scan allows (a convex set: each reading's beam
    meets the circle, each beam just beside the arc that saw farther passes it), so the
    reported circle, its mean, is one of them."""
    cfg = LidarConfig(mean_shift=MeanShiftConfig(posterior_samples=POSTERIOR))
    rng = np.random.default_rng(seed)
    scene, _ = random_scene(rng)
    checked = 0
    for k in range(4):
        scan, _ = simulate_scan(scene, random_pose(scene, rng, clearance=1.0), rng, stamp=k)
        prep = prepare(scan)
        _, on_wall = extract_walls(prep, cfg.ransac, cfg.range_sigma, scan_rng(cfg, scan.stamp))
        fits = extract_cylinders(prep, np.flatnonzero(~on_wall), cfg.mean_shift, cfg.range_sigma)
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        angles = scan.angles() + prep.lidar_theta
        for c, r, members in zip(fits.centres, fits.radii, fits.members, strict=True):
            beams = prep.index[members]
            miss = _miss_beams(ranges, beams, cfg.mean_shift.silhouette_margin, scan.range_max)
            v = c - prep.origin
            for b in beams.tolist():
                assert abs(math.cos(angles[b]) * v[1] - math.sin(angles[b]) * v[0]) <= r + 1e-9
            for b in miss:
                assert abs(math.cos(angles[b]) * v[1] - math.sin(angles[b]) * v[0]) >= r - 1e-9
            checked += 1
    assert checked >= 4


def test_bad_posterior_settings_are_rejected_with_the_setting_named() -> None:
    with pytest.raises(ValueError, match="posterior_samples"):
        MeanShiftConfig(posterior_samples=-1)
    with pytest.raises(ValueError, match="posterior_rounds"):
        MeanShiftConfig(posterior_rounds=0)
