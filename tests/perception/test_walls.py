"""Walls: RANSAC lines against the analytic scenes' ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.config import LidarConfig, RansacConfig
from perception.lidar import extract_landmarks
from perception.lidar.walls import fit_line_tls
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2, wrap
from tests.perception.scenes import Scene, random_pose, random_scene, simulate_scan
from tests.perception.scoring import score_walls

SEEDS = range(8)
POSES_PER_SEED = 4


def test_fit_line_tls_recovers_an_exact_line_in_hesse_form() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        rho, alpha = rng.uniform(0.1, 5.0), rng.uniform(-math.pi, math.pi)
        n = np.array([math.cos(alpha), math.sin(alpha)])
        t = rng.uniform(-3, 3, size=12)
        pts = rho * n + t[:, None] * np.array([-n[1], n[0]])
        r, a = fit_line_tls(pts)
        assert r >= 0
        assert abs(r - rho) < 1e-9
        assert abs(wrap(a - alpha)) < 1e-9


def test_walls_meet_recall_precision_and_accuracy_bounds_over_seeds() -> None:
    """Walls >= 1 m visible with >= 15 returns: recall, precision >= 0.95, rho <= 3 cm, alpha <= 1 deg.

    The errors are those of each wall's longest segment; every segment's errors are also
    checked against its own covariance (normalised errors).
    """
    cfg = LidarConfig()
    eligible = found = detections = true_det = 0
    rho_err: list[float] = []
    alpha_err: list[float] = []
    z: list[float] = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        scene, _ = random_scene(rng)
        for k in range(POSES_PER_SEED):
            pose = random_pose(scene, rng)
            scan, truth = simulate_scan(scene, pose, rng, stamp=k)
            obs = extract_landmarks(scan, cfg)
            s = score_walls(scene, truth, scan, obs, pose, min_hits=15, min_length=1.0)
            eligible += s.eligible
            found += s.found
            detections += s.detections
            true_det += s.true_detections
            rho_err += s.rho_errors
            alpha_err += s.alpha_errors
            z += s.rho_z + s.alpha_z
    assert eligible >= 80
    assert found / eligible >= 0.95
    assert true_det / detections >= 0.95
    # each wall's longest segment. Hesse rho of a short wall seen far from its foot point
    # inherits the angle error times that lever arm: a 1 m wall at 4 m with 20 returns has
    # sigma_rho ~ 2.5 cm, so the bound holds for 95% of walls and the worst stays < 5 cm.
    assert np.percentile(rho_err, 95) <= 0.03
    assert max(rho_err) <= 0.05
    assert math.degrees(max(alpha_err)) <= 1.0
    # every segment, short occluded fragments included, within its reported sigma
    assert np.percentile(z, 95) <= 3.0
    assert max(z) <= 5.0


def test_wall_observations_are_in_the_robot_frame_whatever_the_mount() -> None:
    """A rotated, offset lidar gives the same robot-frame walls as a centred one."""
    scene = Scene(
        walls=np.array([[[3.0, -4.0], [3.0, 4.0]], [[-4.0, 2.5], [4.0, 2.5]]]),
        circles=np.zeros((0, 3)),
    )
    for seed in range(5):
        rng = np.random.default_rng(seed)
        mount = Pose2(
            rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(-math.pi, math.pi)
        )
        scan, _ = simulate_scan(scene, Pose2(), rng, robot_from_lidar=mount)
        lines = extract_landmarks(scan).lines
        for rho, alpha in ((3.0, 0.0), (2.5, math.pi / 2)):
            d = [
                abs(r - rho) + abs(wrap(a - alpha))
                for r, a in zip(lines.rho, lines.alpha, strict=True)
            ]
            assert min(d) < 0.03


def test_line_covariance_is_positive_definite_and_shrinks_with_more_returns() -> None:
    scene = Scene(walls=np.array([[[2.0, -3.0], [2.0, 3.0]]]), circles=np.zeros((0, 3)))
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scan, _ = simulate_scan(scene, Pose2(), rng)
        near = extract_landmarks(scan).lines
        scan_far, _ = simulate_scan(scene, Pose2(-2.0, 0.0, 0.0), rng)
        far = extract_landmarks(scan_far).lines
        assert len(near) == 1 and len(far) == 1
        for cov in (near.covariance[0], far.covariance[0]):
            assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert near.covariance[0, 1, 1] < far.covariance[0, 1, 1]


def test_segments_split_at_doorways_and_endpoints_match_the_wall() -> None:
    """Two collinear walls with a 1 m doorway give two segments with the true endpoints."""
    scene = Scene(
        walls=np.array([[[2.0, -3.0], [2.0, -0.5]], [[2.0, 0.5], [2.0, 3.0]]]),
        circles=np.zeros((0, 3)),
    )
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scan, _ = simulate_scan(scene, Pose2(), rng, robot_from_lidar=Pose2())
        lines = extract_landmarks(scan).lines
        assert len(lines) == 2
        ys = np.sort(lines.endpoints[:, :, 1], axis=1)
        ys = ys[np.argsort(ys[:, 0])]
        # the extreme beams land within one beam spacing (~ 5 cm at 3 m) of the true ends
        assert np.allclose(ys, [[-3.0, -0.5], [0.5, 3.0]], atol=0.12)


def test_extraction_is_reproducible_and_depends_on_the_seed_only_through_sampling() -> None:
    rng = np.random.default_rng(3)
    scene, _ = random_scene(rng)
    scan, _ = simulate_scan(scene, random_pose(scene, rng), rng, stamp=17)
    a = extract_landmarks(scan)
    b = extract_landmarks(scan)
    assert np.array_equal(a.lines.rho, b.lines.rho)
    assert np.array_equal(a.points.range, b.points.range)
    c = extract_landmarks(scan, LidarConfig(seed=99))
    # another sampler seed finds the same walls (maybe in another order)
    assert len(c.lines) == len(a.lines)
    assert np.allclose(np.sort(c.lines.rho), np.sort(a.lines.rho), atol=0.01)


@pytest.mark.parametrize("consensus", [5, 40])
def test_consensus_parameter_controls_which_walls_are_reported(consensus: int) -> None:
    """A 1.5 m wall at 3 m gets ~28 returns: found with C=5, not with C=40."""
    scene = Scene(walls=np.array([[[3.0, -0.75], [3.0, 0.75]]]), circles=np.zeros((0, 3)))
    cfg = LidarConfig(ransac=RansacConfig(consensus=consensus))
    hits = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scan, truth = simulate_scan(scene, Pose2(), rng, robot_from_lidar=Pose2())
        assert LidarScan is type(scan)
        hits += len(extract_landmarks(scan, cfg).lines)
        assert int(np.sum(truth.kind == 1)) < 40
    assert hits == (5 if consensus == 5 else 0)
