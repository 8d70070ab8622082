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

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar._icp_kernels import (
    chain_links,
    chain_normals,
    final_terms,
    grid_build,
    grid_nearest,
    icp_iterate,
    icp_iterate_grid,
    icp_terms,
    nearest,
    transform,
)
from perception.lidar._scan import PreparedScan, prepare
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.core.types import BoolArray, FloatArray, IntArray

#: covariance reported with a failed match
FAILED_COVARIANCE = np.diag([1e6, 1e6, 1e6])
#: up to this many readings x reference readings, a match pairs them by brute force
#: (compiled: a few microseconds for park's scans of ~20 readings, where a KD-tree query
#: costs ~40 us); beyond, by the reference's KD-tree
BRUTE_FORCE_PAIRS = 40_000
#: beyond that, a grid of cells this much wider than the pairing distance gives the pairs
#: (the brute-force search's answer, see ``_icp_kernels.grid_nearest``) unless it would
#: hold more than this many cells per reading (then the KD-tree does)
GRID_MARGIN = 1e-6
GRID_CELLS_PER_POINT = 16


def _links(prep: PreparedScan, max_gap: float, break_angle: float, sigma: float) -> BoolArray:
    """Whether each reading and the next one (cyclically in a full turn) lie on one surface.

    They do when they are closer than ``max_gap`` and than the adaptive breakpoint
    distance (Borges and Aldon): the gap a surface seen at ``break_angle`` from the beam
    (90 degrees minus the steepest incidence believed) would leave between the two beams,
    plus 3 ``sigma`` of range noise. A short return in front of a wall breaks the chain on
    both sides, while a wall at grazing incidence stays linked.
    """
    p = prep.points
    link: BoolArray = chain_links(
        np.asarray(p, np.float64),
        np.asarray(prep.ranges, np.float64),
        np.asarray(prep.angles, np.float64),
        bool(prep.circular),
        float(max_gap),
        float(break_angle),
        3.0 * sigma,
    )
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
    line-like (a corner) get none. (Compiled: :mod:`perception.lidar._icp_kernels`.)
    """
    p = prep.points
    m = p.shape[0]
    if m < 3:
        return np.zeros((0, 2)), np.zeros((0, 2))
    link = _links(prep, max_gap, break_angle, sigma)
    ok, normals = chain_normals(np.asarray(p, np.float64), link, int(half_window))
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
    have a normal, those normals and (built on first use) a KD-tree over them.

    Built once by :func:`match_reference` and reused by :func:`match_to_reference` for
    every scan matched against the same reference (lidar odometry against a keyframe);
    it holds the configuration it was built with, so a match cannot mix two."""

    stamp: int
    points: FloatArray
    normals: FloatArray
    config: LidarConfig

    @functools.cached_property
    def tree(self) -> cKDTree:
        """The KD-tree over ``points`` (only matches of many pairs use it, see
        :data:`BRUTE_FORCE_PAIRS`)."""
        return cKDTree(self.points)

    @functools.cached_property
    def grid(self) -> tuple[IntArray, IntArray, float, float, float, int, int] | None:
        """A grid over ``points`` with cells a little wider than the pairing distance
        (``icp.max_correspondence``) for :func:`_icp_kernels.grid_nearest`, or None where
        it would be too large (the KD-tree then): ``(order, start, x0, y0, cell, nx,
        ny)``."""
        cell = float(self.config.icp.max_correspondence) * (1.0 + GRID_MARGIN) + 1e-12
        order, start, x0, y0, nx, ny = grid_build(
            np.ascontiguousarray(self.points, dtype=np.float64),
            cell,
            GRID_CELLS_PER_POINT * int(self.points.shape[0]) + 4096,
        )
        if nx == 0:
            return None
        return order, start, x0, y0, cell, nx, ny

    @property
    def grid_bound(self) -> float:
        """The widest pairing distance the grid answers (-inf without a grid)."""
        g = self.grid
        return -math.inf if g is None else g[4] / (1.0 + GRID_MARGIN)

    def nearest(self, q: FloatArray, bound: float) -> tuple[FloatArray, IntArray]:
        """Each row of ``q``'s nearest reading within ``bound`` and its distance, as
        ``tree.query(q, distance_upper_bound=bound)`` gives them (``inf`` and
        ``len(points)`` for none): from the grid when there is one and ``bound`` is
        within its cells, else from the tree."""
        g = self.grid
        if g is None or not bound <= self.grid_bound:
            dist, j = self.tree.query(q, distance_upper_bound=bound)
            return dist, j
        order, start, x0, y0, cell, nx, ny = g
        return grid_nearest(q, self.points, order, start, x0, y0, cell, nx, ny, bound)


