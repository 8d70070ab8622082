"""Omega/xi graph SLAM (seed 000): the same linear problem solved by GTSAM, and the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets_synthetic.gridworld import make_data
from mapping.errors import MappingError
from mapping.omega_xi import build_omega_xi, get_poses_landmarks, slam

TUTORIAL = dict(N=20, num_landmarks=5, world_size=100.0, motion_noise=2.0, measurement_noise=2.0)


def _make(seed: int, **over: float):
    p = {**TUTORIAL, "measurement_range": 50.0, "distance": 20.0, **over}
    return make_data(
        int(p["N"]),
        int(p["num_landmarks"]),
        p["world_size"],
        p["measurement_range"],
        p["motion_noise"],
        p["measurement_noise"],
        p["distance"],
        seed=seed,
    )


def _gtsam_solution(data, N, L, world_size, motion_noise, measurement_noise):
    """The same linear Gaussian problem as a GTSAM factor graph of Point2 priors and
    betweens; weight w becomes an isotropic sigma of sqrt(1 / w)."""
    gtsam = pytest.importorskip("gtsam")
    graph = gtsam.NonlinearFactorGraph()
    X = [gtsam.symbol("x", i) for i in range(N)]
    Lm = [gtsam.symbol("l", j) for j in range(L)]
    iso = gtsam.noiseModel.Isotropic.Sigma
    graph.add(
        gtsam.PriorFactorPoint2(X[0], np.array([world_size / 2, world_size / 2]), iso(2, 1.0))
    )
    for i, (measurements, motion) in enumerate(data):
        for j, dx, dy in measurements:
            graph.add(
                gtsam.BetweenFactorPoint2(
                    X[i], Lm[int(j)], np.array([dx, dy]), iso(2, math.sqrt(measurement_noise))
                )
            )
        graph.add(
            gtsam.BetweenFactorPoint2(
                X[i], X[i + 1], np.array(motion), iso(2, math.sqrt(motion_noise))
            )
        )
    initial = gtsam.Values()
    for k in [*X, *Lm]:
        initial.insert(k, np.zeros(2))
    result = gtsam.GaussNewtonOptimizer(graph, initial).optimize()
    return np.concatenate([result.atPoint2(k) for k in [*X, *Lm]]).reshape(-1, 1)


@pytest.mark.parametrize("seed", range(5))
def test_omega_xi_equals_the_gtsam_solution_of_the_same_linear_problem(seed):
    d = _make(seed)
    mu = slam(d.data, **TUTORIAL)
    ref = _gtsam_solution(d.data, TUTORIAL["N"], TUTORIAL["num_landmarks"], 100.0, 2.0, 2.0)
    assert mu.shape == (2 * (20 + 5), 1)
    np.testing.assert_allclose(mu, ref, atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_omega_xi_estimate_is_close_to_the_truth_and_beats_dead_reckoning(seed):
    d = _make(seed)
    mu = slam(d, **TUTORIAL)
    poses, landmarks = get_poses_landmarks(mu, TUTORIAL["N"])
    pose_err = np.linalg.norm(np.asarray(poses) - d.poses, axis=1)
    lm_err = np.linalg.norm(np.asarray(landmarks) - d.landmarks, axis=1)
    # uniform noise in [-2, 2] on every move and sensing: errors of a few units at most
    assert pose_err.max() < 4.0 and lm_err.max() < 4.0, (pose_err.max(), lm_err.max())
    assert np.sqrt(np.mean(pose_err**2)) < 2.0
    commands = np.array([step[1] for step in d.data])
    dead = np.vstack([[50.0, 50.0], 50.0 + np.cumsum(commands, axis=0)])
    dead_err = np.linalg.norm(dead - d.poses, axis=1)
    assert np.sqrt(np.mean(pose_err**2)) < np.sqrt(np.mean(dead_err**2))


def test_omega_and_xi_follow_the_tutorial_update_rule():
    data = [[[[0, 10.0, -5.0]], [3.0, 4.0]]]
    omega, xi = build_omega_xi(data, 2, 1, 100.0, 2.0, 4.0)
    w_mo, w_me = 0.5, 0.25
    # x rows: pose 0 -> index 0, pose 1 -> 2, landmark 0 -> 4
    assert omega[0, 0] == pytest.approx(1 + w_mo + w_me)
    assert omega[0, 2] == -w_mo and omega[0, 4] == -w_me and omega[4, 4] == w_me
    assert xi[0, 0] == pytest.approx(50 - 3 * w_mo - 10 * w_me)
    assert xi[2, 0] == pytest.approx(3 * w_mo) and xi[5, 0] == pytest.approx(-5 * w_me)
    np.testing.assert_allclose(omega, omega.T)
    mu = slam(data, 2, 1, 100.0, 2.0, 4.0)
    np.testing.assert_allclose(mu.ravel(), [50, 50, 53, 54, 60, 45], atol=1e-9)


def test_slam_raises_on_a_landmark_never_seen():
    data = [[[[0, 1.0, 1.0]], [1.0, 0.0]]]
    with pytest.raises(MappingError, match="unconstrained"):
        slam(data, 2, 2, 100.0, 1.0, 1.0)


def test_get_poses_landmarks_rejects_a_short_mu():
    with pytest.raises(MappingError):
        get_poses_landmarks(np.zeros((6, 1)), 4)
