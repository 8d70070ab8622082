"""Occupancy: vectorised ray casting, tiled storage, per-submap composition."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import LayersConfig
from mapping.errors import MappingError
from mapping.layers import SubmapOccupancy, TiledLogOdds, build_occupancy, cast_scan
from semslam.core.grid import GridSpec
from semslam.core.records import LidarScan, LidarSpec
from tests.mapping.layers import toyworld as tw


def test_single_beam_marks_its_end_cell_hit_and_the_cells_before_it_free() -> None:
    cfg = LayersConfig(resolution=0.1)
    st = TiledLogOdds(0.1)
    cast_scan(st, (0.05, 0.05, 0.0), np.array([0.0]), np.array([1.0]), 0.05, 6.0, cfg)
    r0, c0, arr = st.dense()
    # cells along +x from (0,0): cols 0..9 free, col 10 hit
    row = arr[0 - r0]
    assert row[10 - c0] == pytest.approx(cfg.log_odds_hit)
    assert np.all(row[0 - c0 : 10 - c0] == pytest.approx(cfg.log_odds_miss))
    assert np.count_nonzero(arr) == 11


def test_no_return_beams_clear_free_space_only_when_configured() -> None:
    ang, rng = np.array([0.0]), np.array([np.inf])
    on = TiledLogOdds(0.1)
    cast_scan(on, (0.05, 0.05, 0.0), ang, rng, 0.05, 2.0, LayersConfig())
    off = TiledLogOdds(0.1)
    cast_scan(off, (0.05, 0.05, 0.0), ang, rng, 0.05, 2.0, LayersConfig(clear_no_return=False))
    assert np.all(on.dense()[2] <= 0) and np.count_nonzero(on.dense()[2]) >= 18
    assert not off.tiles
    nan = TiledLogOdds(0.1)
    cast_scan(nan, (0.05, 0.05, 0.0), ang, np.array([np.nan]), 0.05, 2.0, LayersConfig())
    assert not nan.tiles


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_occupied_cells_lie_on_obstacles_and_clear_cells_are_free(seed: int) -> None:
    w = tw.make_world(seed)
    rng = np.random.default_rng(seed)
    spec = tw.lidar_spec()
    poses = tw.path(w)[::2]
    ranges = np.stack([tw.scan(w, p, spec, rng) for p in poses])
    occ = build_occupancy(poses, ranges, spec, LayersConfig(), grid=w.grid)
    p = occ.p_occupied
    occupied = occ.observed & (p > 0.6)
    free = occ.observed & (p < 0.4)
    assert occupied.sum() > 200
    # every occupied cell is within a cell diagonal of a true surface
    assert np.percentile(w.distance[occupied], 99) <= 0.15
    clear = occ.observed & (w.distance > 0.3)
    assert free[clear].mean() >= 0.98


def test_memory_grows_with_the_explored_area_not_the_bounding_box() -> None:
    spec = LidarSpec(-np.pi, np.pi / 180, 360, 0.05, 5.0, 5.0)
    occ = SubmapOccupancy(spec, LayersConfig(), scans_per_submap=1)
    ranges = np.full(360, 3.0)
    occ.insert(0, (0.0, 0.0, 0.0), ranges)
    one = occ.memory_bytes
    occ.insert(1, (2000.0, 1500.0, 0.0), ranges)
    # two 6 m x 6 m patches 2.5 km apart: a dense bounding box would need ~2 GB
    assert occ.memory_bytes == 2 * one
    assert occ.memory_bytes < 1_000_000


def _toy_run(seed: int) -> tuple[tw.ToyWorld, LidarSpec, np.ndarray, np.ndarray]:
    w = tw.make_world(seed)
    rng = np.random.default_rng(seed)
    spec = tw.lidar_spec()
    poses = tw.path(w)[:120]
    ranges = np.stack([tw.scan(w, p, spec, rng) for p in poses])
    return w, spec, poses, ranges


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_rigid_submap_correction_recomposes_without_recasting(seed: int) -> None:
    w, spec, poses, ranges = _toy_run(seed)
    occ = SubmapOccupancy(spec, LayersConfig(), scans_per_submap=30)
    for i, (p, r) in enumerate(zip(poses, ranges, strict=True)):
        occ.insert(i, p, r)
    assert occ.casts == len(poses)
    before = occ.compose(poses, w.grid)
    corrected = poses.copy()
    corrected[60:90, 1] += 0.3  # the third submap moves as a block
    after = occ.compose(corrected, w.grid)
    assert occ.casts == len(poses)
    fresh = build_occupancy(corrected, ranges, spec, LayersConfig(), grid=w.grid)
    both = after.observed & fresh.observed
    agree = (after.p_occupied[both] > 0.5) == (fresh.p_occupied[both] > 0.5)
    assert agree.mean() >= 0.97
    assert not np.array_equal(before.log_odds, after.log_odds)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_correction_inside_a_submap_recasts_only_that_submap(seed: int) -> None:
    w, spec, poses, ranges = _toy_run(seed)
    occ = SubmapOccupancy(spec, LayersConfig(), scans_per_submap=30)
    for i, (p, r) in enumerate(zip(poses, ranges, strict=True)):
        occ.insert(i, p, r)
    corrected = poses.copy()
    corrected[40, 0] += 0.2  # one pose of the second submap, relative to its anchor
    out = occ.compose(corrected, w.grid)
    assert occ.casts == len(poses) + 30
    fresh = build_occupancy(corrected, ranges, spec, LayersConfig(), grid=w.grid)
    both = out.observed & fresh.observed
    assert ((out.p_occupied[both] > 0.5) == (fresh.p_occupied[both] > 0.5)).mean() >= 0.99


def test_build_occupancy_takes_lidar_scan_records_or_a_ranges_array() -> None:
    spec = LidarSpec(-np.pi, np.pi / 180, 360, 0.05, 5.0, 5.0)
    ranges = np.full((3, 360), 2.0)
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.1], [1.0, 0.2, 0.2]])
    scans = [LidarScan.from_spec(spec, i, r) for i, r in enumerate(ranges)]
    grid = GridSpec.covering(-3, -3, 4, 3, 0.1)
    a = build_occupancy(poses, ranges, spec, grid=grid)
    b = build_occupancy(poses, scans, spec, grid=grid)
    assert np.array_equal(a.log_odds, b.log_odds)
    default_grid = build_occupancy(poses, ranges, spec)
    assert default_grid.observed.sum() == a.observed.sum()


def test_insert_rejects_a_scan_of_the_wrong_width_and_decreasing_indices() -> None:
    spec = LidarSpec(-np.pi, np.pi / 180, 360, 0.05, 5.0, 5.0)
    occ = SubmapOccupancy(spec)
    with pytest.raises(MappingError, match="beams"):
        occ.insert(0, (0, 0, 0), np.ones(100))
    occ.insert(3, (0, 0, 0), np.ones(360))
    with pytest.raises(MappingError, match="increase"):
        occ.insert(3, (0, 0, 0), np.ones(360))
    with pytest.raises(MappingError, match="poses"):
        occ.compose(np.zeros((2, 3)))


def test_a_dropout_among_returns_clears_only_up_to_the_surface_its_neighbours_hit() -> None:
    # a wall 2 m ahead across 11 beams; the middle beam drops out (inf)
    spec_angles = np.deg2rad(np.arange(-5, 6, 1.0))
    ranges = 2.0 / np.cos(spec_angles)
    ranges[5] = np.inf
    st = TiledLogOdds(0.1)
    cast_scan(st, (0.05, 0.05, 0.0), spec_angles, ranges, 0.05, 6.0, LayersConfig())
    r0, c0, arr = st.dense()
    row = arr[0 - r0]
    assert np.all(row[0 - c0 : 19 - c0] < 0)  # free in front of the wall
    assert row.shape[0] <= 22 - c0 or np.all(row[22 - c0 :] == 0)  # nothing behind it
    # a lone no-return beam in open space still clears to range_max
    open_st = TiledLogOdds(0.1)
    cast_scan(
        open_st, (0.05, 0.05, 0.0), spec_angles, np.full(11, np.inf), 0.05, 6.0, LayersConfig()
    )
    assert np.count_nonzero(open_st.dense()[2][0 - open_st.dense()[0]] < 0) >= 55
