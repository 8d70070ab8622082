"""Correlative scan matching over a wide search window (branch and bound).

Where ICP needs a guess within its correspondence reach (half a metre), this search
takes the whole window of poses the estimate's uncertainty allows: every translation
on a grid of ``resolution`` within ``window_xy`` of the guess and every heading within
``window_theta`` at a step of about one cell at the scan's far end. A pose is scored by
the mean likelihood of the matched points on a grid built from the reference points:
``exp(-d^2 / 2 sigma^2)`` with ``d`` the distance to the nearest reference point (Olson's
correlative matching, "Real-time correlative scan matching", ICRA 2009).

The search is exact and multi-resolution, as in Cartographer's global localisation
(Hess et al., "Real-time loop closure in 2D lidar SLAM", ICRA 2016): for heights
``h = 0..H`` a grid holds the maximum of the likelihood over each block of ``2^h x 2^h``
cells, so the score of a node of ``2^h x 2^h`` translations at one heading, computed on
that grid, bounds the scores of all its translations. Depth-first branch and bound,
best child first, prunes every node whose bound is not above the best leaf found.

A match must also be *unique*: the same search is repeated with the poses near the best
one excluded (``exclusion_xy``, ``exclusion_theta``), and the caller compares the runner-up
with the best (a row of look-alike trees, a corridor: two peaks of about the same score).

Numba kernels (``nopython``, cached on disk) do the scoring and the search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from perception.config import CorrelativeConfig
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@dataclass(frozen=True, slots=True)
class CorrelativeMatch:
    """The best pose ``a_from_b`` of a correlative search and how distinct it is."""

    pose: Pose2
    #: mean likelihood of the points at ``pose`` (0..1)
    score: float
    #: best score of a pose outside the exclusion zone around ``pose`` (0 when none)
    runner_up: float
    #: fraction of the points within one ``sigma`` of a reference point at ``pose``
    overlap: float
    #: search nodes scored (the cost: each is one pass over the points)
    nodes: int


@dataclass(frozen=True, eq=False)
class LikelihoodGrid:
    """Likelihood of a point given the reference points, and its block maxima.

    ``levels[h]`` holds at cell ``(row, col)`` the maximum of ``levels[0]`` over the
    cells ``row..row + 2^h - 1`` x ``col..col + 2^h - 1`` (zero outside the grid). The
    grid is padded with ``2^H`` empty cells on every side so that a block reaching past
    the reference's extent is bounded correctly."""

    #: world position of cell (0, 0)'s centre
    origin: tuple[float, float]
    resolution: float
    levels: NDArray[np.float32]


def likelihood_grid(
    reference: FloatArray, resolution: float, sigma: float, heights: int
) -> LikelihoodGrid:
    """The :class:`LikelihoodGrid` of ``reference`` ``(M, 2)`` points."""
    pad = 2**heights + math.ceil(3.0 * sigma / resolution) + 1
    lo = reference.min(axis=0) - pad * resolution
    hi = reference.max(axis=0) + pad * resolution
    cols, rows = (np.ceil((hi - lo) / resolution).astype(np.int64) + 1).tolist()
    cells = np.rint((reference - lo) / resolution).astype(np.int64)
    empty = np.ones((rows, cols), dtype=bool)
    empty[cells[:, 1], cells[:, 0]] = False
    d = ndimage.distance_transform_edt(empty) * resolution
    base = np.exp(-0.5 * (d / sigma) ** 2).astype(np.float32)
    levels = np.zeros((heights + 1, rows, cols), np.float32)
    levels[0] = base
    for h in range(1, heights + 1):
        s = 2 ** (h - 1)
        prev = levels[h - 1]
        cur = prev.copy()
        cur[:-s, :] = np.maximum(cur[:-s, :], prev[s:, :])
        cur2 = cur.copy()
        cur2[:, :-s] = np.maximum(cur2[:, :-s], cur[:, s:])
        levels[h] = cur2
    return LikelihoodGrid((float(lo[0]), float(lo[1])), float(resolution), levels)


@_jit
def _bound(level: NDArray[np.float32], cells: NDArray[np.int32], t: int, ox: int, oy: int) -> float:
    """Mean of ``level`` at heading ``t``'s point cells shifted by ``(ox, oy)``."""
    rows, cols = level.shape
    n = cells.shape[1]
    total = 0.0
    for i in range(n):
        c = cells[t, i, 0] + ox
        r = cells[t, i, 1] + oy
        if 0 <= r < rows and 0 <= c < cols:
            total += level[r, c]
    return total / n


