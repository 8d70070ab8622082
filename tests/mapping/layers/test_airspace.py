"""The airspace a downward camera saw free (``airspace_seen_free``): a column is seen free
at a height only by rays that pass through it to a surface below, not by seeing the
ground under it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.errors import MappingError
from mapping.layers.evidence import airspace_seen_free
from semslam.core.grid import GridSpec
from semslam.core.records import CameraModel

ALT = 30.0
BLOCK = 4


def _down_camera() -> CameraModel:
    """640 x 480, 60 degrees across, looking straight down (image up = forward)."""
    fx = 320.0 / math.tan(math.radians(30.0))
    rot = np.eye(4)
    rot[:3, :3] = [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    return CameraModel(640, 480, fx, fx, 320.0, 240.0, robot_from_camera=rot)


def _surface(model: CameraModel, disc: tuple[float, float, float, float] | None) -> np.ndarray:
    """The height of what each ``BLOCK``-pixel block shows from (0, 0, yaw 0) at ``ALT``:
    the ground, or a flat disc ``(x, y, radius, height)`` where a block's ray meets it."""
    v, u = np.mgrid[0 : model.height : BLOCK, 0 : model.width : BLOCK].astype(np.float64)
    u, v = u + BLOCK / 2, v + BLOCK / 2
    # forward = -(v - cy) / fy per metre of depth, left = -(u - cx) / fx
    fwd, left = -(v - model.cy) / model.fy, -(u - model.cx) / model.fx
    out = np.zeros(u.shape)
    if disc is not None:
        x, y, r, h = disc
        d = ALT - h
        on = np.hypot(fwd * d - x, left * d - y) <= r
        out[on] = h
    return out


def _grid() -> GridSpec:
    return GridSpec(0.5, -30.0, -30.0, 120, 120)


def _cell(grid: GridSpec, x: float, y: float) -> tuple[int, int]:
    r, c = grid.world_to_cell(np.array([[x, y]]))[0]
    return int(r), int(c)


def test_the_column_is_seen_free_near_the_nadir_but_not_beyond_the_frame_at_its_height() -> None:
    model, grid = _down_camera(), _grid()
    heights = np.array([10.0, 20.0])
    free = airspace_seen_free(
        grid, model, np.zeros((1, 3)), [ALT], [_surface(model, None)], heights, BLOCK
    )
    # the image reaches 0.577 m across per metre of depth: 11.5 m at 10 m up, 5.8 m at 20 m
    near, side = _cell(grid, 0.0, 3.0), _cell(grid, 0.0, 9.0)
    assert free[0][near] == 1 and free[1][near] == 1
    assert free[0][side] == 1 and free[1][side] == 0
    # the ground at 15 m aside is in the image (17 m reach), its column is not
    far = _cell(grid, 0.0, 15.0)
    assert free[:, far[0], far[1]].sum() == 0


def test_a_thin_disc_blocks_the_heights_just_above_it_though_oblique_rays_pass_under_it() -> None:
    model, grid = _down_camera(), _grid()
    disc = (0.0, 8.0, 2.0, 15.0)  # a canopy drawn as a flat disc, 8 m beside the nadir
    heights = np.arange(10.0, 20.01, 0.5)
    surf = _surface(model, disc)
    assert (surf == 15.0).any()
    free = airspace_seen_free(grid, model, np.zeros((1, 3)), [ALT], [surf], heights, BLOCK)
    under = _cell(grid, 0.0, 6.5)  # under the disc's near rim
    column = free[:, under[0], under[1]]
    # the rays through the column 10 m up pass beneath the disc to the ground
    assert column[heights == 10.0][0] == 1
    # within the margin (1 m) above the disc the rays end on it: not seen free, so the
    # column is not clear
    assert column[heights == 15.0][0] == 0 and column[heights == 15.5][0] == 0
    assert column[heights == 17.0][0] == 1
    assert not column.all()
    # without the disc the same column is seen free at every height in the frame there
    clear = airspace_seen_free(
        grid, model, np.zeros((1, 3)), [ALT], [_surface(model, None)], heights, BLOCK
    )
    assert clear[:, under[0], under[1]][heights <= 15.0].all()


def test_unknown_surfaces_see_nothing_free_and_views_add_up() -> None:
    model, grid = _down_camera(), _grid()
    heights = np.array([12.0])
    nan = np.full(_surface(model, None).shape, np.nan)
    ground = _surface(model, None)
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.7]])
    none = airspace_seen_free(grid, model, poses, [ALT, ALT], [nan, nan], heights, BLOCK)
    assert none.sum() == 0
    two = airspace_seen_free(grid, model, poses, [ALT, ALT], [ground, ground], heights, BLOCK)
    assert two[0][_cell(grid, 0.0, 0.0)] == 2
    # a camera below the height sees nothing of it
    low = airspace_seen_free(grid, model, poses[:1], [11.0], [ground], heights, BLOCK)
    assert low.sum() == 0


def test_mismatched_views_are_one_clear_error() -> None:
    model, grid = _down_camera(), _grid()
    with pytest.raises(MappingError, match="one of each per view"):
        airspace_seen_free(grid, model, np.zeros((2, 3)), [ALT], [], np.array([10.0]), BLOCK)
