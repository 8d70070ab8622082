"""FastSLAM's proposal: each keyframe's motion sampled from the odometry conditioned on the
yaw rate (with a yaw-rate bias per particle) and on the scan match of that motion."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from mapping.config import BackendConfig, FastSlamConfig, GraphConfig
from mapping.fastslam import FastSlam
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.se2 import Pose2, wrap_angle
from tests.mapping.worlds import ate_rmse, make_world, run_filter

U = np.array([0.4, 0.02, 0.15])
Q = np.array([[4e-4, 1e-5, 2e-5], [1e-5, 3e-4, 1e-5], [2e-5, 1e-5, 2.5e-3]])


def _cfg(particles: int, **fastslam: bool) -> BackendConfig:
    # no yaw-rate bias spread: the conditional is then one Gaussian for every particle
    return BackendConfig(
        name="fastslam",
        particles=particles,
        graph=GraphConfig(gyro_bias_sigma=0.0, gyro_bias_walk=0.0),
        fastslam=FastSlamConfig(**fastslam),
    )


def _moved(fs: FastSlam) -> FastSlam:
    fs.add_pose(0, None)
    fs.add_pose(1, RelativePoseMeasurement(0, 1, Pose2.from_array(U), Q))
    return fs


def _sample_moments(fs: FastSlam) -> tuple[np.ndarray, np.ndarray]:
    p = fs.particle_poses  # from the origin, so the pose is the motion itself
    mean = p.mean(axis=0)
    return mean, np.cov(p.T)


def _assert_gaussian(fs: FastSlam, mean: np.ndarray, cov: np.ndarray) -> None:
    m = fs.n_particles
    got_mean, got_cov = _sample_moments(fs)
    # Monte Carlo: 5 standard errors of the mean, 6 % of the variances
    se = np.sqrt(np.diag(cov) / m)
    assert np.all(np.abs(got_mean - mean) < 5 * se), (got_mean, mean)
    np.testing.assert_allclose(np.diag(got_cov), np.diag(cov), rtol=0.06)


def test_yaw_rate_proposal_is_the_odometry_conditioned_on_the_turn():
    fs = _moved(FastSlam(_cfg(40_000), initial_covariance=np.zeros((3, 3)), seed=3))
    turn, dt, sigma = 0.19, 0.4, 0.01
    fs.add_yaw_rate(0, 1, turn, dt, sigma)
    h = np.array([[0.0, 0.0, 1.0]])
    s = h @ Q @ h.T + sigma**2
    k = Q @ h.T / s
    mean = U + (k * (turn - U[2])).ravel()
    cov = Q - k @ h @ Q
    _assert_gaussian(fs, mean, cov)
    assert fs.estimate().stats["yaw_rate_applied"] == 1


def test_scan_match_proposal_is_the_odometry_fused_with_the_match():
    fs = _moved(FastSlam(_cfg(40_000), initial_covariance=np.zeros((3, 3)), seed=4))
    z = U + np.array([0.02, -0.01, 0.03])
    r = np.diag([1e-4, 2e-4, 5e-4])
    fs.add_relative(0, 1, RelativePoseMeasurement(0, 1, Pose2.from_array(z), r))
    cov = np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(r))
    mean = cov @ (np.linalg.solve(Q, U) + np.linalg.solve(r, z))
    _assert_gaussian(fs, mean, cov)
    assert fs.estimate().stats["relative_applied"] == 1


def test_a_far_off_scan_match_or_yaw_rate_is_rejected_and_loop_closures_ignored(caplog):
    fs = _moved(FastSlam(_cfg(200), initial_covariance=np.zeros((3, 3))))
    r = np.eye(3) * 1e-4
    with caplog.at_level(logging.WARNING, logger="mapping.fastslam"):
        fs.add_relative(0, 1, RelativePoseMeasurement(0, 1, Pose2(3.0, 1.0, 1.0), r))
        fs.add_yaw_rate(0, 1, 2.0, 0.4, 1e-3)
        fs.add_relative(0, 0, RelativePoseMeasurement(0, 0, Pose2(0.0, 0.0, 0.0), r))
    st = fs.estimate().stats
    assert st["relative_rejected"] == 1 and st["yaw_rate_rejected"] == 1
    assert st["relative_ignored"] == 1
    mean, _ = _sample_moments(fs)
    assert np.all(np.abs(mean - U) < 0.01)
    # once the motion is sampled (the particle poses were read) a yaw rate is too late
    fs.add_yaw_rate(0, 1, 0.15, 0.4, 1e-3)
    assert fs.estimate().stats["yaw_rate_applied"] == 0


def _with_gyro(seed: int, bias: float, sigma: float = 1e-3):
    """The test loop with 8 trees and no walls, a drifting wheel turn (0.02 rad/m) and a
    yaw-rate sensor with a constant bias (rad/s) and white noise, one turn per keyframe of
    0.4 s."""
    world = make_world(seed, n_points=8, walls=False)
    rng = np.random.default_rng(100 + seed)
    odo = []
    for m in world.odometry:
        x, y, th = m.a_from_b.as_array()
        drift = Pose2(float(x), float(y), float(th + 0.02 * math.hypot(x, y)))
        odo.append(RelativePoseMeasurement(m.stamp_a, m.stamp_b, drift, m.covariance))
    true_turn = wrap_angle(np.diff(world.true_poses[:, 2]))
    turns = true_turn + bias * 0.4 + rng.normal(0.0, sigma, true_turn.shape)
    return dataclasses.replace(world, odometry=tuple(odo)), turns


class _GyroFastSlam(FastSlam):
    """Feeds the recorded yaw rate right after each keyframe, as the pipeline does."""

    turns: np.ndarray

    def add_pose(self, stamp: int, odometry: RelativePoseMeasurement | None) -> int:
        index = super().add_pose(stamp, odometry)
        if index > 0:
            self.add_yaw_rate(index - 1, index, float(self.turns[index - 1]), 0.4, 1e-3)
        return index


@pytest.mark.parametrize("seed", [1])
def test_yaw_rate_with_a_biased_gyro_cuts_the_error_of_drifting_wheels(seed):
    world, turns = _with_gyro(seed, bias=0.004)
    cfg = BackendConfig(name="fastslam", particles=100)
    with_gyro = _GyroFastSlam(cfg, seed=seed)
    with_gyro.turns = turns
    run = run_filter(world, with_gyro)
    plain = run_filter(world, FastSlam(cfg, seed=seed))
    ate, ate_plain = ate_rmse(run.poses, world.true_poses), ate_rmse(plain.poses, world.true_poses)
    assert ate < 0.5 * ate_plain, (ate, ate_plain)
    assert with_gyro.estimate().stats["yaw_rate_applied"] == world.n_poses - 1


def test_fastslam2_proposal_keeps_more_particles_alive_and_cuts_the_error():
    """FastSLAM 2.0 samples each pose from the motion updated with the sightings: on the
    test loop (internal association, 100 particles) the minimum ESS is higher and the best
    particle's path closer to the truth than with the FastSLAM 1.0 proposal."""
    world = make_world(2)
    runs = {}
    for fs2 in (False, True):
        cfg = BackendConfig(
            name="fastslam", particles=100, fastslam=FastSlamConfig(sighting_proposal=fs2)
        )
        fs = FastSlam(cfg, seed=2)
        run = run_filter(world, fs, identities=False)
        runs[fs2] = (ate_rmse(run.poses, world.true_poses), fs.estimate().stats["ess_min"])
    assert runs[True][0] < 0.6 * runs[False][0], runs
    assert runs[True][1] > 3 * runs[False][1], runs
