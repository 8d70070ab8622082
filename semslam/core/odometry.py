"""Dead reckoning: wheel encoders or logged velocities integrated to ``odom_from_base`` poses.

Vectorised over the whole stream: the per-step motions of the differential-drive model
(:mod:`semslam.core.motion`, seed 001 with its sign error corrected) are chained with a
cumulative sum in SE(2), so 600 s of 1000 Hz encoders take milliseconds. The ``*_at``
forms integrate piece by piece and keep the poses only at the stamps asked for (the
pipeline's scans), so memory does not grow with the stream's length.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.errors import ShapeError
from semslam.core.motion import diff_drive_increment
from semslam.core.records import (
    CHUNK_SAMPLES,
    EncoderStream,
    EncoderTicks,
    Trajectory,
    VelocitySamples,
)
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray, IntArray


def chain_increments(increments: FloatArray, start: FloatArray | None = None) -> FloatArray:
    """Chain ``(N, 3)`` body-frame increments into ``(N + 1, 3)`` poses, vectorised."""
    inc = np.asarray(increments, dtype=np.float64)
    s = np.zeros(3) if start is None else np.asarray(start, dtype=np.float64)
    theta = s[2] + np.concatenate([[0.0], np.cumsum(inc[:, 2])])
    c, sn = np.cos(theta[:-1]), np.sin(theta[:-1])
    dx = c * inc[:, 0] - sn * inc[:, 1]
    dy = sn * inc[:, 0] + c * inc[:, 1]
    out = np.empty((inc.shape[0] + 1, 3))
    out[:, 0] = s[0] + np.concatenate([[0.0], np.cumsum(dx)])
    out[:, 1] = s[1] + np.concatenate([[0.0], np.cumsum(dy)])
    out[:, 2] = wrap_angle(theta)
    return out


def integrate_encoders(encoders: EncoderTicks) -> Trajectory:
    """Odometry poses at every encoder stamp (the first at the origin)."""
    if len(encoders) == 0:
        raise ShapeError("encoders: empty stream")
    left, right = encoders.travel()
    inc = diff_drive_increment(np.diff(left), np.diff(right), encoders.wheel_base)
    return Trajectory(encoders.stamps, chain_increments(inc.reshape(-1, 3)))


def integrate_velocities(velocities: VelocitySamples) -> Trajectory:
    """Odometry poses from forward speed and yaw rate (midpoint rule on the heading)."""
    if len(velocities) == 0:
        raise ShapeError("velocities: empty stream")
    inc = _velocity_increments(velocities.stamps, velocities.linear, velocities.angular)
    return Trajectory(velocities.stamps, chain_increments(inc))


def _velocity_increments(stamps: IntArray, linear: FloatArray, angular: FloatArray) -> FloatArray:
    dt = np.diff(stamps) / 1e9
    v = 0.5 * (linear[1:] + linear[:-1])
    w = 0.5 * (angular[1:] + angular[:-1])
    dth = w * dt
    d = v * dt
    # travel along the chord of the arc: heading at the midpoint
    return np.stack([d * np.cos(dth / 2), d * np.sin(dth / 2), dth], axis=1)


def _poses_at(
    pieces: Iterable[tuple[IntArray, FloatArray]], stamps: ArrayLike
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Dead reckoning from consecutive pieces of a stream, evaluated only at ``stamps``.

    Each piece is ``(t, inc)``: ``k + 1`` stamps, the first the previous piece's last
    sample (the first piece's the stream's first, at the origin), and the ``k`` body-frame
    increments between them. Within a piece the poses are chained as in
    :func:`chain_increments` (the heading kept unwrapped) and linearly interpolated at
    the stamps it spans, so memory stays one piece whatever the stream's length. Returns
    the poses at every stamp (clamped to the first and last sample, like
    :meth:`Trajectory.interpolate`) and which stamps fell within the stream's span.
    """
    q = np.asarray(stamps, dtype=np.int64).reshape(-1)
    if q.size > 1 and np.any(np.diff(q) < 0):
        raise ShapeError("dead reckoning: query stamps must be sorted")
    out = np.zeros((q.size, 3))
    inside = np.zeros(q.size, bool)
    pose = np.zeros(3)  # x, y and the unwrapped heading at the current piece's start
    first = last = None
    j = 0  # the first query stamp not yet evaluated
    for t, inc in pieces:
        if first is None:
            first = int(t[0])
            j = int(np.searchsorted(q, first, side="left"))
            out[:j] = pose
        theta = pose[2] + np.concatenate([[0.0], np.cumsum(inc[:, 2])])
        c, sn = np.cos(theta[:-1]), np.sin(theta[:-1])
        x = pose[0] + np.concatenate([[0.0], np.cumsum(c * inc[:, 0] - sn * inc[:, 1])])
        y = pose[1] + np.concatenate([[0.0], np.cumsum(sn * inc[:, 0] + c * inc[:, 1])])
        end = int(np.searchsorted(q, int(t[-1]), side="right"))
        if end > j:
            rel = (t - t[0]).astype(np.float64)
            tq = (q[j:end] - t[0]).astype(np.float64)
            out[j:end, 0] = np.interp(tq, rel, x)
            out[j:end, 1] = np.interp(tq, rel, y)
            out[j:end, 2] = np.interp(tq, rel, theta)
            inside[j:end] = True
            j = end
        pose = np.array([x[-1], y[-1], theta[-1]])
        last = int(t[-1])
    if last is not None:
        out[j:] = pose
    out[:, 2] = wrap_angle(out[:, 2])
    return out, inside


