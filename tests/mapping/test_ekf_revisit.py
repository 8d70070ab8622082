"""EKF-SLAM on a revisit after a long loop: the filter comes back metres off and one
sighting of a tree it mapped at the start has to pull it back (park 600 s seed 4: 3 m off
after 420 s, one sighting handed over by the constellation match). A plain EKF step
linearises the bearing at the wrong pose and lands far off with its covariance already
tight; the step is iterated when it was that non-linear (``EkfConfig.relinearise_sigma``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mapping.config import BackendConfig, EkfConfig, GraphConfig
from mapping.ekf import EkfSlam
from mapping.models import range_bearing
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2, wrap_angle
from tests.mapping.worlds import make_world, run_filter

#: the test world measures spikes at the point itself (no trunk): no radius prior
CFG = BackendConfig(name="ekf", graph=GraphConfig(spike_radius_prior=0.0))
R_COV = np.diag([0.05**2, 0.01**2])
TREES = np.array([[4.0, 1.5], [3.0, -2.0], [6.0, -0.5]])


def _points(z: np.ndarray, kind: LandmarkKind = LandmarkKind.CYLINDER) -> PointObservations:
    z = np.atleast_2d(z)
    n = z.shape[0]
    radius = 0.3 if kind == LandmarkKind.CYLINDER else 0.0
    return PointObservations(
        np.full(n, int(kind)),
        z[:, 0],
        z[:, 1],
        np.full(n, radius),
        np.broadcast_to(R_COV, (n, 2, 2)).copy(),
    )


def _loop_back(relinearise_sigma: float, seed: int) -> tuple[EkfSlam, np.ndarray, np.ndarray]:
    """Three trees mapped at the start, then a 50 m circle back to them on odometry that
    turns 0.004 rad per step too far (3 m off at the end, within the filter's sigma), and
    one sighting of the first tree. Returns the filter, its pose before that sighting and
    the true pose."""
    rng = np.random.default_rng(seed)
    cfg = dataclasses.replace(CFG, ekf=EkfConfig(relinearise_sigma=relinearise_sigma))
    ekf = EkfSlam(cfg, initial_covariance=np.diag([1e-4, 1e-4, 1e-5]))
    ekf.add_pose(0, None)
    truth = np.zeros(3)
    noise = (len(TREES), 2)
    z = np.array([range_bearing(truth, t) for t in TREES]) + rng.normal(0, [0.05, 0.01], noise)
    ekf.add_point_sightings(0, np.arange(len(TREES)), _points(z))
    ekf.update()
    steps, radius = 100, 8.0
    turn = 2.0 * math.pi / steps
    chord = 2.0 * radius * math.sin(turn / 2)
    step = Pose2(chord * math.cos(turn / 2), chord * math.sin(turn / 2), turn)
    cov = np.diag([0.01**2, 0.01**2, 0.004**2])
    for k in range(1, steps + 1):
        truth = Pose2.from_array(truth).compose(step).as_array()
        odo = Pose2(step.x, step.y, turn + 0.004)
        ekf.add_pose(k, RelativePoseMeasurement(k - 1, k, odo, cov))
    before = ekf.mean[:3]
    z = np.array([range_bearing(truth, TREES[0])]) + rng.normal(0, [0.05, 0.01], (1, 2))
    ekf.add_point_sightings(steps, [0], _points(z))
    ekf.update()
    return ekf, before, truth


@pytest.mark.parametrize("seed", range(3))
def test_one_sighting_after_a_long_loop_pulls_the_filter_back_when_the_step_is_iterated(
    seed: int,
) -> None:
    plain, before, truth = _loop_back(0.0, seed)
    assert np.hypot(*(before[:2] - truth[:2])) > 2.5  # the loop's drift, about 3 m
    iterated, _, _ = _loop_back(1.0, seed)
    err_plain = float(np.hypot(*(plain.mean[:2] - truth[:2])))
    err_iterated = float(np.hypot(*(iterated.mean[:2] - truth[:2])))
    # the plain step stops about 1 m off (tight: the position sigma is below 0.3 m)
    assert err_plain > 0.8, err_plain
    assert np.sqrt(np.linalg.eigvalsh(plain.covariance[:2, :2])[-1]) < 0.3
    assert err_iterated < 0.3, err_iterated
    assert abs(float(wrap_angle(iterated.mean[2] - truth[2]))) < 0.05
    assert iterated.estimate().stats["relinearised"] == 1
    assert plain.estimate().stats["relinearised"] == 0


def test_ordinary_steps_of_a_loop_are_not_iterated() -> None:
    """On the test loop (sightings every keyframe, centimetre corrections) the trigger never
    fires: the filter is the plain EKF's, to the last bit."""
    world = make_world(1, laps=0.5)
    default = EkfSlam(CFG)
    run = run_filter(world, default)
    plain_cfg = dataclasses.replace(CFG, ekf=EkfConfig(relinearise_sigma=0.0))
    plain = run_filter(world, EkfSlam(plain_cfg))
    assert default.estimate().stats["relinearised"] == 0
    np.testing.assert_array_equal(run.poses, plain.poses)


def test_relinearise_sigma_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="relinearise_sigma"):
        EkfConfig(relinearise_sigma=-1.0)


@pytest.mark.parametrize("correct", [True, False])
def test_spikes_of_a_trunk_are_lengthened_to_its_centre(correct: bool) -> None:
    """A 0.3 m trunk seen first as cylinders (fitted centre, radius 0.3), then as spikes on
    its near surface. With the correction (the graph back-ends' ``SurfaceRadii``) the
    landmark stays at the centre; taken as they are, the spikes pull it 0.16 m short."""
    tree = np.array([5.0, 2.0])
    cfg = BackendConfig(
        name="ekf", graph=GraphConfig(spike_surface_correction=correct, spike_radius_prior=0.0)
    )
    ekf = EkfSlam(cfg, initial_covariance=np.diag([1e-6, 1e-6, 1e-7]))
    rng = np.random.default_rng(3)
    odo_cov = np.diag([1e-6, 1e-6, 1e-7])
    for k in range(12):
        ekf.add_pose(
            k, None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(0.5, 0, 0), odo_cov)
        )
        kind = LandmarkKind.CYLINDER if k < 3 else LandmarkKind.SPIKE
        r, b = range_bearing(np.array([0.5 * k, 0.0, 0.0]), tree)
        z = np.array([[r - (0.3 if kind == LandmarkKind.SPIKE else 0.0), b]])
        ekf.add_point_sightings(k, [7], _points(z + rng.normal(0, [0.01, 0.002], (1, 2)), kind))
        ekf.update()
    err = float(np.linalg.norm(ekf.estimate().landmarks.state[0] - tree))
    if correct:
        assert err < 0.03, err
    else:
        assert err > 0.1, err
