"""A lidar check of the loops that landmark re-sightings close.

The association closes a loop whenever it takes a sighting for a landmark last seen long
ago: the back-end then moves the new pose (and the chain before it) onto that landmark.
Among hundreds of similar trunks a chance fit does the same, and one wrong re-sighting
can turn a whole excursion (Victoria Park at 1,110 s: one spike of a tree last seen 93 s
before, 4.8 degrees off in bearing, turned the graph by 5.7 degrees in one update; the
lidar of the place said the estimate was right before it; docs/real_logs.md, 18 Dec).

:class:`PlaceCheck` sits between the association and the back-end. Of a keyframe's
sightings it takes the *loop* ones: sightings at the current keyframe of landmarks the
back-end holds whose last sighting is at least ``min_gap`` keyframes back. It predicts
the correction they would make to the current pose (one Gauss-Newton step of the pose's
prior, its marginal, against those sightings, each with its own noise plus its
landmark's marginal: :func:`predicted_correction`). When that correction moves the
current scan's returns by more than ``min_shift`` (RMS), the lidar decides: the
returns of the current keyframe and the ``window_keyframes`` before it (placed with
their stored poses, locally accurate) are laid on an occupancy grid of the old
keyframes' returns near the place (``cell`` metres, each occupied cell widened by one),
at the estimate and at the corrected pose, each refined over a small window
(``refine_xy``, ``refine_theta``: neither hypothesis is exact). When the place is
recognised at the estimate (overlap at least ``min_overlap``) and the corrected pose
lies on it worse by ``margin`` or more, the loop sightings are not handed to the
back-end; otherwise (the lidar agrees with the correction, or it cannot tell: new ground,
old scans elsewhere) they are.

The check reads the loop closer's keyframe store (:class:`semslam.loops.LoopCloser`:
every keyframe's scan and pose), so it needs loop closure on.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from mapping.association import Sightings
from mapping.backend import Backend, Belief
from mapping.models import range_bearing_jacobians
from semslam.config import PlaceCheckConfig
from semslam.core.observations import LandmarkKind
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray, IntArray
from semslam.loops import LoopCloser

log = logging.getLogger(__name__)

_SPIKE = int(LandmarkKind.SPIKE)
_LINE = int(LandmarkKind.LINE)


def predicted_correction(
    pose: FloatArray,
    pose_cov: FloatArray,
    landmarks: FloatArray,
    landmark_covs: FloatArray,
    z: FloatArray,
    z_covs: FloatArray,
    surface: FloatArray | None = None,
) -> tuple[FloatArray, float]:
    """The correction ``(dx, dy, dtheta)`` (world frame) one Gauss-Newton step of the pose
    makes to fit range-bearing sightings ``z`` ``(N, 2)`` of world points ``landmarks``
    ``(N, 2)``, with the prior ``pose`` / ``pose_cov`` (3x3); each sighting's noise is its
    own ``z_covs`` ``(N, 2, 2)`` plus its landmark's ``landmark_covs`` ``(N, 2, 2)``
    propagated. ``surface`` ``(N,)``: predicted ranges shortened by this (a spike on a
    trunk's surface). Also the correction's squared Mahalanobis distance under
    ``pose_cov``."""
    p = np.asarray(pose, np.float64)
    d = np.asarray(landmarks, np.float64) - p[None, :2]
    q = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    r = np.sqrt(q)
    pred_r = r - (surface if surface is not None else 0.0)
    pred_b = np.arctan2(d[:, 1], d[:, 0]) - p[2]
    nu = np.stack([z[:, 0] - pred_r, wrap_angle(z[:, 1] - pred_b)], axis=1)
    # Jacobians of (range, bearing) w.r.t. the pose and the landmark (the models' own)
    jac = [range_bearing_jacobians(p, lm) for lm in np.asarray(landmarks, np.float64)]
    hp = np.stack([j[0] for j in jac]) if jac else np.zeros((0, 2, 3))
    hl = np.stack([j[1] for j in jac]) if jac else np.zeros((0, 2, 2))
    s = z_covs + hl @ landmark_covs @ np.transpose(hl, (0, 2, 1))
    s_inv = np.linalg.inv(s)
    ht_s = np.transpose(hp, (0, 2, 1)) @ s_inv
    info = np.linalg.inv(pose_cov) + np.einsum("nij,njk->ik", ht_s, hp)
    rhs = np.einsum("nij,nj->i", ht_s, nu)
    delta = np.linalg.solve(info, rhs)
    m2 = float(delta @ np.linalg.solve(pose_cov, delta))
    return delta, m2


def rms_shift(delta: FloatArray, points: FloatArray) -> float:
    """RMS displacement (m) of robot-frame ``points`` ``(N, 2)`` when the robot's world
    pose moves by the world-frame ``delta`` ``(dx, dy, dtheta)`` (rotation about the
    robot), the points' world frame heading taken as the robot's (a rotation moves a
    point at range r by 2 r sin(dtheta / 2) whatever its bearing)."""
    if points.shape[0] == 0:
        return float(math.hypot(delta[0], delta[1]))
    c, s = math.cos(delta[2]) - 1.0, math.sin(delta[2])
    mx = c * points[:, 0] - s * points[:, 1] + delta[0]
    my = s * points[:, 0] + c * points[:, 1] + delta[1]
    return float(np.sqrt(np.mean(mx * mx + my * my)))


@dataclass
class OccupancyPatch:
    """Cells of ``size`` metres holding a point of a set, each widened by one cell: a
    lookup of "within about a cell of a point" for many poses at once."""

    origin: FloatArray
    size: float
    cells: np.ndarray

    @classmethod
    def of(cls, points: FloatArray, size: float) -> OccupancyPatch:
        lo = points.min(axis=0) - 2.0 * size
        ij = np.floor((points - lo) / size).astype(np.int64)
        shape = (int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3)
        grid = np.zeros(shape, bool)
        grid[ij[:, 0], ij[:, 1]] = True
        return cls(lo, size, ndimage.binary_dilation(grid, structure=np.ones((3, 3), bool)))

    def best_overlap(
        self, world_from_robot: FloatArray, points: FloatArray, xy: float, theta: float
    ) -> tuple[float, FloatArray]:
        """The largest fraction of robot-frame ``points`` landing on the patch over the
        poses within ``xy`` (m, each axis, in steps of one cell) and ``theta`` (rad, in
        steps of a cell at the points' RMS range) of ``world_from_robot``, and that pose."""
        rms = max(float(np.sqrt(np.mean(np.sum(points * points, axis=1)))), self.size)
        step_t = self.size / rms
        nt = math.floor(theta / step_t) if theta > 0 else 0
        thetas = world_from_robot[2] + step_t * np.arange(-nt, nt + 1)
        nx = math.floor(xy / self.size) if xy > 0 else 0
        offs = np.arange(-nx, nx + 1)
        c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
        wx = c * points[None, :, 0] - s * points[None, :, 1] + world_from_robot[0]
        wy = s * points[None, :, 0] + c * points[None, :, 1] + world_from_robot[1]
        ix = np.floor((wx - self.origin[0]) / self.size).astype(np.int64)
        iy = np.floor((wy - self.origin[1]) / self.size).astype(np.int64)
        # (thetas, x offsets, y offsets, points)
        shape = (thetas.shape[0], offs.shape[0], offs.shape[0], points.shape[0])
        gx = np.broadcast_to(ix[:, None, None, :] + offs[None, :, None, None], shape)
        gy = np.broadcast_to(iy[:, None, None, :] + offs[None, None, :, None], shape)
        inside = (gx >= 0) & (gx < self.cells.shape[0]) & (gy >= 0) & (gy < self.cells.shape[1])
        hit = np.zeros(inside.shape, bool)
        hit[inside] = self.cells[gx[inside], gy[inside]]
        frac = hit.mean(axis=3)
        t, a, b = np.unravel_index(int(np.argmax(frac)), frac.shape)
        pose = np.array(
            [
                world_from_robot[0] + offs[a] * self.size,
                world_from_robot[1] + offs[b] * self.size,
                thetas[t],
            ]
        )
        return float(frac[t, a, b]), pose


@dataclass
class PlaceCheck:
    """The check between association and back-end (see the module docstring)."""

    config: PlaceCheckConfig
    loops: LoopCloser
    #: the back-end whose current poses place the keyframes' returns (``None``: the loop
    #: closer's stored poses, each keyframe's estimate when it was added)
    backend: Backend | None = None
    #: radius of a trunk whose spikes are predicted on its surface (m; 0: at the centre)
    spike_radius: float = 0.0
    checks: int = 0
    rejected: int = 0
    #: checks where the lidar preferred the correction by ``margin`` or more
    confirmed: int = 0
    #: loop sightings dropped in all
    dropped: int = 0
    cpu_s: float = 0.0
    #: landmark id -> the newest keyframe a sighting of it went to the back-end from
    _last_seen: dict[int, int] = field(default_factory=dict)
    #: keyframe -> its returns within ``max_range`` (robot frame)
    _points: dict[int, FloatArray] = field(default_factory=dict)
    #: one row per check: keyframe, loop sightings, shift, m2, overlaps (estimate,
    #: corrected), verdict (-1 rejected, 0 no decision, 1 confirmed)
    events: list[tuple[int, int, float, float, float, float, int]] = field(default_factory=list)

    def filter(
        self, belief: Belief, pose_index: int, scan: LidarScan, sightings: Sightings
    ) -> Sightings:
        """``sightings`` without the loop sightings the lidar refuses; records what goes
        to the back-end."""
        out = self._checked(belief, pose_index, scan, sightings)
        for poses, ids in ((out.point_poses, out.point_ids), (out.line_poses, out.line_ids)):
            for p, i in zip(poses.tolist(), ids.tolist(), strict=True):
                if self._last_seen.get(i, -1) < p:
                    self._last_seen[i] = p
        return out

    def _loop_rows(
        self, belief: Belief, pose_index: int, sightings: Sightings
    ) -> tuple[IntArray, IntArray]:
        """Point sightings at ``pose_index`` of landmarks in the belief last seen at least
        ``min_gap`` keyframes back: their rows and their rows in the belief."""
        lm = belief.landmarks
        if len(lm) == 0 or sightings.point_ids.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        here = np.flatnonzero(sightings.point_poses == pose_index)
        gap = self.config.min_gap
        cands = [
            r
            for r in here.tolist()
            if pose_index - self._last_seen.get(int(sightings.point_ids[r]), pose_index) >= gap
        ]
        rows: list[int] = []
        at: list[int] = []
        if not cands:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        order = np.argsort(lm.ids, kind="stable")
        sorted_ids = lm.ids[order]
        for r in cands:
            lid = int(sightings.point_ids[r])
            pos = int(np.searchsorted(sorted_ids, lid))
            if pos < sorted_ids.shape[0] and int(sorted_ids[pos]) == lid:
                if int(lm.kind[order[pos]]) != _LINE:
                    rows.append(r)
                    at.append(int(order[pos]))
        return np.asarray(rows, np.int64), np.asarray(at, np.int64)

    def _robot_points(self, k: int) -> FloatArray:
        pts = self._points.get(k)
        if pts is None:
            pts = self._near_returns(self.loops.scan(k))
            self._points[k] = pts
        return pts

    def _near_returns(self, scan: LidarScan) -> FloatArray:
        pts = scan.points("robot")
        return pts[np.hypot(pts[:, 0], pts[:, 1]) < self.config.max_range]

    def _checked(self, belief: Belief, k: int, scan: LidarScan, sightings: Sightings) -> Sightings:
        cfg = self.config
        rows, at = self._loop_rows(belief, k, sightings)
        if rows.size == 0:
            return sightings
        c0 = time.process_time()
        lm = belief.landmarks
        pts = sightings.points
        z = np.stack([pts.range[rows], pts.bearing[rows]], axis=1)
        surface = np.where(pts.kind[rows] == _SPIKE, self.spike_radius, 0.0)
        pose = np.asarray(belief.pose, np.float64)
        pose_cov = np.asarray(belief.pose_covariance, np.float64)
        try:
            delta, m2 = predicted_correction(
                pose, pose_cov, lm.state[at], lm.covariance[at], z, pts.covariance[rows], surface
            )
        except np.linalg.LinAlgError:
            return sightings
        current = self._near_returns(scan)
        shift = rms_shift(delta, current)
        if shift < cfg.min_shift:
            self.cpu_s += time.process_time() - c0
            return sightings
        self.checks += 1
        o_est, o_cor = self._overlaps(k, pose, delta, current)
        verdict = 0
        if o_est >= cfg.min_overlap and o_est - o_cor >= cfg.margin:
            verdict = -1
        elif o_cor - o_est >= cfg.margin:
            verdict = 1
        self.events.append((k, int(rows.size), shift, m2, o_est, o_cor, verdict))
        log.debug(
            "place check at keyframe %d: %d loop sightings, shift %.2f m (m2 %.1f), overlap "
            "%.2f at the estimate, %.2f corrected: %s",
            k, rows.size, shift, m2, o_est, o_cor, ("refused", "undecided", "confirmed")[verdict + 1],
        )  # fmt: skip
        self.cpu_s += time.process_time() - c0
        if verdict >= 0:
            self.confirmed += int(verdict > 0)
            return sightings
        self.rejected += 1
        self.dropped += int(rows.size)
        keep = np.ones(sightings.point_ids.shape[0], bool)
        keep[rows] = False
        sel = np.flatnonzero(keep)
        return Sightings(
            sightings.point_poses[sel],
            sightings.point_ids[sel],
            sightings.points.take(sel),
            sightings.line_poses,
            sightings.line_ids,
            sightings.lines,
        )

    def _overlaps(
        self, k: int, pose: FloatArray, delta: FloatArray, current: FloatArray
    ) -> tuple[float, float]:
        """The best overlap of the current submap on the old returns near the estimate
        ``pose`` and near ``pose + delta`` (0, 0 when there are no old returns)."""
        cfg = self.config
        every = self.loops.poses
        n = every.shape[0]
        upto = k - cfg.min_gap
        if upto < 0 or n == 0:
            return 0.0, 0.0
        if self.backend is not None:
            every = np.asarray(self.backend.poses(), np.float64)[:n]
            n = every.shape[0]
        poses = every[: min(n, upto + 1)]
        d = np.hypot(poses[:, 0] - pose[0], poses[:, 1] - pose[1])
        old = np.flatnonzero(d < cfg.radius)
        if old.size == 0:
            return 0.0, 0.0
        if old.size > cfg.old_keyframes:
            old = old[np.linspace(0, old.size - 1, cfg.old_keyframes).astype(np.int64)]
        world = [
            Pose2.from_array(poses[i]).transform_points(self._robot_points(int(i))) for i in old
        ]
        world = [w for w in world if w.shape[0]]
        if not world:
            return 0.0, 0.0
        patch = OccupancyPatch.of(np.concatenate(world), cfg.cell)
        # the current submap in the current robot frame: this scan, and the previous
        # keyframes' returns placed with their estimated poses (locally accurate)
        parts = [current]
        to_here = Pose2.from_array(pose).inverse()
        for i in range(max(0, min(n, k) - cfg.window_keyframes), min(n, k)):
            rel = to_here @ Pose2.from_array(every[i])
            parts.append(rel.transform_points(self._robot_points(i)))
        local = np.concatenate(parts)
        if local.shape[0] > cfg.max_points:
            local = local[np.linspace(0, local.shape[0] - 1, cfg.max_points).astype(np.int64)]
        if local.shape[0] == 0:
            return 0.0, 0.0
        corrected = pose + delta
        o_est, _ = patch.best_overlap(pose, local, cfg.refine_xy, cfg.refine_theta)
        o_cor, _ = patch.best_overlap(corrected, local, cfg.refine_xy, cfg.refine_theta)
        return o_est, o_cor

    def stats(self) -> dict[str, float]:
        return {
            "place_checks": self.checks,
            "place_checks_refused": self.rejected,
            "place_checks_confirmed": self.confirmed,
            "place_check_sightings_dropped": self.dropped,
            "place_check_cpu_s": self.cpu_s,
        }
