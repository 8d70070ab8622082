"""Cylinders: mean-shift clustering of the non-wall readings, then a circle fit per cluster.

Mean-shift (seed 001): every reading starts a candidate centroid ``x`` which moves to the
kernel-weighted mean of its neighbours, ``x <- sum K(x_j - x) x_j / sum K(x_j - x)``, until it
stops; candidates that end within half a bandwidth of each other form one cluster. Each
cluster gets an algebraic (Kasa) circle fit, refined by geometric Gauss-Newton; a lidar sees
only the near side of a cylinder, so the fit works on arcs and the checks expect the centre
*behind* the arc. Clusters that are not circular (large residual, impossible radius, centre
in front of the arc, arc narrower than the cylinder's visible width) are rejected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from perception.config import MeanShiftConfig
from perception.errors import PerceptionError
from perception.lidar._scan import PreparedScan
from semslam.core.types import BoolArray, FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class CircleFits:
    """Accepted circles: centres ``(K, 2)``, radii ``(K,)``, xy covariance ``(K, 2, 2)``,
    RMS residuals ``(K,)`` and, for each, the positions of its readings."""

    centres: FloatArray
    radii: FloatArray
    covariance: FloatArray
    rms: FloatArray
    members: tuple[IntArray, ...]

    @classmethod
    def empty(cls) -> CircleFits:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2, 2)), np.zeros(0), ())

    def __len__(self) -> int:
        return int(self.radii.shape[0])


def mean_shift(
    points: FloatArray, bandwidth: float, kernel: str = "flat", max_iterations: int = 30
) -> tuple[IntArray, FloatArray]:
    """Cluster ``(M, 2)`` points; returns a label per point and the ``(K, 2)`` modes."""
    m = points.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    if kernel not in ("flat", "gaussian"):
        raise PerceptionError(f"mean_shift.kernel must be 'flat' or 'gaussian', got {kernel!r}")
    h2 = bandwidth * bandwidth
    x = points.copy()
    active = np.arange(m)
    tol2 = (1e-2 * bandwidth) ** 2
    pn = (points * points).sum(axis=1)
    for _ in range(max(int(max_iterations), 0)):
        xa = x[active]
        d2 = (xa * xa).sum(axis=1)[:, None] + pn[None, :] - 2.0 * (xa @ points.T)
        if kernel == "flat":
            w = (d2 < h2).astype(np.float64)
        else:
            w = np.exp(-0.5 * np.maximum(d2, 0.0) / h2) * (d2 < 9.0 * h2)
        sw = w.sum(axis=1)
        good = sw > 0
        new = xa.copy()
        new[good] = (w[good] @ points) / sw[good, None]
        moved = ((new - xa) ** 2).sum(axis=1) > tol2
        x[active] = new
        active = active[moved]
        if active.size == 0:
            break
    # merge candidates that converged to the same mode (within half a bandwidth)
    labels = np.full(m, -1, dtype=np.int64)
    modes: list[FloatArray] = []
    for i in range(m):
        if labels[i] >= 0:
            continue
        near = (labels < 0) & (((x - x[i]) ** 2).sum(axis=1) < 0.25 * h2)
        labels[near] = len(modes)
        modes.append(x[near].mean(axis=0))
    return labels, np.array(modes).reshape(-1, 2)


#: a silhouette bound whose distance to the centre changes by more than 1 - this per unit
#: of radius (the centre moving with the radius) does not bound the radius
SILHOUETTE_MIN_SLOPE = 0.1


def fit_circles(
    clusters: Sequence[FloatArray],
    origin: FloatArray | None = None,
    iterations: int = 5,
    min_cos: float = 0.3,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Batched circle fits: Kasa (algebraic) then Gauss-Newton on geometric distances.

    With the sensor ``origin`` given, each reading's distance to the circle is weighted by
    ``1 / cos^2(incidence)`` (capped), the maximum-likelihood weighting when the noise is
    along the beam. Returns centres ``(K, 2)``, radii ``(K,)``, RMS residuals ``(K,)`` in
    range-noise units and ``J^T W J`` ``(K, 3, 3)`` at the solution (unit noise).
    """
    k = len(clusters)
    if k == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3, 3))
    sizes = np.array([c.shape[0] for c in clusters])
    pmax = int(sizes.max())
    pts = np.zeros((k, pmax, 2))
    w = np.zeros((k, pmax))
    for i, c in enumerate(clusters):
        pts[i, : c.shape[0]] = c
        w[i, : c.shape[0]] = 1.0
    nw = np.maximum(w.sum(axis=1), 1.0)
    mean = (pts * w[:, :, None]).sum(axis=1) / nw[:, None]
    p = (pts - mean[:, None, :]) * w[:, :, None]
    # Kasa: x^2 + y^2 + D x + E y + F = 0 in least squares (centred coordinates)
    z = (p * p).sum(axis=2)
    a = np.concatenate([p, w[:, :, None]], axis=2)
    at = np.transpose(a, (0, 2, 1))
    ata = at @ a
    atb = -(at @ z[:, :, None])[:, :, 0]
    scale = np.maximum(np.trace(ata, axis1=1, axis2=2), 1e-12)
    ata += (1e-12 * scale)[:, None, None] * np.eye(3)
    sol = np.linalg.solve(ata, atb[:, :, None])[:, :, 0]
    c = -0.5 * sol[:, :2]
    r = np.sqrt(np.maximum((c * c).sum(axis=1) - sol[:, 2], 1e-12))
    jtj = np.zeros((k, 3, 3))
    if origin is not None:
        ray = pts - np.asarray(origin, dtype=np.float64)[None, None, :]
        ray /= np.maximum(np.hypot(ray[:, :, 0], ray[:, :, 1]), 1e-12)[:, :, None]
    omega = w
    for _ in range(iterations):
        dvec = p - c[:, None, :]
        dist = np.sqrt(np.maximum((dvec * dvec).sum(axis=2), 1e-18))
        radial = dvec / dist[:, :, None]
        if origin is not None:
            # range noise moves a reading along its beam: radially that is sigma * cos(incidence)
            cos_inc = np.abs((ray * radial).sum(axis=2))
            omega = w / np.maximum(cos_inc, max(min_cos, 1e-3)) ** 2
        e = (dist - r[:, None]) * w
        j = np.empty((k, pmax, 3))
        j[:, :, :2] = -radial
        j[:, :, 2] = -1.0
        j *= w[:, :, None]
        jwt = np.transpose(j * omega[:, :, None], (0, 2, 1))
        jtj = jwt @ j
        jte = (jwt @ e[:, :, None])[:, :, 0]
        lam = 1e-9 * np.maximum(np.trace(jtj, axis1=1, axis2=2), 1e-12)
        step = np.linalg.solve(jtj + lam[:, None, None] * np.eye(3), -jte[:, :, None])[:, :, 0]
        c = c + step[:, :2]
        r = r + step[:, 2]
        if float(np.max(np.abs(step))) < 1e-6:
            break
    dvec = p - c[:, None, :]
    dist = np.sqrt(np.maximum((dvec * dvec).sum(axis=2), 1e-18))
    e = (dist - np.abs(r)[:, None]) * w
    rms = np.sqrt((omega * e * e).sum(axis=1) / nw)
    return c + mean, np.abs(r), rms, jtj


