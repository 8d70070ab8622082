"""The scan matcher's compiled paths: the brute-force pairs are the KD-tree's, the
compiled iterations give the KD-tree loop's match bit for bit, and a prepared scan
passed in gives the same results as the scan prepared inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar import extract_landmarks, icp, prepare_scan
from perception.lidar._icp_kernels import nearest
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from tests.perception.scenes import random_pose, random_scene, simulate_scan


@pytest.mark.parametrize("bound", [0.2, 0.5, math.inf])
def test_brute_force_pairs_are_the_kd_trees(bound: float) -> None:
    rng = np.random.default_rng(7)
    for m, n in [(3, 5), (40, 25), (300, 200)]:
        ref = rng.uniform(-6.0, 6.0, (m, 2))
        q = rng.uniform(-6.0, 6.0, (n, 2))
        d_tree, j_tree = cKDTree(ref).query(q, distance_upper_bound=bound)
        d, j = nearest(q, ref, bound)
        np.testing.assert_array_equal(d, d_tree)
        np.testing.assert_array_equal(j, j_tree)
        assert (j == m).sum() == np.isinf(d).sum()


def _pairs(seed: int, count: int) -> list[tuple[icp.MatchReference, LidarScan, Pose2]]:
    rng = np.random.default_rng(seed)
    scene, _ = random_scene(rng)
    cfg = LidarConfig()
    out = []
    for k in range(count):
        world_from_a = random_pose(scene, rng, clearance=1.0)
        a_from_b = Pose2(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
        scan_a, _ = simulate_scan(scene, world_from_a, rng, stamp=2 * k)
        scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=2 * k + 1)
        guess = Pose2(
            a_from_b.x + rng.normal(0, 0.05),
            a_from_b.y + rng.normal(0, 0.05),
            a_from_b.theta + rng.normal(0, 0.02),
        )
        out.append((icp.match_reference(scan_a, cfg), scan_b, guess))
    return out


def _same(a: RelativePoseMeasurement, b: RelativePoseMeasurement) -> bool:
    return bool(
        np.array_equal(a.a_from_b.as_array(), b.a_from_b.as_array())
        and np.array_equal(a.covariance, b.covariance)
        and a.score == b.score
        and a.converged == b.converged
    )


def test_compiled_iterations_match_the_kd_tree_loop_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pairs = _pairs(31, 12) + _pairs(32, 12)
    monkeypatch.setattr(icp, "BRUTE_FORCE_PAIRS", 10**9)  # every match by brute force
    brute = [icp.match_to_reference(ref, scan, guess) for ref, scan, guess in pairs]
    monkeypatch.setattr(icp, "BRUTE_FORCE_PAIRS", 0)
    tree = [icp.match_to_reference(ref, scan, guess) for ref, scan, guess in pairs]
    assert sum(m.converged for m in tree) >= len(pairs) // 2
    for a, b in zip(brute, tree, strict=True):
        assert _same(a, b)


def test_a_prepared_scan_gives_the_same_results() -> None:
    cfg = LidarConfig()
    for ref, scan, guess in _pairs(33, 6):
        prep = prepare_scan(scan)
        assert _same(
            icp.match_to_reference(ref, scan, guess),
            icp.match_to_reference(ref, scan, guess, prep),
        )
        r1 = icp.match_reference(scan, cfg)
        r2 = icp.match_reference(scan, cfg, prep)
        np.testing.assert_array_equal(r1.points, r2.points)
        np.testing.assert_array_equal(r1.normals, r2.normals)
        o1 = extract_landmarks(scan, cfg)
        o2 = extract_landmarks(scan, cfg, prep)
        np.testing.assert_array_equal(o1.points.range, o2.points.range)
        np.testing.assert_array_equal(o1.lines.rho, o2.lines.rho)
