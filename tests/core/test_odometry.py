"""Dead reckoning from encoders and velocities."""

from __future__ import annotations

import math

import numpy as np
import pytest

from semslam.core.motion import diff_drive_step
from semslam.core.odometry import chain_increments, integrate_encoders, integrate_velocities
from semslam.core.records import EncoderTicks, VelocitySamples
from semslam.core.se2 import Pose2


def test_encoder_integration_matches_stepping_the_model_one_tick_at_a_time() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    left = np.cumsum(rng.integers(0, 12, n))
    right = np.cumsum(rng.integers(0, 12, n))
    enc = EncoderTicks(np.arange(n, dtype=np.int64) * 1_000_000, left, right, 1e-4, 0.4)
    fast = integrate_encoders(enc).poses
    pose = np.zeros(3)
    for i in range(1, n):
        pose = diff_drive_step(
            pose, (left[i] - left[i - 1]) * 1e-4, (right[i] - right[i - 1]) * 1e-4, 0.4
        )
    assert np.allclose(fast[-1], pose, atol=1e-9)


def test_circle_from_constant_velocities_closes() -> None:
    n = 10_001
    stamps = np.arange(n, dtype=np.int64) * 1_000_000  # 10 s at 1 kHz
    vel = VelocitySamples(stamps, np.full(n, 2 * math.pi), np.full(n, 2 * math.pi / 10))
    poses = integrate_velocities(vel).poses
    # radius 10 m, one full turn in 10 s: back at the start
    assert np.allclose(poses[-1, :2], [0.0, 0.0], atol=1e-6)
    assert np.max(np.hypot(poses[:, 0], poses[:, 1] - 10.0)) == pytest.approx(10.0, abs=1e-6)


def test_chain_increments_equals_repeated_composition() -> None:
    rng = np.random.default_rng(2)
    inc = rng.normal(0, 0.3, (50, 3))
    poses = chain_increments(inc, np.array([1.0, 2.0, 0.5]))
    p = Pose2(1.0, 2.0, 0.5)
    for i in range(50):
        p = p @ Pose2.from_array(inc[i])
    assert np.allclose(poses[-1], p.as_array(), atol=1e-9)
