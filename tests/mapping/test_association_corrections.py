"""Data association when the back-end corrects the pose between scans (iSAM2 hands its
estimate back in jumps), and constellation matching with a tree mapped twice by
tentatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.association import Associator
from mapping.config import AssociationConfig, NoiseConfig
from semslam.core.observations import LandmarkKind, LineObservations, ScanObservations
from semslam.core.se2 import compose_poses, wrap_angle
from tests.mapping.test_association import _belief as belief_of
from tests.mapping.test_association_drift import (
    STEP,
    STEP_COV,
    _belief,
    _observe,
    _tree_field,
)

TIGHT = np.diag([0.02**2, 0.02**2, 0.002**2])
LINE = int(LandmarkKind.LINE)


def test_a_tentative_landmark_moves_with_the_back_ends_correction_of_the_pose() -> None:
    # the belief of scan 0 is 0.3 m off; the back-end corrects it before scan 1 (a jump
    # the odometry does not explain). The tree's tentative was placed from the old pose:
    # it must move with the correction, or its next sighting starts a second tentative
    rng = np.random.default_rng(11)
    tree = np.array([[4.0, 1.0]])
    true_pose = np.zeros(3)
    offset = np.array([0.0, 0.3, 0.0])
    assoc = Associator(AssociationConfig(confirm_after=3), NoiseConfig(), follow_corrections=True)
    labels = []
    for k in range(4):
        belief_pose = true_pose + (offset if k == 0 else 0.0)
        obs, _ = _observe(rng, true_pose, tree)
        s = assoc.associate(_belief(belief_pose, TIGHT, [], [], 0.03), k, ScanObservations(k, obs))
        labels.append(int(assoc.last_point_labels[0]))
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    assert len(set(labels)) == 1 and assoc.is_confirmed(labels[0])
    assert assoc.stats()["tentative_created"] == 1
    assert s.point_ids.tolist() == [labels[0]]


def test_a_constellation_with_one_tree_mapped_twice_by_tentatives_refinds_the_map() -> None:
    # after metres of drift the robot sees three mapped trees; one of them gives two
    # sightings per scan 0.19 m apart (as a tree's spike and cylinder before its radius is
    # known), so two tentatives stand for it. They are one object: the match must take
    # both for that tree instead of rejecting every pairing that contains them
    rng = np.random.default_rng(31)
    trees = _tree_field(rng, 12, 18.0, 3.0)
    ids = np.arange(100, 100 + len(trees))
    true_pose = np.array([9.0, 9.0, 0.3])
    near = np.argsort(np.linalg.norm(trees - true_pose[:2], axis=1))[:3]
    seen_trees = trees[near]
    twin = seen_trees[0] + 0.19 * (true_pose[:2] - seen_trees[0]) / np.linalg.norm(
        true_pose[:2] - seen_trees[0]
    )
    offset = np.array([2.5, -2.0, 0.2])
    p_cov = np.diag([3.0**2, 3.0**2, 0.15**2])
    truth = np.concatenate([ids[near], ids[near[:1]]])
    assoc = Associator(AssociationConfig(), NoiseConfig(), follow_corrections=True)
    correct = wrong = 0
    for k in range(40):
        belief = _belief(compose_poses(offset, true_pose)[0], p_cov, ids, trees, 0.03)
        obs, _ = _observe(rng, true_pose, np.vstack([seen_trees, twin[None]]), max_range=30.0)
        assoc.associate(belief, k, ScanObservations(k, obs))
        labels = assoc.last_point_labels
        mapped = labels >= 100  # tentative ids start at 0
        correct += int(np.sum(labels[mapped] == truth[mapped]))
        wrong += int(np.sum(labels[mapped] != truth[mapped]))
        if assoc.stats()["constellation_matches"] and offset.any():
            # the back-end takes the match's sighting: the pose is found again
            offset, p_cov = np.zeros(3), TIGHT
        true_pose = compose_poses(true_pose, STEP * 0.2)[0]
        assoc.add_motion(STEP * 0.2, STEP_COV)
    assert assoc.stats()["constellation_matches"] == 1
    assert wrong == 0 and correct >= 30


def test_a_mapped_tree_is_found_through_pose_corrections_of_the_size_seen_before() -> None:
    # the belief's pose is carried forward between the back-end's corrections, so it is
    # off the (current) landmarks by about a correction's size: 0.2 m every other scan
    # here, while the relative gate from the odometry alone is a few centimetres wide. The
    # tree must keep its sightings instead of being mapped a second time
    rng = np.random.default_rng(12)
    tree = np.array([[4.0, 1.0]])
    p_cov = np.diag([1.0, 1.0, 0.05**2])
    true_pose = np.zeros(3)
    assoc = Associator(AssociationConfig(), NoiseConfig(), follow_corrections=True)
    labels = []
    for k in range(16):
        stale = np.array([0.0, 0.2 if k % 2 else 0.0, 0.0])
        obs, _ = _observe(rng, true_pose, tree)
        belief = _belief(true_pose + stale, p_cov, [7], tree, 0.02)
        assoc.associate(belief, k, ScanObservations(k, obs))
        labels.append(int(assoc.last_point_labels[0]))
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    # the first stale scan comes before any correction was seen: it may start a
    # tentative; from the second on, every sighting is the mapped tree's
    assert labels[2:] == [7] * 14
    assert assoc.stats()["confirmed"] == 0


def _wall_sighting(
    rng: np.random.Generator, true_pose: np.ndarray, wall: np.ndarray
) -> LineObservations:
    """A robot-frame sighting of the world line ``wall`` (``rho, alpha``) from the pose."""
    x, y, th = true_pose
    rho = wall[0] - (x * math.cos(wall[1]) + y * math.sin(wall[1])) + 0.01 * rng.standard_normal()
    alpha = float(wrap_angle(wall[1] - th + 0.003 * rng.standard_normal()))
    cov = np.diag([0.03**2, 0.01**2])[None]
    return LineObservations(np.array([rho]), np.array([alpha]), np.zeros((1, 2, 2)), cov)


@pytest.mark.parametrize("scale", [0.0, 2.0])
def test_a_wall_seen_from_a_pose_the_back_end_has_not_corrected_yet_keeps_its_sightings(
    scale: float,
) -> None:
    # between two of the back-end's estimates the belief's pose is carried forward by the
    # odometry while its covariance holds the sightings since: its heading drifts away
    # (6 mrad per keyframe, within the odometry's noise, so no correction is seen) until
    # the wall's sightings leave its gate. They start a tentative; the back-end's next
    # estimate puts the pose back, and the tentative lies on the wall: its sightings are
    # the wall's, not a second one (office 600 s seed 3 mapped three walls twice)
    rng = np.random.default_rng(4)
    wall = np.array([3.0, math.pi / 2])
    p_cov = np.diag([0.03**2, 0.03**2, 0.01**2])
    cfg = AssociationConfig(line_contest_scale=scale)
    assoc = Associator(cfg, NoiseConfig(), follow_corrections=True)
    true_pose = np.zeros(3)
    given: list[int] = []
    labels: list[int] = []
    for k in range(16):
        stale = np.array([0.0, 0.0, 0.006 * k if k < 13 else 0.0])
        belief = belief_of(true_pose + stale, p_cov, [5], [LINE], [wall], 0.005)
        obs = ScanObservations(k, lines=_wall_sighting(rng, true_pose, wall))
        s = assoc.associate(belief, k, obs)
        given.extend(s.line_ids.tolist())
        labels.append(int(assoc.last_line_labels[0]))
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    assert labels[0] == 5 and labels[-1] == 5 and set(labels) != {5}  # some missed the gate
    if scale == 0.0:  # walls are never contested: the tentative is confirmed, a second wall
        assert assoc.stats()["confirmed"] == 1
        return
    assert assoc.stats()["confirmed"] == 0 and assoc.stats()["merged"] == 1
    # (the wall is the belief's: this associator did not confirm it)
    assert {assoc.final_id(lab) for lab in labels if lab != 5} == {5}
    assert given == [5] * 16  # every sighting went to the back-end as the wall's


def test_the_sightings_a_constellation_match_held_are_released_once_the_map_is_found() -> None:
    # the match hands the back-end one sighting (a jump of metres through all the buffered
    # ones at once can make iSAM2's step fail); the rest of the tentatives' sightings are
    # those trees' too, from the poses before the match: once a tree is associated again
    # (the pose has followed the match) its held sightings go to the back-end as well
    rng = np.random.default_rng(20)
    trees = _tree_field(rng, 14, 16.0, 2.5)
    ids = np.arange(100, 100 + len(trees))
    true_pose = np.array([2.0, 8.0, 0.0])
    offset = np.array([2.8, -2.8, 0.25])
    p_cov = np.diag([3.5**2, 3.5**2, 0.15**2])
    assoc = Associator(AssociationConfig(), NoiseConfig())
    seen_at: dict[int, set[int]] = {}
    labels: list[tuple[int, int]] = []  # (label, true id)
    given: list[tuple[int, int]] = []  # (pose, landmark id) handed to the back-end
    matched_at = -1
    for k in range(40):
        belief = _belief(compose_poses(offset, true_pose)[0], p_cov, ids, trees, 0.03)
        obs, seen = _observe(rng, true_pose, trees)
        seen_at[k] = set(ids[seen].tolist())
        s = assoc.associate(belief, k, ScanObservations(k, obs))
        labels.extend(zip(assoc.last_point_labels.tolist(), ids[seen].tolist(), strict=True))
        given.extend(zip(s.point_poses.tolist(), s.point_ids.tolist(), strict=True))
        if assoc.stats()["constellation_matches"] and offset.any():
            offset, p_cov, matched_at = np.zeros(3), np.diag([0.05**2, 0.05**2, 0.01**2]), k
        true_pose = compose_poses(true_pose, STEP)[0]
        assoc.add_motion(STEP, STEP_COV)
    assert matched_at > 0 and assoc.stats()["released_held"] >= 3
    before = [(p, lid) for p, lid in given if p < matched_at]
    assert len(before) >= 3 * 2  # the held sightings of at least three trees, two each
    # every sighting handed over is of a tree seen from that pose
    assert all(lid in seen_at[p] for p, lid in given)
    # and the tentatives' labels now stand for the trees they saw
    final = [(assoc.final_id(lab), true) for lab, true in labels if 0 <= lab < 100]
    assert sum(f == t for f, t in final) >= 6 and all(f in (-1, t) for f, t in final)
