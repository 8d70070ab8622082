"""run_planar: a GTSAM planar-SLAM file (written here) through both GTSAM back-ends."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph import run_planar
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.io import load_gtsam_planar
from semslam.core.se2 import between_poses, wrap_angle

COV = "0.0025 0 0 0.0025 0 0.0004"


def planar_file(tmp_path: Path, seed: int) -> tuple[Path, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = 40
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    truth = np.stack([5.0 * np.sin(t), 5.0 * (1 - np.cos(t)), wrap_angle(t)], axis=1)
    trees = np.array([[0.0, 5.0], [6.5, 5.0], [-6.5, 5.0], [0.0, -2.0]])
    # pose k has id 2k + 100; landmark j has id 2j + 1 (one shared id space)
    lines = []
    for k in range(n - 1):
        m = between_poses(truth[k], truth[k + 1])[0] + rng.normal(size=3) * [0.05, 0.05, 0.02]
        lines.append(f"ODOMETRY {2 * k + 100} {2 * k + 102} {m[0]} {m[1]} {m[2]} {COV}")
        c, s = math.cos(truth[k, 2]), math.sin(truth[k, 2])
        for j, tree in enumerate(trees):
            d = tree - truth[k, :2]
            local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            if np.hypot(*local) < 8.0:
                z = local + rng.normal(size=2) * 0.05
                lines.append(f"LANDMARK {2 * k + 100} {2 * j + 1} {z[0]} {z[1]} 0.0025 0 0.0025")
    m = between_poses(truth[0], truth[n - 1])[0]
    lines.append(f"ODOMETRY 100 {2 * (n - 1) + 100} {m[0]} {m[1]} {m[2]} {COV}")  # loop
    path = tmp_path / "planar.txt"
    path.write_text("\n".join(lines) + "\n")
    return path, truth, trees


@pytest.mark.parametrize("seed", [0, 1])
def test_run_planar_through_isam2_and_batch_reaches_the_same_estimate(
    tmp_path: Path, seed: int
) -> None:
    path, truth, trees = planar_file(tmp_path, seed)
    problem = load_gtsam_planar(path)
    assert problem.relative_edges.tolist() == [[0, 39]]
    ests = [run_planar(problem, cls(BackendConfig())) for cls in (Isam2Backend, BatchBackend)]
    e_i, e_b = (e.stats["graph_error"] for e in ests)
    assert abs(e_i - e_b) <= 1e-3 * e_b
    for est in ests:
        assert est.stamps.tolist() == problem.pose_ids.tolist()
        assert est.edges.shape == (40, 2)  # 39 odometry edges and the loop
        err = np.linalg.norm(est.poses[:, :2] - truth[:, :2], axis=1)
        dead = np.linalg.norm(problem.initial_poses[:, :2] - truth[:, :2], axis=1)
        assert err.max() < 0.25
        assert err.mean() < 0.5 * dead.mean(), (err.mean(), dead.mean())
        got = dict(zip(est.landmarks.ids.tolist(), est.landmarks.state, strict=True))
        for j, tree in enumerate(trees):
            assert np.linalg.norm(got[2 * j + 1] - tree) < 0.2
