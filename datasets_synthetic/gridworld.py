"""Seed 000's grid world: a robot that moves by ``(dx, dy)`` and senses landmark offsets.

This reproduces the Udacity "Landmark Detection & Tracking" project (``helpers.py`` /
``robot_class.py``) with explicit seeded randomness:

- ``rand()`` is uniform in ``[-1, 1)``; a move adds ``rand() * motion_noise`` to each
  of ``x`` and ``y`` and is rejected (the robot stays, ``move`` returns False) if it would
  leave the square ``[0, world_size]^2``;
- ``sense()`` returns ``[index, dx, dy]`` with ``dx = landmark_x - x + rand() *
  measurement_noise`` (independent noise for ``dy``) for every landmark whose ``|dx|``
  and ``|dy|`` are both within ``measurement_range`` (``-1``: no limit);
- ``make_data`` places ``num_landmarks`` landmarks at integer coordinates, starts the
  robot in the middle of the world, picks a random heading, and for ``N - 1`` steps
  senses, then moves ``distance`` along the heading, drawing a new heading while the
  move fails; it retries the whole run until every landmark was seen at least once.
  ``data[i] = [measurements, [dx, dy]]`` for step ``i``.

(The seed's garbled copy subtracts the landmark from the robot and shares one noise draw
between x and y; the original project measures ``landmark - robot`` with independent
draws, which is what the omega/xi constraints assume.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datasets_synthetic.errors import SimulationError
from semslam.core.types import FloatArray

__all__ = ["GridRobot", "GridWorldData", "make_data"]

#: whole-run retries before giving up on seeing every landmark
MAX_ATTEMPTS = 1000

Measurement = list[float]
Step = list[list[Measurement] | list[float]]


class GridRobot:
    """The tutorial's robot: position, noise levels, landmarks and a random generator."""

    def __init__(
        self,
        world_size: float = 100.0,
        measurement_range: float = 30.0,
        motion_noise: float = 1.0,
        measurement_noise: float = 1.0,
        *,
        rng: np.random.Generator,
    ) -> None:
        self.world_size = float(world_size)
        self.measurement_range = float(measurement_range)
        self.motion_noise = float(motion_noise)
        self.measurement_noise = float(measurement_noise)
        self.x = self.world_size / 2.0
        self.y = self.world_size / 2.0
        self.landmarks: list[list[float]] = []
        self.rng = rng

    def rand(self) -> float:
        return float(self.rng.random()) * 2.0 - 1.0

    def move(self, dx: float, dy: float) -> bool:
        x = self.x + dx + self.rand() * self.motion_noise
        y = self.y + dy + self.rand() * self.motion_noise
        if x < 0.0 or x > self.world_size or y < 0.0 or y > self.world_size:
            return False
        self.x, self.y = x, y
        return True

    def sense(self) -> list[Measurement]:
        out: list[Measurement] = []
        for i, (lx, ly) in enumerate(self.landmarks):
            dx = lx - self.x + self.rand() * self.measurement_noise
            dy = ly - self.y + self.rand() * self.measurement_noise
            if self.measurement_range == -1 or (
                abs(dx) <= self.measurement_range and abs(dy) <= self.measurement_range
            ):
                out.append([i, dx, dy])
        return out

    def make_landmarks(self, num_landmarks: int) -> None:
        self.landmarks = [
            [
                float(round(float(self.rng.random()) * self.world_size)),
                float(round(float(self.rng.random()) * self.world_size)),
            ]
            for _ in range(num_landmarks)
        ]


@dataclass(frozen=True, slots=True)
class GridWorldData:
    """``data`` is the tutorial's list; ``landmarks`` ``(L, 2)`` and ``poses`` ``(N, 2)``
    are the truth (pose 0 is the start in the middle of the world)."""

    data: list[Step]
    landmarks: FloatArray
    poses: FloatArray
    world_size: float
    attempts: int

    def __len__(self) -> int:
        return len(self.data)


def make_data(
    N: int,
    num_landmarks: int,
    world_size: float,
    measurement_range: float,
    motion_noise: float,
    measurement_noise: float,
    distance: float,
    rng: np.random.Generator | None = None,
    seed: int | None = None,
) -> GridWorldData:
    """Generate the tutorial's data set; see the module docstring. Pass ``rng`` or
    ``seed`` (one of them; ``seed`` defaults to 0)."""
    if rng is not None and seed is not None:
        raise SimulationError("pass rng or seed, not both")
    if N < 2 or num_landmarks < 0 or world_size <= 0 or distance < 0:
        raise SimulationError(
            f"make_data needs N >= 2, num_landmarks >= 0, world_size > 0, distance >= 0; got "
            f"N={N}, num_landmarks={num_landmarks}, world_size={world_size}, distance={distance}"
        )
    gen = rng if rng is not None else np.random.default_rng(0 if seed is None else seed)
    for attempt in range(1, MAX_ATTEMPTS + 1):
        robot = GridRobot(world_size, measurement_range, motion_noise, measurement_noise, rng=gen)
        robot.make_landmarks(num_landmarks)
        seen = [False] * num_landmarks
        data: list[Step] = []
        poses = [(robot.x, robot.y)]
        orientation = float(gen.random()) * 2.0 * math.pi
        dx, dy = math.cos(orientation) * distance, math.sin(orientation) * distance
        for _ in range(N - 1):
            z = robot.sense()
            for m in z:
                seen[int(m[0])] = True
            while not robot.move(dx, dy):
                orientation = float(gen.random()) * 2.0 * math.pi
                dx, dy = math.cos(orientation) * distance, math.sin(orientation) * distance
            data.append([z, [dx, dy]])
            poses.append((robot.x, robot.y))
        if all(seen):
            return GridWorldData(
                data,
                np.asarray(robot.landmarks, float).reshape(num_landmarks, 2),
                np.asarray(poses, float),
                float(world_size),
                attempt,
            )
    raise SimulationError(
        f"no run saw all {num_landmarks} landmarks in {MAX_ATTEMPTS} attempts "
        f"(measurement_range={measurement_range} too small for world_size={world_size}?)"
    )
