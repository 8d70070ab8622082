"""The trusted construction path of observation records (rows the code computed itself)
gives the records the validating constructor gives, and still rejects wrong shapes."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.core.checks import all_finite, as_array, check_shape
from semslam.core.errors import ShapeError
from semslam.core.observations import LineObservations, PointObservations


def _point_rows(n: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(n)
    return (
        rng.integers(0, 2, n).astype(np.int8),
        rng.uniform(1, 5, n),
        rng.uniform(-np.pi, np.pi, n),
        rng.uniform(0, 0.3, n),
        np.eye(2)[None] * np.arange(1, n + 1)[:, None, None],
    )


def _same(a: object, b: object, fields: tuple[str, ...]) -> None:
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name
        assert not x.flags.writeable, name


POINT_FIELDS = ("kind", "range", "bearing", "radius", "covariance")
LINE_FIELDS = ("rho", "alpha", "endpoints", "covariance")


@pytest.mark.parametrize("n", [0, 1, 4])
def test_trusted_points_equal_the_validated_record_bit_for_bit(n: int) -> None:
    rows = _point_rows(n)
    # pi itself wraps to -pi in both paths
    if n:
        rows[2][0] = np.pi
    checked = PointObservations(*(r.copy() for r in rows))
    _same(PointObservations.trusted(*(r.copy() for r in rows)), checked, POINT_FIELDS)
    _same(
        checked.take(np.arange(n)[::-1]), PointObservations(*(r[::-1] for r in rows)), POINT_FIELDS
    )


def test_trusted_lines_and_take_equal_the_validated_record() -> None:
    rng = np.random.default_rng(3)
    rows = (
        rng.uniform(0, 5, 3),
        rng.uniform(-4, 4, 3),
        rng.normal(size=(3, 2, 2)),
        np.stack([np.eye(2)] * 3),
    )
    checked = LineObservations(*(r.copy() for r in rows))
    _same(LineObservations.trusted(*(r.copy() for r in rows)), checked, LINE_FIELDS)
    _same(checked.take([2, 0]), LineObservations(*(r[[2, 0]] for r in rows)), LINE_FIELDS)
    cov = np.stack([np.eye(2) * 2.0] * 3)
    assert np.array_equal(checked.with_covariance(cov).covariance, cov)
    assert np.array_equal(checked.with_covariance(cov).rho, checked.rho)


def test_trusted_path_rejects_wrong_shapes_and_with_covariance_checks_values() -> None:
    kind, rng_, bearing, radius, cov = _point_rows(3)
    with pytest.raises(ShapeError, match=r"points\.covariance"):
        PointObservations.trusted(kind, rng_, bearing, radius, cov[:2])
    with pytest.raises(ShapeError, match=r"points\.range"):
        PointObservations.trusted(kind, rng_.reshape(3, 1), bearing, radius, cov)
    pts = PointObservations(kind, rng_, bearing, radius, cov)
    bad = cov.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        pts.with_covariance(bad)
    with pytest.raises(ShapeError, match="expected shape"):
        pts.with_covariance(cov[:1])


def test_empty_records_are_shared_and_immutable() -> None:
    assert PointObservations.empty() is PointObservations.empty()
    assert len(PointObservations.empty()) == 0 and len(LineObservations.empty()) == 0
    assert not PointObservations.empty().covariance.flags.writeable


def test_checks_keep_their_answers() -> None:
    assert all_finite(np.array([1e308, 1e308])) and all_finite(np.zeros(0))
    assert not all_finite(np.array([1.0, np.inf])) and not all_finite(
        np.array([np.nan], np.float32)
    )
    check_shape(np.zeros((2, 3)), (None, 3), "a")
    for shape in [(2,), (3, 2), (2, 3, 1)]:
        with pytest.raises(ShapeError, match=r"a: expected shape \(N, 3\)"):
            check_shape(np.zeros(shape), (None, 3), "a")
    with pytest.raises(ShapeError, match="contains NaN"):
        as_array([1.0, float("nan")], (2,), "b")
    assert not as_array([1, 2], (2,), "b").flags.writeable
