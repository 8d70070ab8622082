"""Graph back-ends: the wheel odometry's distance-scale variable (``[backend.graph]
odometry_scale``), its factor's Jacobians, and what it recovers from landmark sightings."""

from __future__ import annotations

import logging
import math
from typing import Any

import gtsam
import numpy as np
import pytest

import mapping.graph.gtsam_adapter as ga
from mapping.backend import Estimate
from mapping.config import BackendConfig, GraphConfig
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.se2 import Pose2, between_poses
from tests.mapping.test_graph_scaling import corridor, sightings


def _values(pa: Any, pb: Any, beta: np.ndarray | None, scale: float | None) -> Any:
    values = gtsam.Values()
    values.insert(1, pa)
    values.insert(2, pb)
    if beta is not None:
        values.insert(3, beta)
    if scale is not None:
        values.insert(4, scale)
    return values


@pytest.mark.parametrize("with_bias", [False, True])
def test_scaled_odometry_factor_jacobians_match_finite_differences(with_bias: bool) -> None:
    rng = np.random.default_rng(3)
    k_bias = 3 if with_bias else None
    for _ in range(50):
        meas = np.array([*rng.normal(size=2) * 0.5, rng.normal() * 0.2])
        x, y = rng.normal(size=2) * 10
        pa = gtsam.Pose2(float(x), float(y), rng.uniform(-math.pi, math.pi))
        step = meas + rng.normal(size=3) * [0.03, 0.03, 0.01]
        pb = pa.compose(gtsam.Pose2(float(step[0]), float(step[1]), float(step[2])))
        beta = rng.normal(size=2) * 0.01 if with_bias else None
        scale = 1.0 + rng.normal() * 0.03
        f = ga._biased_odometry_error(meas, 1, 2, k_bias, 4)
        n_vars = 4 if with_bias else 3
        jac: list[Any] = [None] * n_vars
        r0 = f(None, _values(pa, pb, beta, scale), jac)
        np.testing.assert_allclose(f(None, _values(pa, pb, beta, scale), None), r0)
        h = 1e-6
        for d in range(3):
            e = np.zeros(3)
            e[d] = h
            for j, (a, b) in enumerate(((pa.retract(e), pb), (pa, pb.retract(e)))):
                up = f(None, _values(a, b, beta, scale), None)
                a2 = pa.retract(-e) if j == 0 else pa
                b2 = pb.retract(-e) if j == 1 else pb
                down = f(None, _values(a2, b2, beta, scale), None)
                np.testing.assert_allclose(jac[j][:, d], (up - down) / (2 * h), atol=1e-6)
        if beta is not None:
            for d in range(2):
                e2 = np.zeros(2)
                e2[d] = h
                up = f(None, _values(pa, pb, beta + e2, scale), None)
                down = f(None, _values(pa, pb, beta - e2, scale), None)
                np.testing.assert_allclose(jac[2][:, d], (up - down) / (2 * h), atol=1e-6)
        up = f(None, _values(pa, pb, beta, scale + h), None)
        down = f(None, _values(pa, pb, beta, scale - h), None)
        np.testing.assert_allclose(jac[-1][:, 0], (up - down) / (2 * h), atol=1e-6)


def test_scaled_odometry_factor_at_scale_one_is_the_plain_factor() -> None:
    meas = np.array([0.4, 0.05, 0.1])
    pa, pb = gtsam.Pose2(1.0, 2.0, 0.3), gtsam.Pose2(1.3, 2.2, 0.45)
    beta = np.array([0.002, -0.01])
    plain = ga._biased_odometry_error(meas, 1, 2, 3)(None, _values(pa, pb, beta, None), None)
    scaled = ga._biased_odometry_error(meas, 1, 2, 3, 4)(None, _values(pa, pb, beta, 1.0), None)
    np.testing.assert_array_equal(plain, scaled)


def _drive(
    cls: type,
    scale_model: bool,
    bias_model: bool,
    true_scale: float,
    seed: int = 0,
    divergence_sigmas: float = GraphConfig().divergence_sigmas,
) -> Estimate:
    """The 80 m corridor past trees every 2 m, odometry measuring ``1 / true_scale`` of
    the distance driven (plus noise), trees sighted within 8 m with known identities."""
    truth, trees = corridor()
    rng = np.random.default_rng(seed)
    cfg = BackendConfig(
        graph=GraphConfig(
            odometry_scale=scale_model,
            odometry_bias=bias_model,
            odometry_bias_segment=0,
            divergence_sigmas=divergence_sigmas,
        )
    )
    b = cls(cfg)
    cov = np.diag([0.02**2, 0.02**2, 0.003**2])
    for k in range(truth.shape[0]):
        step = None
        if k:
            rel = between_poses(truth[k - 1], truth[k])[0]
            odo = rel * [1 / true_scale, 1 / true_scale, 1.0]
            odo = odo + rng.normal(size=3) * [0.005, 0.005, 0.001]
            step = RelativePoseMeasurement(k - 1, k, Pose2.from_array(odo), cov)
        b.add_pose(k, step)
        ids, obs = sightings(truth[k], trees, rng, 8.0)
        b.add_point_sightings(k, ids, obs)
        b.update()
    b.finish()
    return b.estimate()


@pytest.mark.parametrize("cls", [Isam2Backend, BatchBackend])
def test_graph_recovers_a_two_percent_odometry_distance_scale(cls: type) -> None:
    est = _drive(cls, scale_model=True, bias_model=True, true_scale=1.02)
    scale = est.stats["odometry_distance_scale"]
    assert scale == pytest.approx(1.02, abs=0.002)
    # the estimate's pose graph carries the odometry as the graph used it: scaled
    meas = est.edge_measurements
    steps = np.hypot(meas[:, 0], meas[:, 1])
    assert np.median(steps) == pytest.approx(0.5, abs=0.003)


def test_distance_scale_stays_at_one_for_odometry_without_a_scale_error() -> None:
    est = _drive(Isam2Backend, scale_model=True, bias_model=False, true_scale=1.0)
    assert est.stats["odometry_distance_scale"] == pytest.approx(1.0, abs=0.002)


def test_without_the_scale_variable_the_stats_carry_no_scale() -> None:
    est = _drive(Isam2Backend, scale_model=False, bias_model=False, true_scale=1.0)
    assert "odometry_distance_scale" not in est.stats
    # and the pose graph's odometry is the measured one: 1 / 1.0 of the 0.5 m steps
    assert np.median(np.hypot(*est.edge_measurements[:, :2].T)) == pytest.approx(0.5, abs=0.003)


def test_a_distance_scale_beyond_its_divergence_bound_is_caught_and_the_bound_widened(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """iSAM2's run-away guard checks the distance scale like the heading bias: odometry
    10 % short is 5 sigma of the 0.02 prior, beyond a 3-sigma bound; the whole-graph
    re-solve agrees (it is the optimum's answer), so the bound widens and the run goes on
    with the scale recovered."""
    with caplog.at_level(logging.WARNING):
        est = _drive(
            Isam2Backend, scale_model=True, bias_model=False, true_scale=1.10, divergence_sigmas=3
        )
    assert est.stats["isam2_divergences"] >= 1
    assert any("distance scale" in r.getMessage() for r in caplog.records)
    assert est.stats["odometry_distance_scale"] == pytest.approx(1.10, abs=0.01)


def test_odometry_scale_needs_positive_priors() -> None:
    with pytest.raises(ValueError, match="odometry_scale"):
        GraphConfig(odometry_scale=True, odometry_scale_sigma=0.0)
