"""Localization on a saved map: Monte Carlo localization against fixed landmarks.

:func:`localize` tracks a robot through a :class:`LabelledMap` whose landmarks are held
fixed. Inputs are run-like: the stamps of the steps, the odometry increment
``previous_from_this`` of each step, and the robot-frame landmark observations of each
step (:class:`ScanObservations`, as ``perception.extract_landmarks`` gives them).

- **Global localization** (no ``initial_pose``): particles are drawn half uniformly over
  the map's free cells (or the landmarks' bounding box), half from *pose hypotheses*: each
  pair of observed points and each pair of map point landmarks with the same separation
  fixes a pose. Observation likelihoods start broad (annealed ``sigma``) and sharpen as
  the particle cloud contracts; the filter re-seeds hypotheses while not converged.
- **Tracking**: odometry with noise proportional to the motion, a robust (inlier/outlier
  mixture) likelihood of the nearest map landmark for every point and wall observation,
  systematic resampling when the effective sample size drops below half.
- **Convergence** needs evidence, not only a tight cloud: the spread below
  ``converged_spread`` *and* the scans explained (``min_matched`` observations, and
  ``min_inlier_ratio`` of them, on map landmarks) for ``confirm_steps`` steps in a row.
  A global run whose scans stop being explained (``lost_after`` steps) starts over, so a
  robot outside the mapped area is reported as not converged instead of misplaced.
- **Scans** (optional ``scans``: each step's lidar beam end points in the robot frame):
  a likelihood field of the map's occupied cells (distance to the nearest one) scores a
  subsample of the beams too, as AMCL does. Walls as landmarks are few and alike in an
  office (parallel corridors, equal rooms), so a filter on landmarks alone can settle on
  a symmetric place; the raw beams see doors, furniture and room sizes. With scans, a
  scan is *explained* when ``scan_min_inlier_ratio`` of its beams end within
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
    anneal_sigma: float = 1.0
    outlier_probability: float = 0.1
    #: spread (m) of the particle cloud below which the filter is converged
    converged_spread: float = 0.3
    #: pose-hypothesis pair separation tolerance (m)
    pair_tolerance: float = 0.15
    #: association gate of the Gauss-Newton refinement (m)
    refine_gate: float = 0.5
    #: convergence needs the scans explained: at least ``min_matched`` observations (and
    #: ``min_inlier_ratio`` of them) within the gate, for ``confirm_steps`` steps in a row;
    #: ``lost_after`` unexplained steps in a row send a global run back to global search
    min_matched: int = 3
    min_inlier_ratio: float = 0.4
    confirm_steps: int = 3
    lost_after: int = 5
    #: scans: beams used per step (an even subsample), their end-point error (m), the
    #: weight of one beam's log-likelihood (neighbouring beams are correlated), the cap of
    #: the likelihood field (m), and the explained-scan test
    scan_beams: int = 48
    scan_sigma: float = 0.1
    scan_weight: float = 0.3
    scan_max_distance: float = 2.0
    scan_inlier_distance: float = 0.2
    scan_min_inlier_ratio: float = 0.6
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
    stats: dict[str, float] = field(default_factory=dict)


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

    def field_distance(self, xy: FloatArray, cap: float) -> FloatArray:
        """Distance (m) from world points ``(..., 2)`` to the nearest occupied map cell,
        at most ``cap`` (also outside the map)."""
        g = self.grid
        col = np.floor((xy[..., 0] - g.origin_x) / g.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - g.origin_y) / g.resolution).astype(np.int64)
        inside = (row >= 0) & (row < g.rows) & (col >= 0) & (col < g.cols)
        d = self.field[np.clip(row, 0, g.rows - 1), np.clip(col, 0, g.cols - 1)]
        return np.where(inside, np.minimum(d, cap), cap)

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
    d = idx.field_distance(np.stack([wx, wy], -1), cfg.scan_max_distance)
    # the field is exact to a cell: no sharper than half a cell
    sig = max(cfg.scan_sigma, 0.5 * idx.grid.resolution, sigma * cfg.scan_sigma / cfg.point_sigma)
    eps = cfg.outlier_probability
    ll = np.log((1 - eps) * np.exp(-0.5 * (d / sig) ** 2) + eps)
    return np.asarray(cfg.scan_weight * ll.sum(axis=1), np.float64)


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
    use_scans = scans is not None and idx.has_field
    if idx.tree is None and idx.a.shape[0] == 0:
        raise MappingError("cannot localize: the map has no point or wall landmarks")
    if initial_pose is not None:
        k = cfg.tracking_particles
        particles = initial_pose.as_array()[None] + rng.normal(0, 1, (k, 3)) * np.array(
            [initial_sigma[0], initial_sigma[0], initial_sigma[1]]
        )
        sigma = cfg.point_sigma
        converged = True
    else:
        particles = idx.sample_free(rng, cfg.particles)
        sigma = cfg.anneal_sigma
        converged = False
    weights = np.full(particles.shape[0], 1.0 / particles.shape[0])
    out = np.zeros((n, 3))
    spread = np.zeros(n)
    refined = np.zeros(n, bool)
    cov = np.zeros((n, 3, 3))
    first_converged = 0 if converged else -1
    converged_at = np.zeros(n, bool)
    streak = bad = relocalizations = 0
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
        obs = observations[t]
        obs_xy = _point_obs_xy(obs)
        beams = (
            _scan_points(np.asarray(scans[t], np.float64), cfg.scan_beams)
            if use_scans and scans is not None
            else np.zeros((0, 2))
        )
        beams = beams[np.all(np.isfinite(beams), axis=1)]
        if not converged and obs_xy.shape[0] >= 2:
            # re-seed a share of the particles with pose hypotheses from this scan
            hyp = _hypotheses(idx, obs_xy, rng, particles.shape[0] // 2, cfg.pair_tolerance)
            if hyp.shape[0]:
                repl = rng.choice(particles.shape[0], hyp.shape[0], replace=False)
                particles[repl] = hyp
                weights[repl] = np.median(weights)
        # update
        if obs_xy.shape[0] or len(obs.lines) or beams.shape[0]:
            ll = _log_likelihood(idx, particles, obs_xy, obs, sigma, cfg)
            if beams.shape[0]:
                ll = ll + _scan_log_likelihood(idx, particles, beams, sigma, cfg)
            lw = np.log(np.maximum(weights, 1e-300)) + ll
            lw -= lw.max()
            weights = np.exp(lw)
            weights /= weights.sum()
        mean_xy = weights @ particles[:, :2]
        mean_th = math.atan2(
            float(weights @ np.sin(particles[:, 2])), float(weights @ np.cos(particles[:, 2]))
        )
        dxy = particles[:, :2] - mean_xy
        sp = math.sqrt(float(weights @ np.sum(dxy**2, axis=1)))
        spread[t] = sp
        dth = wrap_angle(particles[:, 2] - mean_th)
        dev = np.c_[dxy, dth]
        cov[t] = (dev * weights[:, None]).T @ dev
        est = np.array([mean_xy[0], mean_xy[1], mean_th])
        ref, used = _refine(idx, est, obs_xy, cfg)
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
            d_b = idx.field_distance(wb, cfg.scan_max_distance)
            gate = max(cfg.scan_inlier_distance, 1.5 * idx.grid.resolution)
            explained = float(np.mean(d_b <= gate)) >= cfg.scan_min_inlier_ratio
            n_obs = max(n_obs, cfg.min_matched)
        if not converged:
            sigma = max(cfg.point_sigma, min(cfg.anneal_sigma, 0.5 * sp))
            streak = streak + 1 if (sp < cfg.converged_spread and explained) else 0
            if streak >= cfg.confirm_steps:
                converged = True
                if first_converged < 0:
                    first_converged = t
                sigma = cfg.point_sigma
        elif n_obs >= cfg.min_matched:
            bad = 0 if explained else bad + 1
        if converged and used >= 2:
            est = ref
            refined[t] = True
        out[t] = est
        # resample
        ess = 1.0 / float(np.sum(weights**2))
        target = cfg.tracking_particles if converged else particles.shape[0]
        if ess < 0.5 * particles.shape[0] or target != particles.shape[0]:
            pick = _systematic(rng, weights, target)
            particles = particles[pick]
            weights = np.full(target, 1.0 / target)
        lost = sp > 3 * cfg.converged_spread or bad >= cfg.lost_after
        if converged and lost and initial_pose is None:
            # lost (or converged to a pose that stopped explaining the scans): start over
            converged = False
            relocalizations += 1
            streak = bad = 0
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
        {
            "steps": float(n),
            "converged_index": float(first_converged),
            "refined_fraction": float(refined.mean()),
            "converged_fraction": float(converged_at.mean()),
            "relocalizations": float(relocalizations),
            "converged_at_end": float(converged),
        },
    )


__all__ = ["LocalizationResult", "LocalizeConfig", "localize"]
