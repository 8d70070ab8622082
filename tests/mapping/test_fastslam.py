"""FastSLAM 1.0: resampling, the per-particle landmark EKF, internal association, loops
with ATE bounds, and localisation from an unknown initial pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.errors import MappingError
from mapping.fastslam import FastSlam, low_variance_resample
from mapping.models import range_bearing, range_bearing_jacobians
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2, wrap_angle
from tests.mapping.worlds import ate_rmse, make_world, run_filter

R_COV = np.diag([0.05**2, 0.01**2])


def _cfg(particles: int = 100) -> BackendConfig:
    return BackendConfig(name="fastslam", particles=particles)


def _points(z, kind=LandmarkKind.CYLINDER):
    z = np.atleast_2d(z)
    n = z.shape[0]
    return PointObservations(
        np.full(n, int(kind)),
        z[:, 0],
        z[:, 1],
        np.zeros(n),
        np.broadcast_to(R_COV, (n, 2, 2)).copy(),
    )


@pytest.mark.parametrize("seed", range(5))
def test_low_variance_resampling_draws_each_particle_floor_or_ceil_of_its_share(seed):
    rng = np.random.default_rng(seed)
    w = rng.random(50) ** 3
    idx = low_variance_resample(w, rng)
    counts = np.bincount(idx, minlength=50)
    share = 50 * w / w.sum()
    assert counts.sum() == 50
    assert np.all(counts >= np.floor(share) - 1e-9) and np.all(counts <= np.ceil(share) + 1e-9)


def test_single_particle_landmark_filter_is_the_ekf_update():
    fs = FastSlam(_cfg(1), initial_covariance=np.zeros((3, 3)))
    fs.add_pose(0, None)
    pose = np.zeros(3)
    lm_true = np.array([3.0, 1.0])
    z1 = range_bearing(pose, lm_true) + np.array([0.03, -0.005])
    fs.add_point_sightings(0, [4], _points(z1))
    fs.update()
    fs.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(0.5, 0, 0), np.zeros((3, 3))))
    pose1 = np.array([0.5, 0.0, 0.0])
    z2 = range_bearing(pose1, lm_true) + np.array([-0.02, 0.004])
    # expected: inverse-model initialisation, then one EKF step on the landmark only
    r, b = z1
    g = np.array([[math.cos(b), -r * math.sin(b)], [math.sin(b), r * math.cos(b)]])
    m0 = np.array([r * math.cos(b), r * math.sin(b)])
    p0 = g @ R_COV @ g.T
    _, h = range_bearing_jacobians(pose1, m0)
    nu = z2 - range_bearing(pose1, m0)
    nu[1] = wrap_angle(nu[1])
    s = h @ p0 @ h.T + R_COV
    k = p0 @ h.T @ np.linalg.inv(s)
    fs.add_point_sightings(1, [4], _points(z2))
    fs.update()
    lm = fs.estimate().landmarks
    np.testing.assert_allclose(lm.state[0], m0 + k @ nu, atol=1e-12)
    np.testing.assert_allclose(lm.covariance[0], (np.eye(2) - k @ h) @ p0, atol=1e-12)


def test_resampling_happens_when_the_effective_sample_size_drops():
    fs = FastSlam(_cfg(200), initial_covariance=np.diag([0.04, 0.04, 0.0]), seed=1)
    fs.add_pose(0, None)
    fs.set_prior_landmarks([0], [int(LandmarkKind.CYLINDER)], [[4.0, 0.0]], [np.eye(2) * 1e-6])
    fs.update()
    assert fs.estimate().stats["resamples"] == 0 and fs.estimate().stats["ess"] == pytest.approx(
        200
    )
    fs.add_point_sightings(0, [0], _points(range_bearing(np.zeros(3), [4.0, 0.0])))
    fs.update()
    st = fs.estimate().stats
    assert st["ess"] < 100 and st["resamples"] == 1
    # resampling kept the particles that explain the sighting: the cloud moved to x ~ 0
    assert abs(float(np.average(fs.particle_poses[:, 0]))) < 0.05


def test_same_seed_gives_the_same_estimate():
    world = make_world(0)
    a, b = FastSlam(_cfg(30), seed=5), FastSlam(_cfg(30), seed=5)
    run_filter(world, a, identities=False, steps=60)
    run_filter(world, b, identities=False, steps=60)
    np.testing.assert_array_equal(a.estimate().poses, b.estimate().poses)
    c = FastSlam(_cfg(30), seed=6)
    run_filter(world, c, identities=False, steps=60)
    assert not np.array_equal(a.estimate().poses, c.estimate().poses)


def test_unknown_identity_associates_only_with_the_same_kind():
    fs = FastSlam(_cfg(1), initial_covariance=np.zeros((3, 3)))
    z = range_bearing(np.zeros(3), [3.0, 0.5])
    still = RelativePoseMeasurement(0, 1, Pose2(), np.zeros((3, 3)))
    fs.add_pose(0, None)
    fs.add_point_sightings(0, [-1], _points(z, LandmarkKind.CYLINDER))
    fs.add_pose(1, still)
    fs.add_point_sightings(1, [-1], _points(z, LandmarkKind.SPIKE))
    fs.add_pose(2, still)
    both = PointObservations(
        np.array([int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)]),
        np.array([z[0], z[0]]),
        np.array([z[1], z[1]]),
        np.zeros(2),
        np.broadcast_to(R_COV, (2, 2, 2)).copy(),
    )
    fs.add_point_sightings(2, [-1, -1], both)
    lm = fs.estimate().landmarks
    # two landmarks at the same place, one per kind, each seen twice
    assert sorted(lm.kind.tolist()) == [int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)]
    assert len(set(lm.ids.tolist())) == 2


def test_spread_after_the_first_keyframe_is_refused():
    fs = FastSlam(_cfg(10))
    fs.add_pose(0, None)
    with pytest.raises(MappingError):
        fs.spread([-1, -1, -1], [1, 1, 1])


@pytest.mark.parametrize("seed", range(5))
def test_fastslam_loop_with_known_identities(seed):
    world = make_world(seed)
    fs = FastSlam(_cfg(100), seed=seed)
    run_filter(world, fs)
    est = fs.estimate()
    ate = ate_rmse(est.poses, world.true_poses)
    assert ate < 0.35, ate
    assert ate < 0.2 * ate_rmse(world.odometry_poses, world.true_poses)
    assert est.stats["ess_min"] >= 1.0 and est.stats["resamples"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_fastslam_loop_associating_internally(seed):
    world = make_world(seed)
    fs = FastSlam(_cfg(100), seed=seed)
    run_filter(world, fs, identities=False)
    est = fs.estimate()
    ate = ate_rmse(est.poses, world.true_poses)
    assert ate < 0.4, ate
    lm = est.landmarks
    pts = lm.state[lm.kind != int(LandmarkKind.LINE)]
    d = np.linalg.norm(pts[:, None] - world.points[None], axis=2)
    # every real landmark is mapped, within 0.7 m; few extra (duplicated) hypotheses
    assert np.all(d.min(axis=0) < 0.7)
    assert len(pts) <= 1.15 * len(world.points)
    assert np.sum(lm.kind == int(LandmarkKind.LINE)) >= 4


@pytest.mark.parametrize("seed", range(5))
def test_fastslam_localises_from_an_unknown_initial_pose_with_a_prior_map(seed):
    """Particles spread over 4 m x 4 m x 0.8 rad around the true start (10x particles while
    localising), a prior map of the point landmarks, unknown identities: the filter settles
    on the true pose and then runs with the configured 100 particles."""
    world = make_world(seed)
    fs = FastSlam(_cfg(100), seed=seed, initial_region=([-2.0, -2.0, -0.4], [2.0, 2.0, 0.4]))
    assert fs.n_particles == 1000 and np.ptp(fs.particle_poses[:, 0]) > 3.0
    n = len(world.points)
    fs.set_prior_landmarks(
        np.arange(n), world.point_kinds, world.points, np.broadcast_to(np.eye(2) * 1e-4, (n, 2, 2))
    )
    run = run_filter(world, fs, identities=False, steps=60)
    truth = world.true_poses[: len(run.poses)]
    err = np.hypot(*(run.poses - truth)[:, :2].T)
    assert err[0] > 0.0 and np.all(err[20:] < 0.1), err.max()
    assert abs(float(wrap_angle(run.poses[-1, 2] - truth[-1, 2]))) < 0.02
    assert fs.estimate().stats["localised_at_scan"] <= 60
    assert fs.n_particles == 100
