"""Localization on a saved map: Monte Carlo localization against fixed landmarks.

:func:`localize` tracks a robot through a :class:`LabelledMap` whose landmarks are held
fixed. Inputs are run-like: the stamps of the steps, the odometry increment
``previous_from_this`` of each step, and the robot-frame landmark observations of each
step (:class:`ScanObservations`, as ``perception.extract_landmarks`` gives them).

- **Global localization** (no ``initial_pose``): a pool of ``initial_pool`` x
  ``particles`` poses uniform over the map's free cells (or the landmarks' bounding box)
  is weighed by the first scan and resampled; observation likelihoods start broad
  (annealed ``sigma``) and sharpen step by step, the resampled copies jittered in step.
  While searching, new *pose hypotheses* join the cloud with a small share of the mass:
  each pair of observed points and pair of map point landmarks with the same separation
  fixes a pose, and every ``reseed_every`` steps a sensor-based proposal (as in
  Mixture-MCL) draws poses from the scan's likelihood alone, half of its candidates
  putting an observed wall on a map wall (heading and wall distance fixed, the place
  along the wall drawn), annealed on the scan.
- **Ambiguity is explicit**: each step the particles are grouped into *modes* (connected
  cells of ``mode_cell`` x ``mode_angle``) with their posterior mass. Resampling is
  low-variance within each mode and keeps ``min_mode_particles`` in every mode of at
  least ``min_mode_mass``, so a second place that explains the scans as well is not
  resampled away by chance; while searching, old evidence fades (``mode_memory``), so an
  early lead from sampling noise does not decide between look-alike places. The output
  pose is the heaviest mode's, never the mean of separated modes.
- **Tracking**: odometry with noise proportional to the motion, a robust (inlier/outlier
  mixture) likelihood of the nearest map landmark for every point and wall observation,
  low-variance resampling (per mode) every step.
- **Convergence** needs one mode to dominate and evidence, not only a tight cloud: the
  heaviest mode holding ``dominant_mass`` of the posterior, its spread below
  ``converged_spread``, *and* the scans explained there (``min_matched`` observations, and
  ``min_inlier_ratio`` of them, on map landmarks) for ``confirm_steps`` steps in a row.
  The result says per step how many modes were alive and the heaviest one's mass.
  A global run whose scans stop being explained (``lost_after`` steps) starts over, so a
  robot outside the mapped area is reported as not converged instead of misplaced; after
  such a loss a new claim needs ``reclaim_steps`` steps in a row (outside the map some
  place elsewhere often explains part of the scans for a while).
- **Scans** (optional ``scans``: each step's lidar beam end points in the robot frame):
  a likelihood field of the map's occupied cells (distance to the nearest one) scores a
  subsample of the beams too, as AMCL does; a beam ending in a cell the map never
  observed counts as half a hit (the map cannot tell), so a place the map saw only in
  part does not lose to a fully mapped look-alike. Walls as landmarks are few and alike
  in an office (parallel corridors, equal rooms), so a filter on landmarks alone can
  settle on a symmetric place; the raw beams see doors, furniture and room sizes. With
  scans, a scan is *explained* when ``scan_min_inlier_ratio`` of its beams end within
  ``scan_inlier_distance`` of an occupied map cell.
- **Output**: once converged, each pose is refined
  by Gauss-Newton on the landmarks associated to the particle mean, so the reported
  trajectory is as precise as the landmark observations allow.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mapping.errors import MappingError
from semslam.core.bundle import FREE_THRESH, OCCUPIED_THRESH
from semslam.core.labelled_map import LabelledMap
from semslam.core.observations import LandmarkKind, ScanObservations
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class LocalizeConfig:
    particles: int = 3000
    #: particles kept once converged
    tracking_particles: int = 400
    #: odometry noise: metres per metre, radians per radian, radians per metre
    odom_trans_noise: float = 0.05
    odom_rot_noise: float = 0.05
    odom_rot_per_metre: float = 0.01
    #: floor on the per-step noise (m, rad)
    min_trans_noise: float = 0.005
    min_rot_noise: float = 0.002
    #: position error of a point observation (m) and angle error of a wall (rad)
    point_sigma: float = 0.08
    line_sigma: float = 0.08
    line_angle_sigma: float = math.radians(3.0)
    #: initial (global) likelihood width, annealed down to ``point_sigma``
    anneal_sigma: float = 0.5
    outlier_probability: float = 0.1
    #: spread (m) of the particle cloud below which the filter is converged
    converged_spread: float = 0.3
    #: pose-hypothesis pair separation tolerance (m)
    pair_tolerance: float = 0.15
    #: association gate of the Gauss-Newton refinement (m)
    refine_gate: float = 0.5
    #: the refinement may move the pose by at most this (m) or twice the mode's spread
    refine_max_shift: float = 0.1
    #: convergence needs the scans explained: at least ``min_matched`` observations (and
    #: ``min_inlier_ratio`` of them) within the gate, for ``confirm_steps`` steps in a row;
    #: ``lost_after`` unexplained steps in a row send a global run back to global search
    min_matched: int = 3
    min_inlier_ratio: float = 0.4
    confirm_steps: int = 3
    lost_after: int = 5
    #: steps in a row a convergence needs after the filter lost its track once
    reclaim_steps: int = 30
    #: scans: beams used per step (an even subsample), their end-point error (m), the
    #: weight of one beam's log-likelihood (neighbouring beams are correlated), the cap of
    #: the likelihood field (m), and the explained-scan test
    scan_beams: int = 48
    scan_sigma: float = 0.1
    scan_weight: float = 0.3
    scan_max_distance: float = 2.0
    scan_inlier_distance: float = 0.2
    scan_min_inlier_ratio: float = 0.6
    #: a beam ending in a cell the map never observed scores as this much of a hit
    scan_unknown_hit: float = 0.5
    #: the global search's likelihood width shrinks by ``anneal_decay`` a step (and to half
    #: the cloud's spread) from ``anneal_sigma`` to ``point_sigma``
    anneal_decay: float = 0.7
    #: the global search starts from ``initial_pool`` x ``particles`` uniform particles
    #: (resampled to ``particles`` after the first scan); while searching, resampled
    #: particles are jittered by ``anneal_jitter`` x the likelihood width
    initial_pool: int = 50
    anneal_jitter: float = 0.5
    #: modes: particles in connected cells of ``mode_cell`` (m) x ``mode_angle`` (rad)
    #: form one mode; particles below ``mode_weight_floor`` of the heaviest one's weight
    #: belong to none. Converged needs the heaviest mode to hold ``dominant_mass`` of the
    #: posterior (and be tight and explain the scans, above)
    mode_cell: float = 0.5
    mode_angle: float = math.radians(30.0)
    mode_weight_floor: float = 1e-6
    dominant_mass: float = 0.99
    #: each step the search's log-weights are multiplied by this (fading memory)
    mode_memory: float = 0.8
    #: resampling keeps ``min_mode_particles`` in each mode of at least ``min_mode_mass``
    #: (the ``max_modes`` heaviest)
    min_mode_mass: float = 1e-3
    min_mode_particles: int = 50
    max_modes: int = 30
    #: global search: pose hypotheses from each scan join as up to ``reseed_share`` of the
    #: particles, with ``reseed_mass`` of the posterior between them
    reseed_share: float = 0.25
    reseed_mass: float = 0.01
    reseed_every: int = 5
    #: the scan-likelihood proposal: ``search_pool`` candidates per pose kept, scored at
    #: ``search_sigma``
    search_pool: int = 20
    search_sigma: float = 0.3
    #: the measurement model: ``"auto"`` (landmarks, plus the beams when scans are
    #: given; the beams alone when the map has no landmarks, e.g. an imported nav2
    #: map), ``"landmarks"`` (scans ignored) or ``"beams"`` (the likelihood field of the
    #: beam end points alone, landmarks ignored)
    model: str = "auto"
    seed: int = 0


@dataclass(frozen=True, slots=True)
class LocalizationResult:
    """``trajectory`` in the map frame; ``converged_index`` is the first step at which the
    filter had converged (-1: never); ``spread`` the particle cloud's position spread (m)
    per step; ``refined`` whether the step's pose came from the landmark refinement."""

    trajectory: Trajectory
    converged_index: int
    spread: FloatArray
    refined: np.ndarray
    covariance: FloatArray
    #: per step: converged (the pose is the dominant mode's), the number of modes alive
    #: (posterior mass >= ``min_mode_mass``) and the heaviest mode's mass
    converged: np.ndarray
    modes: IntArray
    mode_mass: FloatArray
    stats: dict[str, float] = field(default_factory=dict)
    #: the measurement model used: ``"landmarks"``, ``"landmarks+beams"`` or ``"beams"``
    #: (the beams' likelihood field alone)
    model: str = "landmarks"


