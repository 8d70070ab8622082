"""Dead reckoning from encoders and velocities."""

from __future__ import annotations

import math

import numpy as np
import pytest

from semslam.core.errors import ShapeError
from semslam.core.motion import diff_drive_step
from semslam.core.odometry import (
    chain_increments,
    encoder_poses_at,
    integrate_encoders,
    integrate_velocities,
    velocity_poses_at,
)
from semslam.core.records import EncoderTicks, VelocitySamples
from semslam.core.se2 import Pose2


def test_encoder_integration_matches_stepping_the_model_one_tick_at_a_time() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    left = np.cumsum(rng.integers(0, 12, n))
    right = np.cumsum(rng.integers(0, 12, n))
    enc = EncoderTicks(np.arange(n, dtype=np.int64) * 1_000_000, left, right, 1e-4, 0.4)
    fast = integrate_encoders(enc).poses
    pose: np.ndarray = np.zeros(3)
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


def _ticks(n: int, seed: int = 0) -> EncoderTicks:
    rng = np.random.default_rng(seed)
    left = np.cumsum(rng.integers(0, 12, n))
    right = np.cumsum(rng.integers(0, 14, n))
    return EncoderTicks(np.arange(n, dtype=np.int64) * 1_000_000, left, right, 1e-4, 0.4)


@pytest.mark.parametrize("chunk", [1, 7, 64, 100_000])
def test_encoder_poses_at_stamps_equal_the_whole_integration_interpolated(chunk: int) -> None:
    enc = _ticks(3000)
    # scan-like stamps between samples, exactly on samples, and outside the span
    q = np.concatenate([[-5_000_000], np.arange(0, 3_000_000_000, 123_456_789), [4 * 10**9]])
    whole = integrate_encoders(enc).interpolate(q)
    poses, inside = encoder_poses_at(enc, q, chunk=chunk)
    assert np.allclose(poses, whole, atol=1e-9)
    assert not inside[0] and not inside[-1] and inside[1:-1].all()


@pytest.mark.parametrize("chunk", [1, 5, 100_000])
def test_velocity_poses_at_stamps_equal_the_whole_integration_interpolated(chunk: int) -> None:
    rng = np.random.default_rng(4)
    n = 400
    vel = VelocitySamples(
        np.arange(n, dtype=np.int64) * 5_000_000, rng.uniform(0, 1, n), rng.normal(0, 0.5, n)
    )
    q = np.arange(-10_000_000, 2_100_000_000, 33_333_333)
    whole = integrate_velocities(vel).interpolate(q)
    poses, inside = velocity_poses_at(vel, q, chunk=chunk)
    assert np.allclose(poses, whole, atol=1e-9)
    assert inside.sum() == np.count_nonzero((q >= 0) & (q <= vel.stamps[-1]))


def test_poses_at_refuses_unsorted_stamps() -> None:
    with pytest.raises(ShapeError, match="sorted"):
        encoder_poses_at(_ticks(10), np.array([5, 3]))


def test_encoder_chunks_cover_the_stream_in_order() -> None:
    enc = _ticks(100)
    parts = list(enc.chunks(30))
    assert [len(p) for p in parts] == [30, 30, 30, 10]
    assert np.array_equal(np.concatenate([p.left for p in parts]), enc.left)
