"""Isam2Backend / BatchBackend: interface contract, robust kernels, belief, bad calls."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mapping.config import BackendConfig, GraphConfig
from mapping.errors import MappingError
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.registry import backend_class
from semslam.config import load_config
from semslam.core.errors import ConfigError
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, between_poses

BACKENDS = [Isam2Backend, BatchBackend]
COV = np.diag([0.01, 0.01, 0.001])


def odo(dx: float, dy: float = 0.0, dth: float = 0.0) -> RelativePoseMeasurement:
    return RelativePoseMeasurement(0, 1, Pose2(dx, dy, dth), COV)


def points(rng: list[float], brg: list[float]) -> PointObservations:
    n = len(rng)
    return PointObservations(
        np.full(n, int(LandmarkKind.CYLINDER)),
        np.array(rng),
        np.array(brg),
        np.zeros(n),
        np.tile(np.diag([0.01, 0.001]), (n, 1, 1)),
    )


def test_registry_finds_both_graph_backends() -> None:
    assert backend_class("isam2") is Isam2Backend
    assert backend_class("batch") is BatchBackend


@pytest.mark.parametrize("cls", BACKENDS)
def test_first_keyframe_is_anchored_at_the_initial_pose(cls: type) -> None:
    b = cls(BackendConfig(), initial_pose=Pose2(1.0, 2.0, 0.5))
    assert b.add_pose(0, None) == 0
    assert b.add_pose(1, odo(1.0)) == 1
    b.update()
    belief = b.belief()
    np.testing.assert_allclose(belief.pose, [1.0 + math.cos(0.5), 2.0 + math.sin(0.5), 0.5])
    # world-frame covariance: the forward (body x) uncertainty is rotated by theta
    c = belief.pose_covariance
    assert np.all(np.linalg.eigvalsh(c) > 0)
    assert len(belief.landmarks) == 0
    b.finish()
    est = b.estimate()
    assert est.stamps.tolist() == [0, 1]
    assert est.edges.tolist() == [[0, 1]]
    np.testing.assert_allclose(est.edge_information[0], np.linalg.inv(COV))


@pytest.mark.parametrize("cls", BACKENDS)
def test_unseen_landmark_ids_create_landmarks_from_the_inverse_model(cls: type) -> None:
    b = cls(BackendConfig())
    b.add_pose(0, None)
    b.add_point_sightings(0, [42, 7], points([2.0, 3.0], [0.0, math.pi / 2]))
    lines = LineObservations(
        np.array([4.0]), np.array([math.pi]), np.zeros((1, 2, 2)), np.array([np.diag([1e-3, 1e-4])])
    )
    b.add_line_sightings(0, [9], lines)
    b.update()
    lm = b.belief().landmarks
    got = dict(zip(lm.ids.tolist(), lm.state.tolist(), strict=True))
    np.testing.assert_allclose(got[42], [2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(got[7], [0.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(got[9], [4.0, -math.pi], atol=1e-9)
    assert lm.kind[lm.ids.tolist().index(9)] == int(LandmarkKind.LINE)
    assert np.all(np.linalg.eigvalsh(lm.covariance) > 0)


@pytest.mark.parametrize("cls", BACKENDS)
def test_bearing_only_landmark_waits_for_parallax(cls: type) -> None:
    b = cls(BackendConfig(graph=GraphConfig(visual_min_parallax=0.1)))
    target = np.array([10.0, 5.0])
    b.add_pose(0, None)
    b.add_bearing_sightings(0, [3], [math.atan2(5.0, 10.0)], [0.002])
    b.add_pose(1, odo(0.01))  # no parallax yet
    b.add_bearing_sightings(1, [3], [math.atan2(5.0, 9.99)], [0.002])
    b.update()
    assert 3 not in b.belief().landmarks.ids.tolist()
    b.add_pose(2, odo(3.0))
    b.add_bearing_sightings(2, [3], [math.atan2(5.0, 6.99)], [0.002])
    b.update()
    b.finish()
    est = b.estimate()
    k = est.landmarks.ids.tolist().index(3)
    assert est.landmarks.kind[k] == int(LandmarkKind.VISUAL)
    np.testing.assert_allclose(est.landmarks.state[k], target, atol=0.05)
    assert est.stats["buffered_bearing_landmarks"] == 0


def loop_with_outlier(cls: type, kernel: str) -> np.ndarray:
    """A square loop with a good and a wrong loop closure; returns the estimated poses."""
    cfg = BackendConfig(robust_kernel=kernel, robust_threshold=1.0)  # type: ignore[arg-type]
    b = cls(cfg)
    truth = [Pose2(0, 0, 0)]
    b.add_pose(0, None)
    for k in range(1, 16):
        step = Pose2(1.0, 0.0, math.pi / 2 if k % 4 == 0 else 0.0)
        truth.append(truth[-1] @ step)
        b.add_pose(k, RelativePoseMeasurement(k - 1, k, step, COV))
        b.update()
    t = np.array([p.as_array() for p in truth])
    good = Pose2.from_array(between_poses(t[0], t[15])[0])
    b.add_relative(0, 15, RelativePoseMeasurement(0, 15, good, COV))
    b.add_relative(4, 12, RelativePoseMeasurement(4, 12, Pose2(3.0, 3.0, 1.0), COV))
    b.update()
    b.finish()
    return b.estimate().poses - t


@pytest.mark.parametrize("cls", BACKENDS)
def test_robust_kernels_shrink_the_damage_of_a_wrong_loop_closure(cls: type) -> None:
    err = {k: np.abs(loop_with_outlier(cls, k)[:, :2]).max() for k in ("none", "huber", "cauchy")}
    assert err["huber"] < 0.6 * err["none"], err
    assert err["cauchy"] < 0.2 * err["none"], err
    assert err["cauchy"] < 0.1


@pytest.mark.parametrize("cls", BACKENDS)
def test_bad_calls_raise_mapping_errors(cls: type) -> None:
    b = cls(BackendConfig())
    with pytest.raises(MappingError, match="no keyframe"):
        b.belief()
    with pytest.raises(MappingError, match="anchored"):
        b.add_pose(0, odo(1.0))
    b.add_pose(0, None)
    with pytest.raises(MappingError, match="has no odometry"):
        b.add_pose(1, None)
    with pytest.raises(MappingError, match="pose 5 does not exist"):
        b.add_point_sightings(5, [1], points([1.0], [0.0]))
    with pytest.raises(MappingError, match="non-negative"):
        b.add_point_sightings(0, [-1], points([1.0], [0.0]))
    with pytest.raises(MappingError, match="2 landmark ids for 1"):
        b.add_point_sightings(0, [1, 2], points([1.0], [0.0]))
    b.add_point_sightings(0, [1], points([1.0], [0.0]))
    lines = LineObservations(np.array([1.0]), np.array([0.0]), np.zeros((1, 2, 2)), np.eye(2)[None])
    with pytest.raises(MappingError, match="landmark 1 is a cylinder, not a line"):
        b.add_line_sightings(0, [1], lines)
    with pytest.raises(MappingError, match="not positive definite"):
        b.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(1, 0, 0), -np.eye(3)))
    # semidefinite: one direction without noise (the scalar Cholesky check)
    flat = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 1e-4
    with pytest.raises(MappingError, match="not positive definite"):
        b.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(1, 0, 0), flat))
    with pytest.raises(MappingError, match="to itself"):
        b.add_relative(0, 0, odo(0.0))
    with pytest.raises(MappingError, match="bearing sightings: 2 sigmas for 1"):
        b.add_bearing_sightings(0, [5], [0.1], [0.01, 0.01])
    with pytest.raises(MappingError, match="ranges must be finite and > 0"):
        b.add_point_sightings(0, [3], points([0.0], [0.0]))
    with pytest.raises(MappingError, match="bearings must be finite"):
        b.add_bearing_sightings(0, [5], [float("inf")], [0.01])
    with pytest.raises(MappingError, match="sigma must be > 0"):
        b.add_bearing_sightings(0, [6], [0.5], [0.0])
    with pytest.raises(MappingError, match="not positive definite"):
        b.add_point_sightings(0, [8], replace(points([1.0], [0.0]), covariance=-np.eye(2)[None]))
    # nothing half-done survives the errors: the graph still solves
    assert b.add_pose(1, odo(1.0)) == 1
    b.add_point_sightings(1, [1], points([0.1], [0.0]))
    b.update()
    b.finish()
    est = b.estimate()
    assert est.landmarks.ids.tolist() == [1]
    np.testing.assert_allclose(est.poses[1], [1.0, 0.0, 0.0], atol=0.2)


def test_isam2_belief_refreshes_landmark_marginals_lazily() -> None:
    b = Isam2Backend(BackendConfig(graph=GraphConfig(marginals_every=5)))
    b.add_pose(0, None)
    b.add_point_sightings(0, [1], points([5.0], [0.3]))
    b.update()
    first = b.belief().landmarks.covariance[0].copy()
    covs = []
    for k in range(1, 12):
        b.add_pose(k, odo(0.2))
        rel = (
            Pose2(0.2 * k, 0.0, 0.0)
            .inverse()
            .transform_points(np.array([[5.0 * math.cos(0.3), 5.0 * math.sin(0.3)]]))[0]
        )
        b.add_point_sightings(k, [1], points([float(np.hypot(*rel))], [math.atan2(rel[1], rel[0])]))
        b.update()
        covs.append(b.belief().landmarks.covariance[0].copy())
    # cached (identical) until 5 keyframes passed, then recomputed: never larger
    for k in range(4):
        np.testing.assert_array_equal(covs[k], first)
    assert np.trace(covs[4]) < 0.9 * np.trace(first)
    assert all(np.trace(c) <= np.trace(first) + 1e-12 for c in covs)
    cov = covs[-1]
    b.finish()
    exact = b.estimate().landmarks.covariance[0]
    assert np.trace(exact) <= np.trace(cov) + 1e-12


def test_batch_belief_between_solves_shows_new_landmarks_with_propagated_covariances() -> None:
    cfg = BackendConfig(graph=GraphConfig(batch_resolve_every=1000))
    b = BatchBackend(cfg)
    b.add_pose(0, None)
    b.update()
    b.belief()  # the first belief solves
    for k in range(1, 6):
        b.add_pose(k, odo(0.5, 0.0, 0.1))
        b.update()
    b.add_point_sightings(5, [11], points([4.0], [0.2]))
    lines = LineObservations(
        np.array([3.0]), np.array([0.5]), np.zeros((1, 2, 2)), np.array([np.diag([1e-3, 1e-4])])
    )
    b.add_line_sightings(5, [12], lines)
    belief = b.belief()
    assert sorted(belief.landmarks.ids.tolist()) == [11, 12]
    assert b.estimate().stats["lm_solves"] == 1  # still only the first solve
    before = dict(zip(belief.landmarks.ids.tolist(), belief.landmarks.covariance, strict=True))
    b.finish()
    after = b.belief().landmarks
    for lid, cov in zip(after.ids.tolist(), after.covariance, strict=True):
        # first-order propagation through the dead-reckoned pose matches the solved marginal
        np.testing.assert_allclose(before[lid], cov, rtol=0.05, atol=1e-6)


@pytest.mark.parametrize("cls", BACKENDS)
def test_belief_before_update_matches_belief_after_it(cls: type) -> None:
    b = cls(BackendConfig())
    b.add_pose(0, None)
    b.add_point_sightings(0, [1], points([3.0], [0.4]))
    b.update()
    b.belief()
    for k in range(1, 4):
        b.add_pose(k, odo(0.4, 0.05, 0.05))
        b.update()
    b.add_pose(4, odo(0.4, 0.05, 0.05))
    b.add_point_sightings(4, [2], points([2.0], [-0.3]))
    before = b.belief()
    assert sorted(before.landmarks.ids.tolist()) == [1, 2]
    b.update()
    if isinstance(b, BatchBackend):
        b.finish()
    after = b.belief()
    np.testing.assert_allclose(before.pose, after.pose, atol=1e-6)
    np.testing.assert_allclose(before.pose_covariance, after.pose_covariance, rtol=0.05, atol=1e-8)
    k_b = before.landmarks.ids.tolist().index(2)
    k_a = after.landmarks.ids.tolist().index(2)
    np.testing.assert_allclose(
        before.landmarks.covariance[k_b], after.landmarks.covariance[k_a], rtol=0.05, atol=1e-8
    )


def test_a_line_reported_flipped_has_its_covariance_flipped_too() -> None:
    # lines are stored as free 2-vectors and may end with rho < 0; reporting flips them to
    # rho >= 0, which is diag(-1, 1) on the covariance (checked on the reporting helper)
    b = Isam2Backend(BackendConfig())
    b.add_pose(0, None)
    cov = np.array([[[1e-3, 2e-4], [2e-4, 1e-4]]])
    lines = LineObservations(np.array([2.0]), np.array([0.3]), np.zeros((1, 2, 2)), cov)
    b.add_line_sightings(0, [4], lines)
    b.update()
    b.finish()
    est = b.estimate()
    raw_state = b._solver.landmark(4)
    raw_cov = b._solver.landmark_covariance(4)
    assert raw_state[0] > 0
    np.testing.assert_allclose(est.landmarks.covariance[0], raw_cov)
    flipped = b._landmark_cov(4, np.array([-raw_state[0], raw_state[1]]), raw_cov)
    assert flipped[0, 1] == pytest.approx(-raw_cov[0, 1])
    assert flipped[0, 0] == raw_cov[0, 0] and flipped[1, 1] == raw_cov[1, 1]


def test_graph_options_load_from_toml_and_negative_values_are_rejected(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[backend.graph]\nbelief_margin = 3.5\nodometry_bias = false\n")
    cfg = load_config(good)
    assert cfg.backend.graph.belief_margin == 3.5
    assert cfg.backend.graph.odometry_bias is False
    assert not Isam2Backend(cfg.backend).model_odometry_bias
    bad = tmp_path / "bad.toml"
    bad.write_text("[backend.graph]\nodometry_bias_walk = -0.1\n")
    with pytest.raises(ConfigError, match="odometry_bias_walk must be finite and >= 0"):
        load_config(bad)


def _small_run(backend: Isam2Backend) -> None:
    tree = np.array([4.0, 2.0])
    cov = np.diag([0.01, 0.01, 0.001])
    for k in range(5):
        step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(1.0, 0.02, 0.01), cov)
        backend.add_pose(k * 10**9, step)
        d = tree - np.array([float(k), 0.0])
        sighting = PointObservations(
            np.array([0]),
            np.array([np.hypot(*d)]),
            np.array([np.arctan2(d[1], d[0])]),
            np.array([0.2]),
            np.diag([0.01, 0.001])[None],
        )
        backend.add_point_sightings(k, [7], sighting)
        backend.update()
    backend.finish()


def test_a_failed_final_gauss_newton_pass_falls_back_to_levenberg_marquardt(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import mapping.graph.gtsam_adapter as adapter

    normal = Isam2Backend(BackendConfig())
    _small_run(normal)

    def singular(*args: object, **kwargs: object) -> None:
        raise MappingError("Gauss-Newton failed: Indeterminate linear system")

    monkeypatch.setattr(adapter, "_gauss_newton", singular)
    fallback = Isam2Backend(BackendConfig())
    with caplog.at_level("WARNING"):
        _small_run(fallback)
    assert "Levenberg-Marquardt instead" in caplog.text
    a, b = normal.estimate(), fallback.estimate()
    assert np.allclose(a.poses, b.poses, atol=1e-6)
    assert a.stats["graph_error"] == pytest.approx(b.stats["graph_error"], rel=1e-6)
