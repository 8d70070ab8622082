"""Row selection on observation records and concatenation of map landmarks."""

from __future__ import annotations

import numpy as np

from semslam.core.labelled_map import MapLandmarks
from semslam.core.observations import LineObservations, PointObservations


def test_point_and_line_take_select_the_same_rows_of_every_field() -> None:
    rng = np.random.default_rng(0)
    pts = PointObservations(
        np.array([0, 1, 0], np.int8),
        rng.uniform(1, 5, 3),
        rng.uniform(-1, 1, 3),
        np.array([0.2, 0.0, 0.3]),
        np.stack([np.eye(2) * (k + 1) for k in range(3)]),
    )
    sub = pts.take([2, 0])
    assert np.array_equal(sub.range, pts.range[[2, 0]])
    assert np.array_equal(sub.covariance[0], pts.covariance[2])
    assert np.array_equal(pts.take(slice(1, 2)).kind, [1])
    assert len(pts.take(np.array([False, False, False]))) == 0
    lines = LineObservations(
        np.array([1.0, 2.0]),
        np.array([0.1, -0.2]),
        rng.uniform(0, 1, (2, 2, 2)),
        np.stack([np.eye(2)] * 2),
    )
    assert np.array_equal(lines.take([1]).endpoints[0], lines.endpoints[1])


def test_map_landmarks_concat_of_the_parts_is_the_whole() -> None:
    n = 5
    rng = np.random.default_rng(1)
    whole = MapLandmarks(
        np.arange(n),
        np.zeros(n, np.int8),
        np.full(n, 2, np.int16),
        rng.normal(size=(n, 2)),
        rng.normal(size=(n, 2)),
        rng.uniform(0, 1, n),
        np.stack([np.eye(2)] * n),
        rng.integers(0, 256, (n, 32), dtype=np.uint8),
        np.array([True, False, True, False, True]),
    )
    parts = [
        MapLandmarks(*(getattr(whole, k)[s] for k in MapLandmarks.field_names()))
        for s in (slice(0, 2), slice(2, 5))
    ]
    back = MapLandmarks.concat(parts)
    for k in MapLandmarks.field_names():
        assert np.array_equal(getattr(back, k), getattr(whole, k)), k
    assert len(MapLandmarks.concat([])) == 0