class _MapIndex:
    def __init__(self, m: LabelledMap) -> None:
        lm = m.landmarks
        pt = np.isin(lm.kind, (LandmarkKind.CYLINDER, LandmarkKind.SPIKE))
        self.points = lm.xy[pt]
        self.tree = cKDTree(self.points) if self.points.shape[0] else None
        ln = lm.kind == LandmarkKind.LINE
        self.a, self.b = lm.xy[ln], lm.xy2[ln]
        d = self.b - self.a
        self.dir_angle = np.arctan2(d[:, 1], d[:, 0])
        self.grid = m.grid
        L = m.layers
        free = L.observed & (L.occupancy < FREE_THRESH)
        self.free_cells = np.argwhere(free)
        self.observed = np.asarray(L.observed, bool)
        occupied = L.observed & (L.occupancy > OCCUPIED_THRESH)
        self.has_field = bool(occupied.any())
        self.field = (
            ndimage.distance_transform_edt(~occupied) * self.grid.resolution
            if self.has_field
            else np.zeros(self.grid.shape)
        ).astype(np.float32)
        # map point pairs for pose hypotheses
        n = self.points.shape[0]
        if n >= 2:
            i, j = np.triu_indices(n, 1)
            dist = np.linalg.norm(self.points[i] - self.points[j], axis=1)
            order = np.argsort(dist)
            self.pair_i, self.pair_j, self.pair_d = i[order], j[order], dist[order]
        else:
            self.pair_i = self.pair_j = np.zeros(0, np.int64)
            self.pair_d = np.zeros(0)

    def field_distance(self, xy: FloatArray, cap: float) -> tuple[FloatArray, np.ndarray]:
        """Distance (m) from world points ``(..., 2)`` to the nearest occupied map cell,
        at most ``cap`` (also outside the map), and whether the point's cell was observed."""
        g = self.grid
        col = np.floor((xy[..., 0] - g.origin_x) / g.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - g.origin_y) / g.resolution).astype(np.int64)
        inside = (row >= 0) & (row < g.rows) & (col >= 0) & (col < g.cols)
        r, c = np.clip(row, 0, g.rows - 1), np.clip(col, 0, g.cols - 1)
        d = self.field[r, c]
        return np.where(inside, np.minimum(d, cap), cap), inside & self.observed[r, c]

    def sample_free(self, rng: np.random.Generator, k: int) -> FloatArray:
        if self.free_cells.shape[0]:
            cells = self.free_cells[rng.integers(0, self.free_cells.shape[0], k)]
            xy = (
                self.grid.cell_to_world(cells)
                + rng.uniform(-0.5, 0.5, (k, 2)) * self.grid.resolution
            )
        else:
            pts = np.concatenate([self.points, self.a, self.b]) if self.a.size else self.points
            if pts.shape[0] == 0:
                raise MappingError("cannot localize: the map has no landmarks and no free cells")
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            xy = rng.uniform(lo, hi, (k, 2))
        return np.c_[xy, rng.uniform(-math.pi, math.pi, k)]