def silhouette_update(
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    origin: FloatArray,
    rays: FloatArray,
    ray_kind: IntArray,
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Condition circle fits on their silhouettes (the bias correction of a short arc).

    The arc's curvature fixes the radius loosely (few readings, 1 cm noise), but the scan
    also says where the cylinder's silhouette is: the outermost readings' beams (``ray_kind
    -1``) hit it, so ``r >= `` their distance from the centre, and the beams just beyond
    (``+1``) saw something farther, so ``r <=`` theirs. The centre moves with the radius
    (their fitted correlation), so each bound is linearised along that line. The fit's
    radius is a Gaussian ``N(r, var_r)``; restricted to ``[lo, hi]`` its mean and variance
    are those of a truncated normal, and the centre and the covariance follow by Gaussian
    conditioning on the radius.
    Returns the updated centres, radii, ``(K, 3, 3)`` covariances and a mask of the fits
    whose silhouette is consistent (the interval is not empty and not far in the tail).
    """
    from scipy.special import ndtr

    var_r = np.maximum(cov3[:, 2, 2], 1e-12)
    sd = np.sqrt(var_r)
    gain = cov3[:, :, 2] / var_r[:, None]
    # a change dr of the radius moves the centre by gain * dr (they are correlated), and
    # with it each ray's distance |q| from the centre: |q| + a dr. The constraint
    # kind * (|q| - r) >= 0 is then c0 + c1 dr >= 0, a bound on dr unless c1 ~ 0 (a bound
    # that moves with the radius says nothing about it).
    v = centres - origin
    ux, uy = rays[:, :, 0], rays[:, :, 1]
    qs = ux * v[:, 1, None] - uy * v[:, 0, None]
    a = np.where(qs < 0, -1.0, 1.0) * (ux * gain[:, 1, None] - uy * gain[:, 0, None])
    kind = ray_kind.astype(np.float64)
    c0 = kind * (np.abs(qs) - radii[:, None])
    c1 = kind * (a - 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -c0 / c1
    lo = np.where((kind != 0) & (c1 > SILHOUETTE_MIN_SLOPE), bound, -np.inf).max(axis=1)
    hi = np.where((kind != 0) & (c1 < -SILHOUETTE_MIN_SLOPE), bound, np.inf).min(axis=1)
    # standardised bounds, clipped: beyond 30 sigma a bound is as good as infinite
    al = np.clip(lo / sd, -30.0, 30.0)
    be = np.clip(hi / sd, -30.0, 30.0)
    mass = ndtr(be) - ndtr(al)
    ok = (hi >= lo) & (mass > 1e-6)
    pa = np.exp(-0.5 * al * al) / math.sqrt(2.0 * math.pi)
    pb = np.exp(-0.5 * be * be) / math.sqrt(2.0 * math.pi)
    zm = np.maximum(mass, 1e-12)
    shift = (pa - pb) / zm
    ratio = np.clip(1.0 + (al * pa - be * pb) / zm - shift * shift, 1e-6, 1.0)
    new_r = np.where(ok, radii + sd * shift, radii)
    new_var = np.where(ok, var_r * ratio, var_r)
    new_c = centres + gain[:, :2] * (new_r - radii)[:, None]
    cov = cov3 + gain[:, :, None] * gain[:, None, :] * (new_var - var_r)[:, None, None]
    return new_c, new_r, cov, ok


def _silhouette_rays(
    prep: PreparedScan, groups: Sequence[IntArray], margin: float
) -> tuple[FloatArray, IntArray]:
    """Per cluster, the beams that bound its silhouette: the outermost readings' beams
    (must hit) and, beyond each, the first beam that is not a dropout when it saw something
    farther or nothing at all (must miss). ``(K, 4, 2)`` unit rays and ``(K, 4)`` kinds."""
    k = len(groups)
    n = prep.beams
    rays = np.zeros((k, 4, 2))
    kind = np.zeros((k, 4), dtype=np.int64)
    inc = prep.angle_increment
    if n == 0 or inc == 0.0:
        return rays, kind
    raw_valid = prep.valid
    full = np.full(n, np.nan)
    full[prep.index] = prep.ranges
    beams = np.empty((k, 4), dtype=np.int64)
    for g, members in enumerate(groups):
        b = prep.index[members]
        if prep.circular and b.size and int(b.max() - b.min()) > n // 2:
            b = np.where(b < n // 2, b + n, b)
        first, last = int(b.min()), int(b.max())
        far = float(prep.ranges[members].max()) + margin
        beams[g, 0], beams[g, 1] = first, last
        kind[g, 0] = kind[g, 1] = -1
        for slot, start, step in ((2, first - 1, -1), (3, last + 1, 1)):
            for off in range(2):
                bb = start + off * step
                if not prep.circular and (bb < 0 or bb >= n):
                    break
                bm = bb % n
                if raw_valid[bm]:
                    if full[bm] > far:
                        beams[g, slot], kind[g, slot] = bb, 1
                    break
                if prep.no_return[bm]:
                    beams[g, slot], kind[g, slot] = bb, 1
                    break
                # a dropout: look one beam further
    ang = prep.angle_min + inc * beams.astype(np.float64) + prep.lidar_theta
    rays[:, :, 0] = np.cos(ang)
    rays[:, :, 1] = np.sin(ang)
    return rays, kind


def extract_cylinders(
    prep: PreparedScan, positions: IntArray, cfg: MeanShiftConfig, sigma: float
) -> CircleFits:
    """Cylinders among the readings ``positions`` of ``prep`` (the ones no wall took)."""
    points = prep.points[positions]
    origin = prep.origin
    angle_increment = prep.angle_increment
    if points.shape[0] < max(cfg.min_points, 3):
        return CircleFits.empty()
    labels, _ = mean_shift(points, cfg.bandwidth, cfg.kernel, cfg.max_iterations)
    order = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.flatnonzero(np.diff(labels[order])) + 1])
    sizes = np.diff(np.append(starts, order.shape[0]))
    sorted_pts = points[order]
    span = np.maximum.reduceat(sorted_pts, starts, axis=0) - np.minimum.reduceat(
        sorted_pts, starts, axis=0
    )
    # enough readings, and no wider than a diameter (the visible arc of a cylinder)
    fits = (sizes >= max(cfg.min_points, 3)) & (
        (span * span).sum(axis=1) <= (2.0 * cfg.max_radius + 3.0 * cfg.max_residual) ** 2
    )
    groups = [
        order[a : a + n] for a, n in zip(starts[fits].tolist(), sizes[fits].tolist(), strict=True)
    ]
    if not groups:
        return CircleFits.empty()
    centres, radii, rms, jtj = fit_circles(
        [points[g] for g in groups], origin, min_cos=cfg.min_cos_incidence
    )
    sizes = np.array([g.shape[0] for g in groups], dtype=np.float64)
    s = np.maximum(sigma, rms * np.sqrt(sizes / np.maximum(sizes - 3.0, 1.0)))
    cov3 = np.linalg.inv(jtj + 1e-12 * np.eye(3)) * (s * s)[:, None, None]
    rays, kind = _silhouette_rays(prep, [positions[g] for g in groups], cfg.silhouette_margin)
    # where the silhouette contradicts the fit (a mixed pixel at the edge), the fit stands
    centres, radii, cov3, _ = silhouette_update(centres, radii, cov3, origin, rays, kind)
    cov = 0.5 * (cov3[:, :2, :2] + np.transpose(cov3[:, :2, :2], (0, 2, 1)))
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    with np.errstate(invalid="ignore"):
        # a fit this loose is not reported: its centre could be anywhere within centimetres
        major = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)
        sharp = major <= (cfg.max_centre_sigma_ratio * sigma) ** 2
    keep = sharp & _plausible(points, groups, centres, radii, rms, origin, angle_increment, cfg)
    if not np.any(keep):
        return CircleFits.empty()
    idx = np.flatnonzero(keep)
    return CircleFits(
        centres[idx], radii[idx], cov[idx], rms[idx], tuple(positions[groups[i]] for i in idx)
    )


def _plausible(
    points: FloatArray,
    groups: Sequence[IntArray],
    centres: FloatArray,
    radii: FloatArray,
    rms: FloatArray,
    origin: FloatArray,
    angle_increment: float,
    cfg: MeanShiftConfig,
) -> BoolArray:
    inc = abs(angle_increment)
    with np.errstate(invalid="ignore"):
        fit_ok = (
            np.all(np.isfinite(centres), axis=1)
            & np.isfinite(radii)
            & np.isfinite(rms)
            & (radii >= cfg.min_radius)
            & (radii <= cfg.max_radius)
            & (rms <= cfg.max_residual)
        )
    # per reading of every group at once: its range and its bearing off the centre's
    sizes = np.array([g.shape[0] for g in groups])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    owner = np.repeat(np.arange(len(groups)), sizes)
    rel = points[np.concatenate(list(groups))] - origin
    cen = centres - origin
    dc = np.hypot(cen[:, 0], cen[:, 1])
    mid = np.arctan2(cen[:, 1], cen[:, 0])
    near = np.add.reduceat(np.hypot(rel[:, 0], rel[:, 1]), starts) / sizes
    dev = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - mid[owner] + math.pi, 2.0 * math.pi) - math.pi
    span = np.maximum.reduceat(dev, starts) - np.minimum.reduceat(dev, starts)
    with np.errstate(invalid="ignore"):
        visible = 2.0 * np.arcsin(np.clip(radii / np.maximum(dc, 1e-12), 0.0, 1.0))
        keep = (
            fit_ok
            # the sensor is outside the cylinder and the centre lies behind the arc it sees
            & (dc > 1.05 * radii)
            & (dc - near >= 0.3 * radii)
            # the arc is as wide as the cylinder looks from here (or a good part of it)
            & (span <= visible + 2.0 * inc + 1e-9)
            & (span >= cfg.min_arc_fraction * visible - inc)
        )
    out: BoolArray = keep
    return out
