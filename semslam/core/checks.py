"""Array validation whose messages name the expected and the actual shape."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

from semslam.core.errors import ShapeError

#: ``None`` in an expected shape matches any length on that axis.
Shape = Sequence[int | None]


def shape_str(shape: Shape) -> str:
    return (
        "("
        + ", ".join("N" if s is None else str(s) for s in shape)
        + ("," if len(shape) == 1 else "")
        + ")"
    )


def check_shape(array: NDArray[np.generic], expected: Shape, name: str) -> None:
    """Raise :class:`ShapeError` unless ``array.shape`` matches ``expected``."""
    shape = array.shape
    ok = len(shape) == len(expected)
    if ok:
        # a plain loop: records check a few small arrays per scan, and a generator in
        # any() cost more than the rest of the check
        for e, a in zip(expected, shape, strict=True):
            if e is not None and e != a:
                ok = False
                break
    if not ok:
        raise ShapeError(f"{name}: expected shape {shape_str(expected)}, got {tuple(shape)}")


def all_finite(array: NDArray[np.generic]) -> bool:
    """Whether every element of ``array`` is finite (``ndarray.all`` on the mask: the
    ``np.all`` wrapper cost as much again as the test for the few numbers of a record)."""
    return bool(np.isfinite(array).all())


def as_array(
    value: ArrayLike,
    expected: Shape,
    name: str,
    dtype: DTypeLike = np.float64,
    finite: bool = True,
) -> NDArray[np.generic]:
    """Convert to a read-only array of ``dtype`` and check shape (and finiteness)."""
    try:
        array = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as err:
        raise ShapeError(f"{name}: cannot convert to {np.dtype(dtype).name}: {err}") from err
    check_shape(array, expected, name)
    if finite and array.dtype.kind == "f" and not all_finite(array):
        raise ShapeError(f"{name}: contains NaN or inf")
    array.setflags(write=False)
    return array


def readonly(array: NDArray[np.generic]) -> NDArray[np.generic]:
    """Return ``array`` marked read-only (no copy)."""
    array.setflags(write=False)
    return array


def check_increasing(stamps: NDArray[np.integer[Any]], name: str, strict: bool = True) -> None:
    """Raise :class:`ShapeError` unless ``stamps`` increase (strictly by default)."""
    if stamps.size < 2:
        return
    steps = np.diff(stamps)
    bad = np.flatnonzero(steps <= 0) if strict else np.flatnonzero(steps < 0)
    if bad.size:
        i = int(bad[0])
        raise ShapeError(
            f"{name}: timestamps not increasing at index {i + 1} "
            f"({int(stamps[i])} then {int(stamps[i + 1])})"
        )


def freeze_array_fields(record: object) -> None:
    """Make every numpy-array field of a frozen dataclass a contiguous read-only array
    (call from ``__post_init__``)."""
    for name in getattr(record, "__dataclass_fields__", {}):
        value = getattr(record, name)
        if isinstance(value, np.ndarray):
            frozen = np.ascontiguousarray(value)
            frozen.setflags(write=False)
            object.__setattr__(record, name, frozen)
