"""The aerial robot's altitude from the altimeter and the images' zooms
(perception.camera.aerial_vo.image_zoom, semslam.aerial_pipeline.altitude_from_zooms)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.camera.aerial_vo import AerialOdometry, image_zoom
from semslam.aerial_pipeline import (
    MIN_ZOOMS,
    altitude_from_zooms,
    smoothed_altitude,
)
from semslam.core.records import CameraFrame
from semslam.core.se2 import Pose2
from tests.perception.camera.cameras import downward_camera
from tests.perception.camera.images import texture
from tests.perception.camera.scenes import ground, render

FRAME_NS = 500_000_000
ALT_NS = 50_000_000


def _similar_views(
    rng: np.random.Generator, n: int, zoom: float, noise_px: float
) -> tuple[np.ndarray, np.ndarray]:
    b = rng.uniform(-250.0, 250.0, (n, 2))
    th = rng.uniform(-math.pi, math.pi)
    c, s = math.cos(th), math.sin(th)
    a = zoom * b @ np.array([[c, s], [-s, c]]) + rng.uniform(-100.0, 100.0, 2)
    return a + rng.normal(0, noise_px, a.shape), b + rng.normal(0, noise_px, b.shape)


def test_image_zoom_is_the_ratio_of_the_spreads_unbiased_by_the_pixel_noise() -> None:
    rng = np.random.default_rng(0)
    zoom, noise = 1.03, 3.0
    ours, ls, normed = [], [], []
    for _ in range(400):
        a, b = _similar_views(rng, 60, zoom, noise)
        lz, sig = image_zoom(a, b)
        ours.append(lz - math.log(zoom))
        normed.append((lz - math.log(zoom)) / sig)
        # a least-squares similarity of b onto a, for comparison: pulled towards 0
        a0, b0 = a - a.mean(0), b - b.mean(0)
        cross = np.sum(b0[:, 0] * a0[:, 1] - b0[:, 1] * a0[:, 0])
        ls.append(math.log(math.hypot(np.sum(b0 * a0), cross) / np.sum(b0 * b0)) - math.log(zoom))
    ours_a, ls_a = np.array(ours), np.array(ls)
    sem = ours_a.std() / math.sqrt(ours_a.size)
    assert abs(ours_a.mean()) < 3 * sem
    assert ls_a.mean() < -3 * sem  # the bias the spread ratio avoids (noise^2 / spread^2)
    assert 0.8 < float(np.std(normed)) < 1.25  # the sigma is calibrated


def test_image_zoom_of_degenerate_points_is_nan() -> None:
    p = np.ones((5, 2))
    assert all(math.isnan(v) for v in image_zoom(p, p))
    assert all(math.isnan(v) for v in image_zoom(np.zeros((2, 2)), np.eye(2)))


def test_the_odometry_measures_the_zoom_between_two_altitudes() -> None:
    cam = downward_camera()
    rng = np.random.default_rng(3)
    plane = ground(rng, 20.0, 20.0, 60.0, 60.0, 0.05, image=texture(rng, 1200, 1200, colour=True))
    vo = AerialOdometry(cam, loop_closure=False)
    pose_a, pose_b = Pose2(50.0, 50.0, 0.3), Pose2(51.5, 50.4, 0.32)
    assert vo.process(CameraFrame(0, render([plane], cam, pose_a, 30.0)), 30.0) is None
    assert vo.last_motion is None
    rel = vo.process(CameraFrame(FRAME_NS, render([plane], cam, pose_b, 31.2)), 30.0)
    assert rel is not None and vo.last_motion is not None
    m = vo.last_motion
    assert abs(m.log_zoom - math.log(31.2 / 30.0)) < max(4 * m.log_zoom_sigma, 2e-3)


def _flight(seed: int, duration_s: float = 180.0) -> dict[str, np.ndarray]:
    """An altitude profile 15-35 m, an altimeter at 20 Hz as the simulator's (0.3 m noise,
    a bias 0.2 m sigma at the start, drifting 0.045 m / sqrt(s)) and frames at 2 Hz."""
    rng = np.random.default_rng(seed)
    ta = np.arange(0, int(duration_s * 1e9) + 1, ALT_NS, dtype=np.int64)
    tf = np.arange(0, int(duration_s * 1e9) + 1, FRAME_NS, dtype=np.int64)

    def profile(t_ns: np.ndarray) -> np.ndarray:
        t = t_ns / 1e9
        return 25.0 + 8.0 * np.sin(2 * np.pi * t / 40.0) + 2.0 * np.sin(2 * np.pi * t / 13.0 + 1)

    bias = rng.normal(0, 0.2) + np.cumsum(rng.normal(0, 0.01, ta.size))
    reading = profile(ta) + bias + rng.normal(0, 0.3, ta.size)
    return {"ta": ta, "tf": tf, "reading": reading, "true": profile(tf), "rng_seed": np.array(seed)}


def _zooms(true: np.ndarray, rng: np.random.Generator, sigma: float = 4e-4) -> list:
    return [
        (k - 1, k, float(np.log(true[k] / true[k - 1]) + rng.normal(0, sigma)), sigma)
        for k in range(1, true.size)
    ]


def test_the_zooms_take_out_most_of_the_altimeters_bias() -> None:
    raw, ours = [], []
    for seed in range(8):
        f = _flight(seed)
        smooth = smoothed_altitude(f["ta"], f["reading"], f["tf"])
        zooms = _zooms(f["true"], np.random.default_rng(100 + seed))
        est = altitude_from_zooms(f["tf"], f["ta"], f["reading"], zooms, smooth)
        raw.append(float(np.mean(smooth / f["true"]) - 1))
        ours.append(float(np.mean(est / f["true"]) - 1))
    rms_raw, rms = (float(np.sqrt(np.mean(np.square(v)))) for v in (raw, ours))
    assert rms_raw > 0.008  # the bias over the altitude: the map's scale error
    assert rms < 0.4 * rms_raw, (raw, ours)
    assert rms < 0.005


def test_a_wrong_zoom_is_dropped_and_too_few_leave_the_altimeter_as_it_is() -> None:
    f = _flight(7)
    smooth = smoothed_altitude(f["ta"], f["reading"], f["tf"])
    zooms = _zooms(f["true"], np.random.default_rng(1))
    good = altitude_from_zooms(f["tf"], f["ta"], f["reading"], zooms, smooth)
    i, j, lz, sig = zooms[100]
    bad = [*zooms[:100], (i, j, lz + 0.1, sig), *zooms[101:]]  # a roof's zoom: 10 % off
    est = altitude_from_zooms(f["tf"], f["ta"], f["reading"], bad, smooth)
    assert float(np.max(np.abs(est / good - 1))) < 1e-3
    few = zooms[: MIN_ZOOMS - 1]
    assert altitude_from_zooms(f["tf"], f["ta"], f["reading"], few, smooth) is smooth


@pytest.mark.slow
def test_on_a_simulated_flight_the_zooms_are_the_altitude_ratios() -> None:
    from datasets_synthetic import simulate
    from semslam.aerial_pipeline import image_zooms
    from semslam.config import SemslamConfig

    run = simulate("park", platform="aerial", duration_s=30.0, seed=2)
    assert run.truth is not None and run.truth.altitude is not None
    assert run.altimeter is not None and run.odometry is not None
    stream = run.cameras["down"]
    smooth = smoothed_altitude(run.altimeter.stamps, run.altimeter.altitude, stream.stamps)
    zooms = image_zooms(stream, smooth, run.odometry.interpolate(stream.stamps), SemslamConfig())
    true = np.interp(stream.stamps, run.truth.trajectory.stamps, run.truth.altitude)
    assert len(zooms) >= 0.8 * (len(stream) - 1)
    err = np.array([lz - math.log(true[j] / true[i]) for i, j, lz, _ in zooms])
    assert float(np.median(np.abs(err))) < 1e-3
    assert float(np.max(np.abs(err))) < 0.01
