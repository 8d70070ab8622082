"""Occupancy of a long run: the keyframes' rows read in place, float32 ranges kept as
they are, and composition without every submap's dense window alive at once."""

from __future__ import annotations

import tracemalloc
from typing import Any

import numpy as np
import pytest

from mapping.config import LayersConfig
from mapping.errors import MappingError
from mapping.layers import SubmapOccupancy, build_occupancy
from semslam.core.records import LidarSpec


def _corridor(n: int, seed: int = 0) -> tuple[LidarSpec, np.ndarray, np.ndarray]:
    """``n`` poses along a 0.3 m-step path and float32 scans of walls 1.5-3 m away."""
    spec = LidarSpec(-np.pi, np.pi / 90, 180, 0.05, 4.0, 5.0)
    rng = np.random.default_rng(seed)
    poses = np.stack([np.arange(n) * 0.3, 0.2 * np.sin(np.arange(n) / 7), np.zeros(n)], 1)
    ranges = rng.uniform(1.5, 3.0, (n, spec.beams)).astype(np.float32)
    ranges[:, ::17] = np.inf  # some no-return beams
    return spec, poses, ranges


def test_rows_of_a_whole_runs_ranges_give_the_grid_of_the_copied_rows() -> None:
    spec, poses, ranges = _corridor(40)
    rows = np.arange(0, 80, 2) % 40
    every = np.repeat(ranges, 2, axis=0)  # a "run" of 80 scans; keyframes every 2nd
    a = build_occupancy(poses, every, spec, rows=rows * 2)
    b = build_occupancy(poses, np.asarray(ranges[rows], np.float64), spec)
    assert a.grid == b.grid
    assert a.log_odds.tobytes() == b.log_odds.tobytes()
    assert np.array_equal(a.observed, b.observed)


def test_float32_scans_are_kept_as_they_are_and_cast_like_float64() -> None:
    spec, poses, ranges = _corridor(12)
    occ = SubmapOccupancy(spec, LayersConfig(scans_per_submap=5))
    for i in range(len(poses)):
        occ.insert(i, poses[i], ranges[i])
    kept = [r for sm in occ.submaps for r in sm.ranges]
    assert all(r.dtype == np.float32 and np.shares_memory(r, ranges) for r in kept)
    a = occ.compose(poses)
    b = build_occupancy(poses, ranges.astype(np.float64), spec, LayersConfig(scans_per_submap=5))
    assert a.log_odds.tobytes() == b.log_odds.tobytes()


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        (np.arange(5), "poses but"),
        (np.array([0, 1, 2, 40]), r"\[0, 40\)"),
        (np.array([0, -1, 2, 3]), r"\[0, 40\)"),
        (np.array([0.0, 1.0, 2.0, 3.0]), "integer"),
    ],
)
def test_bad_rows_are_one_clear_error(rows: np.ndarray, match: str) -> None:
    spec, poses, ranges = _corridor(40)
    with pytest.raises(MappingError, match=match):
        build_occupancy(poses[:4], ranges, spec, rows=rows)


def test_compose_holds_one_submap_window_at_a_time() -> None:
    spec, poses, ranges = _corridor(300)
    occ = SubmapOccupancy(spec, LayersConfig(scans_per_submap=5))
    for i in range(len(poses)):
        occ.insert(i, poses[i], ranges[i])
    assert len(occ.submaps) == 60
    tracemalloc.start()
    try:
        out = occ.compose(poses)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # the output (float32 log-odds + bool observed) and one submap's window with its
    # resampling temporaries; every window at once would be about the tiles' size again
    grid_bytes = out.log_odds.nbytes + out.observed.nbytes
    assert peak < grid_bytes + 0.3 * occ.memory_bytes


def test_cues_without_image_evidence_skip_the_fused_prior_and_equal_it() -> None:
    """A lidar-only run has no image cues: build_cues takes the uniform terrain prior as a
    view instead of fusing nothing into full per-class rasters, with the same cues as
    image cues that fall outside the grid (the fusing path with no evidence)."""
    from mapping.layers import build_cues
    from semslam.core.cues import N_CLASSES, ImageCues

    spec, poses, ranges = _corridor(60)
    occ = build_occupancy(poses, ranges, spec)
    far = ImageCues(np.array([[1e4, 1e4]]), np.ones((1, N_CLASSES), np.float32), np.ones(1))

    def traced(cues: list[ImageCues]) -> tuple[Any, int]:
        tracemalloc.start()
        try:
            out = build_cues(occ, image_cues=cues)
            return out, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    fused, fused_peak = traced([far])
    plain, peak = traced([])
    assert np.array_equal(plain.terrain_probability, fused.terrain_probability)
    for name, raster in fused.scalars.items():
        assert np.array_equal(plain.scalars[name], raster, equal_nan=True), name
    # fusing nothing held a float64 accumulator (2x the float32 prior) next to the prior
    prior = N_CLASSES * occ.grid.rows * occ.grid.cols * 4
    assert peak < fused_peak - prior, (peak, fused_peak, prior)
