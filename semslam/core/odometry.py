"""Dead reckoning: wheel encoders or logged velocities integrated to ``odom_from_base`` poses.

Vectorised over the whole stream: the per-step motions of the differential-drive model
(:mod:`semslam.core.motion`, seed 001 with its sign error corrected) are chained with a
cumulative sum in SE(2), so 600 s of 1000 Hz encoders take milliseconds.
"""

from __future__ import annotations

import numpy as np

from semslam.core.errors import ShapeError
from semslam.core.motion import diff_drive_increment
from semslam.core.records import EncoderTicks, Trajectory, VelocitySamples
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray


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
    dt = np.diff(velocities.stamps) / 1e9
    v = 0.5 * (velocities.linear[1:] + velocities.linear[:-1])
    w = 0.5 * (velocities.angular[1:] + velocities.angular[:-1])
    dth = w * dt
    d = v * dt
    # travel along the chord of the arc: heading at the midpoint
    inc = np.stack([d * np.cos(dth / 2), d * np.sin(dth / 2), dth], axis=1)
    return Trajectory(velocities.stamps, chain_increments(inc))


def odometry_covariance(
    increment: FloatArray, trans_sigma_per_m: float, rot_sigma_per_rad: float, floor: float = 1e-3
) -> FloatArray:
    """A diagonal covariance for a relative motion: noise grows with distance and turn."""
    dist = float(np.hypot(increment[0], increment[1]))
    turn = abs(float(increment[2]))
    st = trans_sigma_per_m * dist + floor
    sr = rot_sigma_per_rad * turn + 0.5 * trans_sigma_per_m * dist + floor * 0.1
    return np.diag([st**2, st**2, sr**2])
