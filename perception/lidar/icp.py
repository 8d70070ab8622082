"""Scan matching: point-to-line ICP (numpy + a scipy KD-tree), covariance and failure checks.

``match_scans(scan_a, scan_b, guess)`` estimates ``a_from_b`` (points of ``b``'s robot frame
mapped into ``a``'s). Each iteration pairs every reading of ``b`` with its nearest reading of
``a`` (within ``max_correspondence``), whose normal comes from its scan neighbours along one
surface (a chain of readings no further apart than a surface seen at ``normal_break_angle_deg``
from the beam would leave them), drops the pairs further off their line than
``trim_sigmas`` robust sigmas (at least ``trim_min``), and takes one Gauss-Newton step on the
Huber-weighted point-to-line residuals of the rest. The covariance is ``s^2 (J^T J)^-1``
with ``s^2`` the residual variance; the match fails (``converged=False``) when it does not
converge, has too few correspondences or inliers, or when ``J^T J`` is ill-conditioned (a
corridor leaves a direction unconstrained), also once the ``min_support`` reference readings
that hold its weakest direction most are left out (short spurious returns in a corridor).

The reference scan's part (readings with a normal, the normals, the KD-tree) can be built
once with ``match_reference`` and matched against many scans with ``match_to_reference``
(lidar odometry against a keyframe); ``match_scans`` does both for one pair.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar._scan import PreparedScan, prepare
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.core.types import BoolArray, FloatArray, IntArray

#: covariance reported with a failed match
FAILED_COVARIANCE = np.diag([1e6, 1e6, 1e6])


def _links(prep: PreparedScan, max_gap: float, break_angle: float, sigma: float) -> BoolArray:
    """Whether each reading and the next one (cyclically in a full turn) lie on one surface.

    They do when they are closer than ``max_gap`` and than the adaptive breakpoint
    distance (Borges and Aldon): the gap a surface seen at ``break_angle`` from the beam
    (90 degrees minus the steepest incidence believed) would leave between the two beams,
    plus 3 ``sigma`` of range noise. A short return in front of a wall breaks the chain on
    both sides, while a wall at grazing incidence stays linked.
    """
    p = prep.points
    d = np.diff(p, axis=0, append=p[:1])
    gap = np.sqrt((d * d).sum(axis=1))
    dphi = np.abs(np.diff(prep.angles, append=prep.angles[:1]))
    dphi = np.minimum(dphi, 2.0 * math.pi - dphi)
    near = np.minimum(prep.ranges, np.roll(prep.ranges, -1))
    lam = float(break_angle)
    phi = np.minimum(dphi, 0.5 * lam)
    adaptive = near * np.sin(phi) / np.sin(lam - phi) + 3.0 * sigma
    limit = np.where(dphi < 0.5 * lam, np.minimum(adaptive, max_gap), max_gap)
    link: BoolArray = gap < limit
    if not prep.circular:
        link[-1] = False
    return link


def _normals(
    prep: PreparedScan,
    max_gap: float,
    half_window: int = 3,
    break_angle: float = math.pi / 2,
    sigma: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Readings of ``prep`` that have a reliable normal, and those unit normals.

    The normal of a reading is the minor axis of its scan neighbours: up to
    ``half_window`` either side, walking outwards only while consecutive readings are
    linked (``_links``: a chain along one surface). A short spurious return
    floating in front of a wall is thus no neighbour of the wall's readings, and gets no
    normal of its own: with the wall in its neighbourhood its few readings would look
    line-like across the wall and constrain the match along a corridor that does not
    constrain it. Readings with fewer than 3 neighbours or whose neighbourhood is not
    line-like (a corner) get none.
    """
    p = prep.points
    m = p.shape[0]
    if m < 3:
        return np.zeros((0, 2)), np.zeros((0, 2))
    link = _links(prep, max_gap, break_angle, sigma)
    cnt = np.ones(m)
    sx = np.zeros(m)
    sy = np.zeros(m)
    sxx = np.zeros(m)
    sxy = np.zeros(m)
    syy = np.zeros(m)
    idx = np.arange(m)
    for sign in (1, -1):
        chained = np.ones(m, dtype=bool)
        for step in range(1, half_window + 1):
            j = (idx + sign * step) % m
            # the link crossed on this step: (j - 1, j) going up, (j, j + 1) going down
            chained &= link[(j - 1) % m] if sign > 0 else link[j]
            q = p[j] - p  # relative coordinates keep the sums well conditioned
            f = chained.astype(np.float64)
            cnt += f
            sx += f * q[:, 0]
            sy += f * q[:, 1]
            sxx += f * q[:, 0] ** 2
            sxy += f * q[:, 0] * q[:, 1]
            syy += f * q[:, 1] ** 2
    c = np.maximum(cnt, 1.0)
    cxx = sxx / c - (sx / c) ** 2
    cyy = syy / c - (sy / c) ** 2
    cxy = sxy / c - (sx / c) * (sy / c)
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    tr = cxx + cyy
    det = cxx * cyy - cxy * cxy
    disc = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    small, large = 0.5 * tr - disc, 0.5 * tr + disc
    ok = (cnt >= 3) & (large > 0) & (small < 0.1 * np.maximum(large, 1e-18))
    normals = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    return p[ok], normals[ok]


