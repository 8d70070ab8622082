"""EKF-SLAM: motion model and Jacobians, sparse batch correction against the dense EKF
equations, augmentation, and seeded loops with ATE and NEES bounds."""

from __future__ import annotations

import dataclasses
import functools
import logging
import math

import numpy as np
import pytest

from mapping.association import Associator
from mapping.config import AssociationConfig, BackendConfig, EkfConfig, GraphConfig, NoiseConfig
from mapping.ekf import EkfSlam, compose_jacobians
from mapping.models import line_in_robot, range_bearing
from semslam.core.motion import diff_drive_step
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, wrap_angle
from tests.mapping.worlds import (
    FilterRun,
    LandmarkWorld,
    association_scores,
    ate_rmse,
    make_world,
    pose_nees,
    run_filter,
)

#: the test world measures spikes at the point itself (no trunk): no radius prior
CFG = BackendConfig(name="ekf", graph=GraphConfig(spike_radius_prior=0.0))
#: without the bias states: the state is exactly [pose, landmarks] (the algebra tests)
PLAIN = dataclasses.replace(CFG, ekf=EkfConfig(odometry_bias=False, yaw_rate=False))
R_COV = np.diag([0.05**2, 0.01**2])
L_COV = np.diag([0.03**2, 0.01**2])


