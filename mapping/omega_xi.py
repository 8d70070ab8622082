"""Omega/xi graph SLAM on seed 000's grid world (the Udacity "Landmark Detection &
Tracking" project): a linear least-squares problem over 2D positions, no orientation.

Unknowns, interleaved: ``[Px0, Py0, ..., Px(N-1), Py(N-1), Lx0, Ly0, ...]``. Constraints:

- the initial pose at ``(world_size / 2, world_size / 2)`` with weight 1;
- for every motion ``[dx, dy]`` between poses ``i`` and ``i + 1``: ``P(i+1) - P(i) = d``
  with weight ``1 / motion_noise``;
- for every measurement ``[j, dx, dy]`` at pose ``i``: ``L(j) - P(i) = d`` with weight
  ``1 / measurement_noise``.

Each constraint adds ``w`` to the two diagonal entries of ``omega``, ``-w`` to the two
off-diagonal ones, and ``-w d`` / ``+w d`` to ``xi``; then ``mu = omega^-1 xi`` (solved,
not inverted). Data come as the tutorial's list ``data[i] = [measurements, [dx, dy]]``
(``datasets_synthetic.gridworld.make_data``; an object with a ``.data`` list works too).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mapping.errors import MappingError
from semslam.core.types import FloatArray

__all__ = ["build_omega_xi", "get_poses_landmarks", "slam"]


def build_omega_xi(
    data: Any,
    N: int,
    num_landmarks: int,
    world_size: float,
    motion_noise: float,
    measurement_noise: float,
) -> tuple[FloatArray, FloatArray]:
    """The ``omega`` ``(2M, 2M)`` and ``xi`` ``(2M, 1)`` of the problem, ``M = N + L``."""
    steps: Sequence[Any] = getattr(data, "data", data)
    if motion_noise <= 0 or measurement_noise <= 0:
        raise MappingError("motion_noise and measurement_noise must be > 0")
    if len(steps) > N - 1:
        raise MappingError(f"{len(steps)} steps of data for N = {N} poses (at most N - 1)")
    size = 2 * (N + num_landmarks)
    omega = np.zeros((size, size))
    xi = np.zeros((size, 1))
    omega[0, 0] = omega[1, 1] = 1.0
    xi[0, 0] = xi[1, 0] = world_size / 2.0

    def constrain(a: int, b: int, d: Sequence[float], w: float) -> None:
        for axis in (0, 1):
            i, j = 2 * a + axis, 2 * b + axis
            omega[i, i] += w
            omega[j, j] += w
            omega[i, j] -= w
            omega[j, i] -= w
            xi[i, 0] -= d[axis] * w
            xi[j, 0] += d[axis] * w

    for i, step in enumerate(steps):
        measurements, motion = step[0], step[1]
        for m in measurements:
            j = int(m[0])
            if not 0 <= j < num_landmarks:
                raise MappingError(f"step {i}: landmark index {j} outside 0..{num_landmarks - 1}")
            constrain(i, N + j, (float(m[1]), float(m[2])), 1.0 / measurement_noise)
        constrain(i, i + 1, (float(motion[0]), float(motion[1])), 1.0 / motion_noise)
    return omega, xi


def slam(
    data: Any,
    N: int,
    num_landmarks: int,
    world_size: float,
    motion_noise: float,
    measurement_noise: float,
) -> FloatArray:
    """``mu`` ``(2 (N + num_landmarks), 1)``: poses first, then landmarks, x and y
    interleaved. Raises :class:`MappingError` when a pose or landmark is unconstrained."""
    omega, xi = build_omega_xi(data, N, num_landmarks, world_size, motion_noise, measurement_noise)
    unseen = np.flatnonzero(np.diag(omega) == 0)
    if unseen.size:
        which = sorted({int(k) // 2 for k in unseen})
        raise MappingError(
            f"unconstrained unknowns (index < N are poses, >= N landmarks): {which[:10]}"
        )
    try:
        return np.linalg.solve(omega, xi)
    except np.linalg.LinAlgError as err:
        raise MappingError(f"omega is singular: {err}") from err


def get_poses_landmarks(
    mu: FloatArray, N: int
) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """Split ``mu`` into ``N`` pose and the remaining landmark ``(x, y)`` tuples."""
    flat = np.asarray(mu, float).reshape(-1)
    if flat.size % 2 or flat.size < 2 * N:
        raise MappingError(f"mu of length {flat.size} does not hold {N} poses")
    xy = flat.reshape(-1, 2)
    poses = [(float(x), float(y)) for x, y in xy[:N]]
    landmarks = [(float(x), float(y)) for x, y in xy[N:]]
    return poses, landmarks
