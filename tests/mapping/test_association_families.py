"""Data association across the point family: a pole seen sometimes as a spike and
sometimes as a small cylinder is one landmark; points and lines stay apart."""

from __future__ import annotations

import math

import numpy as np

from mapping.association import Associator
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


def _empty_belief(pose) -> Belief:
    return Belief(
        np.asarray(pose, float),
        np.eye(3) * 1e-4,
        LandmarkEstimates(
            np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros((0, 2)), np.zeros((0, 2, 2))
        ),
    )


def _observe(rng, pose, points, kinds) -> PointObservations:
    x, y, th = np.asarray(pose, float)
    d = np.asarray(points, float) - [x, y]
    n = len(d)
    r = np.hypot(d[:, 0], d[:, 1]) + 0.05 * rng.standard_normal(n)
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - th + 0.01 * rng.standard_normal(n))
    return PointObservations(
        np.asarray(kinds), r, b, np.full(n, 0.05), np.broadcast_to(R_COV, (n, 2, 2)).copy()
    )


def test_a_pole_seen_alternately_as_spike_and_cylinder_stays_one_landmark():
    rng = np.random.default_rng(7)
    pole = np.array([[4.0, 1.5]])
    assoc = Associator(AssociationConfig(confirm_after=3, prune_after=10), NoiseConfig())
    labels, released = [], []
    for k in range(12):
        pose = [0.3 * k, 0.0, 0.02 * k]
        kind = SPIKE if k % 2 == 0 else CYL
        s = assoc.associate(
            _empty_belief(pose), k, ScanObservations(k, _observe(rng, pose, pole, [kind]))
        )
        labels.append(int(assoc.last_point_labels[0]))
        released.extend(s.point_ids.tolist())
    # without a back-end belief the Associator's own confirmed estimate carries the landmark
    assert len(set(labels)) == 1 and labels[0] >= 0
    assert released == [labels[0]] * 12
    st = assoc.stats()
    assert st["confirmed"] == 1 and st["tentative_created"] == 1 and st["gated_dropped"] == 0


def test_the_landmark_keeps_the_kind_of_its_first_sighting():
    rng = np.random.default_rng(8)
    pole = np.array([[3.0, -1.0]])
    assoc = Associator(AssociationConfig(confirm_after=2), NoiseConfig())
    for k, kind in enumerate([SPIKE, CYL]):
        pose = [0.2 * k, 0.0, 0.0]
        s = assoc.associate(
            _empty_belief(pose), k, ScanObservations(k, _observe(rng, pose, pole, [kind]))
        )
    # both buffered rows are released in order, each with the kind it was seen as, so the
    # back-end creates the landmark from the first (a spike)
    np.testing.assert_array_equal(s.point_poses, [0, 1])
    np.testing.assert_array_equal(s.points.kind, [SPIKE, CYL])
    assert assoc._confirmed[int(s.point_ids[0])][0] == SPIKE


def test_a_point_never_associates_with_a_line_at_the_same_place():
    rng = np.random.default_rng(9)
    # a wall x = 3 (Hesse rho 3, alpha 0) and a point observation on it
    belief = Belief(
        np.zeros(3),
        np.eye(3) * 1e-4,
        LandmarkEstimates(
            np.array([4], np.int64),
            np.array([LINE], np.int8),
            np.array([[3.0, 0.0]]),
            np.eye(2)[None] * 1e-4,
        ),
    )
    assoc = Associator(AssociationConfig(), NoiseConfig())
    obs = _observe(rng, [0, 0, 0], [[3.0, 0.0]], [SPIKE])
    s = assoc.associate(belief, 0, ScanObservations(0, obs))
    assert len(s) == 0 and int(assoc.last_point_labels[0]) != 4
    lines = LineObservations(
        np.array([3.0]), np.array([0.0]), np.zeros((1, 2, 2)), np.diag([0.03**2, 0.01**2])[None]
    )
    s = assoc.associate(belief, 1, ScanObservations(1, lines=lines))
    np.testing.assert_array_equal(s.line_ids, [4])


def _drifted_belief(pose, pose_cov, lm_ids, lm_states, lm_covs) -> Belief:
    """A graph back-end's belief: marginals only, no pose-landmark cross-covariance."""
    return Belief(
        np.asarray(pose, float),
        np.asarray(pose_cov, float),
        LandmarkEstimates(
            np.asarray(lm_ids, np.int64),
            np.full(len(lm_ids), CYL, np.int8),
            np.asarray(lm_states, float).reshape(-1, 2),
            np.asarray(lm_covs, float).reshape(-1, 2, 2),
        ),
    )