def _numeric_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, float)
    f0 = f(x)
    out = np.empty((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        diff = f(x + d) - f(x - d)
        out[:, i] = diff / (2 * eps)
    return out


def _points(rng_bearing, kind=LandmarkKind.CYLINDER):
    z = np.atleast_2d(rng_bearing)
    n = z.shape[0]
    return PointObservations(
        np.full(n, int(kind)),
        z[:, 0],
        z[:, 1],
        np.zeros(n),
        np.broadcast_to(R_COV, (n, 2, 2)).copy(),
    )


def _random_filter(seed: int, n_points: int = 12, n_lines: int = 3) -> tuple[EkfSlam, np.ndarray]:
    """A filter with landmarks from noisy sightings and a few motions: a dense state with
    non-trivial correlations."""
    rng = np.random.default_rng(seed)
    ekf = EkfSlam(PLAIN, initial_covariance=np.diag([0.01, 0.01, 0.001]))
    ekf.add_pose(0, None)
    pts = rng.uniform(-8, 8, (n_points, 2))
    pose = np.zeros(3)
    z = np.array([range_bearing(pose, p) for p in pts]) + rng.normal(0, [0.05, 0.01], (n_points, 2))
    ekf.add_point_sightings(0, np.arange(n_points), _points(z))
    lines = np.stack([rng.uniform(2, 8, n_lines), rng.uniform(-math.pi, math.pi, n_lines)], 1)
    zl = np.array([line_in_robot(pose, ln)[0] for ln in lines])
    ekf.add_line_sightings(
        0,
        np.arange(100, 100 + n_lines),
        LineObservations(
            zl[:, 0],
            zl[:, 1],
            np.zeros((n_lines, 2, 2)),
            np.broadcast_to(L_COV, (n_lines, 2, 2)).copy(),
        ),
    )
    ekf.update()
    for k in range(3):
        ekf.add_pose(
            k + 1,
            RelativePoseMeasurement(k, k + 1, Pose2(0.5, 0.02, 0.1), np.diag([1e-3, 1e-3, 1e-3])),
        )
    return ekf, pts


def test_compose_jacobians_match_finite_differences():
    pose, motion = np.array([1.0, -2.0, 2.5]), np.array([0.4, -0.1, 0.3])

    def compose(p, u):
        return Pose2.from_array(p).compose(Pose2.from_array(u)).as_array()

    f, g = compose_jacobians(pose, motion)
    np.testing.assert_allclose(f, _numeric_jacobian(lambda p: compose(p, motion), pose), atol=1e-7)
    np.testing.assert_allclose(g, _numeric_jacobian(lambda u: compose(pose, u), motion), atol=1e-7)


@pytest.mark.parametrize(("left", "right"), [(0.3, 0.3), (0.25, 0.35), (0.4, -0.1)])
def test_predict_wheels_uses_the_differential_drive_model_and_its_jacobians(left, right):
    p0 = np.diag([0.01, 0.02, 0.003])
    ekf = EkfSlam(PLAIN, Pose2(1.0, 2.0, 0.7), p0)
    ekf.add_pose(0, None)
    sigma = np.array([0.01, 0.02])
    ekf.predict_wheels(left, right, 0.5, sigma)
    start = np.array([1.0, 2.0, 0.7])
    np.testing.assert_allclose(ekf.mean[:3], diff_drive_step(start, left, right, 0.5), atol=1e-12)
    jp = _numeric_jacobian(lambda p: diff_drive_step(p, left, right, 0.5), start)
    ju = _numeric_jacobian(
        lambda u: diff_drive_step(start, u[0], u[1], 0.5), np.array([left, right])
    )
    expected = jp @ p0 @ jp.T + ju @ np.diag(sigma**2) @ ju.T
    np.testing.assert_allclose(ekf.covariance[:3, :3], expected, rtol=1e-5, atol=1e-10)
    # the keyframe made from the wheel motion carries it as its odometry edge
    ekf.add_pose(1, None)
    est = ekf.estimate()
    rel = Pose2.from_array(start).between(Pose2.from_array(ekf.mean[:3])).as_array()
    np.testing.assert_allclose(est.edge_measurements[0], rel, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_batch_correction_equals_the_dense_ekf_update(seed):
    ekf, pts = _random_filter(seed)
    rng = np.random.default_rng(100 + seed)
    mu, p = ekf.mean, ekf.covariance
    seen = rng.choice(len(pts), 4, replace=False)
    z_true = np.array([range_bearing(mu[:3], pts[i]) for i in seen])
    z = z_true + rng.normal(0, [0.05, 0.01], z_true.shape)
    line_id = 101
    off_line = 3 + 2 * (len(pts) + 1)
    zl = line_in_robot(mu[:3], mu[off_line : off_line + 2])[0] + rng.normal(0, [0.03, 0.01])

    def h(state):
        out = []
        for i in seen:
            o = 3 + 2 * i
            out.append(range_bearing(state[:3], state[o : o + 2]))
        out.append(line_in_robot(state[:3], state[off_line : off_line + 2])[0])
        return np.concatenate(out)

    z_all = np.concatenate([*z, zl])
    hj = _numeric_jacobian(h, mu)
    r = np.kron(np.eye(len(seen)), R_COV)
    r = np.block([[r, np.zeros((2 * len(seen), 2))], [np.zeros((2, 2 * len(seen))), L_COV]])
    nu = z_all - h(mu)
    nu[1::2] = wrap_angle(nu[1::2])
    s = hj @ p @ hj.T + r
    k = p @ hj.T @ np.linalg.inv(s)
    mu_dense = mu + k @ nu
    p_dense = (np.eye(len(mu)) - k @ hj) @ p

    ekf.add_point_sightings(3, seen, _points(z))
    ekf.add_line_sightings(
        3, [line_id], LineObservations([zl[0]], [zl[1]], np.zeros((1, 2, 2)), L_COV[None])
    )
    ekf.update()
    got = ekf.mean
    d = got - mu_dense
    d[2] = wrap_angle(d[2])
    np.testing.assert_allclose(d, 0.0, atol=1e-7)
    np.testing.assert_allclose(ekf.covariance, p_dense, atol=1e-9)
    np.testing.assert_allclose(ekf.covariance, ekf.covariance.T, atol=0)
    assert np.all(np.linalg.eigvalsh(ekf.covariance) > 0)


@pytest.mark.parametrize("kind", ["point", "line"])
def test_augmentation_covariance_is_the_inverse_model_linearised(kind):
    p0 = np.diag([0.04, 0.03, 0.01])
    pose = np.array([1.0, -1.0, 0.6])
    ekf = EkfSlam(PLAIN, Pose2.from_array(pose), p0)
    ekf.add_pose(0, None)
    z = np.array([3.0, -2.5])
    if kind == "point":
        ekf.add_point_sightings(0, [7], _points(z))
        r = R_COV

        def g(v):
            x, y, th, rr, b = v
            return np.array([x + rr * math.cos(th + b), y + rr * math.sin(th + b)])
    else:
        ekf.add_line_sightings(
            0, [7], LineObservations([z[0]], [z[1]], np.zeros((1, 2, 2)), L_COV[None])
        )
        r = L_COV

        def g(v):
            x, y, th, rr, a = v
            aw = a + th
            return np.array([rr + x * math.cos(aw) + y * math.sin(aw), aw])

    ekf.update()
    j = _numeric_jacobian(g, np.concatenate([pose, z]))
    full = np.zeros((5, 5))
    full[:3, :3], full[3:, 3:] = p0, r
    cov = ekf.covariance
    np.testing.assert_allclose(cov[3:5, 3:5], j @ full @ j.T, atol=1e-9)
    np.testing.assert_allclose(cov[3:5, :3], j[:, :3] @ p0, atol=1e-9)
    b = ekf.belief()
    np.testing.assert_allclose(b.cross_covariance[0], cov[:3, 3:5], atol=0)
    assert b.landmarks.ids.tolist() == [7]


def test_line_landmark_is_tracked_across_the_angle_wrap():
    """A wall whose world normal points along -x: alpha near +-pi, and the sightings'
    alpha near +-pi too; the estimate must not jump by 2 pi."""
    rng = np.random.default_rng(7)
    wall = np.array([4.0, math.pi - 1e-3])
    ekf = EkfSlam(PLAIN, initial_covariance=np.diag([1e-4, 1e-4, 1e-4]))
    for k in range(30):
        ekf.add_pose(
            k,
            None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(0, 0, 0), np.eye(3) * 1e-8),
        )
        z = line_in_robot(np.zeros(3), wall)[0] + rng.normal(0, [0.03, 0.01])
        ekf.add_line_sightings(
            k, [3], LineObservations([z[0]], [z[1]], np.zeros((1, 2, 2)), L_COV[None])
        )
        ekf.update()
    est = ekf.belief().landmarks
    assert abs(est.state[0, 0] - wall[0]) < 0.03
    assert abs(float(wrap_angle(est.state[0, 1] - wall[1]))) < 0.01


def test_sightings_of_earlier_keyframes_are_skipped_and_counted(caplog):
    ekf = EkfSlam(CFG)
    ekf.add_pose(0, None)
    ekf.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(1, 0, 0), np.eye(3) * 1e-4))
    with caplog.at_level(logging.WARNING, logger="mapping.ekf"):
        ekf.add_point_sightings(0, [1, 2], _points([[2.0, 0.1], [3.0, -0.2]]))
        ekf.add_bearing_sightings(1, [5], [0.1], [0.01])
        ekf.add_bearing_sightings(1, [5], [0.1], [0.01])
        ekf.add_pose(2, RelativePoseMeasurement(1, 2, Pose2(1, 0, 0), np.eye(3) * 1e-4))
        ekf.add_relative(0, 2, RelativePoseMeasurement(0, 2, Pose2(2, 0, 0), np.eye(3)))
        ekf.add_relative(0, 2, RelativePoseMeasurement(0, 2, Pose2(2, 0, 0), np.eye(3)))
    ekf.update()
    est = ekf.estimate()
    assert est.stats["stale_sightings"] == 2 and len(est.landmarks) == 0
    assert sum("bearing" in r.message for r in caplog.records) == 1
    assert sum("relative" in r.message for r in caplog.records) == 1
    assert est.stats["relative_ignored"] == 2


