"""run_planar: a GTSAM planar-SLAM file (written here) through both GTSAM back-ends; and
run_planar_auto: such a file with its identities removed, its odometry biased beyond its
noise model."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph import run_planar
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.io import PlanarSlamProblem, load_gtsam_planar
from semslam.config import SemslamConfig
from semslam.core.progress import no_progress
from semslam.core.se2 import between_poses, wrap_angle
from semslam.evaluation import association_scores
from semslam.graph_inputs import _association_pass, odometry_drift_scale, run_planar_auto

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


def test_run_planar_takes_the_files_odometry_model_even_with_scale_and_bias_configured(
    tmp_path: Path,
) -> None:
    """A planar file brings its own odometry noise model: the graph's odometry-bias and
    distance-scale variables stay out even when the config turns them on, so the solution
    is the one of the file's own factors."""
    path, _truth, _trees = planar_file(tmp_path, 0)
    problem = load_gtsam_planar(path)
    plain = BackendConfig()
    graph = dataclasses.replace(plain.graph, odometry_bias=True, odometry_scale=True)
    configured = dataclasses.replace(plain, graph=graph)
    a = run_planar(problem, Isam2Backend(plain))
    b = run_planar(problem, Isam2Backend(configured))
    assert "odometry_distance_scale" not in b.stats
    assert "odometry_heading_bias_rad_per_m" not in b.stats
    assert b.stats["graph_error"] == pytest.approx(a.stats["graph_error"], rel=1e-9)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)


def biased_loops(tmp_path: Path, seed: int, bias: float) -> tuple[PlanarSlamProblem, np.ndarray]:
    """Two laps of a 12 m circle among 30 trees, in GTSAM's planar format with Victoria
    Park's odometry noise model (0.002 rad per step): the turns the file reports carry a
    bias of ``bias * sin(2 pi k / 80)`` rad per step on top, which the model leaves out
    (the robot's odometry heading bias drifting, as Victoria Park's does). Sightings of
    the trees ahead within 8 m, every second pose, 0.2 m noise. Returns the problem and
    the true poses."""
    rng = np.random.default_rng(seed)
    step, radius = 0.5, 12.0
    n = int(2 * 2 * math.pi * radius / step)
    t = np.arange(n) * step / radius
    truth = np.stack([radius * np.sin(t), radius * (1 - np.cos(t)), wrap_angle(t)], axis=1)
    trees: list[np.ndarray] = []
    while len(trees) < 30:
        a, r = rng.uniform(0, 2 * math.pi), rng.uniform(4.0, 20.0)
        centre = np.array([r * math.sin(a), radius - r * math.cos(a)])
        if all(np.hypot(*(centre - o)) > 5.0 for o in trees):
            trees.append(centre)
    lines = []
    for k in range(n - 1):
        m = between_poses(truth[k], truth[k + 1])[0] + rng.normal(size=3) * [0.01, 0.002, 0.002]
        m[2] += bias * math.sin(2 * math.pi * k / 80)
        lines.append(f"ODOMETRY {k} {k + 1} {m[0]} {m[1]} {m[2]} 0.0001 0 0 4e-6 0 4e-6")
    for k in range(0, n, 2):
        c, s = math.cos(truth[k, 2]), math.sin(truth[k, 2])
        for j, tree in enumerate(trees):
            d = tree - truth[k, :2]
            local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            if np.hypot(*local) < 8.0 and local[0] > 0:
                z = local + rng.normal(size=2) * 0.2
                lines.append(f"LANDMARK {k} {n + j} {z[0]} {z[1]} 0.04 0 0.04")
    path = tmp_path / "loops.txt"
    path.write_text("\n".join(lines) + "\n")
    return load_gtsam_planar(path), truth


def test_odometry_drift_scale_finds_a_bias_the_noise_model_leaves_out(tmp_path: Path) -> None:
    honest, truth = biased_loops(tmp_path, 1, 0.0)
    assert odometry_drift_scale(honest, truth) < 2.0
    biased, truth = biased_loops(tmp_path, 1, 0.01)
    assert odometry_drift_scale(biased, truth) > 50.0
    # an estimate that is the odometry itself shows no drift
    assert odometry_drift_scale(biased, biased.initial_poses) == pytest.approx(1.0)


def test_automatic_association_widens_the_odometry_to_the_drift_and_finds_the_revisits(
    tmp_path: Path,
) -> None:
    # 1.8 s CPU. Against the file's own odometry model one pass gives half the sightings
    # of a revisited tree to a second landmark (recall 0.51); the pass repeated with the
    # odometry covariance widened to the drift that pass's estimate shows finds them
    problem, truth = biased_loops(tmp_path, 1, 0.01)
    config = SemslamConfig()
    one, _ = _association_pass(problem, config, 1.0, no_progress)
    _, recall_one = association_scores(one.sighting_ids(), problem.sighting_landmark)
    est, scores = run_planar_auto(problem, config, no_progress)
    assert recall_one is not None and recall_one < 0.8
    passes, scale = scores["association_passes"], scores["association_odometry_scale"]
    assert passes is not None and passes >= 2
    assert scale is not None and scale > 10.0
    precision, recall = scores["association_precision"], scores["association_recall"]
    assert precision is not None and recall is not None
    assert precision >= 0.99 and recall >= 0.95, scores
    assert 30 <= len(est.landmarks) <= 33
    # the map is as good as the one solved with the file's identities (the odometry's
    # bias bends both between the trees)
    known = run_planar(problem, Isam2Backend(BackendConfig()))
    err, err_known = (np.linalg.norm(e.poses[:, :2] - truth[:, :2], axis=1) for e in (est, known))
    assert err.mean() < 1.1 * err_known.mean() + 0.02, (err.mean(), err_known.mean())


def test_automatic_association_keeps_an_honest_odometry_model_as_it_is(tmp_path: Path) -> None:
    problem, _ = biased_loops(tmp_path, 1, 0.0)
    _, scores = run_planar_auto(problem, SemslamConfig(), no_progress)
    assert scores["association_passes"] == 1
    assert scores["association_odometry_scale"] == 1.0
    assert scores["association_recall"] is not None and scores["association_recall"] >= 0.95


def test_automatic_association_scores_the_map_of_a_backend_that_associates_itself(
    tmp_path: Path,
) -> None:
    # FastSLAM takes the passes' labels as identities and prunes landmarks seen fewer
    # than twice: the scores are of its best particle's map, not of the labels
    problem, _ = biased_loops(tmp_path, 1, 0.01)
    config = SemslamConfig()
    config = dataclasses.replace(
        config, backend=dataclasses.replace(config.backend, name="fastslam")
    )
    est, scores = run_planar_auto(problem, config, no_progress)
    precision, recall = scores["association_precision"], scores["association_recall"]
    assert precision is not None and recall is not None
    assert precision >= 0.99 and recall >= 0.95, scores
    assert len(est.landmarks) <= 33
