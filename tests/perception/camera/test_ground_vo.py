"""Ground-plane visual odometry of the forward camera (perception.camera.GroundOdometry)."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from perception.camera import GroundOdometry, GroundView, ground_mask, ground_motion
from perception.camera.ground_vo import seeded_ground_motion
from perception.camera.orb import grey_image
from perception.config import CameraConfig, GroundVoConfig
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from tests.perception.camera.cameras import forward_camera
from tests.perception.camera.scenes import Plane, ground, render, wall

CAMERA = forward_camera(height_m=0.5)


def _scene(seed: int, with_wall: bool = True) -> list[Plane]:
    rng = np.random.default_rng(seed)
    planes = [ground(rng, -2.0, -6.0, 14.0, 12.0, resolution=0.02)]
    if with_wall:
        # a wall 3.5 m ahead across part of the view: its lower rows look like ground
        # beyond it and must not be taken for ground points
        planes.insert(0, wall(rng, (3.5, 0.4), (3.5, 3.0), height_m=1.0))
    return planes


def _frame(planes: list[Plane], pose: Pose2, stamp: int, camera: CameraModel) -> CameraFrame:
    return CameraFrame(stamp, render(planes, camera, pose))


def _motion(seed: int) -> Pose2:
    rng = np.random.default_rng(100 + seed)
    return Pose2(
        float(rng.uniform(0.15, 0.35)),
        float(rng.uniform(-0.01, 0.01)),
        float(rng.uniform(-0.06, 0.06)),
    )


@pytest.mark.parametrize("seed", range(4))
def test_relative_pose_follows_the_truth(seed: int) -> None:
    planes = _scene(seed, with_wall=False)
    start = Pose2(0.0, 0.0, float(np.random.default_rng(seed).uniform(-0.2, 0.2)))
    step = _motion(seed)
    vo = GroundOdometry(CAMERA)
    assert vo.process(_frame(planes, start, 1, CAMERA)) is None  # the first frame: no motion
    meas = vo.process(_frame(planes, start @ step, 2, CAMERA))
    assert meas is not None and (meas.stamp_a, meas.stamp_b) == (1, 2)
    err = meas.a_from_b.as_array() - step.as_array()
    # 0.2-2.3 mm, 0.0-2 mm, 0.1-1.2 mrad on these seeds
    assert abs(err[0]) < 0.004, err
    assert abs(err[1]) < 0.006, err
    assert abs(err[2]) < 0.003, err
    sd = np.sqrt(np.diag(meas.covariance))
    assert np.all(np.abs(err) < 3.0 * sd), (err, sd)


@pytest.mark.parametrize("seed", range(4))
def test_a_wall_in_view_is_not_taken_for_ground(seed: int) -> None:
    """A wall 3.5 m ahead: its lower rows back-project beyond it, onto ground that moves
    otherwise. The estimate stays within a few per cent of the step and within three of
    its (wider) standard deviations.
    (The worst of these seeds: 10 mm on a 0.32 m step, against 0.4 mm without the wall.)"""
    planes = _scene(seed, with_wall=True)
    start = Pose2(0.0, 0.0, float(np.random.default_rng(seed).uniform(-0.2, 0.2)))
    step = _motion(seed)
    vo = GroundOdometry(CAMERA)
    vo.process(_frame(planes, start, 1, CAMERA))
    meas = vo.process(_frame(planes, start @ step, 2, CAMERA))
    assert meas is not None
    err = meas.a_from_b.as_array() - step.as_array()
    assert abs(err[0]) < 0.05 * step.x, err
    sd = np.sqrt(np.diag(meas.covariance))
    assert np.all(np.abs(err) < 3.0 * sd), (err, sd)


def test_distance_is_metric_over_a_drive() -> None:
    """Chained over a 3 m drive with turns, the distance is right to a few tenths of a
    percent (the wheels' scale error is 0.1-0.2 %): a wrong camera height would show."""
    planes = _scene(7, with_wall=False)
    pose = Pose2(0.0, -1.0, 0.1)
    vo = GroundOdometry(CAMERA)
    vo.process(_frame(planes, pose, 1, CAMERA))
    travelled = measured = 0.0
    for k in range(12):
        step = Pose2(0.25, 0.0, 0.03 * np.sin(k))
        pose = pose @ step
        meas = vo.process(_frame(planes, pose, k + 2, CAMERA))
        assert meas is not None
        travelled += step.x
        measured += float(np.hypot(meas.a_from_b.x, meas.a_from_b.y))
    assert abs(measured / travelled - 1.0) < 0.003, measured / travelled
    # the same images through a camera model 5 cm too high: 10 % too long
    high = CAMERA.robot_from_camera.copy()
    high[2, 3] += 0.05
    wrong = GroundOdometry(replace(CAMERA, robot_from_camera=high))
    pose = Pose2(0.0, -1.0, 0.1)
    wrong.process(_frame(planes, pose, 1, CAMERA))
    meas = wrong.process(_frame(planes, pose @ Pose2(0.25, 0.0, 0.0), 2, CAMERA))
    assert meas is not None and meas.a_from_b.x > 0.25 * 1.05


def test_blank_and_black_frames_are_skipped(caplog: pytest.LogCaptureFixture) -> None:
    planes = _scene(1)
    vo = GroundOdometry(CAMERA)
    assert vo.process(_frame(planes, Pose2(0.0, 0.0, 0.0), 1, CAMERA)) is None
    black = CameraFrame(2, np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8))
    with caplog.at_level(logging.WARNING):
        assert vo.process(black) is None
    assert any("skipped" in r.getMessage() for r in caplog.records)
    # the black frame left the reference as it was: the next good frame pairs with it
    meas = vo.process(_frame(planes, Pose2(0.2, 0.0, 0.0), 3, CAMERA))
    assert meas is not None and meas.stamp_a == 1
    assert abs(meas.a_from_b.x - 0.2) < 0.003
    # out of order
    with caplog.at_level(logging.WARNING):
        assert vo.process(_frame(planes, Pose2(0.3, 0.0, 0.0), 3, CAMERA)) is None
    assert any("not after" in r.getMessage() for r in caplog.records)


