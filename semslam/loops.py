"""Loop closure for the pipeline: find candidates, verify them with lidar scan matching,
and hand verified constraints to the back-end with a robust kernel.

Candidates come from place recognition (``perception.camera.LoopDetector``) when a
camera is used, and otherwise from the proximity of the estimated poses. Either way the
metric constraint is the scan match of the two keyframes' scans; a match that fails,
scores low, or moves the guess further than the pose uncertainty allows is a false loop
and is rejected. With ``reference_keyframes`` the old keyframe's scan is merged with its
neighbours' (placed with their estimated poses) into the reference the new scan is matched
against: a 180-degree scanner that turned there saw more of the place than one scan holds.

A single scan can be too sparse to match: in the park world a 6 m scan holds 5-30
returns from one to three trunks, and the robot comes back the other way, so the two
scans see the trunks' opposite sides. When the two keyframes' scans do not match, the
closer matches two *submaps* instead: virtual scans at the two keyframes built from the
returns of the keyframes around each (placed with their estimated poses, which are
locally accurate), then verified by the same tests.

When the drift is past ICP's half-metre reach (park, coming back after a few hundred
metres), neither match can start near enough. The *wide* verifier then searches the new
keyframe's submap over the old one's by correlative branch and bound
(:func:`perception.lidar.correlative.correlative_match`) within the window the pose
uncertainty allows (``n_sigma`` of the relative covariance, from the back-end's marginals
of the two keyframes when the pipeline hands them in), refines the best pose by ICP, and
accepts it only when the peak is unique (the runner-up outside a small zone around it
scores at most ``max_ambiguity`` of it), the submaps overlap, ICP converges well posed
with the loop's minimum score, and ICP moves the correlative pose by little.

A place-recognition candidate that no scan match verifies can still give its relative
heading (``WideLoopConfig.camera_yaw_sigma``, off by default): a *heading-only* loop, the
camera's yaw with no position information, when the yaw lies within the pair's heading
window and the two estimates within their relative uncertainty. Where a robot comes back
with metres of drift to a place it approaches from elsewhere (park seed 4, 7 m), the
scans do not match but the drift is mostly heading.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from mapping.backend import Backend
from perception import match_scans
from perception.config import LidarConfig, WideLoopConfig
from perception.lidar.correlative import correlative_match
from perception.lidar.icp import (
    MatchReference,
    match_reference,
    match_to_reference,
    merged_reference,
)
from semslam.config import LoopClosureConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2, between_poses, wrap, wrap_angle
from semslam.core.types import FloatArray, IntArray

log = logging.getLogger(__name__)

#: a proximity candidate must share this fraction of the lidar's field of view with the
#: current keyframe (headings at most (1 - this) x the field of view apart); a lidar that
#: sees all around shares its whole view at any heading
MIN_VIEW_OVERLAP = 0.5
#: beams of a submap's virtual scan over the full turn (0.5 degrees: the returns of
#: several keyframes reach further than one scan's)
SUBMAP_BEAMS = 720
#: cell (ix, iy) of the proximity grid has the key ix * CELL_KEY + iy
CELL_KEY = 2**32
#: position variance of a heading-only loop (m^2: 1 km standard deviation, no information)
HEADING_LOOP_VAR_XY = 1.0e6


@dataclass
class LoopCloser:
    """Keyframe poses and scans for loop search.

    Poses are kept in one growing array and indexed by a grid of ``search_radius`` cells
    (keyframes sorted by cell), so a proximity query reads the cells around the new pose,
    not every keyframe; keyframes added since the grid was built are searched one by one
    until there are ``n / 8`` of them. After an accepted closure the stored poses are
    stale; they are refreshed from the back-end's :meth:`~mapping.backend.Backend.poses`
    (and the grid rebuilt) at the next query that passes the cooldown (or by
    :meth:`refresh`), not once per closure. Refreshing less often than that is not safe:
    a refresh every 7 keyframes instead of 5 let park seed 2 accept a loop 1.71 m off
    (an old pose stale by more than the search window).
    """

    config: LoopClosureConfig
    lidar: LidarConfig
    #: every keyframe's scan; ranges a float32 copy when that is exact (the lidar's own
    #: precision: half the memory of a scan's float64), the scan itself otherwise
    _kept: list[LidarScan | tuple[int, np.ndarray]] = field(default_factory=list)
    _geometry: LidarScan | None = None
    #: every accepted closure ``(old, new, measurement)`` as handed to the back-end
    closures: list[tuple[int, int, RelativePoseMeasurement]] = field(default_factory=list)
    rejected: int = 0
    attempts: int = 0
    _last_attempt: int = -(10**9)
    _poses: FloatArray = field(default_factory=lambda: np.zeros((64, 3)))
    _n: int = 0
    #: an accepted closure moved the estimate since the poses were refreshed
    _stale: bool = False
    #: when the two keyframes' own scans do not match, match submaps of this many
    #: keyframes (the old keyframe's neighbours either side, the new one's predecessors)
    #: instead; 0 matches single scans only
    submap_keyframes: int = 0
    #: closures whose verified match came from submaps
    submap_accepted: int = 0
    #: the wide verifier (correlative search over the pose uncertainty, then ICP)
    wide: WideLoopConfig = field(default_factory=WideLoopConfig)
    wide_attempts: int = 0
    wide_accepted: int = 0
    #: why wide searches were rejected (test name -> count), for diagnostics
    wide_rejections: dict[str, int] = field(default_factory=dict)
    #: search nodes the wide verifier scored in all (its cost)
    wide_nodes: int = 0
    #: every heading-only loop ``(old, new, measurement)`` added (``camera_yaw_sigma``);
    #: not in :attr:`closures`, whose measurements are metric
    heading_closures: list[tuple[int, int, RelativePoseMeasurement]] = field(default_factory=list)
    #: each keyframe's marginal pose covariance when it was added (NaN: not given)
    _covariances: FloatArray = field(default_factory=lambda: np.full((64, 3, 3), np.nan))
    #: the grid index: cell keys sorted, the keyframes in that order, how many it holds
    _cell_keys: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    _cell_order: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    _indexed: int = 0

    @property
    def accepted(self) -> list[tuple[int, int]]:
        """The keyframe pairs ``(old, new)`` of the accepted closures."""
        return [(j, k) for j, k, _ in self.closures]

    @property
    def poses(self) -> FloatArray:
        """Estimated pose of every keyframe ``(N, 3)`` (a read-only view)."""
        view = self._poses[: self._n]
        view.flags.writeable = False
        return view

    def add_keyframe(
        self, pose: FloatArray, scan: LidarScan, covariance: FloatArray | None = None
    ) -> None:
        """Keep keyframe ``pose``'s scan; ``covariance`` (3x3, the back-end's marginal of
        the pose) sizes the wide verifier's search window."""
        if self._n == self._poses.shape[0]:
            grown = np.zeros((2 * self._n, 3))
            grown[: self._n] = self._poses[: self._n]
            self._poses = grown
            grown_cov = np.full((2 * self._n, 3, 3), np.nan)
            grown_cov[: self._n] = self._covariances[: self._n]
            self._covariances = grown_cov
        self._poses[self._n] = np.asarray(pose, dtype=np.float64)
        if covariance is not None:
            self._covariances[self._n] = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        self._n += 1
        if self._geometry is None:
            self._geometry = scan
        r32 = np.asarray(scan.ranges).astype(np.float32)
        if _same_geometry(self._geometry, scan) and np.array_equal(
            r32, scan.ranges, equal_nan=True
        ):
            self._kept.append((int(scan.stamp), r32))
        else:
            self._kept.append(scan)

    def scan(self, k: int) -> LidarScan:
        """Keyframe ``k``'s scan as it was added."""
        item = self._kept[k]
        if isinstance(item, LidarScan):
            return item
        g = self._geometry
        assert g is not None
        stamp, ranges = item
        return LidarScan(
            stamp,
            g.angle_min,
            g.angle_increment,
            ranges.astype(np.float64),
            g.range_min,
            g.range_max,
            g.robot_from_lidar,
        )

    def proximity_candidate(self, k: int, backend: Backend | None = None) -> int | None:
        """The nearest keyframe at least ``min_separation`` back within the search radius,
        or, with the wide verifier, the nearest one the pose uncertainty allows: its
        estimated distance within ``search_radius`` plus ``n_sigma`` standard deviations
        of the relative position (:meth:`relative_sd`), at most ``search_radius`` plus
        ``max_window_xy``.

        With ``backend``, stale poses (after an accepted closure) are refreshed from it
        first."""
        cfg = self.config
        if k - self._last_attempt < cfg.cooldown or k < cfg.min_separation:
            return None
        if self._stale and backend is not None:
            self.refresh(backend.poses())
        upto = k - cfg.min_separation
        here = self._poses[k]
        reach = cfg.search_radius
        if self.wide.enabled:
            reach += self.wide.max_window_far_xy
        near = self._near(here[:2], reach, upto)
        if near.size == 0:
            return None
        d = np.hypot(self._poses[near, 0] - here[0], self._poses[near, 1] - here[1])
        fov = self.field_of_view()
        if fov < 2.0 * np.pi:
            # a lidar that does not see all around shares little view with a keyframe that
            # faced elsewhere (a 180-degree scanner passing the other way: nothing to match)
            turn = np.abs(wrap_angle(self._poses[near, 2] - here[2]))
            d = np.where(turn <= (1.0 - MIN_VIEW_OVERLAP) * fov, d, np.inf)
        i = int(np.argmin(d))
        if d[i] <= cfg.search_radius:
            return int(near[i])
        if not self.wide.enabled:
            return None
        gate = cfg.search_radius + np.minimum(
            self.wide.n_sigma * self.relative_sd(near, k), self.wide.max_window_far_xy
        )
        d = np.where(d <= gate, d, np.inf)
        i = int(np.argmin(d))
        return int(near[i]) if np.isfinite(d[i]) else None

    def _cell(self, xy: FloatArray) -> IntArray:
        c = np.floor(np.asarray(xy, np.float64) / self.config.search_radius).astype(np.int64)
        return c[..., 0] * CELL_KEY + c[..., 1]

    def _reindex(self) -> None:
        keys = self._cell(self._poses[: self._n, :2])
        self._cell_order = np.argsort(keys, kind="stable")
        self._cell_keys = keys[self._cell_order]
        self._indexed = self._n

    def _near(self, xy: FloatArray, radius: float, upto: int) -> IntArray:
        """Keyframes ``0..upto`` in the grid cells within ``radius`` of ``xy`` (a
        superset of those within ``radius``)."""
        if self._n - self._indexed > max(64, self._n // 8):
            self._reindex()
        size = self.config.search_radius
        c = np.floor(np.asarray(xy, np.float64) / size).astype(np.int64)
        span = math.ceil(radius / size)
        ix = np.arange(c[0] - span, c[0] + span + 1)
        iy = np.arange(c[1] - span, c[1] + span + 1)
        keys = (ix[:, None] * CELL_KEY + iy[None, :]).ravel()
        lo = np.searchsorted(self._cell_keys, keys, side="left")
        hi = np.searchsorted(self._cell_keys, keys, side="right")
        hit = hi > lo
        parts = [self._cell_order[a:b] for a, b in zip(lo[hit], hi[hit], strict=True)]
        parts.append(np.arange(self._indexed, self._n))
        found = np.concatenate(parts)
        return np.sort(found[found <= upto])

    def relative_sd(self, old: IntArray | int, k: int) -> FloatArray:
        """Standard deviation (m, the largest axis) of the position of keyframe ``k``
        relative to keyframes ``old``: the growth of the marginal covariance from each old
        keyframe to ``k`` (NaN without covariances).

        It ignores the correlation an accepted closure creates, so after a closure it
        overstates the uncertainty between the two paths. Taking the growth since the
        closure instead (tried on 18 Dec) accepted a loop 1.71 m off on park seed 2: a
        0.5 m window around a guess 1.73 m off, whose best peak lay inside it."""
        j = np.atleast_1d(np.asarray(old, np.int64))
        var = _largest_eig(self._covariances[k, :2, :2] - self._covariances[j, :2, :2])
        return np.sqrt(var)

    def field_of_view(self) -> float:
        """The angle the keyframes' scans cover (radians, at most a full turn)."""
        g = self._geometry
        if g is None:
            return 2.0 * np.pi
        return float(min(abs(g.angle_increment) * g.ranges.shape[0], 2.0 * np.pi))

    def submap_points(self, centre: int, first: int, last: int) -> FloatArray:
        """Every return of keyframes ``first..last`` ``(M, 2)`` in keyframe ``centre``'s
        robot frame, placed with their estimated poses."""
        c_pose = self._poses[centre]
        parts = []
        for i in range(max(first, 0), min(last, self._n - 1) + 1):
            c_from_i = Pose2.from_array(between_poses(c_pose, self._poses[i])[0])
            parts.append(c_from_i.transform_points(self.scan(i).points("robot")))
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def submap_scan(self, centre: int, first: int, last: int) -> LidarScan:
        """A virtual full-turn scan from keyframe ``centre``'s robot origin: the returns
        of keyframes ``first..last`` placed with their estimated poses relative to the
        centre's, the nearest return per beam (what a scanner there would see of them).
        """
        xy = self.submap_points(centre, first, last)
        ranges = np.full(SUBMAP_BEAMS, np.inf)
        increment = 2.0 * np.pi / SUBMAP_BEAMS
        r = np.hypot(xy[:, 0], xy[:, 1])
        keep = r > 1e-6
        # the nearest beam (its angle within half an increment: 1 cm tangentially at 2.3 m)
        beam = np.rint((np.arctan2(xy[keep, 1], xy[keep, 0]) + np.pi) / increment)
        np.minimum.at(ranges, beam.astype(np.int64) % SUBMAP_BEAMS, r[keep])
        g = self._geometry
        range_max = float(r.max()) + 1.0 if r.size else (g.range_max if g else 1.0)
        stamp = int(self.scan(centre).stamp)
        return LidarScan(stamp, -np.pi, increment, ranges, 0.0, range_max)

    def reference(self, j: int, k: int) -> MatchReference:
        """Keyframe ``j``'s scan prepared as the reference a loop from keyframe ``k`` is
        matched against: merged with the scans of ``reference_keyframes`` keyframes either
        side of ``j`` (none from ``k`` on), placed with their estimated poses relative to
        ``j``'s."""
        own = match_reference(self.scan(j), self.lidar)
        n = self.config.reference_keyframes
        parts = [(Pose2.identity(), own)]
        for i in range(max(j - n, 0), min(j + n, k - 1, self._n - 1) + 1):
            if i != j:
                j_from_i = Pose2.from_array(between_poses(self._poses[j], self._poses[i])[0])
                parts.append((j_from_i, match_reference(self.scan(i), self.lidar)))
        return merged_reference(parts)

    def _verified(
        self, guess: Pose2, ref_j: MatchReference, scan_k: LidarScan
    ) -> RelativePoseMeasurement | None:
        """The scan match of ``scan_k`` onto the prepared reference ``ref_j`` from
        ``guess`` if it passes the loop tests (converged, score, correction within
        bounds), else ``None``."""
        cfg = self.config
        m = match_to_reference(ref_j, scan_k, guess)
        correction = guess.between(m.a_from_b)
        ok = (
            m.converged
            and m.score >= cfg.min_score
            and np.hypot(correction.x, correction.y) <= cfg.max_correction
            and abs(wrap(correction.theta)) <= cfg.max_correction_angle
        )
        return m if ok else None

    @staticmethod
    def _submap_spans(j: int, k: int, w: int) -> tuple[tuple[int, int], tuple[int, int]]:
        """The keyframe spans ``(first, last)`` of ``w``-keyframe submaps at ``j`` and ``k``."""
        # the old keyframe's neighbours either side, the new one's predecessors (it has
        # no successors yet); never a scan in both (the submaps would match themselves:
        # park seed 0 turning back, 911 ~ 951 shared five scans and was 0.27 m off)
        first_k = k - w + 1
        return (j - w // 2, min(j + w // 2, first_k - 1)), (first_k, k)

    def _submaps(self, j: int, k: int, w: int) -> tuple[LidarScan, LidarScan]:
        """The virtual scans of ``w`` keyframes around ``j`` and up to ``k``."""
        span_j, span_k = self._submap_spans(j, k, w)
        return self.submap_scan(j, *span_j), self.submap_scan(k, *span_k)

    def search_window(self, j: int, k: int) -> tuple[float, float]:
        """Half-widths (m per axis, rad) of the wide search between keyframes ``j`` and
        ``k``: ``n_sigma`` standard deviations of their relative pose (position:
        :meth:`relative_sd`; heading: the growth of its marginal variance from ``j`` to
        ``k``), within the configured bounds (``max_window_far_xy`` for a pair estimated
        beyond ``search_radius`` apart); the fixed window without covariances."""
        cfg = self.wide
        cj, ck = self._covariances[j], self._covariances[k]
        if not (np.all(np.isfinite(cj)) and np.all(np.isfinite(ck))):
            return cfg.window_xy, cfg.window_theta
        sd_xy = float(self.relative_sd(j, k)[0])
        sd_theta = math.sqrt(max(float(ck[2, 2] - cj[2, 2]), 0.0))
        apart = math.hypot(*(self._poses[k, :2] - self._poses[j, :2]))
        cap = cfg.max_window_far_xy if apart > self.config.search_radius else cfg.max_window_xy
        return (
            float(np.clip(cfg.n_sigma * sd_xy, cfg.min_window_xy, max(cap, cfg.min_window_xy))),
            float(np.clip(cfg.n_sigma * sd_theta, cfg.min_window_theta, cfg.max_window_theta)),
        )

    def _wide_reject(self, reason: str) -> None:
        self.wide_rejections[reason] = self.wide_rejections.get(reason, 0) + 1

    def _wide_verified(self, j: int, k: int, guess: Pose2) -> RelativePoseMeasurement | None:
        """Correlative search of ``k``'s submap over ``j``'s within the search window,
        ICP refinement, and the acceptance tests; the measurement or ``None``."""
        cfg = self.wide
        self.wide_attempts += 1
        span_j, span_k = self._submap_spans(j, k, cfg.submap_keyframes)
        pts_j, pts_k = self.submap_points(j, *span_j), self.submap_points(k, *span_k)
        if min(pts_j.shape[0], pts_k.shape[0]) < cfg.min_points:
            self._wide_reject("points")
            return None
        window_xy, window_theta = self.search_window(j, k)
        found = correlative_match(pts_j, pts_k, guess, window_xy, window_theta, cfg.correlative)
        self.wide_nodes += found.nodes if found is not None else 0
        if found is None:
            self._wide_reject("score")
            return None
        if found.runner_up > cfg.max_ambiguity * found.score:
            self._wide_reject("ambiguous")
            return None
        if found.overlap < cfg.min_overlap:
            self._wide_reject("overlap")
            return None
        sub_j, sub_k = self._submaps(j, k, cfg.submap_keyframes)
        m = match_scans(sub_j, sub_k, found.pose, self.lidar)
        step = found.pose.between(m.a_from_b)
        if not (m.converged and m.score >= self.config.min_score):
            self._wide_reject("icp")
            return None
        if (
            np.hypot(step.x, step.y) > cfg.max_refinement
            or abs(wrap(step.theta)) > cfg.max_refinement_angle
        ):
            self._wide_reject("refinement")
            return None
        self.wide_accepted += 1
        floor = np.diag([cfg.sigma_xy**2, cfg.sigma_xy**2, cfg.sigma_theta**2])
        return RelativePoseMeasurement(
            m.stamp_a, m.stamp_b, m.a_from_b, m.covariance + floor, m.score, True
        )

    def heading_loop(
        self, j: int, k: int, guess: Pose2, yaw: float
    ) -> RelativePoseMeasurement | None:
        """The heading-only loop of a place-recognition candidate (``camera_yaw_sigma``):
        the relative heading ``yaw`` (``theta_k - theta_j``, e.g. the camera's) with that
        standard deviation and no position information (the guess's, with a variance of
        ``HEADING_LOOP_VAR_XY``), or ``None`` when the yaw is outside the heading window of
        the pair or their estimates lie further apart than their relative uncertainty
        allows (``loops.search_radius`` plus ``n_sigma`` standard deviations)."""
        cfg = self.wide
        _window_xy, window_theta = self.search_window(j, k)
        if abs(wrap(yaw - guess.theta)) > window_theta:
            self._wide_reject("heading_window")
            return None
        sd = float(self.relative_sd(j, k)[0])
        reach = self.config.search_radius + (cfg.n_sigma * sd if math.isfinite(sd) else 0.0)
        if math.hypot(guess.x, guess.y) > reach:
            self._wide_reject("heading_reach")
            return None
        cov = np.diag([HEADING_LOOP_VAR_XY, HEADING_LOOP_VAR_XY, cfg.camera_yaw_sigma**2])
        stamp_j, stamp_k = int(self.scan(j).stamp), int(self.scan(k).stamp)
        return RelativePoseMeasurement(
            stamp_j, stamp_k, Pose2(guess.x, guess.y, float(wrap(yaw))), cov, 1.0, True
        )

    def try_close(self, backend: Backend, j: int, k: int, camera_yaw: float | None = None) -> bool:
        """Verify keyframes ``j`` (old) and ``k`` (new) by scan matching (their scans, then
        their submaps); add on success. ``camera_yaw`` is the relative heading place
        recognition measured for the pair: when no scan match verifies it and
        ``wide.camera_yaw_sigma`` > 0, a heading-only loop (:meth:`heading_loop`) is
        added instead."""
        self._last_attempt = k
        self.attempts += 1
        guess = Pose2.from_array(between_poses(self._poses[j], self._poses[k])[0])
        m = self._verified(guess, self.reference(j, k), self.scan(k))
        w = self.submap_keyframes
        if m is None and w > 0:
            sub_j, sub_k = self._submaps(j, k, w)
            m = self._verified(guess, match_reference(sub_j, self.lidar), sub_k)
            self.submap_accepted += int(m is not None)
        if m is None and self.wide.enabled:
            m = self._wide_verified(j, k, guess)
        if m is None and camera_yaw is not None and self.wide.camera_yaw_sigma > 0.0:
            heading = self.heading_loop(j, k, guess, camera_yaw)
            if heading is not None:
                backend.add_relative(j, k, heading, robust=True)
                self.heading_closures.append((j, k, heading))
                self._stale = True
                log.info("heading-only loop: keyframe %d ~ %d (yaw %.3f)", k, j, camera_yaw)
                return True
        if m is None:
            self.rejected += 1
            return False
        loop = RelativePoseMeasurement(m.stamp_a, m.stamp_b, m.a_from_b, m.covariance, m.score)
        backend.add_relative(j, k, loop, robust=True)
        self.closures.append((j, k, loop))
        self._stale = True
        log.info("loop closed: keyframe %d ~ %d (score %.2f)", k, j, m.score)
        return True

    def refresh(self, poses: FloatArray) -> None:
        """Replace the stored keyframe poses by the back-end's current estimate."""
        m = min(self._n, int(np.asarray(poses).shape[0]))
        self._poses[:m] = np.asarray(poses, dtype=np.float64)[:m]
        self._stale = False
        self._reindex()

    def stats(self) -> dict[str, int]:
        return {
            "loop_attempts": self.attempts,
            "loops_accepted": len(self.accepted),
            "loops_rejected": self.rejected,
            "loops_from_submaps": self.submap_accepted,
            "loop_wide_searches": self.wide_attempts,
            "loops_from_wide_search": self.wide_accepted,
            "loop_wide_search_nodes": self.wide_nodes,
            "loops_heading_only": len(self.heading_closures),
        }


def _largest_eig(blocks: FloatArray) -> FloatArray:
    """The largest eigenvalue of each symmetric part of ``(..., 2, 2)`` blocks (closed
    form), at least 0; NaN where a block is not finite."""
    a = blocks[..., 0, 0]
    b = 0.5 * (blocks[..., 0, 1] + blocks[..., 1, 0])
    c = blocks[..., 1, 1]
    top = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return np.maximum(top, 0.0)


def _same_geometry(a: LidarScan, b: LidarScan) -> bool:
    return (
        a.angle_min == b.angle_min
        and a.angle_increment == b.angle_increment
        and a.range_min == b.range_min
        and a.range_max == b.range_max
        and a.robot_from_lidar == b.robot_from_lidar
        and a.ranges.shape == b.ranges.shape
    )
