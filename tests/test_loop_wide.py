"""The wide loop verifier: a correlative search of submaps over the pose uncertainty closes
loops whose guess is beyond ICP's reach, and refuses places that only look alike."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest

from mapping.backend import Backend
from perception.config import LidarConfig, WideLoopConfig
from semslam.config import LoopClosureConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.loops import LoopCloser
from tests.test_loops import _Recorder

ANGLES = math.radians(1.0) * np.arange(360) - math.pi
#: trunks (x, y, radius) of a small park around the route y = 0
TREES = np.array(
    [
        [0.5, 2.1, 0.25],
        [2.2, -1.8, 0.2],
        [3.1, 2.6, 0.3],
        [4.6, -1.3, 0.25],
        [5.9, 1.7, 0.2],
        [7.4, -2.4, 0.3],
        [8.8, 1.2, 0.25],
        [10.3, -1.6, 0.2],
        [11.2, 2.4, 0.3],
        [-1.2, -2.2, 0.25],
    ]
)


#: position variance the synthetic marginals grow by per keyframe (m^2): 3.5 m at 70
VAR = 0.175
#: a long double row of equal trunks 2 m apart: every place along it looks like the next
ROW = np.array([[x, side, 0.2] for x in np.arange(-20.0, 30.0, 2.0) for side in (-1.8, 2.1)])


def _ranges(pose: np.ndarray, rng: np.random.Generator, trees: np.ndarray = TREES) -> np.ndarray:
    """A 6 m, 360-beam scan of the trunks from ``pose`` (1 cm noise, misses are inf)."""
    a = pose[2] + ANGLES
    d = np.stack([np.cos(a), np.sin(a)], axis=1)
    rel = trees[:, :2] - pose[:2]
    along = d @ rel.T  # (beams, trees)
    off2 = np.sum(rel * rel, axis=1)[None, :] - along**2
    inside = trees[:, 2][None, :] ** 2 - off2
    hit = np.where((inside > 0) & (along > 0), along - np.sqrt(np.maximum(inside, 0.0)), np.inf)
    r = hit.min(axis=1)
    r = np.where(r < 6.0, r + rng.normal(0.0, 0.01, r.shape), np.inf)
    return r


def _out_and_back(
    drift: Pose2,
    wide: WideLoopConfig,
    var_per_keyframe: float | None = None,
    trees: np.ndarray = TREES,
) -> tuple[LoopCloser, np.ndarray]:
    """Keyframes 0.2 m apart out along y = 0 (heading +x) and back along y = 0.3
    (heading -x), 40 each; the way back's estimate carries a rigid ``drift``. With
    ``var_per_keyframe`` each keyframe comes with a marginal covariance whose position
    variance grows by that much (m^2) per keyframe, as dead reckoning's does."""
    rng = np.random.default_rng(7)
    out = [np.array([0.2 * k, 0.0, 0.0]) for k in range(40)]
    back = [np.array([7.8 - 0.2 * k, 0.3, math.pi]) for k in range(40)]
    poses = np.array(out + back)
    loops = LoopCloser(LoopClosureConfig(), LidarConfig(), wide=wide)
    for k, pose in enumerate(poses):
        ranges = _ranges(pose, rng, trees)
        scan = LidarScan(10 * k, -math.pi, math.radians(1.0), ranges, 0.1, 6.0)
        cov = None
        if var_per_keyframe is not None:
            var = var_per_keyframe * k
            cov = np.diag([var, var, 0.01 * var])
        loops.add_keyframe(pose, scan, cov)
    estimate = [drift.compose(Pose2.from_array(p)).as_array() for p in poses[40:]]
    loops.refresh(np.vstack([poses[:40], np.array(estimate)]))
    return loops, poses


def _close(loops: LoopCloser, j: int, k: int) -> list[tuple[int, int, RelativePoseMeasurement]]:
    recorder = _Recorder()
    loops.try_close(cast(Backend, recorder), j, k)
    return recorder.added


def test_a_loop_a_metre_off_the_guess_closes_by_the_wide_search_only() -> None:
    drift = Pose2(0.9, -0.6, 0.06)
    loops, poses = _out_and_back(drift, WideLoopConfig(enabled=False))
    guess = Pose2.from_array(loops.poses[10]).between(Pose2.from_array(loops.poses[69]))
    truth = Pose2.from_array(poses[10]).between(Pose2.from_array(poses[69]))
    off = truth.between(guess)
    assert math.hypot(off.x, off.y) > 1.0  # twice ICP's correspondence reach
    assert _close(loops, 10, 69) == []
    loops, _ = _out_and_back(drift, WideLoopConfig(enabled=True))
    added = _close(loops, 10, 69)
    assert len(added) == 1 and loops.wide_accepted == 1
    err = truth.between(added[0][2].a_from_b)
    assert math.hypot(err.x, err.y) < 0.05 and abs(err.theta) < 0.01
    # its covariance carries the submaps' own error, not only the matcher's centimetre
    assert added[0][2].covariance[0, 0] >= 0.05**2


