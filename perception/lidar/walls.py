"""Walls: the seed's RANSAC line extractor, with a total-least-squares refit and gap splitting.

The algorithm of seed 001 (parameters N, S, D, X, C of :class:`RansacConfig`)::

    while readings remain unassociated, more of them than C, and fewer than N trials are done:
        pick a random unassociated reading; sample S readings within D degrees of it;
        fit a line to the S + 1 readings; count the readings within X of it;
        if the count exceeds C: refit on those readings, keep the line, remove its readings.

Trials are drawn in vectorised batches (``RansacConfig.batch``) for speed; every batch
counts against the N-trial budget. The consensus set is split at gaps along the line
(``max_gap``) and only the run that contains the seed reading is kept, so collinear but
separate objects do not merge.
"""

from __future__ import annotations

import math

import numpy as np

from perception.config import RansacConfig
from perception.lidar._scan import PreparedScan
from semslam.core.observations import LineObservations
from semslam.core.types import BoolArray, FloatArray, IntArray

#: one wall: rho, alpha, the endpoints (x0, y0, x1, y1) and the (rho, alpha) covariance
Wall = tuple[float, float, float, float, float, float, list[list[float]]]


def _line_fit(
    points: FloatArray, weights: FloatArray | None = None
) -> tuple[float, float, float, float, float, float, float]:
    """(Weighted) TLS line of ``(M, 2)`` points: Hesse ``rho >= 0`` with its unit normal
    ``(nx, ny)``, the weighted centroid's position along the line, the weighted residual
    sum of squares and spread along the line (the weighted scatter matrix's two
    eigenvalues) and the weight sum. ``weights`` None means all 1."""
    if weights is None:
        sw = float(points.shape[0])
        c = points.sum(axis=0) * (1.0 / sw)
        q = points - c
        (vxx, vxy), (_, vyy) = (q.T @ q).tolist()
    else:
        sw = float(weights.sum())
        c = (weights @ points) * (1.0 / sw)
        q = points - c
        (vxx, vxy), (_, vyy) = ((q * weights[:, None]).T @ q).tolist()
    cx, cy = c.tolist()
    theta = 0.5 * math.atan2(2.0 * vxy, vxx - vyy)
    nx, ny = -math.sin(theta), math.cos(theta)
    rho = nx * cx + ny * cy
    if rho < 0:
        rho, nx, ny = -rho, -nx, -ny
    half = 0.5 * (vxx + vyy)
    disc = math.sqrt(max(0.25 * (vxx - vyy) ** 2 + vxy * vxy, 0.0))
    return rho, nx, ny, nx * cy - ny * cx, max(half - disc, 0.0), half + disc, sw


def fit_line_tls(points: FloatArray) -> tuple[float, float]:
    """Total least squares line through ``(M, 2)`` points, as Hesse ``(rho >= 0, alpha)``."""
    rho, nx, ny, *_ = _line_fit(points)
    return rho, math.atan2(ny, nx)


