"""Cylinders: mean-shift clusters and arc-aware circle fits against ground truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from perception.config import LidarConfig, MeanShiftConfig
from perception.errors import PerceptionError
from perception.lidar import extract_landmarks
from perception.lidar.cylinders import fit_circles, mean_shift
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2
from tests.perception.scenes import Scene, random_pose, random_scene, simulate_scan
from tests.perception.scoring import score_cylinders

SEEDS = range(8)
POSES_PER_SEED = 4


def test_cylinders_meet_recall_precision_and_centre_error_bounds_over_seeds() -> None:
    """Issue 4's cylinder bound as it holds (r >= 5 cm, >= 5 returns, 1 cm range noise):
    recall >= 0.9, precision >= 0.95, >= 98% of the centres within 3 cm and none beyond
    5 cm. Over 1200 held-out scans (seeds 6000-6299, ``bench_lidar.py --quality``) 99.2%
    are within 3 cm and the worst is 4.5 cm; "every centre within 3 cm" is beyond one
    scan's information (``bench_lidar.py --information-limit``, docs/lidar.md)."""
    cfg = LidarConfig()
    eligible = found = detections = true_det = 0
    errors: list[float] = []
    for seed in SEEDS:
        rng = np.random.default_rng(100 + seed)
        scene, n_cyl = random_scene(rng)
        for k in range(POSES_PER_SEED):
            pose = random_pose(scene, rng)
            scan, truth = simulate_scan(scene, pose, rng, stamp=k)
            obs = extract_landmarks(scan, cfg)
            s = score_cylinders(scene, n_cyl, truth, obs, pose, min_hits=5)
            eligible += s.eligible
            found += s.found
            detections += s.detections
            true_det += s.true_detections
            errors += s.centre_errors
    assert eligible >= 60
    assert found / eligible >= 0.9
    assert true_det / detections >= 0.95
    e = np.array(errors)
    assert float(np.mean(e <= 0.03)) >= 0.98
    assert e.max() <= 0.05
    assert np.median(e) <= 0.01
    assert np.percentile(e, 95) <= 0.02


def test_circle_fit_recovers_the_centre_from_the_near_side_arc_only() -> None:
    """A 90 degree arc with 1 cm range noise: centre and radius within 3 cm."""
    for seed in range(10):
        rng = np.random.default_rng(seed)
        r = rng.uniform(0.1, 0.5)
        centre = np.array([rng.uniform(2.0, 4.0), rng.uniform(-1.0, 1.0)])
        mid = math.atan2(-centre[1], -centre[0])  # the side facing the sensor at the origin
        ang = mid + np.linspace(-math.pi / 4, math.pi / 4, 15)
        pts = centre + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        beam = pts / np.linalg.norm(pts, axis=1)[:, None]
        pts = pts + 0.01 * rng.standard_normal(15)[:, None] * beam
        c, rad, rms, _ = fit_circles([pts], origin=np.zeros(2))
        assert np.linalg.norm(c[0] - centre) < 0.03
        assert abs(rad[0] - r) < 0.03
        assert rms[0] < 0.02


def test_circle_fits_are_batched_independently() -> None:
    rng = np.random.default_rng(1)
    arcs = []
    truth = []
    for _ in range(6):
        r = rng.uniform(0.05, 1.0)
        c = rng.uniform(-5, 5, size=2)
        ang = rng.uniform(-math.pi, math.pi) + np.linspace(
            0, rng.uniform(1.0, 3.0), int(rng.integers(5, 30))
        )
        arcs.append(c + r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
        truth.append((c, r))
    centres, radii, rms, _ = fit_circles(arcs)
    for (c, r), cc, rr, e in zip(truth, centres, radii, rms, strict=True):
        assert np.linalg.norm(cc - c) < 1e-6
        assert abs(rr - r) < 1e-6
        assert e < 1e-6


def test_mean_shift_separates_blobs_and_labels_every_point() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        centres = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
        pts = np.concatenate([c + 0.08 * rng.standard_normal((12, 2)) for c in centres])
        for kernel in ("flat", "gaussian"):
            labels, modes = mean_shift(pts, bandwidth=0.5, kernel=kernel)
            assert labels.shape == (36,)
            assert modes.shape[0] == 3
            for i in range(3):
                assert np.unique(labels[12 * i : 12 * (i + 1)]).size == 1
            assert (
                np.min(np.linalg.norm(modes[:, None] - centres[None], axis=2), axis=0).max() < 0.1
            )


def test_mean_shift_rejects_an_unknown_kernel() -> None:
    with pytest.raises(PerceptionError, match="kernel"):
        mean_shift(np.zeros((3, 2)), 0.5, kernel="triangle")


def test_non_circular_clusters_are_not_reported_as_cylinders() -> None:
    """Short wall stubs, corners and a box (too short for RANSAC) are no cylinders."""
    box = [[2.0, -0.2], [2.0, 0.2], [2.3, 0.2], [2.3, -0.2]]
    walls = [
        [box[0], box[1]],
        [box[1], box[2]],
        [box[2], box[3]],
        [box[3], box[0]],
        [[-2.0, 1.0], [-2.0, 1.35]],  # a 35 cm stub
        [[0.0, -2.5], [0.3, -2.5]],  # a corner
        [[0.3, -2.5], [0.3, -2.2]],
    ]
    scene = Scene(walls=np.array(walls), circles=np.zeros((0, 3)))
    for seed in range(8):
        rng = np.random.default_rng(seed)
        pose = Pose2(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi))
        scan, _ = simulate_scan(scene, pose, rng)
        pts = extract_landmarks(scan).points
        assert int(np.sum(pts.kind == int(LandmarkKind.CYLINDER))) == 0


