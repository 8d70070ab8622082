"""Data association after drift: gates from the motion since a landmark's last sighting,
the "new landmark" density test, contested tentative landmarks and constellation matching.
"""

from __future__ import annotations

import numpy as np
import pytest

from mapping.association import Associator
from mapping.backend import Belief
from mapping.config import AssociationConfig, NoiseConfig
from semslam.core.observations import LandmarkKind, PointObservations, ScanObservations
from semslam.core.se2 import compose_poses, wrap_angle
from tests.mapping.test_association import _belief as belief_of

CYL = int(LandmarkKind.CYLINDER)
R_COV = np.diag([0.05**2, 0.01**2])
STEP = np.array([0.25, 0.0, 0.0])
STEP_COV = np.diag([0.01**2, 0.01**2, 0.005**2])


def _belief(pose, pose_cov, ids, states, lm_sigma) -> Belief:
    """A graph back-end's belief of trees: marginals only, no pose-landmark cross-covariance."""
    return belief_of(pose, pose_cov, ids, np.full(len(ids), CYL), states, lm_sigma)


def _observe(rng, true_pose, points, max_range=6.0) -> tuple[PointObservations, np.ndarray]:
    """Noisy range-bearing sightings of the world ``points`` within range from the true pose,
    and which points they are."""
    x, y, th = np.asarray(true_pose, float)
    d = np.asarray(points, float) - [x, y]
    r = np.hypot(d[:, 0], d[:, 1])
    seen = np.flatnonzero(r < max_range)
    n = seen.size
    rng_r = r[seen] + 0.05 * rng.standard_normal(n)
    b = wrap_angle(np.arctan2(d[seen, 1], d[seen, 0]) - th + 0.01 * rng.standard_normal(n))
    obs = PointObservations(
        np.full(n, CYL, np.int8),
        rng_r,
        b,
        np.full(n, 0.1),
        np.broadcast_to(R_COV, (n, 2, 2)).copy(),
    )
    return obs, seen


def test_with_the_motion_known_a_new_tree_near_a_drifted_landmark_is_not_taken_for_it():
    rng = np.random.default_rng(3)
    cfg = AssociationConfig(new_point_density=0.0)  # the relative gate alone
    p_cov = np.diag([1.5**2, 1.5**2, 0.03**2])
    tree_a, tree_b = np.array([4.0, 0.0]), np.array([4.0, 1.2])
    pose0, pose1 = np.zeros(3), STEP.copy()
    with_motion, marginals_only = Associator(cfg, NoiseConfig()), Associator(cfg, NoiseConfig())
    for assoc in (with_motion, marginals_only):
        obs, _ = _observe(rng, pose0, [tree_a])
        s = assoc.associate(_belief(pose0, p_cov, [7], [tree_a], 1.5), 0, ScanObservations(0, obs))
        np.testing.assert_array_equal(s.point_ids, [7])
    with_motion.add_motion(STEP, STEP_COV)
    # marginals_only gets no motion, and its (modelled cross-covariance) fallback is
    # disabled by giving its belief landmark an unknown history: a fresh associator
    marginals_only = Associator(cfg, NoiseConfig())
    belief1 = _belief(pose1, p_cov + STEP_COV, [7], [tree_a], 1.5)
    obs_b, _ = _observe(rng, pose1, [tree_b])
    assert marginals_only.associate(belief1, 1, ScanObservations(1, obs_b)).point_ids.tolist() == [
        7
    ]
    s = with_motion.associate(belief1, 1, ScanObservations(1, obs_b))
    assert len(s) == 0 and int(with_motion.last_point_labels[0]) not in (-1, 7)
    obs_a, _ = _observe(rng, pose1, [tree_a])
    s = with_motion.associate(belief1, 2, ScanObservations(2, obs_a))
    np.testing.assert_array_equal(s.point_ids, [7])


def test_a_sighting_a_wide_gate_does_not_explain_starts_a_new_landmark():
    rng = np.random.default_rng(4)
    p_cov = np.diag([3.0**2, 3.0**2, 0.1**2])
    tree = np.array([5.0, 0.0])
    obs, _ = _observe(rng, np.zeros(3), [[5.0, 1.5]])  # an unmapped tree 1.5 m away
    belief = _belief(np.zeros(3), p_cov, [7], [tree], 0.05)
    off = Associator(AssociationConfig(new_point_density=0.0), NoiseConfig())
    assert off.associate(belief, 0, ScanObservations(0, obs)).point_ids.tolist() == [7]
    on = Associator(AssociationConfig(), NoiseConfig())
    s = on.associate(belief, 0, ScanObservations(0, obs))
    assert len(s) == 0 and int(on.last_point_labels[0]) not in (-1, 7)
    assert on.stats()["unexplained"] == 1
    # a tight gate explains the landmark itself
    obs, _ = _observe(rng, np.zeros(3), [tree])
    tight = _belief(np.zeros(3), np.eye(3) * 1e-4, [7], [tree], 0.05)
    assert on.associate(tight, 1, ScanObservations(1, obs)).point_ids.tolist() == [7]


