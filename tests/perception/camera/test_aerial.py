from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from perception.camera.aerial_vo import AerialOdometry, Orthomosaic, ground_points, rigid_fit
from semslam.core.grid import GridSpec
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import CameraFrame
from semslam.core.se2 import Pose2, wrap
from tests.perception.camera.cameras import downward_camera
from tests.perception.camera.images import texture
from tests.perception.camera.scenes import Plane, ground, render

CAM = downward_camera()
ALTITUDE = 30.0
STEP_NS = 500_000_000


@dataclass
class Flight:
    poses: list[Pose2]
    images: list[np.ndarray]
    odometry: list[RelativePoseMeasurement | None]
    loops: list[RelativePoseMeasurement]
    ortho: np.ndarray


def _orthophoto(seed: int, size_m: float = 100.0) -> tuple[Plane, np.ndarray]:
    rng = np.random.default_rng(seed)
    px = int(size_m / 0.05)
    image = texture(rng, px, px, colour=True)  # size_m x size_m at 5 cm per pixel
    return ground(rng, 0.0, 0.0, size_m, size_m, 0.05, image=image), image


def _circle(n: int = 40, radius: float = 15.0) -> list[Pose2]:
    """A closed circle around (50, 50), heading along the path (~94 m)."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)[:-1] + 0.05
    return [
        Pose2(50 + radius * np.cos(t), 50 + radius * np.sin(t), t + np.pi / 2 + 0.1 * np.sin(3 * t))
        for t in a
    ] + [Pose2(50 + radius * np.cos(0.05), 50 + radius * np.sin(0.05) + 0.8, np.pi / 2 + 0.1)]


@pytest.fixture(scope="module")
def flight() -> Flight:
    plane, ortho = _orthophoto(0)
    poses = _circle()
    vo = AerialOdometry(CAM)
    images, odometry = [], []
    for i, pose in enumerate(poses):
        img = render([plane], CAM, pose, ALTITUDE)
        images.append(img)
        odometry.append(vo.process(CameraFrame(i * STEP_NS, img), ALTITUDE))
    return Flight(poses, images, odometry, vo.take_loop_closures(), ortho)


def test_aerial_odometry_drifts_less_than_one_percent_of_the_distance(flight: Flight) -> None:
    assert flight.odometry[0] is None
    est = flight.poses[0]
    distance = 0.0
    for i, meas in enumerate(flight.odometry[1:], start=1):
        assert meas is not None, f"no estimate for frame {i}"
        assert (meas.stamp_a, meas.stamp_b) == ((i - 1) * STEP_NS, i * STEP_NS)
        truth = flight.poses[i - 1].between(flight.poses[i])
        err = np.array([meas.a_from_b.x - truth.x, meas.a_from_b.y - truth.y])
        sigma = np.sqrt(np.diag(meas.covariance))
        assert np.all(np.abs(err) < 5 * sigma[:2] + 0.01)
        assert abs(wrap(meas.a_from_b.theta - truth.theta)) < 5 * sigma[2] + 1e-3
        est = est @ meas.a_from_b
        distance += math.hypot(truth.x, truth.y)
    final = flight.poses[-1]
    drift = math.hypot(est.x - final.x, est.y - final.y)
    assert distance > 90.0
    assert drift <= 0.01 * distance
    assert abs(wrap(est.theta - final.theta)) < np.radians(0.5)


def test_aerial_loop_closures_are_true_and_accurate(flight: Flight) -> None:
    assert flight.loops, "the closed circle produced no loop closure"
    by_stamp = {i * STEP_NS: p for i, p in enumerate(flight.poses)}
    for lp in flight.loops:
        a, b = by_stamp[lp.stamp_a], by_stamp[lp.stamp_b]
        assert lp.stamp_b - lp.stamp_a >= 20 * STEP_NS  # a real loop, not a neighbour
        truth = a.between(b)
        assert math.hypot(lp.a_from_b.x - truth.x, lp.a_from_b.y - truth.y) < 0.1
        assert abs(wrap(lp.a_from_b.theta - truth.theta)) < np.radians(0.3)


def test_a_different_area_closes_no_aerial_loop(caplog: pytest.LogCaptureFixture) -> None:
    area_a, _ = _orthophoto(1, 60.0)
    area_b, _ = _orthophoto(2, 60.0)  # same texture statistics, different ground
    vo = AerialOdometry(CAM)
    path = [Pose2(22 + 2.5 * i, 30, 0.0) for i in range(6)]
    stamp = 0
    with caplog.at_level(logging.WARNING):
        for area in (area_a, area_b):
            for pose in path:
                stamp += STEP_NS
                vo.process(CameraFrame(stamp, render([area], CAM, pose, ALTITUDE)), ALTITUDE)
    assert vo.take_loop_closures() == []
    # switching areas loses tracking once (a warning, no crash)
    assert any("no motion estimate" in r.getMessage() for r in caplog.records)


def test_orthomosaic_reproduces_the_orthophoto(flight: Flight) -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 1000, 1000)
    mosaic = Orthomosaic(grid)
    for i, (pose, img) in enumerate(zip(flight.poses[::4], flight.images[::4], strict=True)):
        assert mosaic.add(CameraFrame(i, img), CAM, pose, ALTITUDE) > 50_000
    cover = mosaic.coverage
    assert 0.15 < cover.mean() < 0.6
    ref = cv2.resize(flight.ortho, (1000, 1000), interpolation=cv2.INTER_AREA)
    diff = np.abs(mosaic.image()[cover].astype(float) - ref[cover].astype(float))
    assert float(diff.mean()) < 10.0
    # a shifted reference is much worse: the mosaic is registered, not just similar
    shifted = np.roll(ref, 10, axis=1)
    assert (
        float(np.abs(mosaic.image()[cover].astype(float) - shifted[cover]).mean()) > 2 * diff.mean()
    )


def test_bad_aerial_frames_are_skipped(flight: Flight, caplog: pytest.LogCaptureFixture) -> None:
    vo = AerialOdometry(CAM, loop_closure=False)
    assert vo.process(CameraFrame(STEP_NS, flight.images[0]), ALTITUDE) is None
    with caplog.at_level(logging.WARNING, logger="perception.camera.aerial_vo"):
        assert vo.process(CameraFrame(2 * STEP_NS, flight.images[1]), math.nan) is None
        assert (
            vo.process(CameraFrame(3 * STEP_NS, np.zeros((480, 640), np.uint8)), ALTITUDE) is None
        )
        assert vo.process(CameraFrame(4 * STEP_NS, flight.images[1][:100]), ALTITUDE) is None
        assert vo.process(CameraFrame(0, flight.images[1]), ALTITUDE) is None
    assert len(caplog.records) == 4
    meas = vo.process(CameraFrame(5 * STEP_NS, flight.images[1]), ALTITUDE)
    assert meas is not None and meas.stamp_a == STEP_NS


def test_ground_points_and_rigid_fit_are_consistent() -> None:
    f, cx, cy = CAM.fx, CAM.cx, CAM.cy
    # the principal point is straight below; a pixel f to the right is 1 altitude to the right
    g = ground_points(np.array([[cx, cy], [cx + f, cy], [cx, cy - f]]), CAM, 10.0)
    np.testing.assert_allclose(g, [[0, 0], [0, -10], [10, 0]], atol=1e-9)
    rng = np.random.default_rng(0)
    pb = rng.uniform(-10, 10, (50, 2))
    truth = Pose2(1.0, -2.0, 0.3)
    pa = truth.transform_points(pb) + rng.normal(0, 0.01, (50, 2))
    pose, cov, rms = rigid_fit(pa, pb)
    assert abs(pose.x - 1.0) < 0.01 and abs(pose.y + 2.0) < 0.01 and abs(pose.theta - 0.3) < 1e-3
    assert 0.005 < rms < 0.02
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_orthomosaic_skips_unusable_frames(
    flight: Flight, caplog: pytest.LogCaptureFixture
) -> None:
    mosaic = Orthomosaic(GridSpec(0.1, 0.0, 0.0, 1000, 1000))
    pose = flight.poses[0]
    with caplog.at_level(logging.WARNING, logger="perception.camera.aerial_vo"):
        assert mosaic.add(CameraFrame(0, flight.images[0][:100]), CAM, pose, ALTITUDE) == 0
        assert mosaic.add(CameraFrame(1, flight.images[0]), CAM, pose, math.nan) == 0
        assert mosaic.add(CameraFrame(2, flight.images[0]), CAM, pose, -5.0) == 0
    assert len(caplog.records) == 3
    assert not mosaic.coverage.any()
    # a frame entirely outside the grid touches nothing and does not fail
    far = Pose2(500.0, 500.0, 0.0)
    assert mosaic.add(CameraFrame(3, flight.images[0]), CAM, far, ALTITUDE) == 0
