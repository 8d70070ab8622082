"""Scan matching: point-to-line ICP (numpy + a scipy KD-tree), covariance and failure checks.

``match_scans(scan_a, scan_b, guess)`` estimates ``a_from_b`` (points of ``b``'s robot frame
mapped into ``a``'s). Each iteration pairs every reading of ``b`` with its nearest reading of
``a`` (within ``max_correspondence``), whose normal comes from its scan neighbours, and
takes one Gauss-Newton step on the Huber-weighted point-to-line residuals. The covariance
is ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance; the match fails
(``converged=False``) when it does not converge, has too few correspondences or inliers, or
when ``J^T J`` is ill-conditioned (a corridor leaves a direction unconstrained).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar._scan import PreparedScan, prepare
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

#: covariance reported with a failed match
FAILED_COVARIANCE = np.diag([1e6, 1e6, 1e6])


def _normals(prep: PreparedScan, max_gap: float) -> tuple[FloatArray, FloatArray]:
    """Readings that have a normal (from their scan neighbours) and those unit normals."""
    p = prep.points
    m = p.shape[0]
    if m < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if prep.circular:
        prev, nxt = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    else:
        prev = np.concatenate([p[:1], p[:-1]])
        nxt = np.concatenate([p[1:], p[-1:]])
    dp, dn = p - prev, nxt - p
    lp, ln = np.hypot(dp[:, 0], dp[:, 1]), np.hypot(dn[:, 0], dn[:, 1])
    okp = (lp > 1e-9) & (lp < max_gap)
    okn = (ln > 1e-9) & (ln < max_gap)
    tangent = dp * okp[:, None] + dn * okn[:, None]
    # where the two sides bend sharply (a corner), the normal is unreliable: drop it
    cosang = np.sum(dp * dn, axis=1) / np.maximum(lp * ln, 1e-12)
    bend = okp & okn & (cosang < math.cos(math.radians(30.0)))
    tl = np.hypot(tangent[:, 0], tangent[:, 1])
    ok = (okp | okn) & ~bend & (tl > 1e-9)
    t = tangent[ok] / tl[ok, None]
    return p[ok], np.stack([-t[:, 1], t[:, 0]], axis=1)


def match_scans(
    scan_a: LidarScan, scan_b: LidarScan, guess: Pose2, config: LidarConfig | None = None
) -> RelativePoseMeasurement:
    """Point-to-line ICP of ``scan_b`` onto ``scan_a`` from ``guess`` (``a_from_b``)."""
    cfg = (config if config is not None else LidarConfig()).icp
    sigma_floor = (config if config is not None else LidarConfig()).range_sigma
    failed = RelativePoseMeasurement(
        int(scan_a.stamp), int(scan_b.stamp), guess, FAILED_COVARIANCE, 0.0, False
    )
    ref, normals = _normals(prepare(scan_a), cfg.normal_max_gap)
    src = prepare(scan_b).points
    if ref.shape[0] < 3 or src.shape[0] < 3:
        return failed
    tree = cKDTree(ref)
    x, y, th = guess.x, guess.y, guess.theta
    converged = False
    h = np.zeros((3, 3))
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
        jw = jac * w[:, None]
        h = jw.T @ jac
        g = jw.T @ e
        try:
            step = -np.linalg.solve(h + 1e-12 * np.trace(h) * np.eye(3), g)
        except np.linalg.LinAlgError:
            return failed
        if not np.all(np.isfinite(step)):
            return failed
        x, y, th = x + step[0], y + step[1], th + step[2]
        if abs(step[0]) + abs(step[1]) < cfg.tolerance and abs(step[2]) < cfg.tolerance:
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
            int(scan_a.stamp), int(scan_b.stamp), Pose2(x, y, th), FAILED_COVARIANCE, score, False
        )
    dq = np.stack([-(qq[inl, 1] - y), qq[inl, 0] - x], axis=1)
    n_in_arr = nrm[inl]
    jac = np.stack([n_in_arr[:, 0], n_in_arr[:, 1], np.sum(n_in_arr * dq, axis=1)], axis=1)
    h = jac.T @ jac
    s2 = max(float(np.sum(e[inl] ** 2)) / max(n_in - 3, 1), sigma_floor**2 * 1e-2)
    eig = np.linalg.eigvalsh(h)
    # compare the translation and rotation parts on a common scale (radians x 1 m)
    well_posed = eig[0] > cfg.min_conditioning * eig[-1]
    try:
        cov = s2 * np.linalg.inv(h)
    except np.linalg.LinAlgError:
        cov = FAILED_COVARIANCE
    if not np.all(np.isfinite(cov)):
        cov = FAILED_COVARIANCE
    cov = 0.5 * (cov + cov.T)
    ok = converged and well_posed and score >= cfg.min_inlier_fraction
    return RelativePoseMeasurement(
        int(scan_a.stamp), int(scan_b.stamp), Pose2(x, y, th), cov, score, bool(ok)
    )
