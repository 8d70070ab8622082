"""The scan matcher's grid search gives the brute-force search's pairs bit for bit, and
the KD-tree's distances (its row too, except among readings at exactly equal distance,
where the brute force and the grid take the first row); ``MatchReference.nearest`` falls
back to the tree where the grid cannot answer."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar._icp_kernels import grid_build, grid_nearest, nearest
from perception.lidar.icp import GRID_MARGIN, MatchReference
from semslam.core.se2 import Pose2


def _grid(ref: np.ndarray, bound: float) -> tuple:  # type: ignore[type-arg]
    cell = bound * (1.0 + GRID_MARGIN) + 1e-12
    order, start, x0, y0, nx, ny = grid_build(ref, cell, 16 * ref.shape[0] + 4096)
    assert nx > 0
    return order, start, x0, y0, cell, nx, ny


def test_grid_pairs_equal_the_brute_force_and_the_tree() -> None:
    rng = np.random.default_rng(1)
    queries = ties = 0
    for trial in range(600):
        m, n = int(rng.integers(1, 600)), int(rng.integers(1, 300))
        ref = rng.uniform(-6, 6, (m, 2)) + rng.uniform(-50, 50, 2)
        q = ref[rng.integers(0, m, n)] + rng.normal(0, 0.3, (n, 2))
        q[: n // 10] += rng.uniform(-20, 20, (n // 10, 2))  # far from every reading
        quantised = trial % 3 == 0
        if quantised:  # equal distances and repeated readings
            ref, q = np.round(ref * 20) / 20, np.round(q * 20) / 20
        bound = float(rng.choice([0.5, 0.2, 1.3]))
        order, start, x0, y0, cell, nx, ny = _grid(ref, bound)
        dg, jg = grid_nearest(q, ref, order, start, x0, y0, cell, nx, ny, bound)
        db, jb = nearest(q, ref, bound)
        assert np.array_equal(dg, db) and np.array_equal(jg, jb)
        dt, jt = cKDTree(ref).query(q, distance_upper_bound=bound)
        assert np.array_equal(dg, dt)
        if not quantised:
            assert np.array_equal(jg, jt)
        else:
            ties += int((jg != jt).sum())
        queries += n
    assert queries > 50_000 and ties > 0  # the ties were met, and only there do rows differ


def test_queries_off_the_grid_or_not_finite_get_no_pair() -> None:
    ref = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.5]])
    order, start, x0, y0, cell, nx, ny = _grid(ref, 0.5)
    q = np.array([[1e12, 0.0], [-1e12, 1e12], [np.nan, 0.0], [0.0, np.inf], [0.3, 0.0]])
    d, j = grid_nearest(q, ref, order, start, x0, y0, cell, nx, ny, 0.5)
    assert np.array_equal(j, [3, 3, 3, 3, 0]) and np.isinf(d[:4]).all() and d[4] == 0.3


def test_a_grid_too_large_is_refused() -> None:
    ref = np.array([[0.0, 0.0], [1e7, 1e7]])
    assert grid_build(ref, 0.5, 16 * 2 + 4096)[4] == 0
    assert grid_build(np.zeros((0, 2)), 0.5, 4096)[4] == 0
    assert grid_build(ref, 0.0, 4096)[4] == 0


def test_match_reference_nearest_uses_the_tree_beyond_the_grid() -> None:
    rng = np.random.default_rng(3)
    cfg = LidarConfig()
    pts = rng.uniform(-5, 5, (400, 2))
    ref = MatchReference(0, pts, np.zeros_like(pts), cfg)
    q = pts + rng.normal(0, 0.4, pts.shape)
    bound = float(cfg.icp.max_correspondence)
    for b in (bound, 2.5 * bound):  # the second is wider than the grid's cells: the tree
        d, j = ref.nearest(q, b)
        dt, jt = cKDTree(pts).query(q, distance_upper_bound=b)
        assert np.array_equal(d, dt) and np.array_equal(j, jt)
    far = MatchReference(0, np.array([[0.0, 0.0], [1e7, 0.0]]), np.zeros((2, 2)), cfg)
    assert far.grid is None
    d, j = far.nearest(np.array([[0.1, 0.0]]), bound)
    assert j.tolist() == [0] and d[0] == 0.1


def test_matches_from_the_grid_equal_the_brute_force_and_tree_matches() -> None:
    """``match_to_reference`` gives the same match, bit for bit, whether its pairs come
    from the grid or (the grid taken away) from the brute force or the KD-tree."""
    import math

    from perception.lidar import icp
    from tests.perception.scenes import random_pose, random_scene, simulate_scan

    seen = {"brute": 0, "tree": 0}
    for seed in range(12):
        rng = np.random.default_rng(900 + seed)
        scene, _ = random_scene(rng)
        for k in range(3):
            world_from_a = random_pose(scene, rng, clearance=1.0)
            h = rng.uniform(-0.6, 0.6)
            a_from_b = Pose2(0.3 * math.cos(h), 0.3 * math.sin(h), rng.uniform(-0.15, 0.15))
            scan_a, _ = simulate_scan(scene, world_from_a, rng, stamp=2 * k)
            scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=2 * k + 1)
            ref = icp.match_reference(scan_a)
            assert ref.grid is not None
            got = icp.match_to_reference(ref, scan_b, Pose2())
            plain = icp.match_reference(scan_a)
            plain.__dict__["grid"] = None  # the cached grid taken away: the old paths
            for limit in (10**9, 0):  # brute force, then the KD-tree
                saved = icp.BRUTE_FORCE_PAIRS
                icp.BRUTE_FORCE_PAIRS = limit
                try:
                    want = icp.match_to_reference(plain, scan_b, Pose2())
                finally:
                    icp.BRUTE_FORCE_PAIRS = saved
                seen["tree" if limit == 0 else "brute"] += 1
                assert got.a_from_b.as_array().tobytes() == want.a_from_b.as_array().tobytes()
                assert np.array_equal(got.covariance, want.covariance)
                assert (got.score, got.converged) == (want.score, want.converged)
    assert seen["brute"] > 0 and seen["tree"] > 0