def test_a_revisit_estimated_at_another_place_is_refused() -> None:
    # the way back's estimate lies 3 m further along: keyframe 54 (truly at x = 5) is
    # estimated next to keyframe 10 (x = 2); the truth is outside the search window
    loops, _ = _out_and_back(Pose2(-3.0, 0.0, 0.0), WideLoopConfig(enabled=True))
    for j, k in [(10, 54), (15, 49), (20, 44)]:
        assert _close(loops, j, k) == []
    assert loops.wide_attempts == 3 and loops.wide_accepted == 0


def test_the_search_window_follows_the_growth_of_the_pose_uncertainty() -> None:
    wide = WideLoopConfig()
    loops = LoopCloser(LoopClosureConfig(), LidarConfig(), wide=wide)
    scan = LidarScan(0, -math.pi, math.radians(1.0), np.full(360, 3.0), 0.1, 6.0)
    for sd in [0.01, 0.3, 3.0]:
        loops.add_keyframe(np.zeros(3), scan, np.diag([sd**2, (0.5 * sd) ** 2, (0.1 * sd) ** 2]))
    loops.add_keyframe(np.zeros(3), scan)  # no covariance given
    xy, theta = loops.search_window(0, 1)
    assert xy == pytest.approx(wide.n_sigma * math.sqrt(0.3**2 - 0.01**2))
    assert theta == wide.min_window_theta  # 3 x 0.03 rad is below the floor
    assert loops.search_window(0, 2) == (wide.max_window_xy, wide.max_window_theta)
    assert loops.search_window(0, 3) == (wide.window_xy, wide.window_theta)


def test_a_revisit_beyond_the_search_radius_is_found_by_its_uncertainty_and_closed() -> None:
    # the way back is estimated 4.2 m to the side of the way out: no old keyframe lies
    # within the 3 m search radius, but within 3 sigma of the relative position
    drift = Pose2(0.0, 4.2, 0.0)
    default = WideLoopConfig(enabled=True)  # no candidates beyond the radius by default
    assert _out_and_back(drift, default, var_per_keyframe=VAR)[0].proximity_candidate(70) is None
    wide = WideLoopConfig(enabled=True, max_window_far_xy=8.0)
    loops, _ = _out_and_back(drift, wide)  # no covariances: the fixed radius only
    assert loops.proximity_candidate(70) is None
    loops, poses = _out_and_back(drift, wide, var_per_keyframe=VAR)
    j = loops.proximity_candidate(70)
    assert j is not None and j <= 70 - loops.config.min_separation
    guess = Pose2.from_array(loops.poses[j]).between(Pose2.from_array(loops.poses[70]))
    truth = Pose2.from_array(poses[j]).between(Pose2.from_array(poses[70]))
    off = truth.between(guess)
    assert math.hypot(off.x, off.y) > 3.0
    added = _close(loops, j, 70)
    assert len(added) == 1 and loops.wide_accepted == 1
    err = truth.between(added[0][2].a_from_b)
    assert math.hypot(err.x, err.y) < 0.1 and abs(err.theta) < 0.02


def test_a_row_of_look_alike_trunks_one_tree_off_gives_no_loop() -> None:
    # the estimate of the way back is half a tree spacing (1 m) along the row: the true
    # place and the place one tree on are as near the guess and look the same to any
    # match within the window the uncertainty allows
    wide = WideLoopConfig(enabled=True, max_window_xy=8.0)
    loops, poses = _out_and_back(Pose2(1.0, 0.0, 0.0), wide, var_per_keyframe=VAR, trees=ROW)
    for k in (55, 60, 65, 70):
        j = loops.proximity_candidate(k)
        assert j is not None
        for _j, _k, m in _close(loops, j, k):
            truth = Pose2.from_array(poses[j]).between(Pose2.from_array(poses[k]))
            err = truth.between(m.a_from_b)
            assert math.hypot(err.x, err.y) <= 0.5 and abs(err.theta) <= 0.2
    assert loops.wide_attempts == 4
    assert loops.wide_rejections.get("ambiguous", 0) >= 1
