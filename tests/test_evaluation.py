"""Evaluation metrics: invariances and hand-checked values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, compose_poses
from semslam.core.truth import LandmarkTable
from semslam.evaluation import align_se2, association_scores, ate, landmark_rmse, nees, rpe


def _loop(n: int = 200) -> Trajectory:
    t = np.linspace(0, 2 * math.pi, n)
    poses = np.stack([10 * np.cos(t), 5 * np.sin(t), t + math.pi / 2], axis=1)
    return Trajectory(np.arange(n, dtype=np.int64) * 100_000_000, poses)


@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi))
def test_ate_is_zero_for_a_rigidly_moved_copy(x: float, y: float, th: float) -> None:
    truth = _loop()
    moved = compose_poses(np.array([x, y, th]), truth.poses)
    rmse, worst, t_from_e = ate(Trajectory(truth.stamps, moved), truth)
    assert rmse < 1e-6 and worst < 1e-6
    # the alignment undoes the motion
    assert np.allclose((t_from_e @ Pose2(x, y, th)).as_array(), [0, 0, 0], atol=1e-6)


def test_ate_of_a_constant_offset_after_alignment_is_zero_but_of_noise_is_its_rms() -> None:
    truth = _loop(2000)
    rng = np.random.default_rng(0)
    noisy = truth.poses.copy()
    noisy[:, :2] += rng.normal(0, 0.1, (2000, 2))
    rmse, _, _ = ate(Trajectory(truth.stamps, noisy), truth)
    assert 0.13 < rmse < 0.15  # sqrt(2) * 0.1, less a little absorbed by the alignment


def test_rpe_of_a_perfect_estimate_is_zero_and_of_a_scaled_one_is_the_scale_error() -> None:
    truth = _loop()
    trans, rot = rpe(truth, truth)
    assert trans == pytest.approx(0.0, abs=1e-9) and rot == pytest.approx(0.0, abs=1e-9)
    scaled = truth.poses.copy()
    scaled[:, :2] *= 1.02
    trans, _ = rpe(Trajectory(truth.stamps, scaled), truth)
    assert trans == pytest.approx(2.0, rel=0.05)


def test_align_se2_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-10, 10, (30, 2))
    t = Pose2(1.0, -2.0, 0.7)
    assert np.allclose(align_se2(pts, t.transform_points(pts)).as_array(), t.as_array())


def test_landmark_rmse_matches_point_landmarks_within_the_gate() -> None:
    truth = LandmarkTable(
        np.array([0, 1, 2]),
        np.array([0, 0, 1]),
        np.array([2, 2, 5]),
        np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]),
        np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]),
        np.array([0.2, 0.2, 0.0]),
        np.array([3.0, 3.0, 2.0]),
    )
    est = np.array([[0.1, 0.0], [5.0, 0.2], [0.0, 5.0], [20.0, 20.0]])
    kind = np.array([0, 0, 0, 2])  # the last is a wall: not a point landmark
    rmse, matched = landmark_rmse(est, kind, truth, Pose2.identity())
    assert matched == 3
    assert rmse == pytest.approx(math.sqrt((0.01 + 0.04 + 0.0) / 3))


def test_association_scores_on_hand_made_cases() -> None:
    # perfect
    assert association_scores([1, 1, 2, 2], [7, 7, 8, 8]) == (1.0, 1.0)
    # one true landmark split in two estimated ones: precision stays, recall drops
    p, r = association_scores([1, 1, 3, 2, 2], [7, 7, 7, 8, 8])
    assert p == 1.0 and r == pytest.approx(4 / 5)
    # two true landmarks merged into one: precision drops
    p, r = association_scores([1, 1, 1, 1], [7, 7, 7, 8])
    assert p == pytest.approx(3 / 4)
    # a spurious sighting associated is wrong; an unassociated true sighting is lost
    p, r = association_scores([1, 1, 5, -1], [7, 7, -1, 7])
    assert p == pytest.approx(2 / 3) and r == pytest.approx(2 / 3)


def test_nees_wraps_the_angle_error() -> None:
    cov = np.diag([1.0, 1.0, 0.01])
    assert nees([0.0, 0.0, 2 * math.pi + 0.1], cov) == pytest.approx(1.0)


def test_eval_without_truth_reports_a_planar_files_association_against_its_identities(
    tmp_path: Path,
) -> None:
    """A planar file run with ``--association auto`` is its own truth: ``semslam eval MAP``
    (no ``--truth``) gives the agreement with the file's identities; with them known it
    stays null (nothing was associated)."""
    from dataclasses import replace

    from semslam.config import SemslamConfig
    from semslam.facade import build_map
    from semslam.scoring import evaluate
    from tests.mapping.test_graph_planar import planar_file

    path, _truth, _trees = planar_file(tmp_path, 0)
    cfg = SemslamConfig()
    report = evaluate(
        build_map(path, replace(cfg, association=replace(cfg.association, mode="auto"))).map
    )
    assert report["association_recall"] is not None and report["association_recall"] >= 0.9
    assert report["association_precision"] is not None
    assert report["association_precision"] >= 0.9
    known = evaluate(
        build_map(path, replace(cfg, association=replace(cfg.association, mode="known"))).map
    )
    assert known["association_precision"] is None and known["association_recall"] is None
