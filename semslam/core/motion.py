"""The differential-drive motion model (seed 001), with the seed's sign error corrected.

The slides give, for left/right wheel travel ``l``, ``r`` and wheel base ``w``::

    alpha = (r - l) / w,   R = l / alpha
    x' = x + (R + w/2) (sin(theta + alpha) - sin(theta))
    y' = y + (R + w/2) (-cos(theta + alpha) - cos(theta))     <- wrong
    theta' = theta + alpha

The y term must be ``(R + w/2) (cos(theta) - cos(theta + alpha))``: the centre
moves on a circle of radius ``R + w/2`` about the instantaneous centre of rotation,
and for ``alpha -> 0`` it has to reduce to the straight-line case
``y' = y + l sin(theta)``; the seed's ``-cos(theta + alpha) - cos(theta)`` tends to
``-2 (R + w/2) cos(theta)`` instead. We implement the corrected form.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray

#: below this |r - l| (metres) the straight-line branch is used (the arc form is 0/0)
STRAIGHT_EPS = 1e-9


def diff_drive_step(
    pose: ArrayLike, left: ArrayLike, right: ArrayLike, wheel_base: float
) -> FloatArray:
    """Apply wheel travels ``left``/``right`` (metres) to ``pose`` ``[x, y, theta]``.

    Vectorised: ``pose`` may be ``(3,)`` or ``(N, 3)`` with matching ``left``/``right``.
    """
    p = np.asarray(pose, dtype=np.float64)
    l = np.asarray(left, dtype=np.float64)
    r = np.asarray(right, dtype=np.float64)
    x, y, th = p[..., 0], p[..., 1], p[..., 2]
    alpha = (r - l) / wheel_base
    straight = np.abs(r - l) < STRAIGHT_EPS
    safe_alpha = np.where(straight, 1.0, alpha)
    radius = l / safe_alpha + wheel_base / 2.0  # radius of the centre's circle
    mean = 0.5 * (l + r)
    dx = np.where(straight, mean * np.cos(th), radius * (np.sin(th + alpha) - np.sin(th)))
    dy = np.where(straight, mean * np.sin(th), radius * (np.cos(th) - np.cos(th + alpha)))
    return np.stack([x + dx, y + dy, wrap_angle(th + alpha)], axis=-1)


def diff_drive_increment(left: ArrayLike, right: ArrayLike, wheel_base: float) -> FloatArray:
    """The motion ``[dx, dy, dtheta]`` in the robot frame at the start of the step."""
    l = np.asarray(left, dtype=np.float64)
    zero = np.zeros((*np.broadcast(l, np.asarray(right)).shape, 3))
    return diff_drive_step(zero, left, right, wheel_base)


def diff_drive_jacobians(
    pose: ArrayLike, left: float, right: float, wheel_base: float
) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`diff_drive_step` w.r.t. the pose (3x3) and ``[l, r]`` (3x2)."""
    th = float(np.asarray(pose, dtype=np.float64)[2])
    w = wheel_base
    g_pose = np.eye(3)
    if abs(right - left) < STRAIGHT_EPS:
        m = 0.5 * (left + right)
        g_pose[0, 2] = -m * np.sin(th)
        g_pose[1, 2] = m * np.cos(th)
        c, s = np.cos(th), np.sin(th)
        # second-order term for the rotation: d(theta)/dl = -1/w, d/dr = 1/w
        g_ctrl = np.array(
            [
                [0.5 * c + m * s / (2 * w), 0.5 * c - m * s / (2 * w)],
                [0.5 * s - m * c / (2 * w), 0.5 * s + m * c / (2 * w)],
                [-1.0 / w, 1.0 / w],
            ]
        )
        return g_pose, g_ctrl
    alpha = (right - left) / w
    rad = left / alpha + w / 2.0
    s0, c0 = np.sin(th), np.cos(th)
    s1, c1 = np.sin(th + alpha), np.cos(th + alpha)
    g_pose[0, 2] = rad * (c1 - c0)
    g_pose[1, 2] = rad * (s1 - s0)
    # d alpha / d l = -1/w, d alpha / d r = 1/w; d rad / d l = w r / (r - l)^2, d rad / d r = -w l / (r - l)^2
    d = (right - left) ** 2
    drad_dl, drad_dr = w * right / d, -w * left / d
    g_ctrl = np.array(
        [
            [drad_dl * (s1 - s0) - rad * c1 / w, drad_dr * (s1 - s0) + rad * c1 / w],
            [drad_dl * (c0 - c1) - rad * s1 / w, drad_dr * (c0 - c1) + rad * s1 / w],
            [-1.0 / w, 1.0 / w],
        ]
    )
    return g_pose, g_ctrl
