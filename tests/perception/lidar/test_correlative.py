"""Correlative scan matching: exact branch and bound over a wide window, and a runner-up
that tells a unique match from an ambiguous one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.config import CorrelativeConfig
from perception.lidar.correlative import _branch_and_bound, correlative_match, likelihood_grid
from semslam.core.se2 import Pose2


def _segment(a: tuple[float, float], b: tuple[float, float], step: float = 0.05) -> np.ndarray:
    n = max(int(math.hypot(b[0] - a[0], b[1] - a[1]) / step), 1) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(a) + t * (np.asarray(b) - np.asarray(a))


def _posts(centres: np.ndarray, radius: float = 0.2, n: int = 12) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    ring = radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.concatenate([c + ring for c in centres])


def _scene() -> np.ndarray:
    """An irregular room corner (two walls) and five posts: one pose fits it."""
    walls = np.concatenate(
        [_segment((-4.0, -3.0), (5.0, -3.0)), _segment((-4.0, -3.0), (-4.0, 4.0))]
    )
    posts = _posts(np.array([[1.0, 1.0], [2.5, -1.0], [-1.5, 2.0], [3.0, 2.5], [-2.0, -1.5]]))
    return np.concatenate([walls, posts])


def test_it_finds_a_pose_three_times_beyond_icps_reach() -> None:
    rng = np.random.default_rng(0)
    ref = _scene()
    truth = Pose2(1.4, -0.9, 0.3)
    # what the second scan sees, in its own frame, with 1 cm of noise
    pts = truth.inverse().transform_points(ref[::2]) + rng.normal(0.0, 0.01, (ref[::2].shape[0], 2))
    found = correlative_match(ref, pts, Pose2.identity(), 2.0, 0.4)
    assert found is not None
    err = truth.between(found.pose)
    assert math.hypot(err.x, err.y) < 0.05 and abs(err.theta) < 0.01
    assert found.score > 0.8 and found.overlap > 0.9
    # the scene has one fit: the best pose away from it scores far lower
    assert found.runner_up < 0.6 * found.score


def test_a_corridor_gives_a_runner_up_as_good_as_the_best() -> None:
    walls = np.concatenate(
        [_segment((-10.0, -1.0), (10.0, -1.0)), _segment((-10.0, 1.0), (10.0, 1.0))]
    )
    seen = walls[np.abs(walls[:, 0]) < 3.0]
    pts = Pose2(0.8, 0.0, 0.0).inverse().transform_points(seen)
    found = correlative_match(walls, pts, Pose2.identity(), 1.5, 0.2)
    assert found is not None
    # sliding along the corridor fits as well: no unique match
    assert found.runner_up > 0.95 * found.score


def test_branch_and_bound_finds_the_best_score_of_every_pose_in_the_window() -> None:
    rng = np.random.default_rng(4)
    ref = rng.uniform(-3.0, 3.0, (60, 2))
    pts = rng.uniform(-3.0, 3.0, (40, 2))
    grid = likelihood_grid(ref, 0.1, 0.15, 3)
    thetas = np.linspace(-0.3, 0.3, 7)
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    x = c * pts[None, :, 0] - s * pts[None, :, 1]
    y = s * pts[None, :, 0] + c * pts[None, :, 1]
    cells = np.empty((7, 40, 2), np.int32)
    cells[..., 0] = np.rint((x - grid.origin[0]) / 0.1)
    cells[..., 1] = np.rint((y - grid.origin[1]) / 0.1)
    window = 9
    base = grid.levels[0]
    best = 0.0
    for t in range(7):
        for ox in range(-window, window + 1):
            for oy in range(-window, window + 1):
                cc, rr = cells[t, :, 0] + ox, cells[t, :, 1] + oy
                ok = (rr >= 0) & (rr < base.shape[0]) & (cc >= 0) & (cc < base.shape[1])
                best = max(best, float(base[rr[ok], cc[ok]].sum()) / 40)
    none = np.array([-1, 0, 0, -1, 0], np.int64)
    score, t_best, _ox, _oy, nodes = _branch_and_bound(grid.levels, cells, window, 0.0, none)
    assert t_best >= 0
    assert score == pytest.approx(best, abs=1e-6)
    # and it got there scoring fewer nodes than the 7 x 19 x 19 poses
    assert nodes < 7 * 19 * 19


def test_empty_point_sets_give_no_match() -> None:
    assert correlative_match(np.zeros((0, 2)), np.ones((5, 2)), Pose2.identity(), 1.0, 0.1) is None
    assert correlative_match(np.ones((5, 2)), np.zeros((0, 2)), Pose2.identity(), 1.0, 0.1) is None


def test_a_bad_configuration_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="resolution and sigma must be > 0"):
        CorrelativeConfig(resolution=0.0)
