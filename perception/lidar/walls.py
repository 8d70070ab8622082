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
from perception.lidar import _kernels
from perception.lidar._scan import PreparedScan
from semslam.core.observations import LineObservations
from semslam.core.types import BoolArray, FloatArray

#: one wall: rho, alpha, the endpoints (x0, y0, x1, y1) and the (rho, alpha) covariance
Wall = tuple[float, float, float, float, float, float, list[list[float]]]


def _line_fit(
    points: FloatArray, weights: FloatArray | None = None
) -> tuple[float, float, float, float, float, float, float]:
    """(Weighted) TLS line of ``(M, 2)`` points: Hesse ``rho >= 0`` with its unit normal
    ``(nx, ny)``, the weighted centroid's position along the line, the weighted residual
    sum of squares and spread along the line (the weighted scatter matrix's two
    eigenvalues) and the weight sum. ``weights`` None means all 1."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    w = np.ones(pts.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    out: tuple[float, float, float, float, float, float, float] = _kernels.line_fit(
        np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), w
    )
    return out


def fit_line_tls(points: FloatArray) -> tuple[float, float]:
    """Total least squares line through ``(M, 2)`` points, as Hesse ``(rho >= 0, alpha)``."""
    rho, nx, ny, *_ = _line_fit(points)
    return rho, math.atan2(ny, nx)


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
        cols = free_pos.searchsorted(seeds)
        # per hypothesis: its TLS line's inliers, the seed's run (weak ones marked as tried)
        inl, counts, is_cand = _kernels.ransac_batch(
            px,
            py,
            pos,
            ok,
            free_pos,
            seeds,
            cols,
            float(cfg.distance),
            prep.circular,
            consensus,
            float(cfg.min_length),
            tried,
        )
        cand = is_cand.nonzero()[0]
        if cand.size == 0:
            continue
        accepted, sizes = _kernels.accept_batch(
            px[free_pos],
            py[free_pos],
            prep.ranges[free_pos],
            free_pos,
            inl,
            cand[(-counts[cand]).argsort(kind="stable")],
            cols,
            seeds,
            free,
            tried,
            float(cfg.distance),
            float(cfg.max_gap),
            float(cfg.min_length),
            float(cfg.min_cos_incidence),
            origin[0],
            origin[1],
            inc,
            consensus,
        )
        for vals, n in zip(accepted.tolist(), sizes.tolist(), strict=True):
            wall = _wall(vals, n, sigma)
            if wall[6][0][0] <= max_var_rho and wall[6][1][1] <= max_var_alpha:
                found.append(wall)
            since_found = 0
    assigned: BoolArray = ~free[:m]
    if not found:
        return LineObservations.empty(), assigned
    rows = np.array([f[:6] for f in found])
    ends = rows[:, 2:6].reshape(-1, 2, 2)
    lines = LineObservations.trusted(
        rows[:, 0], rows[:, 1], ends, np.array([f[6] for f in found], dtype=np.float64)
    )
    return lines, assigned


def _wall(vals: list[float], n: int, sigma: float) -> Wall:
    """The wall of an accepted hypothesis: ``vals`` from ``_kernels.accept_wall`` (the
    weighted TLS line of its ``n`` readings and their extent along it)."""
    rho, nx, ny, along, rss, spread, sw, t0, t1 = vals
    cov = _line_covariance(n, sw, along, rss, spread, sigma)
    return (
        rho,
        math.atan2(ny, nx),
        rho * nx - t0 * ny,
        rho * ny + t0 * nx,
        rho * nx - t1 * ny,
        rho * ny + t1 * nx,
        cov,
    )
