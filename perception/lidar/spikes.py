"""Spikes: the seed's derivative-based detector for thin poles, made robust to noise.

The seed marks a landmark where the range steps down and back up between neighbouring
beams. On its own that is very sensitive to noise and to missing returns, so here:

- the scan is cut into runs at range steps larger than ``min_jump`` (far above the range
  noise) and at holes of more than ``bridge_beams`` missing returns (a lone dropout does
  not cut a wall in two);
- a run at most ``max_width_beams`` wide is a spike when, on *both* sides, the background
  (the median of up to ``median_window`` returns beyond the step, or no return at all) is
  farther by more than ``min_jump``; an occluding edge (closer on one side) is not.
"""

from __future__ import annotations

import math

import numpy as np

from perception.config import SpikeConfig
from perception.lidar._scan import PreparedScan
from semslam.core.types import IntArray


def detect_spikes(prep: PreparedScan, cfg: SpikeConfig) -> list[IntArray]:
    """Positions (into the prepared scan) of the readings of each spike."""
    m = prep.size
    if m == 0 or cfg.max_width_beams <= 0:
        return []
    idx, r, n = prep.index, prep.ranges, prep.beams
    if prep.circular:
        nxt = np.roll(np.arange(m), -1)
        gap = np.mod(idx[nxt] - idx, n)
        gap[gap == 0] = n
    else:
        nxt = np.minimum(np.arange(m) + 1, m - 1)
        gap = np.append(np.diff(idx), n + 1)
    hole = gap > cfg.bridge_beams + 1
    jump = ~hole & (np.abs(r[nxt] - r) > cfg.min_jump)
    brk = hole | jump
    if prep.circular:
        b = np.flatnonzero(brk)
        if b.size == 0:
            return []
        starts = b + 1
        ends = np.append(b[1:], b[0] + m)
        left_brk, right_brk = b, np.append(b[1:], b[0])
    else:
        b = np.flatnonzero(brk[: m - 1])
        starts = np.concatenate([[0], b + 1])
        ends = np.append(b, m - 1)
        left_brk = np.concatenate([[-1], b])
        right_brk = np.append(b, -1)
    width = np.mod(idx[np.mod(ends, m)] - idx[np.mod(starts, m)], n if prep.circular else n + 1) + 1
    out: list[IntArray] = []
    for s, e, lb, rb, wd in zip(
        starts.tolist(),
        ends.tolist(),
        left_brk.tolist(),
        right_brk.tolist(),
        width.tolist(),
        strict=True,
    ):
        if wd > cfg.max_width_beams or lb < 0 or rb < 0:
            continue
        members = np.mod(np.arange(s, e + 1), m)
        level = float(np.median(r[members]))
        if not _far_side(r, hole, lb, -1, m, level, cfg, prep.circular):
            continue
        if not _far_side(r, hole, rb, +1, m, level, cfg, prep.circular):
            continue
        out.append(members.astype(np.int64))
    return out


def _far_side(
    r: np.ndarray,
    hole: np.ndarray,
    brk: int,
    direction: int,
    m: int,
    level: float,
    cfg: SpikeConfig,
    circular: bool,
) -> bool:
    """Is the background beyond break ``brk`` (between ``brk`` and ``brk + 1``) far enough?"""
    if hole[brk]:
        return True  # no return beyond the step: open space behind the pole
    first = brk if direction < 0 else brk + 1
    k = max(int(cfg.median_window), 1)
    steps = np.arange(k) * direction + first
    if circular:
        steps = np.mod(steps, m)
    else:
        steps = steps[(steps >= 0) & (steps < m)]
    if steps.size == 0:
        return False
    background = float(np.median(r[steps]))
    return math.isfinite(background) and background - level > cfg.min_jump
