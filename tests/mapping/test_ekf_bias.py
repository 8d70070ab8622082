"""EKF-SLAM's odometry-bias and yaw-rate states, and the iterated update: the algebra
against dense joint-Gaussian equations, and a drifting-wheel loop where the bias states
make the difference."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from mapping.config import BackendConfig, EkfConfig, GraphConfig
from mapping.ekf import EkfSlam, compose_jacobians
from mapping.models import range_bearing
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2, wrap_angle
from tests.mapping.test_ekf import _numeric_jacobian
from tests.mapping.worlds import ate_rmse, make_world, run_filter

#: the test world measures spikes at the point itself (no trunk): no radius prior
CFG = BackendConfig(name="ekf", graph=GraphConfig(spike_radius_prior=0.0))
PLAIN = dataclasses.replace(CFG, ekf=EkfConfig(odometry_bias=False, yaw_rate=False))
R_COV = np.diag([0.05**2, 0.01**2])
#: the bias states' places with the default EkfConfig: heading (rad/m), turn (rad/rad), gyro
HEADING, TURN, GYRO = 3, 4, 5


def _points(z: np.ndarray) -> PointObservations:
    z = np.atleast_2d(z)
    n = z.shape[0]
    return PointObservations(
        np.full(n, int(LandmarkKind.CYLINDER)),
        z[:, 0],
        z[:, 1],
        np.zeros(n),
        np.broadcast_to(R_COV, (n, 2, 2)).copy(),
    )


def _filter_with_landmarks(seed: int, config: BackendConfig = CFG) -> EkfSlam:
    """Bias states correlated with pose and landmarks: sightings, turns and more sightings."""
    rng = np.random.default_rng(seed)
    ekf = EkfSlam(config, initial_covariance=np.diag([0.01, 0.01, 0.001]))
    ekf.add_pose(0, None)
    pts = rng.uniform(-6, 6, (5, 2))
    for k in range(4):
        if k:
            u = Pose2(0.5, 0.01, 0.3 * (-1) ** k)
            ekf.add_pose(k, RelativePoseMeasurement(k - 1, k, u, np.diag([1e-3, 1e-3, 4e-3])))
        pose = ekf.mean[:3]
        z = np.array([range_bearing(pose, p) for p in pts]) + rng.normal(0, [0.05, 0.01], (5, 2))
        ekf.add_point_sightings(k, np.arange(5), _points(z))
        ekf.update()
    return ekf


def test_default_state_holds_the_bias_states_with_the_graph_priors():
    ekf = EkfSlam(CFG)
    assert ekf.state_size == 6
    cfg = CFG
    expected = [
        cfg.noise.odom_heading_bias_sigma,
        cfg.graph.odometry_turn_scale_sigma,
        cfg.graph.gyro_bias_sigma,
    ]
    np.testing.assert_allclose(np.sqrt(np.diag(ekf.covariance)[3:]), expected)
    assert EkfSlam(PLAIN).state_size == 3


@pytest.mark.parametrize("seed", range(3))
def test_biased_prediction_then_yaw_rate_equals_the_joint_gaussian_update(seed):
    """Odometry whose turn is corrected by the bias states, then the yaw-rate turn through
    the cloned previous pose: a dense EKF update of the joint Gaussian over (previous pose,
    state) with numeric Jacobians, the previous pose marginalised."""
    ekf = _filter_with_landmarks(seed)
    rng = np.random.default_rng(40 + seed)
    mu0, p0 = ekf.mean, ekf.covariance
    n = mu0.size
    u = np.array([0.6, -0.05, 0.2])
    q = np.diag([4e-4, 2e-4, 1e-4])

    def predict(x):
        d = math.hypot(u[0], u[1])
        step = u.copy()
        step[2] -= x[HEADING] * d + x[TURN] * u[2]
        return np.concatenate(
            [x[:3], Pose2.from_array(x[:3]).compose(Pose2.from_array(step)).as_array(), x[3:]]
        )

    j = _numeric_jacobian(predict, mu0)
    joint_mu = predict(mu0)
    joint_p = j @ p0 @ j.T
    _, g = compose_jacobians(mu0[:3], u)
    joint_p[3:6, 3:6] += g @ q @ g.T
    walk = (
        np.array([CFG.graph.odometry_bias_walk] * 2 + [CFG.graph.gyro_bias_walk]) ** 2
        / CFG.graph.odometry_bias_segment
    )
    joint_p[6:9, 6:9] += np.diag(walk)
    ekf.add_pose(10, RelativePoseMeasurement(9, 10, Pose2.from_array(u), q))
    d = ekf.mean - joint_mu[3:]
    d[2] = wrap_angle(d[2])
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    np.testing.assert_allclose(ekf.covariance, joint_p[3:, 3:], atol=1e-9)

    dt, sigma = 0.4, 2e-3

    def h(x):
        return np.array([x[5] - x[2] + x[3 + GYRO] * dt])

    turn = float(h(joint_mu)[0] + rng.normal(0.0, 0.01))
    hj = _numeric_jacobian(h, joint_mu)
    s = hj @ joint_p @ hj.T + sigma**2
    k = joint_p @ hj.T @ np.linalg.inv(s)
    exp_mu = (joint_mu + k @ (turn - h(joint_mu)))[3:]
    exp_p = ((np.eye(n + 3) - k @ hj) @ joint_p)[3:, 3:]
    ekf.add_yaw_rate(3, 4, turn, dt, sigma)
    d = ekf.mean - exp_mu
    d[2] = wrap_angle(d[2])
    np.testing.assert_allclose(d, 0.0, atol=1e-8)
    np.testing.assert_allclose(ekf.covariance, exp_p, atol=1e-9)
    assert ekf.estimate().stats["yaw_rate_applied"] == 1


def test_yaw_rate_of_other_pairs_or_with_the_option_off_is_ignored(caplog):
    ekf = _filter_with_landmarks(0)
    before = ekf.mean
    with caplog.at_level(logging.WARNING, logger="mapping.ekf"):
        ekf.add_yaw_rate(1, 3, 0.1, 0.4, 1e-3)  # after sightings: no clone of pose 2
        ekf.add_yaw_rate(1, 3, 0.1, 0.4, 1e-3)
    np.testing.assert_array_equal(ekf.mean, before)
    assert ekf.estimate().stats["yaw_rate_ignored"] == 2
    assert sum("yaw" in r.message for r in caplog.records) == 1
    plain = _filter_with_landmarks(0, PLAIN)
    plain.add_pose(9, RelativePoseMeasurement(8, 9, Pose2(0.3, 0, 0), np.eye(3) * 1e-4))
    before = plain.mean
    plain.add_yaw_rate(3, 4, 0.5, 0.4, 1e-3)
    np.testing.assert_array_equal(plain.mean, before)


def test_a_yaw_rate_far_outside_its_gate_is_rejected():
    ekf = _filter_with_landmarks(1)
    ekf.add_pose(9, RelativePoseMeasurement(8, 9, Pose2(0.3, 0, 0), np.eye(3) * 1e-4))
    before = ekf.mean
    ekf.add_yaw_rate(3, 4, 2.0, 0.4, 1e-3)
    np.testing.assert_array_equal(ekf.mean, before)
    assert ekf.estimate().stats["yaw_rate_rejected"] == 1


@pytest.mark.parametrize("seed", range(3))
def test_iterated_update_reaches_the_stationary_point_of_the_map_cost(seed):
    """With a wide heading prior a sighting is non-linear in the state. The iterated EKF's
    mean makes the gradient of ``|x - x0|^2_P0 + |z - h(x)|^2_R`` vanish; one plain EKF step
    does not (so the test can fail)."""
    rng = np.random.default_rng(seed)

    def make(iterations: int) -> EkfSlam:
        cfg = dataclasses.replace(
            PLAIN, ekf=EkfConfig(False, False, iterations, relinearise_sigma=0.0)
        )
        ekf = EkfSlam(cfg, initial_covariance=np.diag([1e-4, 1e-4, 1e-4]))
        ekf.add_pose(0, None)
        ekf.add_point_sightings(0, [1, 2], _points([[4.0, 0.2], [3.0, -1.0]]))
        ekf.update()
        # a wide, uncorrelated heading before the next sightings
        cov = np.diag([0.05, 0.05, 0.3])
        ekf.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(1.0, 0.0, 0.0), cov))
        return ekf

    lms = make(1).mean[3:].reshape(-1, 2)
    true_pose = np.array([1.0, 0.1, 0.4 + rng.normal(0, 0.05)])
    z = np.array([range_bearing(true_pose, lm) for lm in lms])
    grads = []
    for iterations in (1, 30):
        ekf = make(iterations)
        x0, p0 = ekf.mean, ekf.covariance
        ekf.add_point_sightings(1, [1, 2], _points(z))
        ekf.update()
        assert ekf.estimate().stats["sightings"] == 2  # both rows applied, none rejected
        x = ekf.mean

        def h(s):
            return np.concatenate([range_bearing(s[:3], s[3:5]), range_bearing(s[:3], s[5:7])])

        nu = z.reshape(-1) - h(x)
        nu[1::2] = wrap_angle(nu[1::2])
        hj = _numeric_jacobian(h, x)
        r_inv = np.linalg.inv(np.kron(np.eye(2), R_COV))
        grad = np.linalg.solve(p0, x - x0) - hj.T @ r_inv @ nu
        grads.append(float(np.abs(grad).max()))
    assert grads[1] < 1e-6 * grads[0], grads


def _drifting_world(seed: int, drift: float, trees: int = 8, laps: float = 1.0):
    """The test loop with a few trees and no walls, with wheels whose turn drifts ``drift``
    rad per metre (a wheel-scale mismatch, not noise)."""
    world = make_world(seed, n_points=trees, walls=False, laps=laps)
    odo = []
    for m in world.odometry:
        x, y, th = m.a_from_b.as_array()
        biased = Pose2(float(x), float(y), float(th + drift * math.hypot(x, y)))
        odo.append(RelativePoseMeasurement(m.stamp_a, m.stamp_b, biased, m.covariance))
    return dataclasses.replace(world, odometry=tuple(odo))


@pytest.mark.parametrize("seed", [1, 2])
def test_heading_bias_states_learn_a_wheel_drift_and_cut_the_error(seed):
    world = _drifting_world(seed, 0.02)
    with_bias = EkfSlam(CFG)
    run = run_filter(world, with_bias)
    plain = run_filter(world, EkfSlam(PLAIN))
    ate, ate_plain = ate_rmse(run.poses, world.true_poses), ate_rmse(plain.poses, world.true_poses)
    assert ate < 0.5 * ate_plain, (ate, ate_plain)
    b = with_bias.mean[HEADING]
    assert abs(b - 0.02) < 0.004, b


@pytest.mark.parametrize("seed", [0, 1])
def test_finish_smooths_the_trajectory_against_the_final_map(seed):
    """A filter's pose knows only the past: in a drifting loop with 15 trees, driven 1.3
    times, the poses before the loop closes are off by up to a metre. ``finish()``
    re-estimates them against the final map; with ``smooth`` off the estimate stays the
    filtered poses."""
    world = _drifting_world(seed, 0.02, trees=15, laps=1.3)
    smoothing = EkfSlam(CFG)
    run = run_filter(world, smoothing)
    filtered = ate_rmse(run.poses, world.true_poses)
    smoothing.finish()
    smoothed = ate_rmse(smoothing.estimate().poses, world.true_poses)
    assert smoothed < 0.6 * filtered, (smoothed, filtered)
    assert smoothing.estimate().stats["smoothed"] == 1.0
    if seed == 0:
        off = EkfSlam(dataclasses.replace(CFG, ekf=EkfConfig(smooth=False)))
        run_off = run_filter(world, off)
        off.finish()
        np.testing.assert_allclose(off.estimate().poses, run_off.poses, atol=1e-12)