@_jit
def _branch_and_bound(
    levels: NDArray[np.float32],
    cells: NDArray[np.int32],
    window: int,
    floor: float,
    excluded: NDArray[np.int64],
) -> tuple[float, int, int, int, int]:
    """Best ``(score, heading index, ox, oy, nodes)`` over offsets ``-window..window`` in
    cells at every heading, scoring above ``floor``; leaves within ``excluded`` =
    ``(t, ox, oy, dt, dxy)`` (heading steps and cells; ``dt < 0``: none) are skipped."""
    heights = levels.shape[0] - 1
    n_t = cells.shape[0]
    top = 2**heights
    per_axis = (2 * window) // top + 1
    n0 = n_t * per_axis * per_axis
    cap = n0 + 4 * (heights + 1) + 8
    st_t = np.empty(cap, np.int64)
    st_x = np.empty(cap, np.int64)
    st_y = np.empty(cap, np.int64)
    st_h = np.empty(cap, np.int64)
    st_b = np.empty(cap, np.float64)
    bounds = np.empty(n0, np.float64)
    k = 0
    for t in range(n_t):
        for a in range(per_axis):
            for b in range(per_axis):
                bounds[k] = _bound(levels[heights], cells, t, -window + a * top, -window + b * top)
                k += 1
    order = np.argsort(bounds)  # ascending: the best is popped first
    sp = 0
    for q in range(n0):
        k = order[q]
        t = k // (per_axis * per_axis)
        rem = k % (per_axis * per_axis)
        st_t[sp] = t
        st_x[sp] = -window + (rem // per_axis) * top
        st_y[sp] = -window + (rem % per_axis) * top
        st_h[sp] = heights
        st_b[sp] = bounds[k]
        sp += 1
    best = floor
    bt, bx, by = -1, 0, 0
    nodes = n0
    cb = np.empty(4, np.float64)
    cx = np.empty(4, np.int64)
    cy = np.empty(4, np.int64)
    et, ex, ey, edt, edxy = excluded[0], excluded[1], excluded[2], excluded[3], excluded[4]
    while sp > 0:
        sp -= 1
        t, x, y, h, bnd = st_t[sp], st_x[sp], st_y[sp], st_h[sp], st_b[sp]
        if bnd <= best:
            continue
        if h == 0:
            if edt >= 0 and abs(t - et) <= edt and (x - ex) ** 2 + (y - ey) ** 2 <= edxy**2:
                continue
            best, bt, bx, by = bnd, t, x, y
            continue
        s = 2 ** (h - 1)
        m = 0
        for dx in range(2):
            for dy in range(2):
                xx = x + dx * s
                yy = y + dy * s
                if xx > window or yy > window:
                    continue
                cb[m] = _bound(levels[h - 1], cells, t, xx, yy)
                cx[m] = xx
                cy[m] = yy
                m += 1
        nodes += m
        # push ascending so that the best child is popped first
        for _ in range(m):
            lo = 0
            for i in range(1, m):
                if cb[i] < cb[lo]:
                    lo = i
            if cb[lo] > best:
                st_t[sp] = t
                st_x[sp] = cx[lo]
                st_y[sp] = cy[lo]
                st_h[sp] = h - 1
                st_b[sp] = cb[lo]
                sp += 1
            cb[lo] = np.inf
    return best, bt, bx, by, nodes


def correlative_match(
    reference: FloatArray,
    points: FloatArray,
    guess: Pose2,
    window_xy: float,
    window_theta: float,
    config: CorrelativeConfig | None = None,
) -> CorrelativeMatch | None:
    """The pose ``a_from_b`` within ``window_xy`` (m, each axis) and ``window_theta`` (rad)
    of ``guess`` that best lays ``points`` (frame ``b``) on ``reference`` (frame ``a``),
    with its runner-up outside the exclusion zone; ``None`` when either set is empty or
    nothing scores above ``config.min_score``."""
    cfg = config or CorrelativeConfig()
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    ref = ref[np.all(np.isfinite(ref), axis=1)]
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if ref.shape[0] == 0 or pts.shape[0] == 0:
        return None
    if pts.shape[0] > cfg.max_points:
        pts = pts[np.linspace(0, pts.shape[0] - 1, cfg.max_points).astype(np.int64)]
    res = cfg.resolution
    window = max(math.ceil(max(window_xy, 0.0) / res), 0)
    # enough heights that the top level's blocks cover the window in a few nodes per axis
    heights = max(1, min(cfg.max_heights, math.ceil(math.log2(max(2 * window, 2))) - 1))
    grid = likelihood_grid(ref, res, cfg.sigma, heights)
    reach = max(float(np.max(np.hypot(pts[:, 0], pts[:, 1]))), res)
    step = max(math.acos(max(1.0 - res * res / (2.0 * reach * reach), -1.0)), 1e-4)
    n_side = math.ceil(max(window_theta, 0.0) / step)
    dthetas = np.arange(-n_side, n_side + 1) * step
    thetas = guess.theta + dthetas
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    wx = c * pts[None, :, 0] - s * pts[None, :, 1] + guess.x
    wy = s * pts[None, :, 0] + c * pts[None, :, 1] + guess.y
    ox, oy = grid.origin
    cells = np.empty((thetas.shape[0], pts.shape[0], 2), np.int32)
    cells[..., 0] = np.rint((wx - ox) / res)
    cells[..., 1] = np.rint((wy - oy) / res)
    none = np.array([-1, 0, 0, -1, 0], np.int64)
    best, bt, bx, by, nodes = _branch_and_bound(grid.levels, cells, window, cfg.min_score, none)
    if bt < 0:
        return None
    zone = np.array(
        [
            bt,
            bx,
            by,
            math.floor(cfg.exclusion_theta / step),
            math.floor(cfg.exclusion_xy / res),
        ],
        np.int64,
    )
    second, _t2, _x2, _y2, nodes2 = _branch_and_bound(grid.levels, cells, window, 0.0, zone)
    pose = Pose2(guess.x + bx * res, guess.y + by * res, float(thetas[bt]))
    base = grid.levels[0]
    cb = cells[bt]
    cc, rr = cb[:, 0] + bx, cb[:, 1] + by
    inside = (rr >= 0) & (rr < base.shape[0]) & (cc >= 0) & (cc < base.shape[1])
    near = np.zeros(pts.shape[0], dtype=bool)
    near[inside] = base[rr[inside], cc[inside]] >= math.exp(-0.5)
    return CorrelativeMatch(
        pose, float(best), float(second), float(near.mean()), int(nodes + nodes2)
    )