def _point_obs_xy(obs: ScanObservations) -> FloatArray:
    p = obs.points
    keep = np.isin(p.kind, (LandmarkKind.CYLINDER, LandmarkKind.SPIKE))
    return np.stack(
        [p.range[keep] * np.cos(p.bearing[keep]), p.range[keep] * np.sin(p.bearing[keep])], 1
    )


def _hypotheses(
    idx: _MapIndex, obs_xy: FloatArray, rng: np.random.Generator, k: int, tol: float
) -> FloatArray:
    """Poses from (observed pair, map pair) with equal separation; up to ``k`` of them."""
    n = obs_xy.shape[0]
    if n < 2 or idx.pair_d.size == 0:
        return np.zeros((0, 3))
    i, j = np.triu_indices(n, 1)
    d_obs = np.linalg.norm(obs_xy[i] - obs_xy[j], axis=1)
    lo = np.searchsorted(idx.pair_d, d_obs - tol)
    hi = np.searchsorted(idx.pair_d, d_obs + tol)
    counts = hi - lo
    total = int(counts.sum())
    if total == 0:
        return np.zeros((0, 3))
    pick = rng.choice(total, size=min(total, k), replace=False)
    owner = np.searchsorted(np.cumsum(counts), pick, side="right")
    offset = pick - (np.cumsum(counts) - counts)[owner]
    mp = lo[owner] + offset
    swap = rng.random(pick.size) < 0.5  # which map landmark is which observation
    mi = np.where(swap, idx.pair_j[mp], idx.pair_i[mp])
    mj = np.where(swap, idx.pair_i[mp], idx.pair_j[mp])
    o1, o2 = obs_xy[i[owner]], obs_xy[j[owner]]
    m1, m2 = idx.points[mi], idx.points[mj]
    th = np.arctan2(*(m2 - m1)[:, ::-1].T) - np.arctan2(*(o2 - o1)[:, ::-1].T)
    c, s = np.cos(th), np.sin(th)
    x = m1[:, 0] - (c * o1[:, 0] - s * o1[:, 1])
    y = m1[:, 1] - (s * o1[:, 0] + c * o1[:, 1])
    return np.stack([x, y, wrap_angle(th)], 1)


def _line_hypotheses(
    idx: _MapIndex, obs: ScanObservations, rng: np.random.Generator, k: int
) -> FloatArray:
    """Up to ``k`` poses that put an observed wall on a map wall: the pairing fixes the
    heading (up to a half turn) and the distance to the wall; the place along the wall
    (its extent and 1 m beyond) is drawn at random."""
    lines = obs.lines
    if not len(lines) or idx.a.shape[0] == 0 or k <= 0:
        return np.zeros((0, 3))
    e = lines.endpoints
    d = e[:, 1] - e[:, 0]
    u = d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    foot = e[:, 0] - np.sum(e[:, 0] * u, axis=1)[:, None] * u  # nearest point to the robot
    seg = idx.b - idx.a
    length = np.linalg.norm(seg, axis=1)
    su = seg / np.maximum(length, 1e-9)[:, None]
    i = rng.integers(0, len(lines), k)
    j = rng.integers(0, idx.a.shape[0], k)
    th = idx.dir_angle[j] - np.arctan2(u[i, 1], u[i, 0]) + np.where(rng.random(k) < 0.5, math.pi, 0)
    q = idx.a[j] + rng.uniform(-1.0, length[j] + 1.0)[:, None] * su[j]
    c, s = np.cos(th), np.sin(th)
    x = q[:, 0] - (c * foot[i, 0] - s * foot[i, 1])
    y = q[:, 1] - (s * foot[i, 0] + c * foot[i, 1])
    return np.stack([x, y, wrap_angle(th)], 1)


