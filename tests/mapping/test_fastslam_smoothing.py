"""The trajectory smoother (``mapping.smoothing``) and FastSLAM's use of it at ``finish()``:
the best particle's path, and with ``smooth = "map"`` its landmarks and the yaw-rate bias,
re-estimated from everything the particle associated."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import pytest
from scipy.optimize import least_squares

from mapping.config import BackendConfig, FastSlamConfig, GraphConfig
from mapping.errors import MappingError
from mapping.fastslam import FastSlam
from mapping.smoothing import (
    GyroBiasModel,
    SmoothingProblem,
    between,
    sightings_batch,
    smooth_trajectory,
)
from semslam.core.se2 import compose_poses, wrap_angle
from tests.mapping.worlds import ate_rmse, make_world, run_filter

DT = 0.5


def _circle(n: int) -> np.ndarray:
    """``n`` poses on an arc of radius 6 m, 0.4 m apart."""
    step = np.array([0.4, 0.0, 0.4 / 6.0])
    poses = [np.zeros(3)]
    for _ in range(n - 1):
        poses.append(compose_poses(poses[-1], step)[0])
    return np.array(poses)


def _problem(
    rng: np.random.Generator, *, n: int = 24, bias: float = 0.01, noise: float = 1.0
) -> tuple[SmoothingProblem, np.ndarray, np.ndarray]:
    """Odometry, yaw rates with a constant bias and range-bearing / line sightings of a
    small map along an arc; noise scaled by ``noise``. Returns the problem (starting from
    the dead-reckoned path and a map built along it), the true poses and landmarks."""
    truth = _circle(n)
    pts = np.array([[2.0, 2.0], [6.0, 4.0], [9.0, 9.0], [3.0, 9.0], [-1.0, 5.0]])
    line = np.array([[3.0, 0.3]])  # Hesse rho, alpha
    lm = np.concatenate([pts, line])
    is_line = np.array([False] * len(pts) + [True])
    # odometry, and a loop closure from the last keyframe to the first
    ab = np.concatenate([np.stack([np.arange(n - 1), np.arange(1, n)], axis=1), [[0, n - 1]]])
    z_b = between(truth[ab[:, 0]], truth[ab[:, 1]])[0]
    odo_sig = np.array([0.02, 0.02, 0.02])
    z_b = z_b + noise * odo_sig * rng.standard_normal(z_b.shape)
    info = np.broadcast_to(np.diag(1.0 / odo_sig**2), (n, 3, 3))
    yaw_sig = 0.002
    turn = wrap_angle(truth[1:, 2] - truth[:-1, 2]) + bias * DT
    turn = turn + noise * yaw_sig * rng.standard_normal(n - 1)
    s_pose, s_lm = np.meshgrid(np.arange(n), np.arange(len(lm)), indexing="ij")
    s_pose, s_lm = s_pose.ravel(), s_lm.ravel()
    r = np.diag([0.03**2, 0.01**2])
    nu, _, _ = sightings_batch(truth[s_pose], lm[s_lm], is_line[s_lm], np.zeros((s_pose.size, 2)))
    z = -nu + noise * rng.standard_normal(nu.shape) * np.array([0.03, 0.01])
    # the starting guess: dead reckoning, and the map seen from it at the first sightings
    guess = [np.zeros(3)]
    for u in z_b[:-1]:
        guess.append(compose_poses(guess[-1], u)[0])
    x0 = np.array(guess)
    x0[:, 2] += 0.003 * np.arange(n)  # a drifting heading on top
    lm0 = lm + rng.normal(0.0, 0.2, lm.shape)
    problem = SmoothingProblem(
        poses=x0,
        prior_pose=np.zeros(3),
        prior_covariance=np.diag([1e-6, 1e-6, 1e-8]),
        between_ab=ab,
        between_z=z_b,
        between_information=np.array(info),
        yaw_ab=np.stack([np.arange(n - 1), np.arange(1, n)], axis=1),
        yaw_turn=turn,
        yaw_duration=np.full(n - 1, DT),
        yaw_sigma=np.full(n - 1, yaw_sig),
        sight_pose=s_pose,
        sight_line=is_line[s_lm],
        sight_landmark=s_lm,
        sight_z=z,
        sight_covariance=np.broadcast_to(r, (s_pose.size, 2, 2)).copy(),
        landmarks=lm0,
        landmark_covariances=np.broadcast_to(np.eye(2) * 0.04, (len(lm), 2, 2)).copy(),
        landmark_line=is_line,
    )
    return problem, truth, lm


def _residuals(p: SmoothingProblem, model: GyroBiasModel, v: np.ndarray) -> np.ndarray:
    """The whitened residuals of the full problem (a reference written independently of
    the smoother's normal equations: scipy differentiates it numerically)."""
    n, n_l = p.poses.shape[0], p.landmarks.shape[0]
    x = v[: 3 * n].reshape(n, 3)
    lm = v[3 * n : 3 * n + 2 * n_l].reshape(n_l, 2)
    b = v[3 * n + 2 * n_l :]
    out = []
    e0 = x[0] - p.prior_pose
    e0[2] = wrap_angle(e0[2])
    out.append(np.linalg.cholesky(np.linalg.inv(p.prior_covariance)).T @ e0)
    z_hat, _, _ = between(x[p.between_ab[:, 0]], x[p.between_ab[:, 1]])
    e = z_hat - p.between_z
    e[:, 2] = wrap_angle(e[:, 2])
    for k in range(e.shape[0]):
        out.append(np.linalg.cholesky(p.between_information[k]).T @ e[k])
    seg = (p.yaw_ab.max(axis=1) - 1) // model.segment
    ey = wrap_angle(
        x[p.yaw_ab[:, 1], 2] - x[p.yaw_ab[:, 0], 2] - (p.yaw_turn - b[seg] * p.yaw_duration)
    )
    out.append(ey / p.yaw_sigma)
    out.append(np.array([b[0] / model.sigma]))
    out.append(np.diff(b) / model.walk)
    nu, _, _ = sightings_batch(x[p.sight_pose], lm[p.sight_landmark], p.sight_line, p.sight_z)
    for k in range(nu.shape[0]):
        out.append(np.linalg.cholesky(np.linalg.inv(p.sight_covariance[k])).T @ nu[k])
    return np.concatenate([np.ravel(o) for o in out])


def test_full_smoothing_is_the_least_squares_solution_of_poses_landmarks_and_biases() -> None:
    rng = np.random.default_rng(1)
    problem, _, _ = _problem(rng, n=20)
    model = GyroBiasModel(sigma=0.01, walk=0.002, segment=8)
    got = smooth_trajectory(problem, free_landmarks=True, gyro_bias=model, huber=math.inf)
    assert got.gyro_bias.shape == (3,)  # keyframes 1-8, 9-16, 17-19
    v0 = np.concatenate([problem.poses.ravel(), problem.landmarks.ravel(), np.zeros(3)])
    ref = least_squares(lambda v: _residuals(problem, model, v), v0, xtol=1e-12, ftol=1e-12)
    n, n_l = problem.poses.shape[0], problem.landmarks.shape[0]
    np.testing.assert_allclose(got.poses, ref.x[: 3 * n].reshape(n, 3), atol=1e-6)
    np.testing.assert_allclose(
        got.landmarks, ref.x[3 * n : 3 * n + 2 * n_l].reshape(n_l, 2), atol=1e-6
    )
    np.testing.assert_allclose(got.gyro_bias, ref.x[3 * n + 2 * n_l :], atol=1e-7)
    # the landmark marginals are those of the Gauss-Newton information at the solution
    j = ref.jac
    cov = np.linalg.inv(j.T @ j)[3 * n : 3 * n + 2 * n_l, 3 * n : 3 * n + 2 * n_l]
    for i in range(n_l):
        np.testing.assert_allclose(
            got.landmark_covariances[i], cov[2 * i : 2 * i + 2, 2 * i : 2 * i + 2], rtol=1e-4
        )
    # ... with their cross-covariances (the duplicate merging's joint test), and the cost is
    # the chi-square of the solution (no kernel: the sum of the squared whitened residuals)
    np.testing.assert_allclose(got.landmark_joint_covariance, cov, rtol=1e-4, atol=1e-12)
    assert got.cost == pytest.approx(float(np.sum(ref.fun**2)), rel=1e-6)


@pytest.mark.parametrize("loop", [False, True], ids=["consecutive", "loop-closure"])
def test_poses_only_smoothing_is_the_least_squares_solution_against_the_fixed_map(
    loop: bool,
) -> None:
    """The poses alone against an exact map, a fixed yaw-rate bias: with odometry and yaw
    rates between consecutive keyframes only (banded normal equations, the EKF's problem)
    and with a loop closure (sparse), the least-squares solution."""
    problem, _, lm = _problem(np.random.default_rng(3), n=16)
    n_b = problem.between_ab.shape[0] if loop else problem.between_ab.shape[0] - 1
    problem = dataclasses.replace(
        problem,
        between_ab=problem.between_ab[:n_b],
        between_z=problem.between_z[:n_b],
        between_information=problem.between_information[:n_b],
        landmarks=lm,
        landmark_covariances=np.zeros_like(problem.landmark_covariances),
    )
    got = smooth_trajectory(problem, free_landmarks=False, gyro_bias=0.01, huber=math.inf)
    model = GyroBiasModel(sigma=1.0, walk=1.0, segment=10**6)  # one bias, held at 0.01
    fixed = np.concatenate([lm.ravel(), [0.01]])
    ref = least_squares(
        lambda v: _residuals(problem, model, np.concatenate([v, fixed])),
        problem.poses.ravel(),
        xtol=1e-12,
        ftol=1e-12,
    )
    np.testing.assert_allclose(got.poses, ref.x.reshape(-1, 3), atol=1e-6)
    np.testing.assert_array_equal(got.landmarks, lm)


def test_a_bent_map_holds_the_poses_bent_unless_it_is_solved_with_them() -> None:
    """Noise-free measurements, a map and path started off the truth: solving the
    landmarks with the poses recovers both (and the yaw-rate bias); holding the map
    fixed leaves the path on the wrong map."""
    problem, truth, lm = _problem(np.random.default_rng(2), noise=0.0)
    model = GyroBiasModel(sigma=10.0, walk=1e-4, segment=0)  # a prior that does not pull
    full = smooth_trajectory(problem, free_landmarks=True, gyro_bias=model)
    assert ate_rmse(full.poses, truth) < 1e-6
    np.testing.assert_allclose(full.landmarks, lm, atol=1e-6)
    np.testing.assert_allclose(full.gyro_bias, [0.01], atol=1e-7)
    fixed = smooth_trajectory(problem, free_landmarks=False, gyro_bias=0.01)
    assert ate_rmse(fixed.poses, truth) > 0.02
    np.testing.assert_array_equal(fixed.landmarks, problem.landmarks)


def test_smoothing_refuses_factors_of_keyframes_that_do_not_exist() -> None:
    problem, _, _ = _problem(np.random.default_rng(3), n=6)
    for pairs in ([[0, 1], [1, 2], [2, 3], [3, 4], [4, 6], [0, 5]], [[0, 1], [1, 1]] * 3):
        with pytest.raises(MappingError, match="does not exist"):
            smooth_trajectory(dataclasses.replace(problem, between_ab=np.array(pairs)))
    stray = dataclasses.replace(problem, sight_landmark=problem.sight_landmark + 100)
    with pytest.raises(MappingError, match="landmark that does not exist"):
        smooth_trajectory(stray)


def _cfg(smooth: Literal["off", "poses", "map"]) -> BackendConfig:
    # the test world's spikes are the landmarks themselves, not a trunk's surface
    return BackendConfig(
        name="fastslam",
        particles=30,
        graph=GraphConfig(spike_surface_correction=False),
        # the labels stay the filter's (merging duplicates: test_fastslam_merge.py)
        fastslam=FastSlamConfig(smooth=smooth, merge_duplicates=False),
    )


@pytest.mark.parametrize("seed", [0])
def test_finish_smooths_the_best_particle_path_and_map_with_its_own_association(seed: int) -> None:
    """The test loop with twice its usual wheel noise and internal association: the
    smoothed path is closer to the truth than the best particle's, the map moves with it,
    and the association labels are those of the filter."""
    world = make_world(seed, wheel_sigma_per_m=0.02)
    runs = {}
    modes: tuple[Literal["off", "poses", "map"], ...] = ("off", "map")
    for mode in modes:
        fs = FastSlam(_cfg(mode), seed=seed)
        run_filter(world, fs, identities=False)
        fs.finish()
        runs[mode] = (fs.estimate(), fs.sighting_labels())
    raw, smoothed = runs["off"][0], runs["map"][0]
    assert "smoothed" not in raw.stats and smoothed.stats["smoothed"] == 1.0
    assert smoothed.stats["smooth_sightings"] > 5 * world.n_poses
    raw_ate = ate_rmse(raw.poses, world.true_poses)
    ate = ate_rmse(smoothed.poses, world.true_poses)
    assert ate < 0.7 * raw_ate, (ate, raw_ate)
    np.testing.assert_array_equal(raw.landmarks.ids, smoothed.landmarks.ids)
    assert not np.allclose(raw.landmarks.state, smoothed.landmarks.state)
    labels_off, labels_map = runs["off"][1], runs["map"][1]
    assert labels_off.keys() == labels_map.keys()
    for k, (pts, lines) in labels_off.items():
        np.testing.assert_array_equal(pts, labels_map[k][0])
        np.testing.assert_array_equal(lines, labels_map[k][1])
