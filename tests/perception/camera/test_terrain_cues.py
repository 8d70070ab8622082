from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from perception.camera.terrain_cues import FEATURE_NAMES, GroundCues, ground_cues
from semslam.core.cues import ImageCues
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from tests.perception.camera.cameras import downward_camera, forward_camera
from tests.perception.camera.scenes import ground, render

SQUARE_M = 1.0
RES = 0.02


def _checker(seed: int, size_m: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """A ground of 1 m squares of random flat colours: (texture image, colour per square)."""
    rng = np.random.default_rng(seed)
    n = int(size_m / SQUARE_M)
    colours = rng.integers(20, 236, (n, n, 3)).astype(np.uint8)
    px = int(SQUARE_M / RES)
    return np.repeat(np.repeat(colours, px, axis=0), px, axis=1), colours


def _expected(colours: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour of the square under each xy and whether xy is well inside a square."""
    ij = np.floor(xy / SQUARE_M).astype(int)
    frac = xy / SQUARE_M - ij
    inner = np.all((frac > 0.25) & (frac < 0.75), axis=1)
    return colours[ij[:, 1], ij[:, 0]].astype(float), inner


@pytest.mark.parametrize(
    ("camera", "pose", "altitude", "max_range", "near_m"),
    [
        # a 16 px patch of the low ground camera covers ~1 m of ground at 2.5 m: check near ones
        (forward_camera(), Pose2(10.0, 12.0, 0.7), 0.0, None, 2.0),
        (downward_camera(), Pose2(20.0, 20.0, -0.4), 15.0, math.inf, math.inf),
    ],
    ids=["ground-camera", "aerial-camera"],
)
def test_ground_cues_land_on_the_right_world_colour(
    camera: CameraModel, pose: Pose2, altitude: float, max_range: float | None, near_m: float
) -> None:
    image, colours = _checker(0)
    plane = ground(np.random.default_rng(0), 0.0, 0.0, 40.0, 40.0, RES, image=image)
    frame = CameraFrame(7, render([plane], camera, pose, altitude))
    cues = ground_cues(frame, camera, pose, altitude, max_range_m=max_range)
    assert cues.stamp == 7 and len(cues) >= 40
    assert cues.features.shape == (len(cues), len(FEATURE_NAMES))
    expected, inner = _expected(colours, cues.xy)
    inner &= np.hypot(cues.xy[:, 0] - pose.x, cues.xy[:, 1] - pose.y) < near_m
    assert inner.sum() >= 15
    err = np.abs(cues.rgb[inner] - expected[inner]).max(axis=1)
    assert np.mean(err < 12.0) > 0.9
    # flat squares have little texture inside; weights fall with distance
    assert np.median(cues.feature("grey_std")[inner]) < 0.05
    assert np.all((cues.weight > 0) & (cues.weight <= 1))


def test_ground_camera_cues_stay_below_the_horizon_and_within_range() -> None:
    image, _ = _checker(1)
    plane = ground(np.random.default_rng(1), 0.0, 0.0, 40.0, 40.0, RES, image=image)
    cam, pose = forward_camera(), Pose2(5.0, 20.0, 0.0)
    cues = ground_cues(CameraFrame(0, render([plane], cam, pose)), cam, pose)
    rel = pose.inverse().transform_points(cues.xy)
    assert np.all(rel[:, 0] > 0)  # in front of the robot
    assert np.all(np.hypot(rel[:, 0], rel[:, 1]) <= 8.0 + 1e-9)
    near = cues.weight[np.argmin(np.hypot(rel[:, 0], rel[:, 1]))]
    assert near == pytest.approx(cues.weight.max())


def test_texture_features_separate_smooth_from_rough_ground() -> None:
    rng = np.random.default_rng(2)
    smooth = np.full((500, 500, 3), 120, np.uint8)
    rough = rng.integers(0, 256, (500, 500, 3)).astype(np.uint8)
    cam, pose = downward_camera(), Pose2(5.0, 5.0, 0.0)
    out = []
    for img in (smooth, rough):
        plane = ground(rng, 0.0, 0.0, 10.0, 10.0, 0.02, image=img)
        cues = ground_cues(
            CameraFrame(0, render([plane], cam, pose, 3.0)), cam, pose, 3.0, max_range_m=1.5
        )
        out.append(cues)
    assert np.median(out[1].feature("gradient")) > 5 * np.median(out[0].feature("gradient")) + 0.01
    assert np.median(out[1].feature("grey_std")) > 5 * np.median(out[0].feature("grey_std")) + 0.01


def test_cues_convert_to_core_image_cues() -> None:
    image, _ = _checker(3)
    plane = ground(np.random.default_rng(3), 0.0, 0.0, 40.0, 40.0, RES, image=image)
    cam, pose = forward_camera(), Pose2(10.0, 10.0, 0.3)
    cues = ground_cues(CameraFrame(0, render([plane], cam, pose)), cam, pose)
    ic = cues.to_image_cues()
    assert isinstance(ic, ImageCues)
    assert len(ic) == len(cues)
    np.testing.assert_allclose(ic.xy, cues.xy)
    np.testing.assert_allclose(ic.weight, cues.weight)


def test_bad_frames_give_no_cues_and_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    cam = forward_camera()
    with caplog.at_level(logging.WARNING, logger="perception.camera.terrain_cues"):
        assert (
            len(ground_cues(CameraFrame(0, np.zeros((240, 320, 3), np.uint8)), cam, Pose2())) == 0
        )
        assert (
            len(ground_cues(CameraFrame(1, np.zeros((10, 10), np.uint8) + 50), cam, Pose2())) == 0
        )
    assert len(caplog.records) == 2
    assert len(GroundCues.empty(3)) == 0