def _well_posed(jac: FloatArray, ref_index: IntArray, min_ratio: float, support: int) -> bool:
    """Whether the pairs' information ``jac^T jac`` (rows scaled to common units) is well
    conditioned (min/max eigenvalue above ``min_ratio``), still so without the pairs of the
    ``support`` reference readings that carry most of its weakest direction.

    A direction held by one or two readings is not held: in a corridor, a short return in
    front of a wall (or a reading whose normal it bent) is all that constrains the match
    along it, and a few spurious readings must not turn an undetermined match into a
    confident wrong one."""
    h = jac.T @ jac
    eig, vec = np.linalg.eigh(h)
    if not eig[0] > min_ratio * eig[-1]:
        return False
    if support <= 0 or jac.shape[0] == 0:
        return True
    share = np.bincount(ref_index, weights=(jac @ vec[:, 0]) ** 2)
    if share.shape[0] <= support:
        return False
    top = np.argpartition(share, -support)[-support:]
    keep = np.ones(ref_index.shape[0], dtype=bool)
    for t in top.tolist():
        keep &= ref_index != t
    rest = jac[keep]
    eig = np.linalg.eigvalsh(rest.T @ rest)
    return bool(eig[0] > min_ratio * eig[-1])


@dataclass(frozen=True, eq=False)
class MatchReference:
    """The part of a match that depends on the reference scan alone: its readings that
    have a normal, those normals and a KD-tree over them.

    Built once by :func:`match_reference` and reused by :func:`match_to_reference` for
    every scan matched against the same reference (lidar odometry against a keyframe);
    it holds the configuration it was built with, so a match cannot mix two."""

    stamp: int
    points: FloatArray
    normals: FloatArray
    tree: cKDTree
    config: LidarConfig


def match_reference(scan: LidarScan, config: LidarConfig | None = None) -> MatchReference:
    """``scan`` prepared as the reference of scan matches (see :class:`MatchReference`)."""
    cfg = config if config is not None else LidarConfig()
    ref, normals = _normals(
        prepare(scan),
        cfg.icp.normal_max_gap,
        break_angle=math.radians(cfg.icp.normal_break_angle_deg),
        sigma=cfg.range_sigma,
    )
    return MatchReference(int(scan.stamp), ref, normals, cKDTree(ref), cfg)


def merged_reference(parts: Sequence[tuple[Pose2, MatchReference]]) -> MatchReference:
    """One reference from several prepared scans (a local submap): each part's readings
    and normals mapped into a common frame by its pose ``common_from_part``, with one
    KD-tree over them all. A scan matched against it pairs each reading with the nearest
    reading of any part, on that part's own normal (normals come from each scan's own
    chain of readings, never across two scans). The first part gives the stamp (the
    match's ``a``) and the configuration; a single part at the identity is returned as is.
    """
    if not parts:
        raise ValueError("merged_reference needs at least one part")
    first_pose, first = parts[0]
    if len(parts) == 1 and first_pose == Pose2.identity():
        return first
    if any(ref.config is not first.config and ref.config != first.config for _, ref in parts):
        raise ValueError("merged_reference: the parts were prepared with different configurations")
    points, normals = [], []
    for pose, ref in parts:
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        rot = np.array([[c, -s], [s, c]])
        points.append(ref.points @ rot.T + np.array([pose.x, pose.y]))
        normals.append(ref.normals @ rot.T)
    xy = np.concatenate(points)
    return MatchReference(first.stamp, xy, np.concatenate(normals), cKDTree(xy), first.config)


def match_scans(
    scan_a: LidarScan, scan_b: LidarScan, guess: Pose2, config: LidarConfig | None = None
) -> RelativePoseMeasurement:
    """Point-to-line ICP of ``scan_b`` onto ``scan_a`` from ``guess`` (``a_from_b``)."""
    return match_to_reference(match_reference(scan_a, config), scan_b, guess)