def _seg_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distances ``(..., L)`` from points ``(..., 2)`` to the segments ``a``-``b`` ``(L, 2)``."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    rel = p[..., None, :] - a
    t = np.clip(np.sum(rel * ab, axis=-1) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p[..., None, :] - closest, axis=-1)


def _log_likelihood(
    idx: _MapIndex,
    particles: FloatArray,
    obs_xy: FloatArray,
    obs: ScanObservations,
    sigma: float,
    cfg: LocalizeConfig,
) -> FloatArray:
    n = particles.shape[0]
    ll = np.zeros(n)
    c, s = np.cos(particles[:, 2]), np.sin(particles[:, 2])
    eps = cfg.outlier_probability
    if obs_xy.shape[0] and idx.tree is not None:
        wx = (
            particles[:, None, 0]
            + c[:, None] * obs_xy[None, :, 0]
            - s[:, None] * obs_xy[None, :, 1]
        )
        wy = (
            particles[:, None, 1]
            + s[:, None] * obs_xy[None, :, 0]
            + c[:, None] * obs_xy[None, :, 1]
        )
        d, _ = idx.tree.query(np.stack([wx.ravel(), wy.ravel()], 1), k=1)
        d = d.reshape(n, -1)
        ll += np.sum(np.log((1 - eps) * np.exp(-0.5 * (d / sigma) ** 2) + eps), axis=1)
    lines = obs.lines
    if len(lines) and idx.a.shape[0]:
        mid = 0.5 * (lines.endpoints[:, 0] + lines.endpoints[:, 1])
        wx = particles[:, None, 0] + c[:, None] * mid[None, :, 0] - s[:, None] * mid[None, :, 1]
        wy = particles[:, None, 1] + s[:, None] * mid[None, :, 0] + c[:, None] * mid[None, :, 1]
        dist = _seg_distance(np.stack([wx, wy], -1), idx.a, idx.b)  # (n, k, L)
        d_ep = lines.endpoints[:, 1] - lines.endpoints[:, 0]
        obs_ang = np.arctan2(d_ep[:, 1], d_ep[:, 0])
        wang = obs_ang[None, :, None] + particles[:, 2, None, None] - idx.dir_angle[None, None, :]
        dang = np.abs(np.angle(np.exp(2j * wang))) / 2.0  # undirected
        lsig = max(cfg.line_sigma, sigma * cfg.line_sigma / cfg.point_sigma)
        asig = cfg.line_angle_sigma * max(1.0, sigma / cfg.point_sigma)
        cost = (dist / lsig) ** 2 + (dang / asig) ** 2
        best = cost.min(axis=2)
        ll += np.sum(np.log((1 - eps) * np.exp(-0.5 * best) + eps), axis=1)
    return ll