def match_reference(
    scan: LidarScan, config: LidarConfig | None = None, prepared: PreparedScan | None = None
) -> MatchReference:
    """``scan`` prepared as the reference of scan matches (see :class:`MatchReference`);
    ``prepared`` is ``prepare(scan)`` when the caller has it already."""
    cfg = config if config is not None else LidarConfig()
    ref, normals = _normals(
        prepared if prepared is not None else prepare(scan),
        cfg.icp.normal_max_gap,
        break_angle=math.radians(cfg.icp.normal_break_angle_deg),
        sigma=cfg.range_sigma,
    )
    return MatchReference(int(scan.stamp), ref, normals, cfg)


def merged_reference(parts: Sequence[tuple[Pose2, MatchReference]]) -> MatchReference:
    """One reference from several prepared scans (a local submap): each part's readings
    and normals mapped into a common frame by its pose ``common_from_part``, with one
    KD-tree over them all (built on first use). A scan matched against it pairs each reading with the nearest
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
    return MatchReference(first.stamp, xy, np.concatenate(normals), first.config)


def match_scans(
    scan_a: LidarScan, scan_b: LidarScan, guess: Pose2, config: LidarConfig | None = None
) -> RelativePoseMeasurement:
    """Point-to-line ICP of ``scan_b`` onto ``scan_a`` from ``guess`` (``a_from_b``)."""
    return match_to_reference(match_reference(scan_a, config), scan_b, guess)


def match_to_reference(
    reference: MatchReference,
    scan_b: LidarScan,
    guess: Pose2,
    prepared: PreparedScan | None = None,
) -> RelativePoseMeasurement:
    """Point-to-line ICP of ``scan_b`` onto a prepared reference scan from ``guess``
    (``a_from_b``, ``a`` the reference), with the reference's configuration;
    ``prepared`` is ``prepare(scan_b)`` when the caller has it already.

    The iterations are compiled (:mod:`perception.lidar._icp_kernels`); their pairs come
    from a brute-force nearest-neighbour search up to :data:`BRUTE_FORCE_PAIRS` readings
    x reference readings, from the reference's KD-tree beyond (the same pairs)."""
    cfg = reference.config.icp
    sigma_floor = reference.config.range_sigma
    stamp_b = int(scan_b.stamp)
    ref, normals = reference.points, reference.normals
    src = (prepared if prepared is not None else prepare(scan_b)).points
    if ref.shape[0] < 3 or src.shape[0] < 3:
        return _failed(reference.stamp, stamp_b, guess)
    bound = float(cfg.max_correspondence)
    trim_scale = cfg.trim_sigmas * 1.4826
    params = (
        float(cfg.huber),
        cfg.trim_min / trim_scale,
        trim_scale,
        float(cfg.trim_min),
        max(cfg.min_correspondences, 3),
        float(cfg.tolerance),
    )
    iterations = max(int(cfg.max_iterations), 1)
    brute = src.shape[0] * ref.shape[0] <= BRUTE_FORCE_PAIRS
    # small matches search every pair (cheaper than building a grid); larger ones take the
    # brute-force search's pairs from the reference's grid
    grid = None if brute or not bound <= reference.grid_bound else reference.grid
    if grid is not None:
        order, start, x0, y0, cell, nx, ny = grid
        ok, x, y, th, converged = icp_iterate_grid(
            src, ref, normals, guess.x, guess.y, guess.theta, iterations, bound, *params,
            order, start, x0, y0, cell, nx, ny,
        )  # fmt: skip
    elif brute:
        ok, x, y, th, converged = icp_iterate(
            src, ref, normals, guess.x, guess.y, guess.theta, iterations, bound, *params
        )
    else:
        ok, x, y, th, converged = _iterate_with_tree(
            reference, src, guess, iterations, bound, *params
        )
    if not ok:
        return _failed(reference.stamp, stamp_b, guess)
    th = math.atan2(math.sin(th), math.cos(th))
    # final residuals at the solution: the inliers' residuals, Jacobian and reference rows
    q = transform(src, math.cos(th), math.sin(th), x, y)
    if brute and grid is None:
        dist, j = nearest(q, ref, bound)
    else:
        dist, j = reference.nearest(q, bound)
    e_in, jac, ref_in = final_terms(q, dist, j, ref, normals, x, y, cfg.inlier_distance)
    n_in = int(e_in.shape[0])
    score = float(n_in) / float(src.shape[0])
    if n_in < max(cfg.min_correspondences, 4):
        return RelativePoseMeasurement(
            reference.stamp, stamp_b, Pose2(x, y, th), FAILED_COVARIANCE, score, False
        )
    h = jac.T @ jac
    s2 = max(float(np.sum(e_in**2)) / max(n_in - 3, 1), sigma_floor**2 * 1e-2)
    # compare translation and rotation on a common scale: radians x the scan's RMS radius
    radius = max(float(np.sqrt(np.mean(np.sum(src * src, axis=1)))), 1e-3)
    scale = np.array([1.0, 1.0, 1.0 / radius])
    well_posed = _well_posed(jac * scale, ref_in, cfg.min_conditioning, cfg.min_support)
    try:
        cov = s2 * np.linalg.inv(h)
    except np.linalg.LinAlgError:
        cov = FAILED_COVARIANCE
    if not np.all(np.isfinite(cov)):
        cov = FAILED_COVARIANCE
    cov = 0.5 * (cov + cov.T)
    ok = converged and well_posed and score >= cfg.min_inlier_fraction
    return RelativePoseMeasurement(reference.stamp, stamp_b, Pose2(x, y, th), cov, score, bool(ok))


