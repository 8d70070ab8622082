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


def _tls_moments(points: FloatArray) -> tuple[float, float, float, float, float, float]:
    """TLS line of ``(M, 2)`` points: ``rho >= 0, alpha``, the centroid's position along
    the line, the residual sum of squares and the spread along the line (the scatter
    matrix's two eigenvalues)."""
    m = points.shape[0]
    sx, sy = points.sum(axis=0).tolist()
    (sxx, sxy), (_, syy) = (points.T @ points).tolist()
    cx, cy = sx / m, sy / m
    vxx, vyy, vxy = sxx - m * cx * cx, syy - m * cy * cy, sxy - m * cx * cy
    theta = 0.5 * math.atan2(2.0 * vxy, vxx - vyy)
    nx, ny = -math.sin(theta), math.cos(theta)
    rho = nx * cx + ny * cy
    if rho < 0:
        rho, nx, ny = -rho, -nx, -ny
    half = 0.5 * (vxx + vyy)
    disc = math.sqrt(max(0.25 * (vxx - vyy) ** 2 + vxy * vxy, 0.0))
    return rho, math.atan2(ny, nx), nx * cy - ny * cx, max(half - disc, 0.0), half + disc, m


def _weighted_moments(
    points: FloatArray, w: FloatArray
) -> tuple[float, float, float, float, float, float]:
    """Weighted TLS line of ``(M, 2)`` points: ``rho >= 0, alpha``, the weighted centroid's
    position along the line, the weighted residual sum of squares, the weighted spread
    along the line and the sum of the weights."""
    sw = float(w.sum())
    c = (w @ points) / sw
    q = points - c
    wq = q * w[:, None]
    vxx, vxy, vyy = float(wq[:, 0] @ q[:, 0]), float(wq[:, 0] @ q[:, 1]), float(wq[:, 1] @ q[:, 1])
    theta = 0.5 * math.atan2(2.0 * vxy, vxx - vyy)
    nx, ny = -math.sin(theta), math.cos(theta)
    rho = nx * c[0] + ny * c[1]
    if rho < 0:
        rho, nx, ny = -rho, -nx, -ny
    half = 0.5 * (vxx + vyy)
    disc = math.sqrt(max(0.25 * (vxx - vyy) ** 2 + vxy * vxy, 0.0))
    along = nx * float(c[1]) - ny * float(c[0])
    return rho, math.atan2(ny, nx), along, max(half - disc, 0.0), half + disc, sw


def _incidence_weights(
    points: FloatArray, origin: FloatArray, alpha: float, min_cos: float
) -> FloatArray:
    """``1 / cos^2(incidence)`` per reading (capped): range noise along a beam that meets the
    line at incidence ``i`` moves the reading ``sigma cos(i)`` off the line, so these are
    the maximum-likelihood weights of the perpendicular residuals."""
    ray = points - origin
    dist = np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-9)
    cos_i = np.abs(ray[:, 0] * math.cos(alpha) + ray[:, 1] * math.sin(alpha)) / dist
    w: FloatArray = 1.0 / np.maximum(cos_i, max(min_cos, 1e-3)) ** 2
    return w


def fit_line_tls(points: FloatArray) -> tuple[float, float]:
    """Total least squares line through ``(M, 2)`` points, as Hesse ``(rho >= 0, alpha)``."""
    rho, alpha, *_ = _tls_moments(points)
    return rho, alpha


