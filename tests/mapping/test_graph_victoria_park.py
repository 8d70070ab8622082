"""GTSAM's Victoria Park planar-SLAM file through Isam2Backend and BatchBackend."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph import run_planar
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.io import load_gtsam_planar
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
