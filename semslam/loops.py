"""Loop closure for the pipeline: find candidates, verify them with lidar scan matching,
and hand verified constraints to the back-end with a robust kernel.

Candidates come from place recognition (``perception.camera.LoopDetector``) when a
camera is used, and otherwise from the proximity of the estimated poses. Either way the
metric constraint is the scan match of the two keyframes' scans; a match that fails,
scores low, or moves the guess further than the pose uncertainty allows is a false loop
and is rejected.

A single scan can be too sparse to match: in the park world a 6 m scan holds 5-30
returns from one to three trunks, and the robot comes back the other way, so the two
scans see the trunks' opposite sides. When the two keyframes' scans do not match, the
closer matches two *submaps* instead: virtual scans at the two keyframes built from the
returns of the keyframes around each (placed with their estimated poses, which are
locally accurate), then verified by the same tests.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mapping.backend import Backend
from perception import match_scans
from perception.config import LidarConfig
from semslam.config import LoopClosureConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2, between_poses, wrap, wrap_angle
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)

#: a proximity candidate must share this fraction of the lidar's field of view with the
#: current keyframe (headings at most (1 - this) x the field of view apart); a lidar that
#: sees all around shares its whole view at any heading
MIN_VIEW_OVERLAP = 0.5
#: beams of a submap's virtual scan over the full turn (0.5 degrees: the returns of
#: several keyframes reach further than one scan's)
SUBMAP_BEAMS = 720


@dataclass
class LoopCloser:
    """Keyframe poses and scans for loop search.

    Poses are kept in one growing array, so a proximity query is one vectorised pass
    (about 10 us per thousand keyframes: a 1-hour run's 9000 keyframes cost well under a
    second in all, less than a spatial index would to maintain under loop corrections).
    After an accepted closure the stored poses are stale; they are refreshed from the
    back-end's :meth:`~mapping.backend.Backend.poses` at the next query that passes the
    cooldown (or by :meth:`refresh`), not once per closure.
    """

    config: LoopClosureConfig
    lidar: LidarConfig
    #: every keyframe's scan; ranges a float32 copy when that is exact (the lidar's own
    #: precision: half the memory of a scan's float64), the scan itself otherwise
    _kept: list[LidarScan | tuple[int, np.ndarray]] = field(default_factory=list)
    _geometry: LidarScan | None = None
    accepted: list[tuple[int, int]] = field(default_factory=list)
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

    @property
    def poses(self) -> FloatArray:
        """Estimated pose of every keyframe ``(N, 3)`` (a read-only view)."""
        view = self._poses[: self._n]
        view.flags.writeable = False
        return view

    def add_keyframe(self, pose: FloatArray, scan: LidarScan) -> None:
        if self._n == self._poses.shape[0]:
            grown = np.zeros((2 * self._n, 3))
            grown[: self._n] = self._poses[: self._n]
            self._poses = grown
        self._poses[self._n] = np.asarray(pose, dtype=np.float64)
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
        """The nearest keyframe at least ``min_separation`` back within the search radius.

        With ``backend``, stale poses (after an accepted closure) are refreshed from it
        first."""
        cfg = self.config
        if k - self._last_attempt < cfg.cooldown or k < cfg.min_separation:
            return None
        if self._stale and backend is not None:
            self.refresh(backend.poses())
        old = self._poses[: k - cfg.min_separation + 1]
        here = self._poses[k]
        d = np.hypot(old[:, 0] - here[0], old[:, 1] - here[1])
        fov = self.field_of_view()
        if fov < 2.0 * np.pi:
            # a lidar that does not see all around shares little view with a keyframe that
            # faced elsewhere (a 180-degree scanner passing the other way: nothing to match)
            turn = np.abs(wrap_angle(old[:, 2] - here[2]))
            d = np.where(turn <= (1.0 - MIN_VIEW_OVERLAP) * fov, d, np.inf)
        j = int(np.argmin(d))
        return j if d[j] <= cfg.search_radius else None

    def field_of_view(self) -> float:
        """The angle the keyframes' scans cover (radians, at most a full turn)."""
        g = self._geometry
        if g is None:
            return 2.0 * np.pi
        return float(min(abs(g.angle_increment) * g.ranges.shape[0], 2.0 * np.pi))

    def submap_scan(self, centre: int, first: int, last: int) -> LidarScan:
        """A virtual full-turn scan from keyframe ``centre``'s robot origin: the returns
        of keyframes ``first..last`` placed with their estimated poses relative to the
        centre's, the nearest return per beam (what a scanner there would see of them).
        """
        c_pose = self._poses[centre]
        parts = []
        for i in range(max(first, 0), min(last, self._n - 1) + 1):
            c_from_i = Pose2.from_array(between_poses(c_pose, self._poses[i])[0])
            parts.append(c_from_i.transform_points(self.scan(i).points("robot")))
        xy = np.concatenate(parts) if parts else np.zeros((0, 2))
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

    def _verified(
        self, guess: Pose2, scan_j: LidarScan, scan_k: LidarScan
    ) -> RelativePoseMeasurement | None:
        """The scan match of ``scan_k`` onto ``scan_j`` from ``guess`` if it passes the
        loop tests (converged, score, correction within bounds), else ``None``."""
        cfg = self.config
        m = match_scans(scan_j, scan_k, guess, self.lidar)
        correction = guess.between(m.a_from_b)
        ok = (
            m.converged
            and m.score >= cfg.min_score
            and np.hypot(correction.x, correction.y) <= cfg.max_correction
            and abs(wrap(correction.theta)) <= cfg.max_correction_angle
        )
        return m if ok else None

    def try_close(self, backend: Backend, j: int, k: int) -> bool:
        """Verify keyframes ``j`` (old) and ``k`` (new) by scan matching (their scans, then
        their submaps); add on success."""
        self._last_attempt = k
        self.attempts += 1
        guess = Pose2.from_array(between_poses(self._poses[j], self._poses[k])[0])
        m = self._verified(guess, self.scan(j), self.scan(k))
        w = self.submap_keyframes
        if m is None and w > 0:
            # the old keyframe's neighbours either side, the new one's predecessors (it has
            # no successors yet); never a scan in both (the submaps would match themselves:
            # park seed 0 turning back, 911 ~ 951 shared five scans and was 0.27 m off)
            first_k = k - w + 1
            last_j = min(j + w // 2, first_k - 1)
            m = self._verified(
                guess, self.submap_scan(j, j - w // 2, last_j), self.submap_scan(k, first_k, k)
            )
            self.submap_accepted += int(m is not None)
        if m is None:
            self.rejected += 1
            return False
        backend.add_relative(
            j,
            k,
            RelativePoseMeasurement(m.stamp_a, m.stamp_b, m.a_from_b, m.covariance, m.score),
            robust=True,
        )
        self.accepted.append((j, k))
        self._stale = True
        log.info("loop closed: keyframe %d ~ %d (score %.2f)", k, j, m.score)
        return True

    def refresh(self, poses: FloatArray) -> None:
        """Replace the stored keyframe poses by the back-end's current estimate."""
        m = min(self._n, int(np.asarray(poses).shape[0]))
        self._poses[:m] = np.asarray(poses, dtype=np.float64)[:m]
        self._stale = False

    def stats(self) -> dict[str, int]:
        return {
            "loop_attempts": self.attempts,
            "loops_accepted": len(self.accepted),
            "loops_rejected": self.rejected,
            "loops_from_submaps": self.submap_accepted,
        }


def _same_geometry(a: LidarScan, b: LidarScan) -> bool:
    return (
        a.angle_min == b.angle_min
        and a.angle_increment == b.angle_increment
        and a.range_min == b.range_min
        and a.range_max == b.range_max
        and a.robot_from_lidar == b.robot_from_lidar
        and a.ranges.shape == b.ranges.shape
    )