def _encoder_pieces(
    chunks: Iterable[EncoderTicks],
) -> Iterator[tuple[IntArray, FloatArray]]:
    prev: tuple[int, int, int] | None = None
    for ch in chunks:
        if len(ch) == 0:
            continue
        t, left, right = ch.stamps, ch.left, ch.right
        if prev is not None:
            t = np.concatenate([[prev[0]], t])
            left = np.concatenate([[prev[1]], left])
            right = np.concatenate([[prev[2]], right])
        prev = (int(t[-1]), int(left[-1]), int(right[-1]))
        inc = diff_drive_increment(
            np.diff(left) * ch.metres_per_tick, np.diff(right) * ch.metres_per_tick, ch.wheel_base
        )
        yield t, inc.reshape(-1, 3)


def encoder_poses_at(
    encoders: EncoderTicks | EncoderStream, stamps: ArrayLike, chunk: int = CHUNK_SAMPLES
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Dead reckoning from wheel encoders at ``stamps`` only (sorted), integrated piece
    by piece: the same poses as ``integrate_encoders(e).interpolate(stamps)`` to rounding,
    without a pose per encoder sample (an hour at 1000 Hz is 3.6 M rows). Returns the
    poses and which stamps fall within the encoders' span (the others are clamped)."""
    if len(encoders) == 0:
        raise ShapeError("encoders: empty stream")
    return _poses_at(_encoder_pieces(encoders.chunks(chunk)), stamps)


def velocity_poses_at(
    velocities: VelocitySamples, stamps: ArrayLike, chunk: int = CHUNK_SAMPLES
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """:func:`integrate_velocities` at ``stamps`` only (sorted), piece by piece (see
    :func:`encoder_poses_at`)."""
    if len(velocities) == 0:
        raise ShapeError("velocities: empty stream")

    def pieces() -> Iterator[tuple[IntArray, FloatArray]]:
        n = len(velocities)
        step = max(1, int(chunk))
        for i in range(0, max(n - 1, 1), step):
            sl = slice(i, min(n, i + step + 1))
            yield (
                velocities.stamps[sl],
                _velocity_increments(
                    velocities.stamps[sl], velocities.linear[sl], velocities.angular[sl]
                ),
            )

    return _poses_at(pieces(), stamps)


def odometry_covariance(
    increment: FloatArray, trans_sigma_per_m: float, rot_sigma_per_rad: float, floor: float = 1e-3
) -> FloatArray:
    """A diagonal covariance for a relative motion: noise grows with distance and turn."""
    dist = float(np.hypot(increment[0], increment[1]))
    turn = abs(float(increment[2]))
    st = trans_sigma_per_m * dist + floor
    sr = rot_sigma_per_rad * turn + 0.5 * trans_sigma_per_m * dist + floor * 0.1
    return np.diag([st**2, st**2, sr**2])


def odometry_covariances(
    increments: ArrayLike, trans_sigma_per_m: float, rot_sigma_per_rad: float, floor: float = 1e-3
) -> FloatArray:
    """:func:`odometry_covariance` of every row of ``(N, 3)`` increments: ``(N, 3, 3)``."""
    inc = np.asarray(increments, dtype=np.float64).reshape(-1, 3)
    dist = np.hypot(inc[:, 0], inc[:, 1])
    st = trans_sigma_per_m * dist + floor
    sr = rot_sigma_per_rad * np.abs(inc[:, 2]) + 0.5 * trans_sigma_per_m * dist + floor * 0.1
    out = np.zeros((inc.shape[0], 3, 3))
    out[:, 0, 0] = out[:, 1, 1] = st**2
    out[:, 2, 2] = sr**2
    return out