def _failed(stamp_a: int, stamp_b: int, guess: Pose2) -> RelativePoseMeasurement:
    """A failed match: the guess with :data:`FAILED_COVARIANCE`."""
    return RelativePoseMeasurement(stamp_a, stamp_b, guess, FAILED_COVARIANCE, 0.0, False)


def _iterate_with_tree(
    reference: MatchReference,
    src: FloatArray,
    guess: Pose2,
    iterations: int,
    bound: float,
    huber: float,
    floor_spread: float,
    trim_scale: float,
    trim_min: float,
    min_pairs: int,
    tolerance: float,
) -> tuple[bool, float, float, float, bool]:
    """:func:`~perception.lidar._icp_kernels.icp_iterate` with the reference's KD-tree
    for the pairs (many pairs: a brute-force search would cost more than the tree)."""
    ref, normals = reference.points, reference.normals
    x, y, th = guess.x, guess.y, guess.theta
    converged = False
    prev = np.full(3, np.inf)
    for _ in range(iterations):
        q = transform(src, math.cos(th), math.sin(th), x, y)
        dist, j = reference.nearest(q, bound)
        # the pairs (a finite distance), their point-to-line residuals e, Jacobian
        # (d(q)/d(theta) = R' p = (q - t) rotated by 90 degrees) and Huber weights; trimmed:
        # a pair far off its line for this iteration's spread (1.4826 MAD, when more than
        # half are beyond trim_min) is no pair at all (a spurious short return, a surface
        # the other scan does not see)
        n_pairs, e, jac, jw = icp_terms(
            q, dist, j, ref, normals, x, y, huber, floor_spread, trim_scale, trim_min
        )
        if n_pairs < min_pairs:
            return False, x, y, th, False
        h = jw.T @ jac
        g = jw.T @ e
        try:
            step = -np.linalg.solve(h + 1e-12 * np.trace(h) * np.eye(3), g)
        except np.linalg.LinAlgError:
            return False, x, y, th, False
        if not np.all(np.isfinite(step)):
            return False, x, y, th, False
        if float(np.sum(np.abs(step + prev))) < 0.1 * float(np.sum(np.abs(step))):
            # correspondences flip back and forth (a 2-cycle): settle in the middle
            step = 0.5 * step
            converged = True
        x, y, th = x + step[0], y + step[1], th + step[2]
        prev = step
        if converged or (abs(step[0]) + abs(step[1]) < tolerance and abs(step[2]) < tolerance):
            converged = True
            break
    return True, float(x), float(y), float(th), converged
