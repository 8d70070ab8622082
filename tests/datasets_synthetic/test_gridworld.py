"""Seed 000's grid world: tutorial move/sense semantics, data layout, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from datasets_synthetic.errors import SimulationError
from datasets_synthetic.gridworld import GridRobot, make_data


def test_make_data_has_the_tutorial_layout_and_sees_every_landmark():
    d = make_data(20, 5, 100.0, 50.0, 2.0, 2.0, 20.0, seed=3)
    assert len(d.data) == 19 and d.poses.shape == (20, 2) and d.landmarks.shape == (5, 2)
    seen = set()
    for measurements, motion in d.data:
        assert len(motion) == 2 and np.hypot(*motion) == pytest.approx(20.0)
        for m in measurements:
            assert len(m) == 3 and 0 <= m[0] < 5
            seen.add(m[0])
    assert seen == set(range(5))
    np.testing.assert_array_equal(d.poses[0], [50.0, 50.0])
    np.testing.assert_array_equal(d.landmarks, np.round(d.landmarks))


@pytest.mark.parametrize("seed", range(5))
def test_moves_stay_in_the_world_with_bounded_noise(seed):
    d = make_data(50, 8, 100.0, 50.0, 2.0, 2.0, 20.0, seed=seed)
    assert np.all((d.poses >= 0) & (d.poses <= 100))
    steps = np.diff(d.poses, axis=0)
    commands = np.array([s[1] for s in d.data])
    # each executed move is the command plus uniform noise in [-motion_noise, motion_noise]
    assert np.all(np.abs(steps - commands) <= 2.0 + 1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_measurements_are_landmark_minus_robot_with_bounded_noise_and_range(seed):
    d = make_data(30, 6, 100.0, 30.0, 1.0, 3.0, 15.0, seed=seed)
    for i, (measurements, _) in enumerate(d.data):
        for j, dx, dy in measurements:
            true = d.landmarks[j] - d.poses[i]
            assert abs(dx - true[0]) <= 3.0 + 1e-12 and abs(dy - true[1]) <= 3.0 + 1e-12
            assert abs(dx) <= 30.0 and abs(dy) <= 30.0


def test_move_outside_the_world_is_rejected_and_the_robot_stays():
    robot = GridRobot(10.0, 5.0, 0.0, 0.0, rng=np.random.default_rng(0))
    assert not robot.move(6.0, 0.0)
    assert (robot.x, robot.y) == (5.0, 5.0)
    assert robot.move(4.0, -5.0)
    assert (robot.x, robot.y) == (9.0, 0.0)


def test_same_seed_gives_identical_data_and_generator_is_accepted():
    a = make_data(20, 5, 100.0, 50.0, 2.0, 2.0, 20.0, seed=11)
    b = make_data(20, 5, 100.0, 50.0, 2.0, 2.0, 20.0, rng=np.random.default_rng(11))
    assert a.data == b.data
    np.testing.assert_array_equal(a.poses, b.poses)
    c = make_data(20, 5, 100.0, 50.0, 2.0, 2.0, 20.0, seed=12)
    assert a.data != c.data


def test_make_data_gives_up_when_landmarks_cannot_be_seen():
    with pytest.raises(SimulationError, match="attempts"):
        make_data(2, 50, 1000.0, 0.5, 0.1, 0.1, 1.0, seed=0)
    with pytest.raises(SimulationError):
        make_data(1, 5, 100.0, 50.0, 2.0, 2.0, 20.0, seed=0)
