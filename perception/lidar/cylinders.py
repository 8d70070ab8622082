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

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from perception.config import MeanShiftConfig
from perception.errors import PerceptionError
from perception.lidar import _kernels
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
    lab, x = _mean_shift_labels(points, bandwidth, kernel, max_iterations)
    if lab.shape[0] == 0:
        return lab, np.zeros((0, 2))
    n_modes = int(lab.max()) + 1
    counts = np.bincount(lab, minlength=n_modes).astype(np.float64)
    modes = (
        np.stack([np.bincount(lab, x[:, 0], n_modes), np.bincount(lab, x[:, 1], n_modes)], axis=1)
        / counts[:, None]
    )
    return lab, modes


def _mean_shift_labels(
    points: FloatArray, bandwidth: float, kernel: str, max_iterations: int
) -> tuple[IntArray, FloatArray]:
    """Mean-shift labels of ``(M, 2)`` points and where each candidate ended."""
    m = points.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    if kernel not in ("flat", "gaussian"):
        raise PerceptionError(f"mean_shift.kernel must be 'flat' or 'gaussian', got {kernel!r}")
    labels, x = _kernels.mean_shift_labels(
        np.ascontiguousarray(points, dtype=np.float64),
        float(bandwidth),
        kernel == "gaussian",
        int(max_iterations),
    )
    return labels, x


#: a silhouette bound whose distance to the centre changes by more than 1 - this per unit
#: of radius (the centre moving with the radius) does not bound the radius
SILHOUETTE_MIN_SLOPE = 0.1
#: Gauss-Newton: at most GN_ITERATIONS steps; it stops once every fit has converged
#: (step below GN_TOLERANCE, m) or is diverging (step above DIVERGING_STEP after the
#: first); a fit whose last step exceeds GN_CONVERGED is not converged and not reported
GN_ITERATIONS = 6
GN_TOLERANCE = 1e-3
GN_CONVERGED = 1e-3
DIVERGING_STEP = 0.1


#: a silhouette posterior with fewer effective importance samples than this is not
#: trusted (its covariance would be a few samples' scatter): the cylinder is not reported
POSTERIOR_MIN_ESS = 20.0

_EYE3 = np.eye(3)


@functools.lru_cache(maxsize=4)
def posterior_draws(samples: int) -> FloatArray:
    """The fixed standard normal draws ``(samples, 3)`` of the silhouette posterior (the
    same every call, so the extractor stays a pure function of scan and configuration)."""
    z: FloatArray = np.random.default_rng(20261217).standard_normal((samples, 3))
    z.setflags(write=False)
    return z


#: the beam directions of an unweighted fit (not read)
_NO_RAYS = np.zeros((0, 2))