@functools.lru_cache(maxsize=8)
def _known_run(seed: int) -> tuple[LandmarkWorld, FilterRun, EkfSlam]:
    world = make_world(seed)
    ekf = EkfSlam(CFG)
    return world, run_filter(world, ekf), ekf


@pytest.mark.parametrize("seed", range(5))
def test_ekf_loop_with_known_association_beats_odometry(seed):
    world, run, ekf = _known_run(seed)
    ate = ate_rmse(run.poses, world.true_poses)
    odo = ate_rmse(world.odometry_poses, world.true_poses)
    assert ate < 0.3, ate
    assert ate < 0.15 * odo, (ate, odo)
    lm = ekf.estimate().landmarks
    truth = np.array([world.truth_landmark(int(i)) for i in lm.ids])
    pts = lm.kind != int(LandmarkKind.LINE)
    assert np.sqrt(np.mean(np.sum((lm.state[pts] - truth[pts]) ** 2, axis=1))) < 0.3
    lines = ~pts
    assert lines.sum() == 4
    assert np.all(np.abs(lm.state[lines, 0] - truth[lines, 0]) < 0.3)
    assert np.all(np.abs(wrap_angle(lm.state[lines, 1] - truth[lines, 1])) < 0.02)


def test_ekf_mean_pose_nees_over_seeds_is_near_three():
    nees = [float(pose_nees(run, world).mean()) for world, run, _ in map(_known_run, range(5))]
    assert 2.0 < float(np.mean(nees)) < 5.5, nees
    assert all(0.5 < n < 10.0 for n in nees), nees


