"""Data association: gating, JCBB, tentative landmarks, kinds, ids, wrap-around."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.association import Associator, Sightings, chi2_quantile
from mapping.backend import Belief, LandmarkEstimates
from mapping.config import AssociationConfig, NoiseConfig
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    ScanObservations,
)
from semslam.core.se2 import wrap_angle

CYL, SPIKE, LINE = int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE), int(LandmarkKind.LINE)
R_COV = np.diag([0.05**2, 0.01**2])


def _belief(pose, pose_cov, ids, kinds, states, lm_sigma=0.02) -> Belief:
    n = len(ids)
    return Belief(
        np.asarray(pose, float),
        np.asarray(pose_cov, float),
        LandmarkEstimates(
            np.asarray(ids, np.int64),
            np.asarray(kinds, np.int8),
            np.asarray(states, float).reshape(n, 2),
            np.broadcast_to(np.eye(2) * lm_sigma**2, (n, 2, 2)).copy(),
        ),
    )


def _observe(rng, pose, points, kinds, pose_noise=(0.0, 0.0, 0.0)) -> PointObservations:
    """Range-bearing sightings of world ``points`` from ``pose`` perturbed by ``pose_noise``."""
    x, y, th = np.asarray(pose, float) + np.asarray(pose_noise)
    d = np.asarray(points, float) - [x, y]
    r = np.hypot(d[:, 0], d[:, 1]) + 0.05 * rng.standard_normal(len(d))
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - th + 0.01 * rng.standard_normal(len(d)))
    n = len(d)
    return PointObservations(
        np.asarray(kinds), r, b, np.zeros(n), np.broadcast_to(R_COV, (n, 2, 2)).copy()
    )


def test_chi2_quantile_matches_closed_form_for_two_dof():
    for p in (0.9, 0.95, 0.99, 0.999):
        assert chi2_quantile(p, 2) == pytest.approx(-2 * math.log(1 - p), rel=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_nearest_neighbour_finds_confirmed_landmarks(seed):
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-5, 5, (12, 2))
    lms = lms[np.argsort(lms[:, 0])]
    kinds = np.full(12, CYL)
    ids = np.arange(100, 112)
    pose = np.array([0.3, -0.2, 0.4])
    belief = _belief(pose, np.diag([0.01, 0.01, 0.001]), ids, kinds, lms)
    assoc = Associator(AssociationConfig(), NoiseConfig())
    obs = _observe(rng, pose, lms, kinds)
    s = assoc.associate(belief, 7, ScanObservations(0, obs))
    # every sighting goes to its own landmark (separation permitting)
    sep = np.min([np.linalg.norm(lms[i] - lms[j]) for i in range(12) for j in range(12) if i != j])
    assert len(s.point_ids) >= 11 or sep < 0.3
    np.testing.assert_array_equal(s.point_poses, 7)
    truth = dict(zip(np.round(obs.range, 12), ids, strict=True))
    assert all(truth[round(r, 12)] == i for r, i in zip(s.points.range, s.point_ids, strict=True))


def test_a_spike_at_a_cylinders_place_is_associated_with_it():
    # cylinders and spikes are one point family: a thin pole is either to the extractor
    rng = np.random.default_rng(3)
    lm = np.array([[3.0, 0.0]])
    belief = _belief([0, 0, 0], np.eye(3) * 1e-4, [5], [CYL], lm)
    assoc = Associator(AssociationConfig(confirm_after=3), NoiseConfig())
    s = assoc.associate(belief, 0, ScanObservations(0, _observe(rng, [0, 0, 0], lm, [SPIKE])))
    np.testing.assert_array_equal(s.point_ids, [5])
    np.testing.assert_array_equal(s.points.kind, [SPIKE])  # the row keeps its own kind
    s = assoc.associate(belief, 1, ScanObservations(0, _observe(rng, [0, 0, 0], lm, [CYL])))
    np.testing.assert_array_equal(s.point_ids, [5])


def test_tentative_landmark_is_confirmed_after_k_sightings_with_its_buffered_rows():
    rng = np.random.default_rng(0)
    lm = np.array([[4.0, 1.0]])
    assoc = Associator(AssociationConfig(confirm_after=3, prune_after=10), NoiseConfig())
    got: list[Sightings] = []
    for k in range(3):
        pose = [0.5 * k, 0.1 * k, 0.05 * k]
        empty = _belief(pose, np.eye(3) * 1e-4, [], [], np.zeros((0, 2)))
        obs = _observe(rng, pose, lm, [CYL])
        got.append(assoc.associate(empty, k, ScanObservations(k, obs)))
    assert len(got[0]) == 0 and len(got[1]) == 0
    np.testing.assert_array_equal(got[2].point_poses, [0, 1, 2])
    assert len(set(got[2].point_ids.tolist())) == 1
    assert assoc.is_confirmed(int(got[2].point_ids[0]))
    groups = list(got[2].point_groups())
    assert [g[0] for g in groups] == [0, 1, 2]
    assert assoc.stats()["confirmed"] == 1


def test_spurious_detection_is_pruned_and_ids_are_never_reused():
    rng = np.random.default_rng(1)
    empty = _belief([0, 0, 0], np.eye(3) * 1e-4, [], [], np.zeros((0, 2)))
    assoc = Associator(AssociationConfig(confirm_after=3, prune_after=4), NoiseConfig())
    assoc.associate(empty, 0, ScanObservations(0, _observe(rng, [0, 0, 0], [[2.0, 2.0]], [CYL])))
    first = int(assoc.last_point_labels[0])
    for k in range(1, 5):
        assoc.associate(empty, k, ScanObservations(k, PointObservations.empty()))
    st = assoc.stats()
    assert st["pruned"] == 1 and st["tentative_active"] == 0 and st["confirmed"] == 0
    assoc.associate(empty, 5, ScanObservations(5, _observe(rng, [0, 0, 0], [[2.0, 2.0]], [CYL])))
    assert int(assoc.last_point_labels[0]) > first


def test_association_works_across_the_angle_wrap():
    rng = np.random.default_rng(2)
    # landmarks straight behind the robot: bearings near +-pi
    lms = np.array([[-4.0, 0.0], [-4.0, -1.5]])
    pose = np.array([0.0, 0.0, 0.0])
    belief = _belief(pose, np.eye(3) * 1e-4, [1, 2], [CYL, CYL], lms)
    assoc = Associator(AssociationConfig(), NoiseConfig())
    signs = set()
    for _ in range(30):
        obs = _observe(rng, pose, lms, [CYL, CYL])
        signs.add(bool(obs.bearing[0] > 0))
        s = assoc.associate(belief, 0, ScanObservations(0, obs))
        truth = dict(zip(np.round(obs.range, 12), [1, 2], strict=True))
        assert len(s) == 2
        assert all(
            truth[round(r, 12)] == i for r, i in zip(s.points.range, s.point_ids, strict=True)
        )
    assert signs == {True, False}  # the first landmark was seen on both sides of the wrap


@pytest.mark.parametrize("seed", range(5))
def test_jcbb_resolves_a_set_that_nearest_neighbour_gets_wrong(seed):
    """Two landmarks 0.45 m apart seen with a 0.3 m pose error along x: both observations
    fall inside both gates and the second one's nearest landmark is the wrong one, so
    (unique) nearest neighbour swaps them; the joint test, where the pose error is common
    to both innovations, keeps them apart."""
    rng = np.random.default_rng(seed)
    lms = np.array([[0.0, 4.0], [0.45, 4.0], [-3.0, 4.0], [3.0, 5.0]])
    ids = np.arange(10, 14)
    pose = np.array([0.0, 0.0, 0.0])
    pose_cov = np.diag([0.3**2, 0.02**2, 0.001**2])
    belief = _belief(pose, pose_cov, ids, [CYL] * 4, lms, lm_sigma=0.01)
    assoc = Associator(AssociationConfig(), NoiseConfig())
    seen = np.arange(4)
    # the real robot is 0.3 m ahead (+x) of the belief
    obs = _observe(rng, pose, lms[seen], [CYL] * 4, pose_noise=(0.3, 0.0, 0.0))
    d2_nearest = [np.argmin(np.linalg.norm(lms[:2] - (lms[i] - [0.3, 0]), axis=1)) for i in (0, 1)]
    assert d2_nearest == [0, 0]  # nearest neighbour alone would pick landmark 10 twice
    s = assoc.associate(belief, 0, ScanObservations(0, obs))
    truth = dict(zip(np.round(obs.range, 12), ids[seen], strict=True))
    correct = sum(
        truth[round(r, 12)] == i for r, i in zip(s.points.range, s.point_ids, strict=True)
    )
    assert correct == 4 and len(s) == 4
    assert assoc.stats()["jcbb_sets"] >= 1


def test_lines_associate_with_lines_only():
    rng = np.random.default_rng(4)
    walls = np.array([[5.0, 0.0], [3.0, math.pi / 2]])
    belief = _belief([0, 0, 0], np.eye(3) * 1e-4, [20, 21], [LINE, LINE], walls)
    rho = walls[:, 0] + 0.03 * rng.standard_normal(2)
    alpha = walls[:, 1] + 0.01 * rng.standard_normal(2)
    lines = LineObservations(
        rho,
        alpha,
        np.zeros((2, 2, 2)),
        np.broadcast_to(np.diag([0.03**2, 0.01**2]), (2, 2, 2)).copy(),
    )
    assoc = Associator(AssociationConfig(), NoiseConfig())
    s = assoc.associate(belief, 3, ScanObservations(0, lines=lines))
    np.testing.assert_array_equal(s.line_ids, [20, 21])
    np.testing.assert_array_equal(s.line_poses, [3, 3])
    assert len(s.point_ids) == 0


def test_rows_without_a_covariance_use_the_configured_noise():
    rng = np.random.default_rng(5)
    lm = np.array([[3.0, 1.0], [-2.0, 4.0]])
    belief = _belief([0, 0, 0], np.eye(3) * 1e-4, [1, 2], [CYL, CYL], lm)
    obs = _observe(rng, [0, 0, 0], lm, [CYL, CYL])
    bare = PointObservations(obs.kind, obs.range, obs.bearing, obs.radius, np.zeros((2, 2, 2)))
    s = Associator(AssociationConfig(), NoiseConfig()).associate(
        belief, 0, ScanObservations(0, bare)
    )
    assert sorted(s.point_ids.tolist()) == [1, 2]
    # a sighting 0.8 m long in range: outside the default gate, inside a 1 m range sigma
    far = PointObservations(
        [CYL], [obs.range[0] + 0.8], [obs.bearing[0]], [0.0], np.zeros((1, 2, 2))
    )
    s = Associator(AssociationConfig(), NoiseConfig()).associate(
        belief, 0, ScanObservations(0, far)
    )
    assert len(s) == 0
    loose = NoiseConfig(range_sigma=1.0)
    s = Associator(AssociationConfig(), loose).associate(belief, 0, ScanObservations(0, far))
    assert s.point_ids.tolist() == [1]