def test_textureless_ground_and_a_small_patch_give_no_motion() -> None:
    grey_ground = np.full((400, 400, 3), 128, np.uint8)
    flat = [Plane(np.array([-2.0, -4.0, 0.0]), np.eye(3)[0], np.eye(3)[1], grey_ground, 0.02)]
    vo = GroundOdometry(CAMERA)
    vo.process(_frame(flat, Pose2(0.0, 0.0, 0.0), 1, CAMERA))
    assert vo.process(_frame(flat, Pose2(0.2, 0.0, 0.0), 2, CAMERA)) is None
    assert vo.failures == 1
    # texture in one corner only: a degenerate spread in the image
    cfg = CameraConfig()
    planes = _scene(3, with_wall=False)
    a = grey_image(render(planes, CAMERA, Pose2(0.0, 0.0, 0.0)), cfg)
    b = grey_image(render(planes, CAMERA, Pose2(0.2, 0.0, 0.0)), cfg)
    patch = np.zeros_like(a, dtype=bool)
    patch[190:225, 40:80] = True
    a, b = np.where(patch, a, 128).astype(np.uint8), np.where(patch, b, 128).astype(np.uint8)
    loose = replace(cfg, ground_vo=replace(cfg.ground_vo, min_inliers=4))
    va, vb = GroundView.build(1, a, CAMERA, loose), GroundView.build(2, b, CAMERA, loose)
    assert ground_motion(va, vb, CAMERA, loose) is None


def test_ground_mask_is_the_ground_within_range() -> None:
    mask = ground_mask(CAMERA, 5.0)
    rows = np.flatnonzero(mask.any(axis=1))
    # f = 228.5 px, 0.5 m up: 5 m ahead is about 23 px below the horizon (row 119.5)
    assert rows.min() > CAMERA.cy + 15 and rows.max() == CAMERA.height - 1
    assert not mask[: int(CAMERA.cy)].any()


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="max_range_m"):
        GroundVoConfig(max_range_m=0.0)
    with pytest.raises(ValueError, match="min_inliers"):
        GroundVoConfig(min_inliers=2)


@pytest.mark.parametrize("seed", range(4))
def test_a_wheel_guess_tracks_every_keypoint_and_follows_the_truth(seed: int) -> None:
    """Seeded with a guess 1 % long and 4 mrad off in heading (the wheels' and the
    uncorrected gyro's errors are smaller), the tracked estimate is as accurate as the
    matched one, from several times its inliers."""
    planes = _scene(seed, with_wall=False)
    start = Pose2(0.0, 0.0, float(np.random.default_rng(seed).uniform(-0.2, 0.2)))
    step = _motion(seed)
    cfg = CameraConfig()
    a = GroundView.build(1, grey_image(render(planes, CAMERA, start), cfg), CAMERA, cfg)
    b = GroundView.build(2, grey_image(render(planes, CAMERA, start @ step), cfg), CAMERA, cfg)
    guess = Pose2(step.x * 1.01, step.y, step.theta + 0.004)
    seeded = seeded_ground_motion(a, b, CAMERA, guess, cfg)
    matched = ground_motion(a, b, CAMERA, cfg)
    assert seeded is not None and matched is not None
    err = seeded.a_from_b.as_array() - step.as_array()
    assert abs(err[0]) < 0.004 and abs(err[1]) < 0.006 and abs(err[2]) < 0.003, err
    assert seeded.inliers > 2 * matched.inliers, (seeded.inliers, matched.inliers)
    sd = np.sqrt(np.diag(seeded.covariance))
    assert np.all(np.abs(err) < 3.0 * sd), (err, sd)
    # GroundOdometry takes the guess the same way; a guess far off finds no motion
    vo = GroundOdometry(CAMERA, cfg)
    vo.process(CameraFrame(1, render(planes, CAMERA, start)))
    far = Pose2(step.x + 0.3, step.y, step.theta)
    assert vo.process(CameraFrame(2, render(planes, CAMERA, start @ step)), far) is None
    assert vo.failures == 1