def _fit_flat(
    pts: FloatArray,
    starts: IntArray,
    sizes: IntArray,
    rays: FloatArray | None,
    iterations: int,
    min_cos: float,
    max_radius: float = math.inf,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """Circle fits of the ``K`` clusters stored one after the other in ``pts`` (cluster
    ``k`` at ``starts[k]``, ``sizes[k]`` readings), with unit beam directions ``rays`` or
    None (unweighted). Centres, radii, RMS residuals, ``J^T W J`` and which fits converged.

    Gauss-Newton stops when every fit has converged (step below ``GN_TOLERANCE``) or, after
    the first step, steps more than ``DIVERGING_STEP`` or has a radius beyond 1.25
    ``max_radius``: such a fit is no cylinder, and it does not hold the others up (the
    first is reported as not converged, the second fails the radius check).
    """
    centres, radii, rms, jtj, converged = _kernels.fit_circles_flat(
        np.ascontiguousarray(pts, dtype=np.float64),
        starts.astype(np.int64),
        sizes.astype(np.int64),
        _NO_RAYS if rays is None else np.ascontiguousarray(rays, dtype=np.float64),
        rays is not None,
        int(iterations),
        float(min_cos),
        float(max_radius),
        GN_TOLERANCE,
        GN_CONVERGED,
        DIVERGING_STEP,
    )
    return centres, radii, rms, jtj, converged


def _information(
    pts: FloatArray,
    starts: IntArray,
    rays: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    min_cos: float,
) -> FloatArray:
    """``J^T W J`` (unit noise) of the circles ``(centres, radii)`` for their clusters'
    readings ``pts`` (cluster ``k`` from ``starts[k]``), weighted as in the fit."""
    sizes = np.diff(np.append(starts, pts.shape[0]))
    s, _ = _kernels.circle_normal_equations(
        pts, starts, sizes, rays, True, centres, radii, float(min_cos)
    )
    jtj: FloatArray = s[:, :, :3]
    return jtj


def fit_circles(
    clusters: Sequence[FloatArray],
    origin: FloatArray | None = None,
    iterations: int = GN_ITERATIONS,
    min_cos: float = 0.3,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Batched circle fits: Kasa (algebraic) then Gauss-Newton on geometric distances.

    With the sensor ``origin`` given, each reading's distance to the circle is weighted by
    ``1 / cos^2(incidence)`` (capped), the maximum-likelihood weighting when the noise is
    along the beam. Returns centres ``(K, 2)``, radii ``(K,)``, RMS residuals ``(K,)`` in
    range-noise units (infinite for a fit that did not converge) and ``J^T W J``
    ``(K, 3, 3)`` at the solution (unit noise).
    """
    k = len(clusters)
    if k == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3, 3))
    sizes = np.array([c.shape[0] for c in clusters])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pts = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1, 2) for c in clusters])
    rays = None
    if origin is not None:
        rays = pts - np.asarray(origin, dtype=np.float64)
        rays /= np.maximum(np.hypot(rays[:, 0], rays[:, 1]), 1e-12)[:, None]
    centres, radii, rms, jtj, converged = _fit_flat(pts, starts, sizes, rays, iterations, min_cos)
    rms[~converged] = np.inf
    return centres, radii, rms, jtj


def silhouette_bounds(
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    origin: FloatArray,
    rays: FloatArray,
    ray_kind: IntArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The radius changes ``[lo, hi]`` that the silhouette rays allow (``-inf`` / ``inf``
    where no ray bounds that side) and the centre's gain ``(K, 3)`` per unit of radius.

    The outermost readings' beams (``ray_kind -1``) hit the cylinder, so ``r >= `` their
    distance from the centre, and the beams just beyond (``+1``) missed it, so ``r <=``
    theirs. A change ``dr`` of the radius moves the centre by ``gain * dr`` (their fitted
    correlation), and with it each ray's distance ``|q|`` from the centre: ``|q| + a dr``.
    The constraint ``kind * (|q| - r) >= 0`` is then ``c0 + c1 dr >= 0``, a bound on
    ``dr`` unless ``c1 ~ 0`` (a bound that moves with the radius says nothing about it).
    """
    lo, hi, gain = _kernels.silhouette_bounds(
        *_silhouette_args(centres, radii, cov3, origin, rays, ray_kind)
    )
    return lo, hi, gain


def _silhouette_args(
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    origin: FloatArray,
    rays: FloatArray,
    ray_kind: IntArray,
) -> tuple[FloatArray, FloatArray, FloatArray, float, float, FloatArray, IntArray, float]:
    """The silhouette kernels' arguments: contiguous float64 / int64 arrays."""
    o = np.asarray(origin, dtype=np.float64).reshape(2)
    return (
        np.ascontiguousarray(centres, dtype=np.float64),
        np.ascontiguousarray(radii, dtype=np.float64),
        np.ascontiguousarray(cov3, dtype=np.float64),
        float(o[0]),
        float(o[1]),
        np.ascontiguousarray(rays, dtype=np.float64),
        np.ascontiguousarray(ray_kind, dtype=np.int64),
        SILHOUETTE_MIN_SLOPE,
    )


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
    also says where the cylinder's silhouette is (:func:`silhouette_bounds`). The fit's
    radius is a Gaussian ``N(r, var_r)``; restricted to ``[lo, hi]`` its mean and variance
    are those of a truncated normal, and the centre and the covariance follow by Gaussian
    conditioning on the radius.
    Returns the updated centres, radii, ``(K, 3, 3)`` covariances and a mask of the fits
    whose silhouette is consistent (the interval is not empty and not far in the tail).
    """
    new_c, new_r, cov, ok = _kernels.silhouette_update(
        *_silhouette_args(centres, radii, cov3, origin, rays, ray_kind)
    )
    return new_c, new_r, cov, ok


def _silhouette_rays(
    prep: PreparedScan,
    beams: IntArray,
    ranges: FloatArray,
    starts: IntArray,
    margin: float,
) -> tuple[FloatArray, IntArray, FloatArray]:
    """Per cluster (its readings' ``beams`` and ``ranges`` stored one cluster after the
    other from ``starts``), the beams that bound its silhouette: the outermost readings'
    beams (must hit) and, beyond each, the first beam that is not a dropout when it saw
    something farther or nothing at all (must miss). ``(K, 4, 2)`` unit rays, ``(K, 4)``
    kinds (-1 hit, +1 miss, 0 none) and the arc's angular width in beams (last - first)."""
    k = starts.shape[0]
    n = prep.beams
    inc = prep.angle_increment
    rays = np.zeros((k, 4, 2))
    kind = np.zeros((k, 4), dtype=np.int64)
    if n == 0 or inc == 0.0 or k == 0:
        return rays, kind, np.zeros(k)
    first = np.minimum.reduceat(beams, starts)
    last = np.maximum.reduceat(beams, starts)
    if prep.circular:
        # a cluster across the end of a full-circle scan: unwrap its beams
        wraps = (last - first) > n // 2
        if wraps.any():
            sizes = np.diff(np.append(starts, beams.shape[0]))
            b = np.where((beams < n // 2) & np.repeat(wraps, sizes), beams + n, beams)
            first = np.minimum.reduceat(b, starts)
            last = np.maximum.reduceat(b, starts)
    far = np.maximum.reduceat(ranges, starts) + margin
    full = np.full(n, np.nan)
    full[prep.index] = prep.ranges
    # per beam: 1 = misses a cylinder whose readings reach ``far`` (farther or no return),
    # 0 = a dropout (look one beam further), -1 = a closer return (says nothing)
    out = np.empty((k, 4), dtype=np.int64)
    out[:, 0], out[:, 1], out[:, 2], out[:, 3] = first - 1, first - 2, last + 1, last + 2
    inside = np.ones(out.shape, dtype=bool) if prep.circular else (out >= 0) & (out < n)
    bm = out % n
    with np.errstate(invalid="ignore"):
        # "nothing there" says the beam missed only if the cylinder's silhouette would
        # have been within range: near the maximum range a beam that grazed the cylinder
        # beyond it reads nothing too
        miss = (prep.valid[bm] & (full[bm] > far[:, None])) | (
            prep.no_return[bm] & (far < prep.range_max)[:, None]
        )
    dropout = ~prep.valid[bm] & ~prep.no_return[bm]
    miss &= inside
    dropout &= inside
    beam_sel = np.empty((k, 4), dtype=np.int64)
    beam_sel[:, 0], beam_sel[:, 1] = first, last
    kind[:, 0] = kind[:, 1] = -1
    for slot, near, beyond in ((2, 0, 1), (3, 2, 3)):
        use_beyond = ~miss[:, near] & dropout[:, near] & miss[:, beyond]
        kind[:, slot] = np.where(miss[:, near] | use_beyond, 1, 0)
        beam_sel[:, slot] = np.where(use_beyond, out[:, beyond], out[:, near])
    ang = prep.angle_min + inc * beam_sel.astype(np.float64) + prep.lidar_theta
    rays[:, :, 0] = np.cos(ang)
    rays[:, :, 1] = np.sin(ang)
    return rays, kind, (last - first).astype(np.float64)


def extract_cylinders(
    prep: PreparedScan, positions: IntArray, cfg: MeanShiftConfig, sigma: float
) -> CircleFits:
    """Cylinders among the readings ``positions`` of ``prep`` (the ones no wall took)."""
    points = prep.points[positions]
    origin = prep.origin
    if points.shape[0] < max(cfg.min_points, 3):
        return CircleFits.empty()
    labels, _ = _mean_shift_labels(points, cfg.bandwidth, cfg.kernel, cfg.max_iterations)
    order = np.argsort(labels, kind="stable")
    sizes = np.bincount(labels)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    sorted_pts = points[order]
    span = np.maximum.reduceat(sorted_pts, starts, axis=0) - np.minimum.reduceat(
        sorted_pts, starts, axis=0
    )
    # enough readings, and no wider than a diameter (the visible arc of a cylinder)
    fits = (sizes >= max(cfg.min_points, 3)) & (
        np.einsum("ij,ij->i", span, span) <= (2.0 * cfg.max_radius + 3.0 * cfg.max_residual) ** 2
    )
    if not fits.any():
        return CircleFits.empty()
    # the fitted clusters' readings, one cluster after the other
    sel = order[fits[labels[order]]]
    sizes = sizes[fits]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pos = positions[sel]
    pts = points[sel]
    rng = prep.ranges[pos]
    rays = (pts - origin) / np.maximum(rng, 1e-12)[:, None]
    centres, radii, rms, jtj, converged = _fit_flat(
        pts, starts, sizes, rays, GN_ITERATIONS, cfg.min_cos_incidence, cfg.max_radius
    )
    with np.errstate(invalid="ignore"):
        if not (converged & (rms <= cfg.max_residual)).any():
            # no cluster is circular: nothing to condition or check
            return CircleFits.empty()
    nf = sizes.astype(np.float64)
    s = np.maximum(sigma, rms * np.sqrt(nf / np.maximum(nf - 3.0, 1.0)))
    # the radius-centre correlation (the gains) does not depend on the noise scale
    unit_cov3 = np.linalg.inv(jtj + 1e-12 * _EYE3)
    srays, kind, width = _silhouette_rays(prep, prep.index[pos], rng, starts, cfg.silhouette_margin)
    # the covariance at the fit is most over-confident exactly when the fit is wrong (a
    # too-small radius makes the edge readings look grazing: heavy weights); evaluated
    # at the middle of the radius interval the silhouette allows, it is not tied to the
    # range noise of this scan
    lo, hi, gain = silhouette_bounds(centres, radii, unit_cov3, origin, srays, kind)
    both = np.isfinite(lo) & np.isfinite(hi) & (hi >= lo)
    # the middle only where both sides are bounded: an open side's lo + hi is -inf + inf
    dr = np.zeros(lo.shape[0])
    dr[both] = 0.5 * (lo[both] + hi[both])
    ref_c = centres + gain[:, :2] * dr[:, None]
    jtj_ref = _information(pts, starts, rays, ref_c, radii + dr, cfg.min_cos_incidence)
    cov3 = np.linalg.inv(jtj_ref + 1e-12 * _EYE3) * (s * s)[:, None, None]
    # where the silhouette contradicts the fit (a mixed pixel at the edge), the fit stands
    centres, radii, cov3, _ = silhouette_update(centres, radii, cov3, origin, srays, kind)
    if cfg.posterior_samples > 0:
        # the posterior of (centre, radius) given the readings and the silhouette, started
        # at the conditioned fit: for the circular clusters only (the others are rejected)
        with np.errstate(invalid="ignore"):
            active = converged & (rms <= cfg.max_residual)
        centres, radii, cov3, ess = _kernels.silhouette_posterior(
            rays,
            rng,
            starts.astype(np.int64),
            sizes.astype(np.int64),
            active,
            float(origin[0]),
            float(origin[1]),
            srays,
            kind,
            centres,
            radii,
            np.ascontiguousarray(cov3),
            s,
            posterior_draws(cfg.posterior_samples),
            cfg.posterior_rounds,
            cfg.min_radius,
            cfg.max_radius,
            POSTERIOR_MIN_ESS,
        )
        # a cylinder the posterior cannot place (its samples all miss the silhouette, or a
        # handful carry the weight) is not reported: its start was inconsistent with the scan
        placed = ess >= POSTERIOR_MIN_ESS
    else:
        placed = np.ones(centres.shape[0], dtype=bool)
    cov = 0.5 * (cov3[:, :2, :2] + np.transpose(cov3[:, :2, :2], (0, 2, 1)))
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    with np.errstate(invalid="ignore"):
        # a fit this loose is not reported: its centre could be anywhere within centimetres
        major = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)
        sharp = major <= (cfg.max_centre_sigma_ratio * sigma) ** 2
    keep = (
        sharp
        & placed
        & converged
        & _plausible(
            np.add.reduceat(rng, starts) / nf,
            width * abs(prep.angle_increment),
            centres,
            radii,
            rms,
            origin,
            prep.angle_increment,
            cfg,
        )
    )
    idx = keep.nonzero()[0]
    if not idx.size:
        return CircleFits.empty()
    members = tuple(pos[starts[i] : starts[i] + sizes[i]] for i in idx.tolist())
    return CircleFits(centres[idx], radii[idx], cov[idx], rms[idx], members)


def _plausible(
    near: FloatArray,
    span: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    rms: FloatArray,
    origin: FloatArray,
    angle_increment: float,
    cfg: MeanShiftConfig,
) -> BoolArray:
    """Which fits are cylinders: sane numbers, the sensor outside, the centre behind the arc
    and the arc as wide as the cylinder looks (``near``: the mean range of each cluster's
    readings, ``span``: the angle between its outermost readings' beams)."""
    inc = abs(angle_increment)
    cen = centres - origin
    dc = np.hypot(cen[:, 0], cen[:, 1])
    with np.errstate(invalid="ignore"):
        visible = 2.0 * np.arcsin(np.minimum(radii / np.maximum(dc, 1e-12), 1.0))
        keep = (
            np.isfinite(dc)
            & np.isfinite(radii)
            & np.isfinite(rms)
            & (radii >= cfg.min_radius)
            & (radii <= cfg.max_radius)
            & (rms <= cfg.max_residual)
            # the sensor is outside the cylinder and the centre lies behind the arc it sees
            & (dc > 1.05 * radii)
            & (dc - near >= 0.3 * radii)
            # the arc is as wide as the cylinder looks from here (or a good part of it)
            & (span <= visible + 2.0 * inc + 1e-9)
            & (span >= cfg.min_arc_fraction * visible - inc)
        )
    out: BoolArray = keep
    return out
