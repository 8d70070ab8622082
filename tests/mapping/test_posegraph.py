"""Pose-graph objectives, chordal initialisation and solve_pose_graph."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph import chi2, sesync_objective, solve_pose_graph
from mapping.graph.posegraph import chordal_initialisation, isotropic_weights
from mapping.io import PoseGraphProblem, load_g2o
from semslam.core.se2 import between_poses, compose_poses, wrap_angle
from tests.conftest import shared_data


def synthetic_graph(
    seed: int, n: int = 60, noise: float = 1.0
) -> tuple[PoseGraphProblem, np.ndarray]:
    """A figure of loops with odometry and loop-closure edges; returns (problem, truth)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 4.0 * math.pi, n)
    truth = np.stack([6.0 * np.sin(t), 3.0 * np.sin(2 * t), wrap_angle(t + 0.3)], axis=1)
    pairs = [(k, k + 1) for k in range(n - 1)]
    pairs += [(k, k + n // 2) for k in range(0, n // 2, 3)]  # second lap sees the first
    edges = np.array(pairs, np.int64)
    sig = np.array([0.05, 0.03, 0.02]) * noise
    meas = between_poses(truth[edges[:, 0]], truth[edges[:, 1]])
    meas = meas + rng.normal(size=meas.shape) * sig
    meas[:, 2] = wrap_angle(meas[:, 2])
    info = np.tile(np.diag(1.0 / np.maximum(sig, 1e-6) ** 2), (edges.shape[0], 1, 1))
    dead = np.empty_like(truth)
    dead[0] = truth[0]
    for k in range(n - 1):
        dead[k + 1] = compose_poses(dead[k], meas[k])[0]
    problem = PoseGraphProblem(
        source="synthetic",
        vertex_ids=np.arange(n, dtype=np.int64),
        initial_poses=dead,
        has_vertices=True,
        edges=edges,
        measurements=meas,
        information=info,
        landmark_ids=np.zeros(0, np.int64),
        landmark_initial=np.zeros((0, 2)),
        landmark_edges=np.zeros((0, 2), np.int64),
        landmark_measurements=np.zeros((0, 2)),
        landmark_information=np.zeros((0, 2, 2)),
        fixed=np.zeros(0, np.int64),
    )
    return problem, truth


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    return between_poses(np.repeat(poses[:1], poses.shape[0], axis=0), poses)


def test_objectives_vanish_on_noiseless_data_and_match_a_hand_computed_edge() -> None:
    problem, truth = synthetic_graph(0, noise=0.0)
    assert chi2(problem, truth) == pytest.approx(0.0, abs=1e-9)
    assert sesync_objective(problem, truth) == pytest.approx(0.0, abs=1e-9)
    # one edge, by hand: kappa 4 (1 - cos e) + tau |t_j - t_i - R_i t_ij|^2
    moved = truth.copy()
    moved[1] = moved[1] + np.array([0.1, -0.2, 0.05])
    kappa, tau = isotropic_weights(problem)
    expect = 0.0
    for e in (0, 1):
        i, j = problem.edges[e]
        m = problem.measurements[e]
        err = moved[j, 2] - moved[i, 2] - m[2]
        c, s = math.cos(moved[i, 2]), math.sin(moved[i, 2])
        r = moved[j, :2] - moved[i, :2] - np.array([c * m[0] - s * m[1], s * m[0] + c * m[1]])
        expect += kappa[e] * 4.0 * (1.0 - math.cos(err)) + tau[e] * float(r @ r)
    assert sesync_objective(problem, moved) == pytest.approx(expect, rel=1e-12)
    # tau = 2 / trace(inv(I_xy)): for diag(a, b) that is 2ab / (a + b)
    a, b = problem.information[0, 0, 0], problem.information[0, 1, 1]
    assert tau[0] == pytest.approx(2 * a * b / (a + b))
    assert chi2(problem, moved) > 0


def test_chordal_initialisation_is_exact_on_noiseless_data() -> None:
    problem, truth = synthetic_graph(1, noise=0.0)
    init = chordal_initialisation(problem)
    np.testing.assert_allclose(relative_to_first(init), relative_to_first(truth), atol=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("noise", ["g2o", "isotropic"])
def test_solve_pose_graph_beats_dead_reckoning(seed: int, noise: str) -> None:
    problem, truth = synthetic_graph(seed)
    est = solve_pose_graph(problem, BackendConfig(), noise=noise)  # type: ignore[arg-type]
    err_dead = np.linalg.norm(problem.initial_poses[:, :2] - truth[:, :2], axis=1).mean()
    err_est = np.linalg.norm(est.poses[:, :2] - truth[:, :2], axis=1).mean()
    assert err_est < 0.5 * err_dead
    assert est.stats["chi2"] < chi2(problem, problem.initial_poses)
    if noise == "isotropic":  # the objective optimised is F (to second order)
        assert est.stats["sesync_objective"] <= est.stats["initial_sesync_objective"] + 1e-9
    assert est.stamps.tolist() == problem.vertex_ids.tolist()
    assert np.all(np.linalg.eigvalsh(est.last_pose_covariance) > 0)


def test_solve_pose_graph_from_file_and_chordal_reach_the_same_optimum() -> None:
    problem, _ = synthetic_graph(4)
    a = solve_pose_graph(problem, init="chordal")
    b = solve_pose_graph(problem, init="file")
    assert a.stats["chi2"] == pytest.approx(b.stats["chi2"], rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "optimum"), [("CSAIL", 31.70), ("manhattan", 6432.0)])
def test_sesync_objective_is_within_half_a_percent_of_the_published_optimum(
    name: str, optimum: float
) -> None:
    problem = load_g2o(shared_data("g2o", f"{name}.g2o"))
    est = solve_pose_graph(problem, noise="isotropic")
    f = sesync_objective(problem, est.poses)
    assert f == pytest.approx(est.stats["sesync_objective"])
    assert abs(f - optimum) <= 0.005 * optimum, f
    # dead reckoning (spanning tree) is far worse: the bound is not vacuous
    assert sesync_objective(problem, problem.initial_poses) > 2.0 * optimum


def test_solve_pose_graph_handles_landmarks_and_fixed_poses(tmp_path: Path) -> None:
    lines = [
        "VERTEX_SE2 0 0 0 0",
        "VERTEX_SE2 1 1.1 0 0",
        "VERTEX_XY 5 0.9 1.1",
        "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 100",
        "EDGE_SE2_XY 0 5 1 1 100 0 100",
        "EDGE_SE2_XY 1 5 0 1 100 0 100",
        "FIX 0",
    ]
    path = tmp_path / "lm.g2o"
    path.write_text("\n".join(lines) + "\n")
    problem = load_g2o(path)
    est = solve_pose_graph(problem, init="file")
    np.testing.assert_allclose(est.poses[1], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(est.landmarks.state, [[1.0, 1.0]], atol=1e-6)
    assert est.stats["chi2"] == pytest.approx(0.0, abs=1e-8)
    assert np.all(np.linalg.eigvalsh(est.landmarks.covariance) > 0)
