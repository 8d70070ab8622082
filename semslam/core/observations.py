"""What the front-ends (perception) hand the back-ends (mapping).

All observations are expressed in the **robot frame** (the extractor applies
``robot_from_lidar`` / ``robot_from_camera``), so back-ends never see sensor extrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.checks import as_array, check_shape
from semslam.core.errors import ShapeError
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray, IntArray


class LandmarkKind(IntEnum):
    """Kinds of landmark; the integer values are stored in files."""

    CYLINDER = 0
    SPIKE = 1
    LINE = 2
    VISUAL = 3


@dataclass(frozen=True, slots=True)
class PointObservations:
    """Range-bearing sightings of point-like landmarks (cylinder centres, spikes)."""

    kind: IntArray
    range: FloatArray
    bearing: FloatArray
    radius: FloatArray
    #: ``(N, 2, 2)`` covariance of ``(range, bearing)``
    covariance: FloatArray

    def __post_init__(self) -> None:
        n = np.asarray(self.range).reshape(-1).shape[0]
        object.__setattr__(self, "kind", as_array(self.kind, (n,), "points.kind", dtype=np.int8))
        object.__setattr__(self, "range", as_array(self.range, (n,), "points.range"))
        object.__setattr__(
            self, "bearing", as_array(wrap_angle(self.bearing), (n,), "points.bearing")
        )
        object.__setattr__(self, "radius", as_array(self.radius, (n,), "points.radius"))
        object.__setattr__(
            self, "covariance", as_array(self.covariance, (n, 2, 2), "points.covariance")
        )

    @classmethod
    def trusted(
        cls,
        kind: NDArray[Any],
        rng: NDArray[Any],
        bearing: NDArray[Any],
        radius: NDArray[Any],
        covariance: NDArray[Any],
    ) -> PointObservations:
        """Rows the code computed itself (an extractor's output, rows of a record): the
        arrays already of the fields' dtypes, finite, and owned by the record from here
        on (they are made read-only, not copied). Only the shapes are checked and the
        bearings wrapped, as the constructor does; the constructor's conversion and
        finiteness checks, which input from files needs, cost 70-140 us a record, for
        several records per keyframe."""
        n = _rows(rng, "points.range")
        obj = object.__new__(cls)
        _put(obj, "kind", _owned(kind, np.int8, (n,), "points.kind"))
        _put(obj, "range", _owned(rng, np.float64, (n,), "points.range"))
        _put(obj, "bearing", _owned(wrap_angle(bearing), np.float64, (n,), "points.bearing"))
        _put(obj, "radius", _owned(radius, np.float64, (n,), "points.radius"))
        _put(obj, "covariance", _owned(covariance, np.float64, (n, 2, 2), "points.covariance"))
        return obj

    @classmethod
    def empty(cls) -> PointObservations:
        """No sightings (one shared instance: a record is immutable)."""
        return _EMPTY_POINTS

    def __len__(self) -> int:
        return int(self.range.shape[0])

    def take(self, index: ArrayLike | slice) -> PointObservations:
        """The rows ``index`` (integer indices, a boolean mask or a slice)."""
        i = index if isinstance(index, slice) else np.asarray(index)
        return PointObservations.trusted(
            self.kind[i], self.range[i], self.bearing[i], self.radius[i], self.covariance[i]
        )

    def with_covariance(self, covariance: ArrayLike) -> PointObservations:
        """The same sightings with ``covariance`` ``(N, 2, 2)`` (checked) in place of theirs."""
        cov = as_array(covariance, (len(self), 2, 2), "points.covariance")
        return PointObservations.trusted(self.kind, self.range, self.bearing, self.radius, cov)

    def xy(self) -> FloatArray:
        """``(N, 2)`` positions in the robot frame."""
        return np.stack(
            [self.range * np.cos(self.bearing), self.range * np.sin(self.bearing)], axis=1
        )


@dataclass(frozen=True, slots=True)
class LineObservations:
    """Wall segments in Hesse normal form: points ``p`` with ``p . (cos a, sin a) = rho``, ``rho >= 0``."""

    rho: FloatArray
    alpha: FloatArray
    #: ``(N, 2, 2)`` segment endpoints (two xy rows) in the robot frame
    endpoints: FloatArray
    #: ``(N, 2, 2)`` covariance of ``(rho, alpha)``
    covariance: FloatArray

    def __post_init__(self) -> None:
        n = np.asarray(self.rho).reshape(-1).shape[0]
        object.__setattr__(self, "rho", as_array(self.rho, (n,), "lines.rho"))
        object.__setattr__(self, "alpha", as_array(wrap_angle(self.alpha), (n,), "lines.alpha"))
        object.__setattr__(
            self, "endpoints", as_array(self.endpoints, (n, 2, 2), "lines.endpoints")
        )
        object.__setattr__(
            self, "covariance", as_array(self.covariance, (n, 2, 2), "lines.covariance")
        )

    @classmethod
    def trusted(
        cls,
        rho: NDArray[Any],
        alpha: NDArray[Any],
        endpoints: NDArray[Any],
        covariance: NDArray[Any],
    ) -> LineObservations:
        """Rows the code computed itself (see :meth:`PointObservations.trusted`): float64,
        finite, owned by the record from here on; shapes checked, angles wrapped."""
        n = _rows(rho, "lines.rho")
        obj = object.__new__(cls)
        _put(obj, "rho", _owned(rho, np.float64, (n,), "lines.rho"))
        _put(obj, "alpha", _owned(wrap_angle(alpha), np.float64, (n,), "lines.alpha"))
        _put(obj, "endpoints", _owned(endpoints, np.float64, (n, 2, 2), "lines.endpoints"))
        _put(obj, "covariance", _owned(covariance, np.float64, (n, 2, 2), "lines.covariance"))
        return obj

    @classmethod
    def empty(cls) -> LineObservations:
        """No sightings (one shared instance: a record is immutable)."""
        return _EMPTY_LINES

    def __len__(self) -> int:
        return int(self.rho.shape[0])

    def take(self, index: ArrayLike | slice) -> LineObservations:
        """The rows ``index`` (integer indices, a boolean mask or a slice)."""
        i = index if isinstance(index, slice) else np.asarray(index)
        return LineObservations.trusted(
            self.rho[i], self.alpha[i], self.endpoints[i], self.covariance[i]
        )

    def with_covariance(self, covariance: ArrayLike) -> LineObservations:
        """The same sightings with ``covariance`` ``(N, 2, 2)`` (checked) in place of theirs."""
        cov = as_array(covariance, (len(self), 2, 2), "lines.covariance")
        return LineObservations.trusted(self.rho, self.alpha, self.endpoints, cov)

    def lengths(self) -> FloatArray:
        return np.linalg.norm(self.endpoints[:, 1] - self.endpoints[:, 0], axis=1)


def _rows(array: NDArray[Any], name: str) -> int:
    if not isinstance(array, np.ndarray) or array.ndim != 1:
        raise ShapeError(f"{name}: expected a 1-d array, got {type(array).__name__}")
    return int(array.shape[0])


def _owned(
    array: NDArray[Any], dtype: type[np.generic], shape: tuple[int, ...], name: str
) -> NDArray[Any]:
    """``array`` as ``dtype`` (no copy when it is), shape checked, made read-only."""
    out = np.asarray(array, dtype=dtype)
    check_shape(out, shape, name)
    out.setflags(write=False)
    return out


def _put(record: object, name: str, value: object) -> None:
    object.__setattr__(record, name, value)


_EMPTY_POINTS = PointObservations(
    np.zeros(0, np.int8), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 2, 2))
)
_EMPTY_LINES = LineObservations(np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)))


def line_to_frame(rho: float, alpha: float, target_from_source: Pose2) -> tuple[float, float]:
    """Re-express a Hesse line given in ``source`` in the ``target`` frame (rho kept >= 0)."""
    a = alpha + target_from_source.theta
    r = rho + target_from_source.x * np.cos(a) + target_from_source.y * np.sin(a)
    if r < 0:
        r, a = -r, a + np.pi
    return float(r), float(wrap_angle(a))


@dataclass(frozen=True, slots=True)
class ScanObservations:
    """Everything the lidar front-end saw in one scan."""

    stamp: int
    points: PointObservations = field(default_factory=PointObservations.empty)
    lines: LineObservations = field(default_factory=LineObservations.empty)


@dataclass(frozen=True, slots=True)
class BearingObservations:
    """Camera sightings of tracked visual features: bearing in the robot frame.

    ``track_id`` identifies the feature track across frames (front-end association);
    ``descriptor`` is the 32-byte ORB descriptor representing the track.
    """

    stamp: int
    track_id: IntArray
    bearing: FloatArray
    sigma: FloatArray
    descriptor: NDArray[np.uint8]

    def __post_init__(self) -> None:
        n = np.asarray(self.track_id).reshape(-1).shape[0]
        object.__setattr__(
            self, "track_id", as_array(self.track_id, (n,), "visual.track_id", dtype=np.int64)
        )
        object.__setattr__(
            self, "bearing", as_array(wrap_angle(self.bearing), (n,), "visual.bearing")
        )
        object.__setattr__(self, "sigma", as_array(self.sigma, (n,), "visual.sigma"))
        object.__setattr__(
            self,
            "descriptor",
            as_array(self.descriptor, (n, 32), "visual.descriptor", dtype=np.uint8),
        )

    def __len__(self) -> int:
        return int(self.track_id.shape[0])


@dataclass(frozen=True, slots=True)
class RelativePoseMeasurement:
    """A measured ``a_from_b`` (odometry, scan match, visual odometry, loop closure)."""

    stamp_a: int
    stamp_b: int
    a_from_b: Pose2
    #: 3x3 covariance of ``(x, y, theta)``
    covariance: FloatArray
    #: 0..1, higher is better (inlier fraction for a scan match)
    score: float = 1.0
    converged: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "covariance", as_array(self.covariance, (3, 3), "measurement.covariance")
        )


def empty_points() -> PointObservations:
    return PointObservations.empty()


def as_points(
    kind: ArrayLike, rng: ArrayLike, bearing: ArrayLike, radius: ArrayLike, covariance: ArrayLike
) -> PointObservations:
    return PointObservations(
        np.asarray(kind),
        np.asarray(rng),
        np.asarray(bearing),
        np.asarray(radius),
        np.asarray(covariance),
    )