def match_to_reference(
    reference: MatchReference, scan_b: LidarScan, guess: Pose2
) -> RelativePoseMeasurement:
    """Point-to-line ICP of ``scan_b`` onto a prepared reference scan from ``guess``
    (``a_from_b``, ``a`` the reference), with the reference's configuration."""
    cfg = reference.config.icp
    sigma_floor = reference.config.range_sigma
    failed = RelativePoseMeasurement(
        reference.stamp, int(scan_b.stamp), guess, FAILED_COVARIANCE, 0.0, False
    )
    ref, normals, tree = reference.points, reference.normals, reference.tree
    src = prepare(scan_b).points
    if ref.shape[0] < 3 or src.shape[0] < 3:
        return failed
    x, y, th = guess.x, guess.y, guess.theta
    converged = False
    h = np.zeros((3, 3))
    prev = np.full(3, np.inf)
    for _ in range(max(int(cfg.max_iterations), 1)):
        c, s = math.cos(th), math.sin(th)
        q = np.empty_like(src)
        q[:, 0] = c * src[:, 0] - s * src[:, 1] + x
        q[:, 1] = s * src[:, 0] + c * src[:, 1] + y
        dist, j = tree.query(q, distance_upper_bound=cfg.max_correspondence)
        pair = np.isfinite(dist)
        if int(pair.sum()) < max(cfg.min_correspondences, 3):
            return failed
        jj = j[pair]
        nrm = normals[jj]
        qq = q[pair]
        e = np.sum(nrm * (qq - ref[jj]), axis=1)
        # d(q)/d(theta) = R' p = (q - t) rotated by 90 degrees
        dq = np.stack([-(qq[:, 1] - y), qq[:, 0] - x], axis=1)
        jac = np.stack([nrm[:, 0], nrm[:, 1], np.sum(nrm * dq, axis=1)], axis=1)
        ae = np.abs(e)
        w = np.where(ae <= cfg.huber, 1.0, cfg.huber / np.maximum(ae, 1e-12))
        # trimmed: a pair far off its line for this iteration's spread (1.4826 MAD) is no
        # pair at all (a spurious short return, a surface the other scan does not see)
        cut = cfg.trim_min
        if 2 * np.count_nonzero(ae > cut / (cfg.trim_sigmas * 1.4826)) > ae.shape[0]:
            cut = cfg.trim_sigmas * 1.4826 * float(np.median(ae))  # else the floor decides
        w[ae > cut] = 0.0
        jw = jac * w[:, None]
        h = jw.T @ jac
        g = jw.T @ e
        try:
            step = -np.linalg.solve(h + 1e-12 * np.trace(h) * np.eye(3), g)
        except np.linalg.LinAlgError:
            return failed
        if not np.all(np.isfinite(step)):
            return failed
        if float(np.sum(np.abs(step + prev))) < 0.1 * float(np.sum(np.abs(step))):
            # correspondences flip back and forth (a 2-cycle): settle in the middle
            step = 0.5 * step
            converged = True
        x, y, th = x + step[0], y + step[1], th + step[2]
        prev = step
        if converged or (
            abs(step[0]) + abs(step[1]) < cfg.tolerance and abs(step[2]) < cfg.tolerance
        ):
            converged = True
            break
    th = math.atan2(math.sin(th), math.cos(th))
    # final residuals at the solution
    c, s = math.cos(th), math.sin(th)
    q = np.empty_like(src)
    q[:, 0] = c * src[:, 0] - s * src[:, 1] + x
    q[:, 1] = s * src[:, 0] + c * src[:, 1] + y
    dist, j = tree.query(q, distance_upper_bound=cfg.max_correspondence)
    pair = np.isfinite(dist)
    jj = j[pair]
    nrm = normals[jj]
    qq = q[pair]
    e = np.sum(nrm * (qq - ref[jj]), axis=1)
    inl = (np.abs(e) < cfg.inlier_distance) & (dist[pair] < cfg.inlier_distance * 4.0)
    score = float(inl.sum()) / float(src.shape[0])
    n_in = int(inl.sum())
    if n_in < max(cfg.min_correspondences, 4):
        return RelativePoseMeasurement(
            reference.stamp, int(scan_b.stamp), Pose2(x, y, th), FAILED_COVARIANCE, score, False
        )
    dq = np.stack([-(qq[inl, 1] - y), qq[inl, 0] - x], axis=1)
    n_in_arr = nrm[inl]
    jac = np.stack([n_in_arr[:, 0], n_in_arr[:, 1], np.sum(n_in_arr * dq, axis=1)], axis=1)
    h = jac.T @ jac
    s2 = max(float(np.sum(e[inl] ** 2)) / max(n_in - 3, 1), sigma_floor**2 * 1e-2)
    # compare translation and rotation on a common scale: radians x the scan's RMS radius
    radius = max(float(np.sqrt(np.mean(np.sum(src * src, axis=1)))), 1e-3)
    scale = np.array([1.0, 1.0, 1.0 / radius])
    well_posed = _well_posed(jac * scale, jj[inl], cfg.min_conditioning, cfg.min_support)
    try:
        cov = s2 * np.linalg.inv(h)
    except np.linalg.LinAlgError:
        cov = FAILED_COVARIANCE
    if not np.all(np.isfinite(cov)):
        cov = FAILED_COVARIANCE
    cov = 0.5 * (cov + cov.T)
    ok = converged and well_posed and score >= cfg.min_inlier_fraction
    return RelativePoseMeasurement(
        reference.stamp, int(scan_b.stamp), Pose2(x, y, th), cov, score, bool(ok)
    )