def test_without_a_cross_covariance_a_new_tree_near_a_drifted_landmark_is_not_taken_for_it():
    # after drift the pose and a landmark seen from it both have metre-sized marginals, but
    # their errors are the same error: relative to the robot the landmark is well known
    rng = np.random.default_rng(10)
    pose = np.array([0.0, 0.0, 0.0])
    p_cov = np.diag([1.5**2, 1.5**2, 0.03**2])
    tree_a, tree_b = np.array([4.0, 0.0]), np.array([4.0, 1.2])
    g = np.array([[1.0, 0.0, -tree_a[1]], [0.0, 1.0, tree_a[0]]])
    a_cov = g @ p_cov @ g.T + np.eye(2) * 0.05**2
    belief = _drifted_belief(pose, p_cov, [7], [tree_a], [a_cov])
    fresh = Associator(AssociationConfig(), NoiseConfig())
    assoc = Associator(AssociationConfig(), NoiseConfig())
    s = assoc.associate(belief, 0, ScanObservations(0, _observe(rng, pose, [tree_a], [CYL])))
    np.testing.assert_array_equal(s.point_ids, [7])
    # the next keyframe: the robot moved a little; only the unmapped tree B is in view
    pose1 = np.array([0.25, 0.0, 0.0])
    belief1 = _drifted_belief(pose1, p_cov + np.diag([1e-4, 1e-4, 1e-5]), [7], [tree_a], [a_cov])
    obs_b = _observe(rng, pose1, [tree_b], [CYL])
    # from marginals alone, B is inside A's gate and is taken for it
    s = fresh.associate(belief1, 1, ScanObservations(1, obs_b))
    assert s.point_ids.tolist() == [7]
    # with the modelled correlation A's gate is tight: B starts a tentative landmark
    s = assoc.associate(belief1, 1, ScanObservations(1, obs_b))
    assert len(s) == 0 and int(assoc.last_point_labels[0]) not in (-1, 7)
    # and A itself is still found
    s = assoc.associate(belief1, 2, ScanObservations(2, _observe(rng, pose1, [tree_a], [CYL])))
    np.testing.assert_array_equal(s.point_ids, [7])


def _wall_segments(rng, pose, rho_w, alpha_w, n):
    """``n`` robot-frame sightings of the world line ``(rho_w, alpha_w)`` from ``pose``."""
    x, y, th = pose
    rho = rho_w - (x * math.cos(alpha_w) + y * math.sin(alpha_w)) + 0.01 * rng.standard_normal(n)
    alpha = wrap_angle(alpha_w - th + 0.003 * rng.standard_normal(n))
    cov = np.broadcast_to(np.diag([0.03**2, 0.01**2]), (n, 2, 2)).copy()
    return LineObservations(rho, alpha, np.zeros((n, 2, 2)), cov)


def test_a_wall_cut_into_two_segments_in_every_scan_stays_one_landmark():
    rng = np.random.default_rng(11)
    assoc = Associator(AssociationConfig(confirm_after=3), NoiseConfig())
    released = []
    labels = set()
    for k in range(6):
        pose = [0.25 * k, 0.0, 0.0]
        lines = _wall_segments(rng, pose, 3.0, math.pi / 2, 2)  # the wall y = 3, a door in it
        s = assoc.associate(_empty_belief(pose), k, ScanObservations(k, lines=lines))
        labels.update(assoc.last_line_labels.tolist())
        released.extend(s.line_ids.tolist())
    st = assoc.stats()
    assert len(labels) == 1 and -1 not in labels
    assert st["tentative_created"] == 1 and st["gated_dropped"] == 0
    assert released == [labels.pop()] * 12  # both segments of every scan are sightings


def test_two_parallel_walls_in_one_scan_stay_two_landmarks():
    rng = np.random.default_rng(12)
    assoc = Associator(AssociationConfig(confirm_after=2), NoiseConfig())
    for k in range(3):
        pose = [0.25 * k, 0.0, 0.0]
        a = _wall_segments(rng, pose, 3.0, math.pi / 2, 1)
        b = _wall_segments(rng, pose, 4.5, math.pi / 2, 1)
        lines = LineObservations(
            np.concatenate([a.rho, b.rho]),
            np.concatenate([a.alpha, b.alpha]),
            np.zeros((2, 2, 2)),
            np.concatenate([a.covariance, b.covariance]),
        )
        assoc.associate(_empty_belief(pose), k, ScanObservations(k, lines=lines))
        first, second = assoc.last_line_labels.tolist()
        assert first != second
    assert assoc.stats()["confirmed"] == 2
