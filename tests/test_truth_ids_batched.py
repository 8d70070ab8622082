"""``line_truth_ids`` takes every line of a scan against every wall at once; it gives the
ids of the one-line-at-a-time form it replaced (kept here as the reference), on walls
with doors (collinear pieces), near misses at the gates and lines seen from anywhere."""

from __future__ import annotations

import numpy as np

from semslam.core.observations import LandmarkKind, LineObservations
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.truth import LandmarkTable
from semslam.truth_ids import (
    LINE_GATE_ALPHA_RAD,
    LINE_GATE_RHO_M,
    collinear_wall_ids,
    line_truth_ids,
)


def _line_truth_ids_one_by_one(
    true_pose: Pose2, lines: LineObservations, truth: LandmarkTable
) -> np.ndarray:
    out = np.full(len(lines), -1, np.int64)
    walls = np.flatnonzero(truth.kind == int(LandmarkKind.LINE))
    if len(lines) == 0 or walls.size == 0:
        return out
    a, b = truth.xy[walls], truth.xy2[walls]
    canonical = collinear_wall_ids(truth)
    for i in range(len(lines)):
        ends = true_pose.transform_points(lines.endpoints[i])
        mid = ends.mean(axis=0)
        direction = ends[1] - ends[0]
        obs_angle = np.arctan2(direction[1], direction[0])
        wall_dir = b - a
        wall_len = np.maximum(np.linalg.norm(wall_dir, axis=1), 1e-9)
        u = wall_dir / wall_len[:, None]
        rel = mid - a
        perp = np.abs(rel[:, 0] * u[:, 1] - rel[:, 1] * u[:, 0])
        along = rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]
        ang = np.abs(wrap_angle(2 * (obs_angle - np.arctan2(u[:, 1], u[:, 0])))) / 2
        ok = (
            (perp <= LINE_GATE_RHO_M)
            & (ang <= LINE_GATE_ALPHA_RAD)
            & (along > -0.5)
            & (along < wall_len + 0.5)
        )
        if ok.any():
            j = np.flatnonzero(ok)[np.argmin(perp[ok])]
            out[i] = canonical[walls[j]]
    return out


def _table(rng: np.random.Generator, n_walls: int) -> LandmarkTable:
    start = rng.uniform(-10, 10, (n_walls, 2))
    heading = rng.choice([0.0, np.pi / 2, rng.uniform(-np.pi, np.pi)], n_walls)
    length = rng.uniform(0.3, 8.0, n_walls)
    end = start + length[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    # doors: the second half of some walls continues the first one's line
    door = rng.random(n_walls) < 0.3
    end2 = end + 1.0 * (end - start) / length[:, None]
    xy = np.concatenate([start, end[door] + 0.5 * (end2[door] - end[door])])
    xy2 = np.concatenate([end, end2[door]])
    n = xy.shape[0]
    kind = np.full(n + 3, int(LandmarkKind.LINE), np.int8)
    kind[n:] = int(LandmarkKind.CYLINDER)
    pts = rng.uniform(-10, 10, (3, 2))
    return LandmarkTable(
        ids=np.arange(n + 3) * 3 + 1,
        kind=kind,
        cls=np.zeros(n + 3, np.int16),
        xy=np.concatenate([xy, pts]),
        xy2=np.concatenate([xy2, pts]),
        radius=np.concatenate([np.zeros(n), np.full(3, 0.2)]),
        height=np.ones(n + 3),
    )


def _seen_lines(
    rng: np.random.Generator, table: LandmarkTable, pose: Pose2, n: int
) -> LineObservations:
    walls = np.flatnonzero(table.kind == int(LandmarkKind.LINE))
    pick = rng.choice(walls, n)
    t = np.sort(rng.uniform(-0.2, 1.2, (n, 2)), axis=1)
    a, b = table.xy[pick], table.xy2[pick]
    world = a[:, None, :] + t[..., None] * (b - a)[:, None, :]
    # offsets around the gates: inside, at and beyond 0.3 m / 5 degrees
    world += rng.normal(0, 0.15, (n, 1, 2)) + rng.normal(0, 0.05, (n, 2, 2))
    world[rng.random(n) < 0.2] = rng.uniform(-12, 12, (1, 2, 2))
    robot = np.stack([pose.inverse().transform_points(w) for w in world])
    rho = rng.uniform(0, 5, n)
    alpha = rng.uniform(-np.pi, np.pi, n)
    return LineObservations(rho, alpha, robot, np.tile(np.eye(2) * 1e-4, (n, 1, 1)))


def test_all_lines_at_once_give_the_one_by_one_ids() -> None:
    rng = np.random.default_rng(11)
    hits = 0
    for _ in range(300):
        table = _table(rng, int(rng.integers(1, 30)))
        pose = Pose2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        lines = _seen_lines(rng, table, pose, int(rng.integers(1, 20)))
        want = _line_truth_ids_one_by_one(pose, lines, table)
        got = line_truth_ids(pose, lines, table, collinear_wall_ids(table))
        assert np.array_equal(got, want)
        assert np.array_equal(line_truth_ids(pose, lines, table), want)
        hits += int((want >= 0).sum())
    assert hits > 1000  # most lines are of a wall: the comparison is not of -1s only


def test_no_lines_or_no_walls_give_no_ids() -> None:
    rng = np.random.default_rng(3)
    table = _table(rng, 5)
    pose = Pose2(0.0, 0.0, 0.0)
    assert line_truth_ids(pose, LineObservations.empty(), table).shape == (0,)
    no_walls = LandmarkTable(
        ids=np.array([1]),
        kind=np.array([int(LandmarkKind.CYLINDER)], np.int8),
        cls=np.zeros(1, np.int16),
        xy=np.zeros((1, 2)),
        xy2=np.zeros((1, 2)),
        radius=np.array([0.2]),
        height=np.ones(1),
    )
    lines = _seen_lines(rng, table, pose, 4)
    assert np.array_equal(line_truth_ids(pose, lines, no_walls), np.full(4, -1))