def test_a_contested_landmark_waits_before_it_is_confirmed_and_keeps_its_sightings():
    rng = np.random.default_rng(5)
    cfg = AssociationConfig(confirm_after=3, contested_wait=8, constellation_min=3)
    assoc = Associator(cfg, NoiseConfig())
    p_cov = np.diag([3.0**2, 3.0**2, 0.1**2])
    belief = _belief(np.zeros(3), p_cov, [7], [[5.0, 0.0]], 0.05)
    released = []
    for k in range(9):
        obs, _ = _observe(rng, np.zeros(3), [[5.0, 1.5]])
        s = assoc.associate(belief, k, ScanObservations(k, obs))
        released.append(len(s))
    # not confirmed after 3 sightings (as an uncontested one would be), but at the wait,
    # with every buffered sighting
    assert released == [0] * 8 + [9]
    lid = int(assoc.last_point_labels[0])
    assert lid != 7 and assoc.is_confirmed(lid)
    np.testing.assert_array_equal(s.point_ids, [lid] * 9)
    np.testing.assert_array_equal(s.point_poses, np.arange(9))


def _tree_field(rng, n, size, spacing):
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0.0, size, 2)
        if all(np.hypot(*(p - q)) >= spacing for q in pts):
            pts.append(p)
    return np.array(pts)


@pytest.mark.parametrize("seed", range(3))
def test_after_metres_of_drift_a_constellation_of_tentatives_refinds_the_map(seed):
    rng = np.random.default_rng(20 + seed)
    trees = _tree_field(rng, 14, 16.0, 2.5)
    ids = np.arange(100, 100 + len(trees))
    # the robot believes it is 4 m and 0.25 rad away from where it is; its pose marginal
    # says so, the map itself is accurate
    true_pose = np.array([2.0, 8.0, 0.0])
    offset = np.array([2.8, -2.8, 0.25])
    p_cov = np.diag([3.5**2, 3.5**2, 0.15**2])
    assoc = Associator(AssociationConfig(), NoiseConfig())
    correct = wrong = 0
    for k in range(40):
        belief_pose = compose_poses(offset, true_pose)[0]
        belief = _belief(belief_pose, p_cov, ids, trees, 0.03)
        obs, seen = _observe(rng, true_pose, trees)
        s = assoc.associate(belief, k, ScanObservations(k, obs))
        labels = assoc.last_point_labels
        for lab, tid in zip(labels.tolist(), ids[seen].tolist(), strict=True):
            if lab >= 100:  # a mapped landmark (tentative ids start at 0)
                correct += lab == tid
                wrong += lab != tid
        assert set(s.point_ids.tolist()) <= set(ids.tolist())
        if assoc.stats()["constellation_matches"] and offset.any():
            # the back-end takes the match's sightings: the pose is found again
            offset, p_cov = np.zeros(3), np.diag([0.05**2, 0.05**2, 0.01**2])
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    assert assoc.stats()["constellation_matches"] == 1
    # nothing went to a wrong landmark, and after the match sightings go to the right ones
    assert wrong == 0 and correct >= 10


def test_a_regular_grid_of_trees_is_ambiguous_and_never_matched():
    rng = np.random.default_rng(7)
    gx, gy = np.meshgrid(np.arange(7) * 3.0, np.arange(7) * 3.0)
    trees = np.stack([gx.ravel(), gy.ravel()], axis=1)
    ids = np.arange(100, 100 + len(trees))
    true_pose = np.array([7.5, 7.5, 0.0])
    offset = np.array([3.0, 0.0, 0.0])  # one grid cell: every shift fits as well
    p_cov = np.diag([3.5**2, 3.5**2, 0.05**2])
    assoc = Associator(AssociationConfig(), NoiseConfig())
    for k in range(12):
        belief = _belief(compose_poses(offset, true_pose)[0], p_cov, ids, trees, 0.03)
        obs, seen = _observe(rng, true_pose, trees)
        assoc.associate(belief, k, ScanObservations(k, obs))
        labels = assoc.last_point_labels
        mapped = labels >= 100
        np.testing.assert_array_equal(labels[mapped], ids[seen][mapped])
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    assert assoc.stats()["constellation_matches"] == 0


def test_a_filters_wide_pose_marginal_does_not_merge_two_trees_into_one_tentative():
    """An EKF belief (with a cross-covariance) metres off: a tentative's world covariance
    holds the same pose error as the marginal, so gating against both took another tree
    7 m away for it. The relative model gates it by the sightings' own noise."""
    rng = np.random.default_rng(5)
    p_cov = np.diag([3.3**2, 1.9**2, 0.067**2])
    tree_a, tree_b = np.array([3.0, 3.0]), np.array([3.0, -4.0])
    assoc = Associator(AssociationConfig(), NoiseConfig())

    def ekf_belief(pose: np.ndarray) -> Belief:
        empty = belief_of(pose, p_cov, [], [], np.zeros((0, 2)))
        return Belief(empty.pose, empty.pose_covariance, empty.landmarks, np.zeros((0, 3, 2)))

    obs_a, _ = _observe(rng, np.zeros(3), [tree_a], max_range=10.0)
    assoc.associate(ekf_belief(np.zeros(3)), 0, ScanObservations(0, obs_a))
    label_a = int(assoc.last_point_labels[0])
    assoc.add_motion(STEP, STEP_COV)
    obs_b, _ = _observe(rng, STEP, [tree_b], max_range=10.0)
    assoc.associate(ekf_belief(STEP), 1, ScanObservations(1, obs_b))
    assert int(assoc.last_point_labels[0]) not in (-1, label_a)
    assert assoc.stats()["tentative_created"] == 2
