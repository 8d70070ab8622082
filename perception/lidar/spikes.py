"""Spikes: the seed's derivative-based detector for thin poles, made robust to noise.

The seed marks a landmark where the range steps down and back up between neighbouring
beams. On its own that is very sensitive to noise and to missing returns, so here:

- the scan is cut into runs at range steps larger than ``min_jump`` (far above the range
  noise) and at holes of more than ``bridge_beams`` missing returns (a lone dropout does
  not cut a wall in two);
- a run at most ``max_width_beams`` wide is a spike when, on *both* sides, the background
  (the median of up to ``median_window`` returns beyond the step, or no return at all) is
  farther by more than ``min_jump``; an occluding edge (closer on one side) is not;
- a hole of missing returns is open space only when no return within ``HOLE_REACH_BEAMS``
  beyond it continues the run's surface: in a scan that lost most of its beams (a
  dropout burst), the surviving returns of a wall are short runs between holes, and
  without this check each of them became a spike (242 spikes and 2 walls in 32 dropout
  scans of office seed 0, against 8 spikes and 126 walls in the same scans clean).

A spike is the near surface of a trunk, short of its centre. With
``SpikeConfig.width_radius`` each spike also estimates the trunk's radius from its width
in beams (``spike_radii``): a trunk of radius ``R`` at distance ``d`` subtends
``2 asin(R / d)``, and with the beams' phase against the trunk uniform, a spike of ``w``
beams of increment ``delta`` has that angle ``w delta`` on average. The mean range of its
beams is short of the centre by ``SURFACE_DEPTH R`` on average (beams spread evenly over
the trunk's chord), so the extractor reports the spike at ``range + SURFACE_DEPTH R``,
the trunk's centre, with the spread ``centre_offset_variance`` added to its range
variance. Victoria Park, 1,089 spikes within 4 scans of a cylinder fit of the same tree
(dead reckoning): centre distance minus spike range = 0.83 x the width estimate (least
squares, no intercept; pi / 4 = 0.785 from the model), residual 0.087 m (MAD) against
0.13 m for any constant radius; the 0.05 m pole prior is 0.16 m short (median).
"""

from __future__ import annotations

import math

import numpy as np

from perception.config import SpikeConfig
from perception.lidar._scan import PreparedScan
from semslam.core.types import FloatArray, IntArray

#: a return this many beams beyond a hole (or fewer) still tells what lies behind the run
HOLE_REACH_BEAMS = 10

#: the mean range of beams spread evenly over a trunk's chord is short of its centre by
#: this fraction of its radius on average: ``1 - E[1 - sqrt(1 - u^2)]``, ``u`` uniform in [-1, 1]
SURFACE_DEPTH = math.pi / 4
#: ... and the variance of one beam's depth, in units of the radius squared:
#: ``E[(1 - sqrt(1 - u^2))^2] - (1 - pi / 4)^2 = 5/3 - pi / 2 - (1 - pi / 4)^2``
SURFACE_DEPTH_VARIANCE = 5.0 / 3.0 - math.pi / 2.0 - (1.0 - math.pi / 4.0) ** 2


def detect_spikes(prep: PreparedScan, cfg: SpikeConfig) -> list[IntArray]:
    """Positions (into the prepared scan) of the readings of each spike."""
    m = prep.size
    if m == 0 or cfg.max_width_beams <= 0:
        return []
    idx, r, n = prep.index, prep.ranges, prep.beams
    if prep.circular:
        nxt = np.arange(1, m + 1)
        nxt[-1] = 0
        gap = np.mod(idx[nxt] - idx, n)
        gap[gap == 0] = n
    else:
        nxt = np.minimum(np.arange(m) + 1, m - 1)
        gap = np.empty(m, dtype=idx.dtype)
        np.subtract(idx[1:], idx[:-1], out=gap[:-1])
        gap[-1] = n + 1
    hole = gap > cfg.bridge_beams + 1
    jump = ~hole & (np.abs(r[nxt] - r) > cfg.min_jump)
    brk = hole | jump
    if prep.circular:
        b = np.flatnonzero(brk)
        if b.size == 0:
            return []
        starts = b + 1
        right_brk = np.concatenate([b[1:], b[:1]])
        ends = right_brk.copy()
        ends[-1] += m
        left_brk = b
    else:
        b = np.flatnonzero(brk[: m - 1])
        starts = np.concatenate([[0], b + 1])
        ends = np.concatenate([b, [m - 1]])
        left_brk = np.concatenate([[-1], b])
        right_brk = np.concatenate([b, [-1]])
    width = np.mod(idx[np.mod(ends, m)] - idx[np.mod(starts, m)], n if prep.circular else n + 1) + 1
    out: list[IntArray] = []
    # python floats: the candidate runs are a few beams wide, numpy calls would dominate
    rl: list[float] = r.tolist()
    holes: list[bool] = hole.tolist()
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
        level = _median([rl[i % m] for i in range(s, e + 1)])
        if not _far_side(rl, holes, lb, -1, m, level, cfg, prep.circular):
            continue
        if not _far_side(rl, holes, rb, +1, m, level, cfg, prep.circular):
            continue
        right = (rb + 1) % m if prep.circular else rb + 1
        # (with a single run in a full circle, the reading beyond is the run's other end)
        if (lb != e % m and _resumes_past_hole(prep, lb, s % m, level, cfg.min_jump)) or (
            right != s % m and _resumes_past_hole(prep, right, e % m, level, cfg.min_jump)
        ):
            continue
        members = np.mod(np.arange(s, e + 1), m)
        if members.shape[0] >= 2 and (
            _continues(prep, hole, lb, members[0], members[1], lb, cfg.min_jump)
            or _continues(prep, hole, rb, members[-1], members[-2], (rb + 1) % m, cfg.min_jump)
        ):
            continue
        out.append(members.astype(np.int64))
    return out


