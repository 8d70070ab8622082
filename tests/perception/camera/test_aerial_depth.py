"""Motion stereo of the downward camera: heights of a box of known height on the ground."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.camera.aerial_depth import (
    HeightMap,
    View,
    half_grey,
    patch_heights,
    sweep_heights,
)
from perception.camera.terrain_cues import ground_cues
from semslam.core.errors import UsageError
from semslam.core.records import CameraFrame
from semslam.core.se2 import Pose2
from tests.perception.camera.cameras import downward_camera
from tests.perception.camera.images import texture
from tests.perception.camera.scenes import Plane, ground, render

CAM = downward_camera()
BOX = (-2.0, -3.0, 4.0, 6.0)  # x0, y0, size x, size y (m)
BOX_HEIGHT = 6.0


def _box(rng: np.random.Generator, height: float) -> list[Plane]:
    """A box standing on the ground: its textured top and four textured sides."""
    x0, y0, sx, sy = BOX
    res = 0.02
    top = Plane(
        np.array([x0, y0, height]),
        np.array([1.0, 0.0, 0.0]),
        np.array([0.0, 1.0, 0.0]),
        texture(rng, int(sy / res), int(sx / res), colour=True),
        res,
    )
    corners = [(x0, y0), (x0 + sx, y0), (x0 + sx, y0 + sy), (x0, y0 + sy)]
    sides = []
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        a3, b3 = np.array([*a, 0.0]), np.array([*b, 0.0])
        length = float(np.linalg.norm(b3 - a3))
        img = texture(rng, int(height / res), int(length / res), colour=True)
        sides.append(Plane(a3, (b3 - a3) / length, np.array([0.0, 0.0, 1.0]), img, res))
    return [top, *sides]


@pytest.fixture(scope="module")
def scene() -> list[Plane]:
    rng = np.random.default_rng(3)
    return [ground(rng, -20.0, -20.0, 40.0, 40.0, 0.04), *_box(rng, BOX_HEIGHT)]


def _truth_height(pose: Pose2, altitude: float, hm: HeightMap) -> np.ndarray:
    """The true height of what each grid pixel shows: the box top where its ray meets
    the top inside the footprint, else the ground (the sides: NaN, left out)."""
    px = hm.pixels()
    fwd = -(px[:, 1] - CAM.cy) / CAM.fy
    left = -(px[:, 0] - CAM.cx) / CAM.fx

    def inside(depth: float, pad: float) -> np.ndarray:
        return _in_box(pose.transform_points(np.column_stack([fwd * depth, left * depth])), pad)

    on_top = inside(altitude - BOX_HEIGHT, 0.0)
    # ground rays that pass near the box (its sides, its rim) are left out
    near = inside(altitude, 1.5) | inside(altitude - BOX_HEIGHT, 1.5)
    out = np.where(on_top, BOX_HEIGHT, np.where(near, np.nan, 0.0))
    return out.reshape(hm.height.shape)


def _in_box(xy: np.ndarray, pad: float) -> np.ndarray:
    x0, y0, sx, sy = BOX
    return (
        (xy[:, 0] > x0 - pad)
        & (xy[:, 0] < x0 + sx + pad)
        & (xy[:, 1] > y0 - pad)
        & (xy[:, 1] < y0 + sy + pad)
    )


def _pair(
    scene: list[Plane], b_offset: tuple[float, float, float], lift: float = 0.4
) -> tuple[HeightMap, Pose2, float]:
    pa, alt_a = Pose2(-1.0, 0.3, 0.1), 20.0
    pb = pa @ Pose2(*b_offset)
    alt_b = alt_a + lift
    ga = half_grey(render(scene, CAM, pa, alt_a))
    gb = half_grey(render(scene, CAM, pb, alt_b))
    return sweep_heights(ga, CAM, alt_a, [View(gb, pa.between(pb), alt_b)]), pa, alt_a


def test_box_height_within_bound(scene: list[Plane]) -> None:
    """A 2 m step at 20 m over a 6 m box: the top's pixels read 6 m, the ground's 0
    (median error < 0.15 m, 99 % within 0.6 m)."""
    hm, pose, alt = _pair(scene, (2.0, 0.1, 0.03))
    truth = _truth_height(pose, alt, hm)
    top = (truth == BOX_HEIGHT) & hm.measured
    flat = (truth == 0.0) & hm.measured
    assert top.sum() > 0.6 * (truth == BOX_HEIGHT).sum()
    assert flat.sum() > 0.6 * (truth == 0.0).sum()
    err_top = np.abs(hm.height[top] - BOX_HEIGHT)
    err_flat = np.abs(hm.height[flat])
    # the candidates are 2 px apart (about 0.35 m of height here), refined by a parabola
    assert np.median(err_top) < 0.15 and np.percentile(err_top, 99) < 0.6
    assert np.median(err_flat) < 0.15 and np.percentile(err_flat, 99) < 0.6


def test_sideways_step_and_turn(scene: list[Plane]) -> None:
    """The epipolar direction follows the motion: a step to the left with a 3 degree
    turn and a descent measures the same box."""
    hm, pose, alt = _pair(scene, (0.3, -1.8, math.radians(3.0)), lift=-0.5)
    truth = _truth_height(pose, alt, hm)
    top = (truth == BOX_HEIGHT) & hm.measured
    assert top.sum() > 0.5 * (truth == BOX_HEIGHT).sum()
    assert np.median(np.abs(hm.height[top] - BOX_HEIGHT)) < 0.15


def test_no_baseline_measures_nothing(scene: list[Plane]) -> None:
    hm, _, _ = _pair(scene, (0.05, 0.0, 0.0), lift=0.0)
    assert not hm.measured.any()


def test_mismatched_images_are_refused() -> None:
    g = np.zeros((CAM.height // 2, CAM.width // 2), np.float32)
    step = Pose2(2.0, 0.0, 0.0)
    with pytest.raises(UsageError, match="do not match"):
        sweep_heights(g, CAM, 20.0, [View(g[:-2], step, 20.0)])
    with pytest.raises(UsageError, match="altitudes"):
        sweep_heights(g, CAM, 3.0, [View(g, step, 20.0)])
    with pytest.raises(UsageError, match="at least one view"):
        sweep_heights(g, CAM, 20.0, [])


def test_patch_heights_and_lifted_cues(scene: list[Plane]) -> None:
    """Patch medians of the measured heights; a roof patch's terrain cue lands on the
    roof (inside the box's footprint), not where its ray meets the ground."""
    hm, pose, alt = _pair(scene, (2.0, 0.1, 0.03))
    p = 16
    lift = patch_heights(hm, p)
    assert lift.shape == (CAM.height // p, CAM.width // p)
    roof = lift > 3.0
    assert roof.sum() >= 10
    # the rest: the ground (0), the box's sides seen obliquely (NaN: not the ground,
    # height not measured) and patches astride the edges
    known = np.isfinite(lift)
    assert np.mean(lift[known & ~roof] == 0.0) > 0.9 and (~known).sum() < 0.05 * lift.size
    # patches astride the roof's edge mix the two heights
    err = np.abs(lift[roof] - BOX_HEIGHT)
    assert np.median(err) < 0.15 and np.mean(err < 0.4) > 0.9
    frame = CameraFrame(0, render(scene, CAM, pose, alt))
    flat = ground_cues(frame, CAM, pose, alt, max_range_m=math.inf)
    lifted = ground_cues(
        frame, CAM, pose, alt, max_range_m=math.inf, patch_height_m=np.where(roof, lift, 0.0)
    )
    assert len(flat) == len(lifted)
    moved = np.any(flat.xy != lifted.xy, axis=1)
    assert moved.sum() == roof.sum()
    # lifted: on the roof (a patch astride the edge has its centre at most half a patch,
    # 0.2 m at 14 m, outside); on the ground plane, the same patches spill far outside
    assert _in_box(lifted.xy[moved], 0.25).all()
    assert _in_box(flat.xy[moved], 0.25).mean() < 0.8
    # a patch of unknown height (NaN) is not taken for ground: no sample
    hidden = np.where(roof, np.nan, 0.0)
    assert len(ground_cues(frame, CAM, pose, alt, max_range_m=math.inf, patch_height_m=hidden)) == (
        len(flat) - roof.sum()
    )
    with pytest.raises(ValueError, match="patch_height_m"):
        ground_cues(frame, CAM, pose, alt, max_range_m=math.inf, patch_height_m=lift[:-1])


def test_a_patch_that_tells_nothing_is_ground_or_no_claim() -> None:
    """A blank frame (no texture: no height, no ground, no not-ground): its patches are
    the ground by default, and no claim (NaN) when asked so."""
    g = np.full((CAM.height // 2, CAM.width // 2), 90.0, np.float32)
    hm = sweep_heights(g, CAM, 20.0, [View(g, Pose2(2.0, 0.0, 0.0), 20.0)])
    assert not hm.measured.any()
    assert np.all(patch_heights(hm, 16) == 0.0)
    assert np.isnan(patch_heights(hm, 16, unknown=math.nan)).all()
    with pytest.raises(UsageError, match="multiple of"):
        patch_heights(hm, 15)