def test_ekf_driven_by_wheel_travel_matches_the_odometry_driven_filter():
    world, run, _ = _known_run(0)
    run_w = run_filter(world, EkfSlam(CFG), wheels=True, steps=120)
    d = run_w.poses - run.poses[:121]
    d[:, 2] = wrap_angle(d[:, 2])
    # same wheel data: the two predictions differ only by the tiny covariance floor
    assert np.abs(d).max() < 1e-3
    np.testing.assert_allclose(run_w.covariances[-1], run.covariances[120], rtol=0.05, atol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_ekf_loop_with_automatic_association(seed):
    world = make_world(seed)
    assoc = Associator(AssociationConfig(), NoiseConfig())
    run = run_filter(world, EkfSlam(CFG), assoc)
    precision, recall, duplicates = association_scores(run)
    assert precision >= 0.99 and recall >= 0.95 and duplicates == 0, (precision, recall, duplicates)
    assert ate_rmse(run.poses, world.true_poses) < 0.6


@pytest.mark.parametrize("seed", range(5))
def test_relative_constraint_to_the_previous_keyframe_equals_the_joint_gaussian_update(seed):
    """Scan matching between the previous and the current keyframe: the update through the
    cloned previous pose equals a dense EKF update of the joint Gaussian over (previous
    pose, current pose, landmarks) followed by marginalising the previous pose."""
    ekf, _ = _random_filter(seed, n_points=5, n_lines=1)
    rng = np.random.default_rng(50 + seed)
    mu0, p0 = ekf.mean, ekf.covariance
    n = mu0.size
    u = Pose2(0.6, -0.05, 0.2)
    q = np.diag([4e-4, 2e-4, 1e-4])
    assert ekf.add_pose(10, RelativePoseMeasurement(9, 10, u, q)) == 4
    f, g = compose_jacobians(mu0[:3], u.as_array())
    # joint over [x_prev (3), x_cur (3), landmarks]
    j = np.zeros((n + 3, n))
    j[:3, :3] = np.eye(3)
    j[3:6, :3] = f
    j[6:, 3:] = np.eye(n - 3)
    joint_mu = np.concatenate([mu0[:3], Pose2.from_array(mu0[:3]).compose(u).as_array(), mu0[3:]])
    joint_p = j @ p0 @ j.T
    joint_p[3:6, 3:6] += g @ q @ g.T
    z = Pose2.from_array(u.as_array() + rng.normal(0.0, [0.02, 0.02, 0.01]))
    r = np.diag([1e-4, 1e-4, 2e-5])

    def h(x):
        return Pose2.from_array(x[:3]).between(Pose2.from_array(x[3:6])).as_array()

    hj = _numeric_jacobian(h, joint_mu)
    nu = z.as_array() - h(joint_mu)
    nu[2] = wrap_angle(nu[2])
    s = hj @ joint_p @ hj.T + r
    k = joint_p @ hj.T @ np.linalg.inv(s)
    exp_mu = (joint_mu + k @ nu)[3:]
    exp_p = ((np.eye(n + 3) - k @ hj) @ joint_p)[3:, 3:]
    ekf.add_relative(3, 4, RelativePoseMeasurement(9, 10, z, r))
    d = ekf.mean - exp_mu
    d[2] = wrap_angle(d[2])
    np.testing.assert_allclose(d, 0.0, atol=1e-7)
    np.testing.assert_allclose(ekf.covariance, exp_p, atol=1e-9)
    assert ekf.estimate().stats["relative_applied"] == 1
    # a far-off constraint is rejected as an outlier, a loop closure is ignored
    ekf.add_relative(3, 4, RelativePoseMeasurement(9, 10, Pose2(3.0, 2.0, 1.0), r))
    ekf.add_relative(0, 4, RelativePoseMeasurement(0, 10, z, r))
    st = ekf.estimate().stats
    assert st["relative_rejected"] == 1 and st["relative_ignored"] == 1