def _resumes_past_hole(
    prep: PreparedScan, beyond: int, edge: int, level: float, min_jump: float
) -> bool:
    """Is the reading ``beyond`` the run's edge (across a hole) within
    ``HOLE_REACH_BEAMS`` beams and within ``min_jump`` of the run's range? Then the
    surface goes on behind the hole: the missing returns are a dropout, not open space.
    (Across a range step ``_far_side`` has already required a farther background.)"""
    m, n = prep.size, prep.beams
    if not 0 <= beyond < m:
        return False
    beams = abs(int(prep.index[beyond]) - int(prep.index[edge]))
    if prep.circular:
        beams = min(beams, n - beams)
    return beams <= HOLE_REACH_BEAMS and abs(float(prep.ranges[beyond]) - level) <= min_jump


def _continues(
    prep: PreparedScan,
    hole: np.ndarray,
    brk: int,
    edge: int,
    inner: int,
    beyond: int,
    min_jump: float,
) -> bool:
    """Does the surface go on past this side of the run (a wall at grazing incidence)?

    A surface seen at grazing incidence recedes by more than ``min_jump`` per beam, so its
    last returns form a narrow run. It goes on when the reading ``beyond`` the step
    continues the run's range trend, or, with no return beyond, when that trend leaves
    the sensor's range right there. A pole's step does neither.
    """
    r, idx, n = prep.ranges, prep.index, prep.beams
    per_beam = float(r[edge] - r[inner]) / max(abs(int(idx[edge]) - int(idx[inner])) % n, 1)
    if per_beam <= 0.0:
        return False
    if hole[brk]:
        return float(r[edge]) + per_beam >= prep.range_max - 0.5 * min_jump
    beams = abs(int(idx[beyond]) - int(idx[edge])) % n
    beams = min(beams, n - beams) if prep.circular else beams
    predicted = float(r[edge]) + per_beam * max(beams, 1)
    return abs(float(r[beyond]) - predicted) < max(0.5 * min_jump, 0.5 * per_beam * max(beams, 1))


def _median(values: list[float]) -> float:
    v = sorted(values)
    k = len(v) // 2
    return v[k] if len(v) % 2 else 0.5 * (v[k - 1] + v[k])


def _far_side(
    r: list[float],
    hole: list[bool],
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
    steps = [first + i * direction for i in range(k)]
    if circular:
        steps = [i % m for i in steps]
    else:
        steps = [i for i in steps if 0 <= i < m]
    if not steps:
        return False
    background = _median([r[i] for i in steps])
    return math.isfinite(background) and background - level > cfg.min_jump


def spike_widths(prep: PreparedScan, spikes: list[IntArray]) -> IntArray:
    """Width of each spike in beams: from its first to its last reading, bridged dropouts
    included (a spike's readings are consecutive valid returns, ``detect_spikes``)."""
    n = prep.beams
    out = np.empty(len(spikes), np.int64)
    for k, members in enumerate(spikes):
        first, last = int(prep.index[members[0]]), int(prep.index[members[-1]])
        out[k] = (last - first) % n + 1 if prep.circular else last - first + 1
    return out


def spike_radii(ranges: FloatArray, widths: IntArray, increment: float) -> FloatArray:
    """The trunk radius of spikes of mean range ``ranges`` and ``widths`` beams of
    ``increment`` (rad): ``R = d sin(w delta / 2)`` with the centre's distance
    ``d = r + SURFACE_DEPTH R``, i.e. ``R = r s / (1 - SURFACE_DEPTH s)``,
    ``s = sin(w delta / 2)``. Unbiased for a uniform beam phase; one spike's estimate is
    coarse (a spike of ``w`` beams spans ``(w - 1) delta`` to ``(w + 1) delta``)."""
    r = np.asarray(ranges, np.float64)
    half = np.minimum(np.asarray(widths, np.float64) * abs(float(increment)) / 2.0, math.pi / 4)
    s = np.sin(half)
    return r * s / (1.0 - SURFACE_DEPTH * s)


def centre_offset_variance(
    ranges: FloatArray, radii: FloatArray, widths: IntArray, increment: float
) -> FloatArray:
    """Variance (m^2) of ``range + SURFACE_DEPTH * radius`` about the centre's distance:
    the depth of the beams' hits over the trunk's chord (one beam's depth variance over
    the ``w`` beams averaged), and the radius's own error, the width being ``floor`` or
    ``ceil`` of the angle the trunk subtends (1/6 beam^2 over a uniform phase). The two
    go together (a spike one beam wider reaches deeper into the chord's ends and measures
    a larger radius), which their sum leaves out: on simulated trunks of 0.06-0.4 m that
    span 1.5-4 beams the spread is 0.8-2.1 times this variance."""
    rad = np.asarray(radii, np.float64)
    w = np.maximum(np.asarray(widths, np.float64), 1.0)
    depth = SURFACE_DEPTH_VARIANCE * rad * rad / w
    sd_radius = math.sqrt(1.0 / 6.0) * np.asarray(ranges, np.float64) * abs(increment) / 2.0
    return depth + (SURFACE_DEPTH * sd_radius) ** 2