def _scan_points(points: FloatArray, k: int) -> FloatArray:
    """An even subsample of at most ``k`` beam end points."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    if p.shape[0] <= k:
        return p
    return p[np.linspace(0, p.shape[0] - 1, k).round().astype(np.int64)]


def _scan_log_likelihood(
    idx: _MapIndex, particles: FloatArray, pts: FloatArray, sigma: float, cfg: LocalizeConfig
) -> FloatArray:
    c, s = np.cos(particles[:, 2]), np.sin(particles[:, 2])
    wx = particles[:, None, 0] + c[:, None] * pts[None, :, 0] - s[:, None] * pts[None, :, 1]
    wy = particles[:, None, 1] + s[:, None] * pts[None, :, 0] + c[:, None] * pts[None, :, 1]
    d, known = idx.field_distance(np.stack([wx, wy], -1), cfg.scan_max_distance)
    # the field is exact to a cell: no sharper than half a cell
    sig = max(cfg.scan_sigma, 0.5 * idx.grid.resolution, sigma * cfg.scan_sigma / cfg.point_sigma)
    eps = cfg.outlier_probability
    hit = np.exp(-0.5 * (d / sig) ** 2)
    # a beam ending where the map saw nothing is neither a hit nor a miss: the map cannot
    # tell (else a place the map saw only in part loses to a fully mapped look-alike)
    hit = np.where(known, hit, np.maximum(hit, cfg.scan_unknown_hit))
    ll = np.log((1 - eps) * hit + eps)
    return np.asarray(cfg.scan_weight * ll.sum(axis=1), np.float64)


def _all_log_likelihood(
    idx: _MapIndex,
    particles: FloatArray,
    obs_xy: FloatArray,
    obs: ScanObservations,
    beams: FloatArray,
    sigma: float,
    cfg: LocalizeConfig,
) -> FloatArray:
    """Landmark and beam log-likelihoods of ``particles`` (in chunks: a search pool is
    large)."""
    parts = []
    for chunk in np.array_split(particles, max(1, -(-particles.shape[0] // 20000))):
        ll = _log_likelihood(idx, chunk, obs_xy, obs, sigma, cfg)
        if beams.shape[0]:
            ll = ll + _scan_log_likelihood(idx, chunk, beams, sigma, cfg)
        parts.append(ll)
    return np.concatenate(parts)


def _search(
    idx: _MapIndex,
    rng: np.random.Generator,
    obs_xy: FloatArray,
    obs: ScanObservations,
    beams: FloatArray,
    k: int,
    cfg: LocalizeConfig,
) -> FloatArray:
    """``k`` poses drawn from this scan's likelihood alone (a sensor-based proposal, as
    Mixture-MCL does): ``search_pool`` x ``k`` uniform poses over the free cells, scored
    at ``search_sigma``, importance-resampled, then annealed on this scan (jittered,
    re-scored at half the width, resampled) down to ``point_sigma``, so that they compete
    with particles that have been tracking a place for a while."""
    n_pool = cfg.search_pool * k
    lines = _line_hypotheses(idx, obs, rng, n_pool // 2)
    p = np.vstack([lines, idx.sample_free(rng, n_pool - lines.shape[0])])
    sigma = cfg.search_sigma
    while True:
        ll = _all_log_likelihood(idx, p, obs_xy, obs, beams, sigma, cfg)
        w = np.exp(ll - ll.max())
        p = p[_systematic(rng, w / w.sum(), k)]
        if sigma <= cfg.point_sigma:
            return p
        sigma = max(cfg.point_sigma, 0.5 * sigma)
        j = cfg.anneal_jitter * sigma
        p = p + rng.normal(0, 1, p.shape) * np.array(
            [j, j, j * cfg.line_angle_sigma / cfg.line_sigma]
        )


def _refine(
    idx: _MapIndex, pose: FloatArray, obs_xy: FloatArray, cfg: LocalizeConfig
) -> tuple[FloatArray, int]:
    """Gauss-Newton on point associations (nearest map landmark within ``refine_gate``)."""
    if idx.tree is None or obs_xy.shape[0] < 2:
        return pose, 0
    x = pose.copy()
    used = 0
    for _ in range(5):
        c, s = math.cos(x[2]), math.sin(x[2])
        w = np.c_[
            x[0] + c * obs_xy[:, 0] - s * obs_xy[:, 1], x[1] + s * obs_xy[:, 0] + c * obs_xy[:, 1]
        ]
        d, j = idx.tree.query(w, k=1)
        ok = d <= cfg.refine_gate
        used = int(ok.sum())
        if used < 2:
            return pose, 0
        r = (w - idx.points[j])[ok]
        o = obs_xy[ok]
        J = np.zeros((used, 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 2] = -s * o[:, 0] - c * o[:, 1]
        J[:, 1, 2] = c * o[:, 0] - s * o[:, 1]
        Jm = J.reshape(-1, 3)
        try:
            dx = np.linalg.lstsq(Jm, -r.reshape(-1), rcond=None)[0]
        except np.linalg.LinAlgError:
            return pose, 0
        x = x + dx
        x[2] = float(wrap_angle(x[2]))
        if np.linalg.norm(dx[:2]) < 1e-5 and abs(dx[2]) < 1e-6:
            break
    return x, used


def _measurement_model(model: str, landmarks: bool, scans: bool, occupied: bool) -> str:
    """The model :func:`localize` uses: ``"landmarks"`` (plus the beams when given) or
    ``"beams"`` (the beams' likelihood field alone), or a :class:`MappingError` saying
    what the map or the inputs lack."""
    if model not in ("auto", "landmarks", "beams"):
        raise MappingError(f"localize: model must be auto, landmarks or beams, got {model!r}")
    if model == "auto":
        model = "landmarks" if landmarks or not (scans and occupied) else "beams"
    if model == "landmarks" and not landmarks:
        raise MappingError(
            "cannot localize: the map has no point or wall landmarks"
            + ("" if occupied else " and no occupied cells")
            + ("" if scans else " (with lidar scans, its occupied cells would do)")
        )
    if model == "beams" and not scans:
        raise MappingError("cannot localize on the beams alone without lidar scans")
    if model == "beams" and not occupied:
        raise MappingError("cannot localize on the beams: the map has no occupied cells")
    return model


def _matched_lines(
    idx: _MapIndex, pose: FloatArray, obs: ScanObservations, cfg: LocalizeConfig
) -> int:
    """Observed walls whose midpoint lies on a map wall (gate, 5 degrees) at ``pose``."""
    lines = obs.lines
    if not len(lines) or idx.a.shape[0] == 0:
        return 0
    c, s = math.cos(pose[2]), math.sin(pose[2])
    mid = 0.5 * (lines.endpoints[:, 0] + lines.endpoints[:, 1])
    w = np.c_[pose[0] + c * mid[:, 0] - s * mid[:, 1], pose[1] + s * mid[:, 0] + c * mid[:, 1]]
    dist = _seg_distance(w, idx.a, idx.b)  # (k, L)
    d_ep = lines.endpoints[:, 1] - lines.endpoints[:, 0]
    ang = np.arctan2(d_ep[:, 1], d_ep[:, 0])[:, None] + pose[2] - idx.dir_angle[None, :]
    dang = np.abs(np.angle(np.exp(2j * ang))) / 2.0
    ok = (dist <= cfg.refine_gate) & (dang <= math.radians(5.0))
    return int(ok.any(axis=1).sum())


def _systematic(rng: np.random.Generator, w: FloatArray, k: int) -> IntArray:
    positions = (rng.random() + np.arange(k)) / k
    idx = np.searchsorted(np.cumsum(w), positions)
    return np.minimum(idx, w.size - 1)


@dataclass(frozen=True, slots=True)
class _Modes:
    """Particles grouped into modes (connected cells of ``mode_cell`` x ``mode_angle``),
    heaviest first. ``label`` per particle (-1: weight too small to count), then per mode
    its posterior ``mass``, weighted ``mean`` pose and position ``spread`` (m)."""

    label: IntArray
    mass: FloatArray
    mean: FloatArray
    spread: FloatArray

    def alive(self, cfg: LocalizeConfig) -> int:
        return int(np.count_nonzero(self.mass >= cfg.min_mode_mass))


def _modes(particles: FloatArray, w: FloatArray, cfg: LocalizeConfig) -> _Modes:
    sig = np.flatnonzero(w >= w.max() * cfg.mode_weight_floor)
    p = particles[sig]
    n_th = max(1, round(2 * math.pi / cfg.mode_angle))
    ixy = np.floor(p[:, :2] / cfg.mode_cell).astype(np.int64)
    ith = np.floor((wrap_angle(p[:, 2]) + math.pi) / (2 * math.pi) * n_th).astype(np.int64) % n_th
    keys = np.c_[ixy - ixy.min(axis=0), ith]
    cells, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if cells.shape[0] > 1:
        # neighbouring cells (26-neighbourhood, the heading cells wrap around) join a mode
        box = np.r_[cells[:, :2].max(axis=0) + 3, n_th].astype(np.float64)
        pairs = cKDTree(cells.astype(np.float64), boxsize=box).query_pairs(
            1.0, p=np.inf, output_type="ndarray"
        )
        graph = coo_matrix(
            (np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])),
            shape=(cells.shape[0], cells.shape[0]),
        )
        _, comp = connected_components(graph, directed=False)
    else:
        comp = np.zeros(cells.shape[0], np.int64)
    lab = comp[inverse]
    ws = w[sig]
    mass = np.asarray(np.bincount(lab, ws), np.float64)
    order = np.argsort(-mass, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    lab = rank[lab]
    mass = mass[order]
    k = mass.size
    safe = np.maximum(mass, 1e-300)
    mx = np.bincount(lab, ws * p[:, 0], k) / safe
    my = np.bincount(lab, ws * p[:, 1], k) / safe
    mth = np.arctan2(
        np.bincount(lab, ws * np.sin(p[:, 2]), k), np.bincount(lab, ws * np.cos(p[:, 2]), k)
    )
    d2 = (p[:, 0] - mx[lab]) ** 2 + (p[:, 1] - my[lab]) ** 2
    spread = np.sqrt(np.bincount(lab, ws * d2, k) / safe)
    label = np.full(particles.shape[0], -1, np.int64)
    label[sig] = lab
    return _Modes(label, mass, np.c_[mx, my, mth], spread)


def _resample(
    rng: np.random.Generator,
    particles: FloatArray,
    w: FloatArray,
    modes: _Modes,
    k: int,
    cfg: LocalizeConfig,
) -> tuple[FloatArray, FloatArray]:
    """``k`` particles, low-variance within each mode: every mode of at least
    ``min_mode_mass`` (up to ``max_modes``) keeps ``min_mode_particles``, the rest go by
    weight; each mode keeps its posterior mass (spread evenly over its copies), so a second
    mode that explains the scans as well is not resampled away by chance."""
    kept = np.flatnonzero(modes.mass >= cfg.min_mode_mass)[: cfg.max_modes]
    base = min(cfg.min_mode_particles, k // (2 * max(kept.size, 1)))
    picks: list[IntArray] = []
    if base > 0:
        for m in kept:
            inside = np.flatnonzero(modes.label == m)
            picks.append(inside[_systematic(rng, w[inside] / w[inside].sum(), base)])
    picks.append(_systematic(rng, w / w.sum(), k - base * kept.size))
    pick = np.concatenate(picks)
    n_modes = modes.mass.size
    group = np.where(modes.label < 0, n_modes, modes.label)
    group_mass = np.bincount(group, w, n_modes + 1)
    g = group[pick]
    copies = np.bincount(g, minlength=n_modes + 1)
    nw = group_mass[g] / copies[g]
    return particles[pick], nw / nw.sum()


def localize(
    map: LabelledMap,
    stamps: ArrayLike,
    odometry: ArrayLike,
    observations: Sequence[ScanObservations],
    initial_pose: Pose2 | None = None,
    initial_sigma: tuple[float, float] = (0.1, 0.05),
    config: LocalizeConfig | None = None,
    scans: Sequence[ArrayLike] | None = None,
) -> LocalizationResult:
    """Track a run through ``map`` (landmarks fixed).

    ``stamps`` (N,) int64 ns; ``odometry`` (N, 3) increments ``previous_from_this`` (row 0
    is ignored) or (N - 1, 3); ``observations`` N scans of robot-frame observations.
    ``initial_pose`` None means global localization from an unknown start. ``scans``
    (optional): N arrays ``(M, 2)`` of robot-frame lidar end points, scored against the
    map's occupied cells.
    """
    cfg = config or LocalizeConfig()
    st = np.asarray(stamps, dtype=np.int64)
    n = st.shape[0]
    odo = np.asarray(odometry, dtype=np.float64)
    if odo.ndim != 2 or odo.shape[1] != 3:
        raise MappingError(f"odometry: expected shape (N, 3), got {odo.shape}")
    if odo.shape[0] == n - 1:
        odo = np.vstack([np.zeros((1, 3)), odo])
    if odo.shape[0] != n or len(observations) != n:
        raise MappingError(
            f"localize: {n} stamps, {odo.shape[0]} odometry rows and {len(observations)} scans"
        )
    if n == 0:
        raise MappingError("localize: no steps")
    if not np.all(np.isfinite(odo)):
        raise MappingError("odometry: contains NaN or inf")
    if scans is not None and len(scans) != n:
        raise MappingError(f"localize: {n} stamps but {len(scans)} lidar scans")
    rng = np.random.default_rng(cfg.seed)
    idx = _MapIndex(map)
    model = _measurement_model(
        cfg.model, idx.tree is not None or idx.a.shape[0] > 0, scans is not None, idx.has_field
    )
    beams_only = model == "beams"
    use_scans = scans is not None and idx.has_field and cfg.model != "landmarks"
    if use_scans and not beams_only:
        model = "landmarks+beams"
    reseed = round(cfg.reseed_share * cfg.particles)
    if initial_pose is not None:
        k = cfg.tracking_particles
        particles = initial_pose.as_array()[None] + rng.normal(0, 1, (k, 3)) * np.array(
            [initial_sigma[0], initial_sigma[0], initial_sigma[1]]
        )
        sigma = cfg.point_sigma
        converged = True
    else:
        particles = idx.sample_free(rng, cfg.particles * cfg.initial_pool)
        sigma = cfg.anneal_sigma
        converged = False
    weights = np.full(particles.shape[0], 1.0 / particles.shape[0])
    out = np.zeros((n, 3))
    spread = np.zeros(n)
    refined = np.zeros(n, bool)
    cov = np.zeros((n, 3, 3))
    n_modes = np.zeros(n, np.int64)
    top_mass = np.zeros(n)
    first_converged = 0 if converged else -1
    converged_at = np.zeros(n, bool)
    streak = bad = relocalizations = 0
    search_start = 0  # the step the current global search began (annealing schedule)
    for t in range(n):
        # predict
        if t > 0:
            inc = odo[t]
            k = particles.shape[0]
            dist = math.hypot(inc[0], inc[1])
            st_t = max(cfg.odom_trans_noise * dist, cfg.min_trans_noise)
            st_r = max(
                cfg.odom_rot_noise * abs(inc[2]) + cfg.odom_rot_per_metre * dist, cfg.min_rot_noise
            )
            noisy = inc[None] + rng.normal(0, 1, (k, 3)) * np.array([st_t, st_t, st_r])
            c, s = np.cos(particles[:, 2]), np.sin(particles[:, 2])
            particles = np.stack(
                [
                    particles[:, 0] + c * noisy[:, 0] - s * noisy[:, 1],
                    particles[:, 1] + s * noisy[:, 0] + c * noisy[:, 1],
                    wrap_angle(particles[:, 2] + noisy[:, 2]),
                ],
                1,
            )
        # the beams-only model sees no landmarks
        obs = ScanObservations(observations[t].stamp) if beams_only else observations[t]
        obs_xy = _point_obs_xy(obs)
        beams = (
            _scan_points(np.asarray(scans[t], np.float64), cfg.scan_beams)
            if use_scans and scans is not None
            else np.zeros((0, 2))
        )
        beams = beams[np.all(np.isfinite(beams), axis=1)]
        if not converged and (obs_xy.shape[0] >= 2 or beams.shape[0]):
            # new pose hypotheses from this scan join the cloud with a small share of the
            # posterior mass, so a place the search missed (or that the map explains only
            # from here on) can still be found: pairs of point landmarks, and every
            # ``reseed_every`` steps poses drawn from the scan's likelihood
            hyp = _hypotheses(idx, obs_xy, rng, reseed, cfg.pair_tolerance)
            if (t - search_start) % cfg.reseed_every == cfg.reseed_every - 1:
                hyp = np.vstack([hyp, _search(idx, rng, obs_xy, obs, beams, reseed, cfg)])
            if hyp.shape[0]:
                particles = np.vstack([particles, hyp])
                weights = np.r_[
                    weights * (1.0 - cfg.reseed_mass),
                    np.full(hyp.shape[0], cfg.reseed_mass / hyp.shape[0]),
                ]
        # update
        if obs_xy.shape[0] or len(obs.lines) or beams.shape[0]:
            ll = _all_log_likelihood(idx, particles, obs_xy, obs, beams, sigma, cfg)
            # while searching, old evidence fades (``mode_memory``): two modes that both
            # explain the scans drift to equal mass instead of keeping an early lead
            memory = 1.0 if converged else cfg.mode_memory
            lw = memory * np.log(np.maximum(weights, 1e-300)) + ll
            lw -= lw.max()
            weights = np.exp(lw)
            weights /= weights.sum()
        modes = _modes(particles, weights, cfg)
        n_modes[t] = modes.alive(cfg)
        top_mass[t] = modes.mass[0]
        # the estimate is the heaviest mode's, not the mean of separated modes
        mine = modes.label == 0
        wm = weights[mine] / modes.mass[0]
        est = modes.mean[0].copy()
        sp = float(modes.spread[0])
        spread[t] = sp
        dev = np.c_[particles[mine, :2] - est[:2], wrap_angle(particles[mine, 2] - est[2])]
        cov[t] = (dev * wm[:, None]).T @ dev
        ref, used = _refine(idx, est, obs_xy, cfg)
        if math.hypot(ref[0] - est[0], ref[1] - est[1]) > max(cfg.refine_max_shift, 2 * sp):
            used = 0  # a jump the particles do not support: a wrong association
        at = ref if used >= 2 else est
        matched = used + _matched_lines(idx, at, obs, cfg)
        n_obs = obs_xy.shape[0] + len(obs.lines)
        explained = matched >= cfg.min_matched and matched >= cfg.min_inlier_ratio * n_obs
        if beams.shape[0] >= 10:
            # the beams decide: a scan of the walls around the robot, not a few landmarks
            cs, sn = math.cos(at[2]), math.sin(at[2])
            wb = np.c_[
                at[0] + cs * beams[:, 0] - sn * beams[:, 1],
                at[1] + sn * beams[:, 0] + cs * beams[:, 1],
            ]
            d_b = idx.field_distance(wb, cfg.scan_max_distance)[0]
            gate = max(cfg.scan_inlier_distance, 1.5 * idx.grid.resolution)
            explained = float(np.mean(d_b <= gate)) >= cfg.scan_min_inlier_ratio
            n_obs = max(n_obs, cfg.min_matched)
        just_converged = False
        if not converged:
            # anneal: broad while the search is young or the cloud wide, then sharp
            mxy = weights @ particles[:, :2]
            sp_all = math.sqrt(float(weights @ np.sum((particles[:, :2] - mxy) ** 2, axis=1)))
            schedule = cfg.anneal_sigma * cfg.anneal_decay ** (t - search_start)
            sigma = max(cfg.point_sigma, min(schedule, 0.5 * sp_all))
            dominant = modes.mass[0] >= cfg.dominant_mass
            streak = streak + 1 if (dominant and sp < cfg.converged_spread and explained) else 0
            # after a lost track the robot has most likely left the mapped area, where
            # some place elsewhere explains part of its scans: a re-claim needs longer
            needed = cfg.confirm_steps if relocalizations == 0 else cfg.reclaim_steps
            if streak >= needed:
                converged = just_converged = True
                if first_converged < 0:
                    first_converged = t
                sigma = cfg.point_sigma
        elif n_obs >= cfg.min_matched:
            bad = 0 if explained else bad + 1
        if converged and used >= 2:
            est = ref
            refined[t] = True
        out[t] = est
        # resample (per mode); once converged only the dominant mode is tracked
        if just_converged:
            weights = np.where(mine, weights, 0.0)
            weights /= weights.sum()
            modes = _modes(particles, weights, cfg)
        mxy = weights @ particles[:, :2]
        sp_all = math.sqrt(float(weights @ np.sum((particles[:, :2] - mxy) ** 2, axis=1)))
        target = cfg.tracking_particles if converged else cfg.particles
        particles, weights = _resample(rng, particles, weights, modes, target, cfg)
        if not converged:
            # roughening in step with the annealing: the copies spread out around each
            # peak so the next, sharper likelihood finds its top
            j = cfg.anneal_jitter * sigma
            particles = particles + rng.normal(0, 1, particles.shape) * np.array(
                [j, j, j * cfg.line_angle_sigma / cfg.line_sigma]
            )
            particles[:, 2] = wrap_angle(particles[:, 2])
        lost = sp_all > 3 * cfg.converged_spread or bad >= cfg.lost_after
        if converged and lost and initial_pose is None:
            # lost (or converged to a pose that stopped explaining the scans): start over
            converged = False
            relocalizations += 1
            streak = bad = 0
            search_start = t + 1
            sigma = cfg.anneal_sigma
            particles = np.vstack([particles, idx.sample_free(rng, cfg.particles - target)])
            weights = np.full(particles.shape[0], 1.0 / particles.shape[0])
        converged_at[t] = converged
    traj = Trajectory(st, out)
    return LocalizationResult(
        traj,
        first_converged,
        spread,
        refined,
        cov,
        converged_at,
        n_modes,
        top_mass,
        {
            "steps": float(n),
            "converged_index": float(first_converged),
            "refined_fraction": float(refined.mean()),
            "converged_fraction": float(converged_at.mean()),
            "relocalizations": float(relocalizations),
            "converged_at_end": float(converged),
            "max_modes": float(n_modes.max()),
            "modes_at_end": float(n_modes[-1]),
        },
        model,
    )


__all__ = ["LocalizationResult", "LocalizeConfig", "localize"]