def _batch_tls(pts: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted TLS of ``K`` point sets ``(K, P, 2)``: unit normals ``(K, 2)`` and offsets ``(K,)``."""
    x, y = pts[:, :, 0], pts[:, :, 1]
    sw = np.maximum(w.sum(axis=1), 1e-12)
    mx = (w * x).sum(axis=1) / sw
    my = (w * y).sum(axis=1) / sw
    dx = x - mx[:, None]
    dy = y - my[:, None]
    wdx = w * dx
    sxx = (wdx * dx).sum(axis=1)
    sxy = (wdx * dy).sum(axis=1)
    syy = (w * dy * dy).sum(axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    nx, ny = -np.sin(theta), np.cos(theta)
    return np.stack([nx, ny], axis=1), nx * mx + ny * my


def _line_covariance(
    m: int, sw: float, along_centroid: float, rss: float, spread: float, sigma: float
) -> FloatArray:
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
    return np.array([[s2 / sw + tc * tc * var_a, tc * var_a], [tc * var_a, var_a]])


def _segment_with(
    points: FloatArray,
    members: IntArray,
    rho: float,
    normal: FloatArray,
    seed: int,
    max_gap: float,
    origin: FloatArray,
    increment: float,
) -> IntArray:
    """The gap-free run of ``members`` (positions) along the line that holds ``seed``.

    A gap is a hole wider than ``max_gap`` *and* wider than 2.5 times the spacing expected
    between neighbouring beams there (``range^2 x increment / distance of the sensor to the
    line``, i.e. range x increment / cos(incidence)), so far or oblique walls, whose returns
    are sparse, are not cut up.
    """
    d = np.array([-normal[1], normal[0]])
    t = points[members] @ d
    order = np.argsort(t, kind="stable")
    ts = t[order]
    # the sensor's foot point on the line and its distance to it
    foot = float(d @ origin)
    dist = abs(rho - float(normal @ origin))
    r2 = dist * dist + (ts - foot) ** 2
    den = np.maximum(dist, 0.1 * np.sqrt(r2))
    # a reading at the sensor itself (r2 = 0, possible with range_min 0) has no spacing
    spacing = np.zeros_like(r2)
    np.divide(increment * r2, den, out=spacing, where=den > 0.0)
    allowed = np.maximum(max_gap, 2.5 * np.maximum(spacing[:-1], spacing[1:]))
    breaks = np.flatnonzero(np.diff(ts) > allowed) + 1
    bounds = np.concatenate([[0], breaks, [ts.shape[0]]])
    where = np.flatnonzero(members[order] == seed)
    if where.size:
        k = int(np.searchsorted(bounds, where[0], side="right")) - 1
    else:
        k = int(np.argmax(np.diff(bounds)))
    run: IntArray = members[order[bounds[k] : bounds[k + 1]]]
    return run


def _seed_runs(inl: BoolArray, cols: IntArray, circular: bool) -> BoolArray:
    """Per hypothesis (row), the inliers in the unbroken scan-order run holding its seed.

    ``inl`` is ``(K, F)`` over the free readings in scan order and ``cols`` the seeds'
    columns. A wall's readings are consecutive in the scan, so counting only this run
    rejects lines that collect scattered readings of several objects before the refit.
    """
    k, f = inl.shape
    run_id = np.cumsum(~inl, axis=1)
    seed_id = run_id[np.arange(k), cols]
    in_run = inl & (run_id == seed_id[:, None])
    if circular and f > 1:
        # a run may continue across the end of a full-circle scan
        wraps = inl[:, 0] & inl[:, -1] & (run_id[:, 0] != run_id[:, -1])
        if np.any(wraps):
            at_first = wraps & (seed_id == run_id[:, 0])
            at_last = wraps & (seed_id == run_id[:, -1])
            first = inl & (run_id == run_id[:, :1])
            last = inl & (run_id == run_id[:, -1:])
            in_run |= (at_first[:, None] & last) | (at_last[:, None] & first)
    return in_run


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
    assigned = np.zeros(m, dtype=bool)
    consensus = max(int(cfg.consensus), 3)
    if m < consensus or cfg.trials <= 0:
        return LineObservations.empty(), assigned
    pts = prep.points
    n_beams = prep.beams
    pos_of_beam = np.full(n_beams, -1, dtype=np.int64)
    pos_of_beam[prep.index] = np.arange(m)
    inc = abs(prep.angle_increment)
    half = n_beams if inc <= 0 else max(1, round(math.radians(cfg.window_deg) / inc))
    samples = max(int(cfg.samples), 1)
    batch = max(int(cfg.batch), 1)
    free = np.ones(m, dtype=bool)
    tried = np.zeros(m, dtype=bool)
    rhos: list[float] = []
    alphas: list[float] = []
    ends: list[FloatArray] = []
    covs: list[FloatArray] = []
    # a wall looser than this is not reported (its readings still count as wall): a short
    # segment far from its foot point has a loose rho (the angle error times the lever)
    max_var_rho = (cfg.max_sigma_rho_ratio * sigma) ** 2
    max_var_alpha = (cfg.max_sigma_alpha_per_m * sigma) ** 2
    trials_left = int(cfg.trials)
    since_found = 0
    while trials_left > 0:
        free_pos = np.flatnonzero(free)
        seedable = np.flatnonzero(free & ~tried)
        if free_pos.shape[0] < consensus or seedable.shape[0] == 0:
            break
        if since_found >= _trials_needed(cfg.confidence, consensus, seedable.shape[0]):
            break
        k = min(batch, trials_left)
        trials_left -= k
        since_found += k
        seeds = seedable[rng.integers(0, seedable.shape[0], size=k)]
        beams = prep.index[seeds][:, None] + rng.integers(-half, half + 1, size=(k, samples))
        if prep.circular:
            beams %= n_beams
            inside = np.ones(beams.shape, dtype=bool)
        else:
            inside = (beams >= 0) & (beams < n_beams)
            beams = np.clip(beams, 0, n_beams - 1)
        pos = pos_of_beam[beams]
        ok = inside & (pos >= 0)
        ok[ok] = free[pos[ok]]
        pos = np.where(ok, pos, seeds[:, None])
        sel = np.concatenate([seeds[:, None], pos], axis=1)
        w = np.concatenate([np.ones((k, 1)), ok.astype(np.float64)], axis=1)
        usable = w.sum(axis=1) >= 3
        normal, rho = _batch_tls(pts[sel], w)
        fpt = pts[free_pos].T
        inl = np.abs(normal @ fpt - rho[:, None]) < cfg.distance
        in_run = _seed_runs(inl, np.searchsorted(free_pos, seeds), prep.circular)
        counts = np.where(usable, in_run.sum(axis=1), 0)
        weak = counts < consensus
        if np.any(weak):
            # readings whose neighbourhood gave no line are not seeded again
            tried[free_pos[np.any(in_run[weak], axis=0)]] = True
            tried[seeds[weak]] = True
        cand = np.flatnonzero(~weak)
        if cand.size == 0:
            continue
        # the run must also be long enough along its line
        along = np.stack([-normal[cand, 1], normal[cand, 0]], axis=1) @ fpt
        mask = in_run[cand]
        extent = np.where(mask, along, -np.inf).max(axis=1) - np.where(mask, along, np.inf).min(
            axis=1
        )
        cand = cand[extent >= cfg.min_length]
        for j in cand[np.argsort(-counts[cand], kind="stable")]:
            col = inl[j] & free[free_pos]
            if int(col.sum()) < consensus:
                continue
            line = _accept(
                pts, free, free_pos[col], int(seeds[j]), cfg, sigma, consensus, prep.origin, inc
            )
            if line is None:
                # its readings need not seed the same failing hypothesis again
                tried[free_pos[col]] = True
                tried[seeds[j]] = True
                continue
            r, a, e, c, members = line
            if c[0, 0] <= max_var_rho and c[1, 1] <= max_var_alpha:
                rhos.append(r)
                alphas.append(a)
                ends.append(e)
                covs.append(c)
            free[members] = False
            assigned[members] = True
            since_found = 0
    if not rhos:
        return LineObservations.empty(), assigned
    lines = LineObservations(np.array(rhos), np.array(alphas), np.stack(ends), np.stack(covs))
    return lines, assigned


def _accept(
    pts: FloatArray,
    free: BoolArray,
    members: IntArray,
    seed: int,
    cfg: RansacConfig,
    sigma: float,
    consensus: int,
    origin: FloatArray,
    increment: float,
) -> tuple[float, float, FloatArray, FloatArray, IntArray] | None:
    """Refit a hypothesis on its consensus set; the wall it gives, or None when it fails."""
    rho, alpha = fit_line_tls(pts[members])
    normal = np.array([math.cos(alpha), math.sin(alpha)])
    free_pos = np.flatnonzero(free)
    members = free_pos[np.abs(pts[free_pos] @ normal - rho) < cfg.distance]
    if members.shape[0] < consensus:
        return None
    run = _segment_with(pts, members, rho, normal, seed, cfg.max_gap, origin, increment)
    if run.shape[0] < consensus:
        return None
    seg = pts[run]
    # weighted TLS on the segment, the weights from the consensus line's incidence angles
    # (a second pass changes the line by a small fraction of its standard deviation)
    w = _incidence_weights(seg, origin, alpha, cfg.min_cos_incidence)
    rho, alpha, tc, rss, spread, sw = _weighted_moments(seg, w)
    ca, sa = math.cos(alpha), math.sin(alpha)
    t = seg @ np.array([-sa, ca])
    t0, t1 = float(t.min()), float(t.max())
    if t1 - t0 < cfg.min_length:
        return None
    ends = np.array(
        [[rho * ca - t0 * sa, rho * sa + t0 * ca], [rho * ca - t1 * sa, rho * sa + t1 * ca]]
    )
    cov = _line_covariance(run.shape[0], sw, tc, rss, spread, sigma)
    return rho, alpha, ends, cov, run
