"""SE(2) rigid motions in the plane.

``Pose2(x, y, theta)`` is ``target_from_source``: ``world_from_robot.transform_points(p)``
maps points given in the robot frame into the world frame. Batch functions work
on ``(N, 3)`` arrays of ``[x, y, theta]`` rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from semslam.core.checks import as_array, check_shape
from semslam.core.types import FloatArray

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles to [-pi, pi). Works on scalars and arrays (returns an array)."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + math.pi, _TWO_PI) - math.pi
    # mod can round up to exactly 2*pi for inputs just below -pi: keep the interval half-open.
    return np.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)


def wrap(angle: float) -> float:
    """Scalar form of :func:`wrap_angle`, bit for bit: Python's float ``%`` is the same
    fmod with the same sign correction as ``np.mod``, without numpy's per-call overhead
    (every :class:`Pose2` wraps its heading: tens of thousands of calls per run)."""
    w = (float(angle) + math.pi) % _TWO_PI - math.pi
    return w - _TWO_PI if w >= math.pi else w


@dataclass(frozen=True, slots=True)
class Pose2:
    """A rigid motion of the plane, ``target_from_source``."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x) and math.isfinite(self.y) and math.isfinite(self.theta)):
            raise ValueError(f"Pose2 needs finite values, got ({self.x}, {self.y}, {self.theta})")
        object.__setattr__(self, "x", float(self.x))
        object.__setattr__(self, "y", float(self.y))
        object.__setattr__(self, "theta", wrap(self.theta))

    @classmethod
    def identity(cls) -> Pose2:
        return cls(0.0, 0.0, 0.0)

    @classmethod
    def from_array(cls, values: ArrayLike) -> Pose2:
        v = as_array(values, (3,), "pose")
        return cls(float(v[0]), float(v[1]), float(v[2]))

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Pose2:
        m = as_array(matrix, (3, 3), "pose matrix")
        return cls(float(m[0, 2]), float(m[1, 2]), math.atan2(m[1, 0], m[0, 0]))

    def as_array(self) -> FloatArray:
        return np.array([self.x, self.y, self.theta])

    def as_matrix(self) -> FloatArray:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    @property
    def translation(self) -> FloatArray:
        return np.array([self.x, self.y])

    def compose(self, other: Pose2) -> Pose2:
        """``self * other``: with ``a_from_b.compose(b_from_c)`` giving ``a_from_c``."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            self.theta + other.theta,
        )

    def __matmul__(self, other: Pose2) -> Pose2:
        return self.compose(other)

    def inverse(self) -> Pose2:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2(-c * self.x - s * self.y, s * self.x - c * self.y, -self.theta)

    def between(self, other: Pose2) -> Pose2:
        """``self.inverse() * other``: ``other`` seen from ``self``."""
        return self.inverse().compose(other)

    def transform_points(self, points: ArrayLike) -> FloatArray:
        """Map ``(N, 2)`` points from the source frame to the target frame."""
        p = np.asarray(points, dtype=np.float64)
        check_shape(p, (None, 2), "points")
        c, s = math.cos(self.theta), math.sin(self.theta)
        rot = np.array([[c, -s], [s, c]])
        return p @ rot.T + np.array([self.x, self.y])

    def distance_to(self, other: Pose2) -> float:
        return math.hypot(other.x - self.x, other.y - self.y)


# --- batch functions over (N, 3) arrays -------------------------------------------------


def _poses(a: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        check_shape(arr, (3,), name)
        return arr[None, :]
    check_shape(arr, (None, 3), name)
    return arr


def compose_poses(a_from_b: ArrayLike, b_from_c: ArrayLike) -> FloatArray:
    """Row-wise composition of ``(N, 3)`` (or broadcastable ``(3,)``) pose arrays."""
    a, b = _poses(a_from_b, "a_from_b"), _poses(b_from_c, "b_from_c")
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack(
        [
            a[:, 0] + c * b[:, 0] - s * b[:, 1],
            a[:, 1] + s * b[:, 0] + c * b[:, 1],
            wrap_angle(a[:, 2] + b[:, 2]),
        ],
        axis=1,
    )


def invert_poses(a_from_b: ArrayLike) -> FloatArray:
    a = _poses(a_from_b, "a_from_b")
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack(
        [-c * a[:, 0] - s * a[:, 1], s * a[:, 0] - c * a[:, 1], wrap_angle(-a[:, 2])], axis=1
    )


def between_poses(world_from_a: ArrayLike, world_from_b: ArrayLike) -> FloatArray:
    """Row-wise ``a_from_b = inverse(world_from_a) * world_from_b``."""
    return compose_poses(invert_poses(world_from_a), world_from_b)


def transform_points_batch(world_from_robot: ArrayLike, points: ArrayLike) -> FloatArray:
    """Map ``(N, 2)`` points, each with its own pose from an ``(N, 3)`` array."""
    t = _poses(world_from_robot, "world_from_robot")
    p = np.asarray(points, dtype=np.float64)
    check_shape(p, (None, 2), "points")
    c, s = np.cos(t[:, 2]), np.sin(t[:, 2])
    return np.stack(
        [t[:, 0] + c * p[:, 0] - s * p[:, 1], t[:, 1] + s * p[:, 0] + c * p[:, 1]], axis=1
    )


def integrate_increments(start: Pose2, increments: ArrayLike) -> FloatArray:
    """Chain ``(N, 3)`` relative motions from ``start``; returns ``(N + 1, 3)`` poses."""
    inc = _poses(increments, "increments")
    out = np.empty((inc.shape[0] + 1, 3))
    out[0] = start.as_array()
    for i in range(inc.shape[0]):
        out[i + 1] = compose_poses(out[i], inc[i])[0]
    return out


def fit_points(
    source: ArrayLike,
    target: ArrayLike,
    weights: ArrayLike | None = None,
    scale: bool = False,
    max_scale_error: float | None = None,
) -> tuple[Pose2, float]:
    """Weighted least-squares ``target ~ s R source + t`` (Umeyama's closed form in the
    plane) for two ``(N, 2)`` point sets: ``(target_from_source, s)``.

    ``scale`` False fits a rigid motion (``s = 1``); True also the scale, clamped to
    ``|s - 1| <= max_scale_error`` when that is given. Weights default to equal; a
    degenerate set (all points together) gives ``s = 1``."""
    a = np.asarray(source, dtype=np.float64)
    b = np.asarray(target, dtype=np.float64)
    check_shape(a, (None, 2), "source")
    check_shape(b, (a.shape[0], 2), "target")
    if weights is None:
        w = np.full(a.shape[0], 1.0 / max(a.shape[0], 1))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        w = w / w.sum()
    ca, cb = w @ a, w @ b
    da, db = a - ca, b - cb
    sxx = float(np.sum(w * (da[:, 0] * db[:, 0] + da[:, 1] * db[:, 1])))
    sxy = float(np.sum(w * (da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0])))
    theta = math.atan2(sxy, sxx)
    k = 1.0
    if scale:
        var = float(np.sum(w * (da * da).sum(axis=1)))
        k = math.hypot(sxx, sxy) / var if var > 1e-12 else 1.0
        if max_scale_error is not None:
            k = min(max(k, 1.0 - max_scale_error), 1.0 + max_scale_error)
    c, s = math.cos(theta), math.sin(theta)
    t = cb - k * np.array([c * ca[0] - s * ca[1], s * ca[0] + c * ca[1]])
    return Pose2(float(t[0]), float(t[1]), theta), k