def _batch_tls(
    px: FloatArray, py: FloatArray, pos: IntArray, w: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Weighted TLS of ``K`` point sets, the points ``(px[pos], py[pos])`` with ``pos`` and
    the weights ``w`` ``(K, P)`` (the first point of each set weighted 1): unit normals
    ``(K, 2)`` and offsets ``(K,)``. Coordinates as separate arrays: every sum runs along
    the last axis, the fast one."""
    x = px[pos]
    y = py[pos]
    # relative to each set's first point: the sums stay well conditioned
    qx = x - x[:, :1]
    qy = y - y[:, :1]
    wx = qx * w
    wy = qy * w
    sw = w.sum(axis=1)
    mx = wx.sum(axis=1) / sw
    my = wy.sum(axis=1) / sw
    # the weighted scatter about the weighted mean
    sxx = np.einsum("ij,ij->i", wx, qx) - sw * mx * mx
    sxy = np.einsum("ij,ij->i", wx, qy) - sw * mx * my
    syy = np.einsum("ij,ij->i", wy, qy) - sw * my * my
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    normal = np.empty((pos.shape[0], 2))
    np.sin(theta, out=normal[:, 0])
    np.negative(normal[:, 0], out=normal[:, 0])
    np.cos(theta, out=normal[:, 1])
    rho: FloatArray = normal[:, 0] * (x[:, 0] + mx) + normal[:, 1] * (y[:, 0] + my)
    return normal, rho


def _line_covariance(
    m: int, sw: float, along_centroid: float, rss: float, spread: float, sigma: float
) -> list[list[float]]:
    """Covariance of ``(rho, alpha)`` of a weighted TLS line of ``m`` readings.

    With weights ``w`` (range noise ``sigma`` is ``sigma / sqrt(w)`` off the line):
    ``var(alpha) = s^2 / spread``, ``var(rho) = s^2 / sum(w) + t_c^2 var(alpha)`` with the
    cross term ``t_c var(alpha)``, where ``spread = sum w (t - t_c)^2``, ``t_c`` is the
    weighted centroid's position along the line and ``s = max(sigma, weighted residual RMS)``.
    """
    rms = math.sqrt(rss / max(m - 2, 1))
    s2 = max(sigma, rms) ** 2
    var_a = s2 / max(spread, 1e-12)
    tc = along_centroid
    return [[s2 / sw + tc * tc * var_a, tc * var_a], [tc * var_a, var_a]]


def _segment_cols(
    fpts: FloatArray,
    franges: FloatArray,
    members: IntArray,
    nx: float,
    ny: float,
    rho: float,
    seed_col: int,
    max_gap: float,
    origin: tuple[float, float],
    increment: float,
) -> IntArray:
    """The gap-free run of ``members`` (columns of the free readings) along the line
    ``(nx, ny) . p = rho`` that holds ``seed_col``, in order along the line.

    A gap is a hole wider than ``max_gap`` *and* wider than 2.5 times the spacing expected
    between neighbouring beams there (``range^2 x increment / distance of the sensor to the
    line``, i.e. range x increment / cos(incidence)), so far or oblique walls, whose returns
    are sparse, are not cut up.
    """
    t = fpts[members] @ np.array([-ny, nx])
    order = t.argsort(kind="stable")
    ts = t[order]
    ordered = members[order]
    rr = franges[ordered]
    # the sensor's distance to the line; range^2 / max(dist, 0.1 range) is range / cos(i)
    dist = abs(rho - nx * origin[0] - ny * origin[1])
    den = np.maximum(0.1 * rr, dist)
    if dist > 0.0:
        spacing = (increment * rr) * rr / den
    else:
        # a line through the sensor: a reading at the sensor itself (a denormal range with
        # range_min 0) has no spacing
        spacing = np.zeros(rr.shape[0])
        np.divide(increment * rr * rr, den, out=spacing, where=den > 0.0)
    allowed = np.maximum(np.maximum(spacing[:-1], spacing[1:]) * 2.5, max_gap)
    breaks = ((ts[1:] - ts[:-1]) > allowed).nonzero()[0]
    if breaks.size == 0:
        return ordered
    bounds = np.concatenate([[0], breaks + 1, [ts.shape[0]]])
    where = (ordered == seed_col).nonzero()[0]
    if where.size:
        k = int(bounds.searchsorted(where[0], side="right")) - 1
    else:
        k = int(np.argmax(bounds[1:] - bounds[:-1]))
    run: IntArray = ordered[bounds[k] : bounds[k + 1]]
    return run


_BEFORE = np.array([-1], dtype=np.int64)
#: +1, -1 for the start and end of each run interval (the rows of ``_seed_runs``)
_RUN_EDGES = np.tile(np.array([1.0, -1.0]), 2048)


def _seed_runs(inl: BoolArray, cols: IntArray, circular: bool) -> IntArray:
    """Per hypothesis (row), the unbroken scan-order run of inliers that holds its seed.

    ``inl`` is ``(K, F)`` over the free readings in scan order and ``cols`` the seeds'
    columns. A wall's readings are consecutive in the scan, so counting only this run
    rejects lines that collect scattered readings of several objects before the refit.
    Returns ``(K, 4)`` column bounds ``[a, b)`` and, for a run that continues across the
    end of a full-circle scan, a second interval ``[c, d)`` (else ``c = d``). A seed that
    is itself an outlier gets the inliers right after it.
    """
    k, f = inl.shape
    # the outliers' flat positions (row-major, so sorted): each run is bounded by the last
    # outlier at or before its seed and the first one after it, in the same row
    outl = np.flatnonzero(~inl)
    row0 = np.arange(k) * f
    # with sentinels: ext[after] is the last outlier at or before the seed, ext[after + 1]
    # the next one (the sentinels and other rows' outliers clip to the row's ends)
    ext = np.concatenate([_BEFORE, outl, [k * f]])
    after = outl.searchsorted(row0 + cols, side="right")
    out = np.zeros((k, 4), dtype=np.int64)
    np.maximum(ext[after] + 1 - row0, 0, out=out[:, 0])
    np.minimum(ext[after + 1] - row0, f, out=out[:, 1])
    if circular and f > 1:
        wraps = inl[:, 0] & inl[:, -1]
        if wraps.any():
            at_first = wraps & (out[:, 0] == 0)
            at_last = wraps & (out[:, 1] == f)
            # rows with an outlier: their first outlier and the start of their last run
            first_out = ext[outl.searchsorted(row0) + 1] - row0
            last_start = ext[outl.searchsorted(row0 + f)] + 1 - row0
            has_out = first_out < f
            at_first &= has_out
            at_last &= has_out
            out[:, 2] = np.where(at_first, last_start, 0)
            out[:, 3] = np.where(at_first, f, np.where(at_last, first_out, 0))
    return out


def _trials_needed(confidence: float, consensus: int, seedable: int) -> float:
    """Adaptive RANSAC stop: trials that find a remaining ``consensus``-reading wall, if any.

    A seed on such a wall (probability ``consensus / seedable``) gives a good hypothesis
    about half of the time (its window may also catch other objects).
    """
    if seedable <= 0:
        return 0.0
    p = min(0.5 * consensus / seedable, 0.999)
    return math.log(max(1.0 - confidence, 1e-12)) / math.log(1.0 - p)


def extract_walls(
    prep: PreparedScan, cfg: RansacConfig, sigma: float, rng: np.random.Generator
) -> tuple[LineObservations, BoolArray]:
    """RANSAC walls of a prepared scan and the mask of readings assigned to them."""
    m = prep.size
    consensus = max(int(cfg.consensus), 3)
    if m < consensus or cfg.trials <= 0:
        return LineObservations.empty(), np.zeros(m, dtype=bool)
    n_beams = prep.beams
    inc = abs(prep.angle_increment)
    half = n_beams if inc <= 0 else max(1, round(math.radians(cfg.window_deg) / inc))
    samples = max(int(cfg.samples), 1)
    batch = max(int(cfg.batch), 1)
    origin = (float(prep.origin[0]), float(prep.origin[1]))
    # index m is a dummy reading (never free, weight 0), where beams with no reading point
    pts = np.concatenate([prep.points, np.zeros((1, 2))])
    px = np.ascontiguousarray(pts[:, 0])
    py = np.ascontiguousarray(pts[:, 1])
    free = np.ones(m + 1, dtype=bool)
    free[m] = False
    tried = np.zeros(m, dtype=bool)
    # the reading of beam b + half (-1, i.e. the dummy, for no reading / outside the scan)
    pos_of_beam = np.full(n_beams, -1, dtype=np.int64)
    pos_of_beam[prep.index] = np.arange(m)
    beam = np.arange(-half, n_beams + half)
    if prep.circular:
        lut = pos_of_beam[beam % n_beams]
    else:
        lut = np.where((beam >= 0) & (beam < n_beams), pos_of_beam[beam % n_beams], -1)
    found: list[Wall] = []
    # a wall looser than this is not reported (its readings still count as wall): a short
    # segment far from its foot point has a loose rho (the angle error times the lever)
    max_var_rho = (cfg.max_sigma_rho_ratio * sigma) ** 2
    max_var_alpha = (cfg.max_sigma_alpha_per_m * sigma) ** 2
    trials_left = int(cfg.trials)
    since_found = 0
    while trials_left > 0:
        free_pos = free.nonzero()[0]
        seedable = (free[:m] & ~tried).nonzero()[0]
        if free_pos.shape[0] < consensus or seedable.shape[0] == 0:
            break
        if since_found >= _trials_needed(cfg.confidence, consensus, seedable.shape[0]):
            break
        k = min(batch, trials_left)
        trials_left -= k
        since_found += k
        # a random unassociated reading, and S readings within D degrees of it
        u = rng.random((k, samples + 1))
        seeds = seedable[(u[:, 0] * seedable.shape[0]).astype(np.int64)]
        off = (u * (2 * half + 1)).astype(np.int64)
        off[:, 0] = half
        pos = lut[prep.index[seeds][:, None] + off]
        ok = free[pos]
        w = ok.astype(np.float64)
        normal, rho = _batch_tls(px, py, pos, w)
        fpts = pts[free_pos]
        res = normal @ fpts.T
        res -= rho[:, None]
        np.abs(res, out=res)
        inl = res < cfg.distance
        cols = free_pos.searchsorted(seeds)
        runs = _seed_runs(inl, cols, prep.circular)
        counts = runs[:, 1] - runs[:, 0] + runs[:, 3] - runs[:, 2]
        counts[w.sum(axis=1) < 3.0] = 0
        weak = counts < consensus
        if weak.any():
            # readings whose neighbourhood gave no line are not seeded again
            # +1 at each run's start, -1 at its end: covered where the running sum is > 0
            rw = runs[weak]
            edges = (
                _RUN_EDGES[: rw.size]
                if rw.size <= _RUN_EDGES.size
                else np.resize(_RUN_EDGES[:2], rw.size)
            )
            marks = np.bincount(rw.ravel(), edges, minlength=free_pos.shape[0] + 1)
            tried[free_pos[marks[:-1].cumsum() > 0.5]] = True
            tried[seeds[weak]] = True
        cand = (~weak).nonzero()[0]
        if cand.size == 0:
            continue
        # the run must also be long enough along its line: its readings are consecutive in
        # the scan, so its ends along the line are its first and last readings
        rc = runs[cand]
        wrapped = rc[:, 3] > rc[:, 2]
        first = np.where(wrapped & (rc[:, 3] == free_pos.shape[0]), rc[:, 2], rc[:, 0])
        last = np.where(wrapped & (rc[:, 2] == 0), rc[:, 3], rc[:, 1]) - 1
        span = fpts[last] - fpts[first]
        extent = np.abs(span[:, 1] * normal[cand, 0] - span[:, 0] * normal[cand, 1])
        cand = cand[extent >= cfg.min_length]
        if cand.size == 0:
            continue
        franges = prep.ranges[free_pos]
        alive = np.ones(free_pos.shape[0], dtype=bool)
        seed_cols = cols.tolist()
        for j in cand[(-counts[cand]).argsort(kind="stable")].tolist():
            if not alive[seed_cols[j]]:
                # its seed reading went to a wall accepted in this batch: a void trial
                continue
            col = inl[j] & alive
            if int(np.count_nonzero(col)) < consensus:
                continue
            line = _accept(
                fpts, franges, alive, col, int(cols[j]), cfg, sigma, consensus, origin, inc
            )
            if line is None:
                # its readings need not seed the same failing hypothesis again
                tried[free_pos[col]] = True
                tried[seeds[j]] = True
                continue
            wall, run = line
            if wall[6][0][0] <= max_var_rho and wall[6][1][1] <= max_var_alpha:
                found.append(wall)
            alive[run] = False
            free[free_pos[run]] = False
            since_found = 0
    assigned: BoolArray = ~free[:m]
    if not found:
        return LineObservations.empty(), assigned
    rows = np.array([f[:6] for f in found])
    ends = rows[:, 2:6].reshape(-1, 2, 2)
    lines = LineObservations(rows[:, 0], rows[:, 1], ends, np.array([f[6] for f in found]))
    return lines, assigned


def _accept(
    fpts: FloatArray,
    franges: FloatArray,
    alive: BoolArray,
    col: BoolArray,
    seed_col: int,
    cfg: RansacConfig,
    sigma: float,
    consensus: int,
    origin: tuple[float, float],
    increment: float,
) -> tuple[Wall, IntArray] | None:
    """Refit a hypothesis on its consensus set ``col`` (a mask over the batch's free readings
    ``fpts``): the wall it gives and the columns of its readings, or None when it fails."""
    rho, nx, ny, *_ = _line_fit(fpts[col])
    d = fpts @ np.array([nx, ny])
    members = (alive & (np.abs(d - rho) < cfg.distance)).nonzero()[0]
    if members.shape[0] < consensus:
        return None
    run = _segment_cols(
        fpts, franges, members, nx, ny, rho, seed_col, cfg.max_gap, origin, increment
    )
    n = run.shape[0]
    if n < consensus:
        return None
    # weighted TLS on the segment: range noise along a beam that meets the line at
    # incidence i moves the reading sigma cos(i) off it, with cos(i) = (distance of the
    # sensor to the line) / range, so 1 / cos^2(i) (capped) are the maximum-likelihood
    # weights; they come from the consensus line (a second pass changes the line by a small
    # fraction of its standard deviation)
    seg = fpts[run]
    dist = abs(rho - nx * origin[0] - ny * origin[1])
    # 1 / max(cos_i, cap)^2 with cos_i = dist / max(range, dist) <= 1 (ranges are positive)
    cap = max(cfg.min_cos_incidence, 1e-3)
    wt = np.maximum(franges[run], dist) * (1.0 / max(dist, 1e-300))
    np.minimum(wt, 1.0 / cap, out=wt)
    wt *= wt
    rho, nx, ny, along, rss, spread, sw = _line_fit(seg, wt)
    t = seg @ np.array([-ny, nx])
    t0, t1 = float(t.min()), float(t.max())
    if t1 - t0 < cfg.min_length:
        return None
    cov = _line_covariance(n, sw, along, rss, spread, sigma)
    wall = (
        rho,
        math.atan2(ny, nx),
        rho * nx - t0 * ny,
        rho * ny + t0 * nx,
        rho * nx - t1 * ny,
        rho * ny + t1 * nx,
        cov,
    )
    return wall, run