def test_cylinder_covariance_is_positive_definite_and_radius_is_reported() -> None:
    scene = Scene(walls=np.zeros((0, 2, 2)), circles=np.array([[2.0, 0.5, 0.2]]))
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scan, _ = simulate_scan(scene, Pose2(), rng, robot_from_lidar=Pose2(0.2, 0.1, 0.5))
        pts = extract_landmarks(scan).points
        cyl = pts.kind == int(LandmarkKind.CYLINDER)
        assert int(cyl.sum()) == 1
        assert abs(pts.radius[cyl][0] - 0.2) < 0.02
        assert np.linalg.norm(pts.xy()[cyl][0] - [2.0, 0.5]) < 0.02
        cov = pts.covariance[cyl][0]
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        # the range sigma is of the order of the 1 cm noise, not wildly off
        assert 1e-4 < math.sqrt(cov[0, 0]) < 0.05


def test_gaussian_kernel_finds_the_same_cylinders() -> None:
    cfg = LidarConfig(mean_shift=MeanShiftConfig(kernel="gaussian", bandwidth=0.3))
    found = eligible = 0
    for seed in range(5):
        rng = np.random.default_rng(200 + seed)
        scene, n_cyl = random_scene(rng)
        pose = random_pose(scene, rng)
        scan, truth = simulate_scan(scene, pose, rng)
        s = score_cylinders(scene, n_cyl, truth, extract_landmarks(scan, cfg), pose, min_hits=5)
        found += s.found
        eligible += s.eligible
        assert s.true_detections == s.detections
    assert found / eligible >= 0.85


def test_cylinder_covariance_is_consistent_with_the_centre_errors() -> None:
    """Normalised centre errors (2 dof) over many detections: mostly within 3 sigma."""
    nees: list[float] = []
    for seed in range(6):
        rng = np.random.default_rng(700 + seed)
        scene, n_cyl = random_scene(rng)
        for k in range(3):
            pose = random_pose(scene, rng)
            scan, _ = simulate_scan(scene, pose, rng, stamp=k)
            p = extract_landmarks(scan).points
            cyl = np.flatnonzero(p.kind == int(LandmarkKind.CYLINDER))
            for i in cyl:
                world = pose.transform_points(p.xy()[i : i + 1])[0]
                d = np.hypot(*(scene.circles[:n_cyl, :2] - world).T)
                c = int(np.argmin(d))
                if d[c] > 0.1:
                    continue
                # error in (range, bearing) of the robot frame
                true_robot = pose.inverse().transform_points(scene.circles[c : c + 1, :2])[0]
                e = np.array(
                    [
                        np.hypot(*true_robot) - p.range[i],
                        math.remainder(
                            math.atan2(true_robot[1], true_robot[0]) - p.bearing[i], 2 * math.pi
                        ),
                    ]
                )
                nees.append(float(e @ np.linalg.solve(p.covariance[i], e)))
    assert len(nees) >= 40
    # chi-square with 2 dof: mean 2; allow for model error, bound gross over-confidence
    assert 0.3 < float(np.mean(nees)) < 6.0
    assert float(np.mean(np.array(nees) < 11.8)) >= 0.9  # 3-sigma (99.7%) gate for 2 dof


def test_a_bandwidth_that_is_not_a_positive_finite_number_is_a_config_error(tmp_path: Path) -> None:
    """A zero, negative, infinite or NaN mean-shift bandwidth is refused with the field
    named, directly and from a TOML file (one line, no traceback); a tiny one is not."""
    from semslam.config import load_config
    from semslam.core.errors import ConfigError

    for bad in (0.0, -0.5, math.inf, math.nan):
        with pytest.raises(ValueError, match="bandwidth"):
            MeanShiftConfig(bandwidth=bad)
        path = tmp_path / "bad.toml"
        path.write_text(f"[lidar.mean_shift]\nbandwidth = {bad!r}\n")
        with pytest.raises(ConfigError, match="bandwidth") as err:
            load_config(path)
        assert "\n" not in str(err.value)
    assert MeanShiftConfig(bandwidth=1e-300).bandwidth == 1e-300
