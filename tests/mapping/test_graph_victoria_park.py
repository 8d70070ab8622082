"""GTSAM's Victoria Park planar-SLAM file through Isam2Backend and BatchBackend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph import run_planar
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.io import PlanarSlamProblem, load_gtsam_planar
from semslam.config import SemslamConfig
from semslam.core.progress import no_progress
from semslam.graph_inputs import run_planar_auto
from tests.conftest import shared_data


@pytest.mark.slow
@pytest.mark.realdata
def test_isam2_final_graph_error_equals_batch_levenberg_marquardt_within_0_1_percent() -> None:
    problem = load_gtsam_planar(shared_data("victoria_park", "victoria_park.txt"))
    isam = Isam2Backend(BackendConfig())
    est_i = run_planar(problem, isam)
    est_b = run_planar(problem, BatchBackend(BackendConfig()))
    e_i, e_b = est_i.stats["graph_error"], est_b.stats["graph_error"]
    assert abs(e_i - e_b) <= 1e-3 * e_b, (e_i, e_b)
    # dead reckoning is far from either: the comparison is not between two start points
    assert est_i.poses.shape == (6969, 3)
    drift = np.linalg.norm(est_i.poses[:, :2] - problem.initial_poses[:, :2], axis=1).max()
    assert drift > 5.0
    assert est_i.landmarks.ids.shape == (151,)
    assert np.all(np.linalg.eigvalsh(est_i.landmarks.covariance) > 0)
    assert np.all(np.linalg.eigvalsh(est_i.last_pose_covariance) > 0)
    np.testing.assert_array_equal(est_i.stamps, problem.pose_ids)
    assert est_i.edges.shape == (6968, 2)


def _first_poses(problem: PlanarSlamProblem, n: int) -> PlanarSlamProblem:
    """The file up to pose index ``n`` (exclusive): its odometry chain and sightings."""
    keep = problem.sighting_pose < n
    seen = problem.sighting_landmark[keep]
    _, first = np.unique(seen, return_index=True)
    return dataclasses.replace(
        problem,
        pose_ids=problem.pose_ids[:n],
        initial_poses=problem.initial_poses[:n],
        odometry=problem.odometry[: n - 1],
        odometry_covariance=problem.odometry_covariance[: n - 1],
        sighting_pose=problem.sighting_pose[keep],
        sighting_landmark=seen,
        sighting_range_bearing=problem.sighting_range_bearing[keep],
        sighting_covariance=problem.sighting_covariance[keep],
        landmark_ids=seen[np.sort(first)],
    )


@pytest.mark.realdata
def test_automatic_association_on_the_first_1500_poses_finds_the_files_landmarks() -> None:
    # 5 s CPU. The association passes widen the file's odometry model to the drift their
    # estimate shows (x56 here): against the file's model as it is, recall was 0.619 on
    # these poses (101 landmarks for the file's 74). Before that, the back-end got
    # odometry-bias variables the file's own model does not have, and the associator no
    # odometry: iSAM2 failed at update 1401 (indeterminate system near x1399, one
    # whole-graph recovery), graph error 60,324
    problem = _first_poses(
        load_gtsam_planar(shared_data("victoria_park", "victoria_park.txt")), 1500
    )
    est, scores = run_planar_auto(problem, SemslamConfig(), no_progress)
    assert est.stats["isam2_recoveries"] == 0
    # 925 (76 landmarks); with the file's identities 987 (its 74)
    assert est.stats["graph_error"] < 1000.0, est.stats["graph_error"]
    precision, recall = scores["association_precision"], scores["association_recall"]
    assert precision is not None and recall is not None
    assert precision >= 0.95 and recall >= 0.95, scores
    assert scores["association_passes"] == 2
    assert est.poses.shape == (1500, 3)
    assert len(est.landmarks) <= 80
