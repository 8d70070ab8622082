"""The main job: a run -> perception -> data association -> back-end -> layers -> map.

Processed in time order as a stream of keyframes. Each stage is timed; the timings,
counts and (for synthetic runs) online quality figures go into the map's provenance.

Stages per keyframe (a lidar scan after the robot moved ``keyframe_distance`` or turned
``keyframe_angle`` by odometry; a run without odometry has every scan matched against the
latest keyframe first, :func:`lidar_odometry`, and its keyframes spaced by that motion):

1. odometry increment since the previous keyframe (wheel encoders, logged velocities,
   a dead-reckoned odometry stream, or the lidar odometry's match when the run has none);
2. lidar landmarks (``perception.extract_landmarks``);
3. association (``mapping.association.Associator``; or the truth for
   ``association = "known"``; or inside the back-end for FastSLAM);
4. the back-end update.
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict, deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from mapping.association import Associator
from mapping.backend import Backend, Belief, Estimate
from mapping.config import NoiseConfig
from mapping.registry import make_backend
from perception import extract_landmarks
from perception.config import LidarConfig
from perception.lidar import PreparedScan, prepare_scan
from perception.lidar.icp import (
    MatchReference,
    match_reference,
    match_to_reference,
    merged_reference,
)
from semslam.config import PipelineConfig, SemslamConfig
from semslam.core.errors import UsageError
from semslam.core.mapped import RELEASE_ROWS, release_pages
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
    ScanObservations,
)
from semslam.core.odometry import (
    encoder_poses_at,
    integrate_encoders,
    integrate_velocities,
    odometry_covariances,
    velocity_poses_at,
)
from semslam.core.progress import ProgressFn, no_progress
from semslam.core.records import EncoderTicks, LidarScan, LidarScans, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2, between_poses, compose_poses, invert_poses, wrap_angle
from semslam.core.truth import GroundTruth
from semslam.core.types import FloatArray, IntArray
from semslam.degradation import (
    DISAGREEMENT_GATE,
    MIN_CAMERA_FEATURES,
    Degradation,
    disagreement,
    drop_isolated_returns,
    fuse_slipping,
)
from semslam.evaluation import association_scores, nees
from semslam.loops import LoopCloser
from semslam.place_check import PlaceCheck
from semslam.truth_ids import (
    collinear_wall_ids,
    line_truth_ids,
    point_truth_ids,
    wall_end_points,
)

if TYPE_CHECKING:
    from semslam.camera_stage import CameraFusion

log = logging.getLogger(__name__)

SENSOR_NAMES = ("lidar", "camera", "odometry")
#: suffix of the CPU-time entries next to the wall-clock ones in the stage timings
CPU_SUFFIX = "_cpu"


#: a long run's status line (keyframe, robot time, CPU seconds, map size, re-solves) every
#: this many keyframes, for a progress callback that takes them (:class:`StatusProgress`)
STATUS_EVERY = 1000


@runtime_checkable
class StatusProgress(Protocol):
    """A progress callback (``progress(done, total)``) that also takes a one-line status
    now and then: :class:`Pipeline` hands it one every :data:`STATUS_EVERY` keyframes, so
    a run of hours says where it is (a short run says nothing more than before)."""

    def __call__(self, done: int, total: int) -> None: ...

    def status(self, line: str) -> None: ...


@dataclass
class StageTimer:
    """Seconds per named stage: wall clock, and the process's CPU time (user + system,
    all threads), which is the honest figure on a shared machine."""

    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    cpu_seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0
            self.cpu_seconds[name] += time.process_time() - c0

    def as_dict(self) -> dict[str, float]:
        """Wall seconds under each stage's name, CPU seconds under ``<name>_cpu``."""
        out = dict(self.seconds)
        out.update({f"{k}{CPU_SUFFIX}": v for k, v in self.cpu_seconds.items()})
        return out


@dataclass(frozen=True)
class Keyframes:
    """The scans chosen as keyframes, with their odometry poses."""

    scan_index: IntArray
    stamps: IntArray
    odom: FloatArray


@dataclass
class LineExtent:
    """Observed wall endpoints per line landmark, to give the final map segments."""

    sightings: dict[int, list[tuple[int, FloatArray]]] = field(
        default_factory=lambda: defaultdict(list)
    )

    def add(self, pose: int, ids: IntArray, lines: LineObservations) -> None:
        for k, lid in enumerate(ids.tolist()):
            if lid >= 0:
                self.sightings[lid].append((pose, lines.endpoints[k]))

    def segments(self, estimate: Estimate) -> dict[int, FloatArray]:
        """World endpoints of each line landmark: extreme projections of every observed
        endpoint (placed with the final poses) onto the estimated line."""
        out: dict[int, FloatArray] = {}
        lm = estimate.landmarks
        for row, lid in enumerate(lm.ids.tolist()):
            if int(lm.kind[row]) != int(LandmarkKind.LINE) or lid not in self.sightings:
                continue
            rho, alpha = lm.state[row]
            normal = np.array([np.cos(alpha), np.sin(alpha)])
            direction = np.array([-normal[1], normal[0]])
            foot = rho * normal
            ts = []
            for pose, ends in self.sightings[lid]:
                world = Pose2.from_array(estimate.poses[pose]).transform_points(ends)
                ts.extend(((world - foot) @ direction).tolist())
            out[lid] = np.stack([foot + min(ts) * direction, foot + max(ts) * direction])
        return out


@dataclass
class RadiusTracker:
    """Observed radii per cylinder landmark; the map keeps their median."""

    radii: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))

    def add(self, ids: IntArray, points: PointObservations) -> None:
        for k, lid in enumerate(ids.tolist()):
            if lid >= 0 and int(points.kind[k]) == int(LandmarkKind.CYLINDER):
                self.radii[lid].append(float(points.radius[k]))

    def medians(self) -> dict[int, float]:
        return {lid: float(np.median(r)) for lid, r in self.radii.items()}


@dataclass
class HeadingBias:
    """Online calibration of the heading drift per metre of wheel odometry.

    A wheel-scale mismatch turns the dead reckoning at a constant rate per metre (a bias,
    not noise). The back-end's landmarks keep correcting it: the estimated heading minus
    the dead-reckoned one grows at a fraction of the drift rate. Every ``window`` metres
    the mean of that correction per metre (per-keyframe steps larger than ``jump``, loop
    closures, left out) is added to the bias estimate with ``gain``, and the bias is
    taken off the next increments; the remaining drift shrinks by a constant factor per
    window as long as the landmarks observe it.
    """

    gain: float
    window: float
    jump: float = 0.035
    #: bound on the estimate (rad/m): a wheel-scale mismatch of a few per cent drifts
    #: well under 0.02 rad/m; without landmarks to observe it (Victoria Park with spikes
    #: off) the estimate ran away to 0.15 rad/m and the dead reckoning with it
    limit: float = 0.02
    bias: float = 0.0
    updates: int = 0
    _dr_heading: float = 0.0
    _last: float | None = None
    _sum_dc: float = 0.0
    _sum_ds: float = 0.0
    _pending_ds: float = 0.0

    def correct(self, meas: RelativePoseMeasurement) -> RelativePoseMeasurement:
        """The wheel increment with the current bias estimate taken off its heading."""
        x, y, th = meas.a_from_b.as_array()
        ds = float(np.hypot(x, y))
        return RelativePoseMeasurement(
            meas.stamp_a,
            meas.stamp_b,
            Pose2(float(x), float(y), float(wrap_angle(th - self.bias * ds))),
            meas.covariance,
            meas.score,
            meas.converged,
        )

    def advance(self, meas: RelativePoseMeasurement) -> None:
        """The increment the back-end got (after the wheel checks)."""
        x, y, th = meas.a_from_b.as_array()
        self._dr_heading += float(th)
        self._pending_ds += float(np.hypot(x, y))

    def observe(self, heading: float) -> None:
        """The back-end's heading of the new keyframe before its sightings (propagated
        from the corrected previous ones)."""
        c = float(wrap_angle(heading - self._dr_heading))
        if self._last is not None:
            dc = float(wrap_angle(c - self._last))
            if abs(dc) < self.jump:
                self._sum_dc += dc
            self._sum_ds += self._pending_ds
            if self._sum_ds >= self.window:
                # the correction runs against the drift: dC/ds = -f (drift - bias)
                self.bias -= self.gain * self._sum_dc / self._sum_ds
                self.bias = min(max(self.bias, -self.limit), self.limit)
                self._sum_dc = self._sum_ds = 0.0
                self.updates += 1
        self._pending_ds = 0.0
        self._last = c


#: keyframes' label arrays joined into one at a time (:class:`LabelRows`)
LABEL_BLOCK = 256


class LabelRows:
    """One small label array per keyframe, kept as a few long arrays.

    Every :data:`LABEL_BLOCK` keyframes the arrays appended since are joined into one
    (with their lengths), so a long run does not hold one numpy array per keyframe and
    label kind (park's hour: 36,000 of them, about 4 MB, mostly array headers).
    :meth:`flat` is their concatenation in order, iterating gives them back one by one.
    """

    __slots__ = ("_blocks", "_lengths", "_pending")

    def __init__(self) -> None:
        self._blocks: list[np.ndarray] = []
        self._lengths: list[int] = []
        self._pending: list[np.ndarray] = []

    def append(self, labels: IntArray) -> None:
        a = np.asarray(labels)
        self._pending.append(a)
        self._lengths.append(a.shape[0])
        if len(self._pending) >= LABEL_BLOCK:
            self._blocks.append(np.concatenate(self._pending))
            self._pending = []

    def __len__(self) -> int:
        return len(self._lengths)

    def __bool__(self) -> bool:
        return bool(self._lengths)

    def flat(self) -> IntArray:
        """Every keyframe's labels, in order, as one array (int64 when there are none)."""
        parts = self._blocks + self._pending
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def __iter__(self) -> Iterator[IntArray]:
        flat = self.flat()
        ends = np.cumsum(self._lengths, dtype=np.int64)
        start = 0
        for end in ends.tolist():
            yield flat[start:end]
            start = end


@dataclass
class OnlineScores:
    """Association and consistency scores against the truth, gathered while running."""

    point_labels: LabelRows = field(default_factory=LabelRows)
    point_truth: LabelRows = field(default_factory=LabelRows)
    line_labels: LabelRows = field(default_factory=LabelRows)
    line_truth: LabelRows = field(default_factory=LabelRows)
    nees: list[float] = field(default_factory=list)
    #: keyframes whose sightings the back-end associated itself (FastSLAM), in the order
    #: of the truth entries; their labels come from ``Backend.sighting_labels`` at the end
    internal_poses: list[int] = field(default_factory=list)

    def report(self, final_id: Any, backend: Backend | None = None) -> dict[str, float | None]:
        """Scores; ``final_id`` maps an associator label to the landmark its rows went to
        (-1: never released), ``None`` when the labels are final (known association, or
        a ``backend`` that associates internally and gives its labels)."""

        def flat(parts: list[IntArray]) -> IntArray:
            return np.concatenate(parts) if parts else np.zeros(0, np.int64)

        point_labels, line_labels = self.point_labels.flat(), self.line_labels.flat()
        given = backend.sighting_labels() if backend is not None and self.internal_poses else None
        if given is not None:
            none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            picked = [given.get(pose, none) for pose in self.internal_poses]
            point_labels = flat(
                [
                    p if p.shape == t.shape else np.full(t.shape, -1, np.int64)
                    for (p, _), t in zip(picked, self.point_truth, strict=True)
                ]
            )
            line_labels = flat(
                [
                    q if q.shape == t.shape else np.full(t.shape, -1, np.int64)
                    for (_, q), t in zip(picked, self.line_truth, strict=True)
                ]
            )
        labels = np.concatenate([point_labels, line_labels])
        truth = np.concatenate([self.point_truth.flat(), self.line_truth.flat()])
        if final_id is not None:
            labels = np.array(
                [final_id(int(lab)) if lab >= 0 else -1 for lab in labels.tolist()], np.int64
            )
        p, r = association_scores(labels, truth) if labels.size else (None, None)
        return {
            "association_precision": p,
            "association_recall": r,
            "nees_mean": float(np.mean(self.nees)) if self.nees else None,
        }


@dataclass(frozen=True)
class PipelineResult:
    estimate: Estimate
    trajectory: Trajectory
    keyframes: Keyframes
    line_segments: dict[int, FloatArray]
    radii: dict[int, float]
    #: seconds per stage (the manifest's ``stage_seconds``): wall clock under the stage's
    #: name, process CPU time under ``<stage>_cpu`` (see :meth:`StageTimer.as_dict`)
    timings: dict[str, float]
    stats: dict[str, Any]
    #: representative ORB descriptor per visual landmark id
    descriptors: dict[int, Any] = field(default_factory=dict)
    #: camera terrain cues in the world frame (placed with the final poses)
    image_cues: list[Any] = field(default_factory=list)


def odometry_trajectory(
    run: Run,
    order: Sequence[str] = ("encoders", "odometry", "velocities"),
    at: IntArray | None = None,
) -> Trajectory | None:
    """The run's dead reckoning from the first source in ``order`` it has (by default
    the best over a keyframe's motion: encoders, then a logged odometry stream, then
    velocities); ``None`` when it has none.

    With ``at``, encoders and velocities are integrated piece by piece and the poses kept
    only at the source's first and last samples and at the stamps of ``at`` between them
    (the pipeline's scans): interpolating there gives the same poses, and no pose per
    1000 Hz sample is ever held. A logged odometry stream is returned as it is."""
    encoders = run.encoders if run.encoders is not None else run.encoder_stream

    def sampled(first: int, last: int) -> IntArray:
        assert at is not None
        q = np.asarray(at, dtype=np.int64)
        return np.unique(np.concatenate([[first, last], q[(q > first) & (q < last)]]))

    for source in order:
        if source == "encoders" and encoders is not None and len(encoders) > 1:
            if at is None:
                whole = encoders if isinstance(encoders, EncoderTicks) else encoders.load()
                return integrate_encoders(whole)
            span = (
                (int(encoders.stamps[0]), int(encoders.stamps[-1]))
                if isinstance(encoders, EncoderTicks)
                else (encoders.first_stamp, encoders.last_stamp)
            )
            stamps = sampled(*span)
            return Trajectory(stamps, encoder_poses_at(encoders, stamps)[0])
        if source == "odometry" and run.odometry is not None and len(run.odometry) > 1:
            return run.odometry
        if source == "velocities" and run.velocities is not None and len(run.velocities) > 1:
            if at is None:
                return integrate_velocities(run.velocities)
            v = run.velocities
            stamps = sampled(int(v.stamps[0]), int(v.stamps[-1]))
            return Trajectory(stamps, velocity_poses_at(v, stamps)[0])
    return None


def select_keyframes(
    scan_stamps: IntArray, odom: Trajectory | None, distance: float, angle: float
) -> Keyframes:
    """Every scan after enough odometry motion (all scans when there is no odometry)."""
    n = scan_stamps.shape[0]
    if odom is None:
        return Keyframes(np.arange(n), scan_stamps, np.full((n, 3), np.nan))
    inside = (scan_stamps >= odom.stamps[0]) & (scan_stamps <= odom.stamps[-1])
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        raise UsageError("run: no lidar scan falls within the odometry's time span")
    poses = odom.interpolate(scan_stamps[idx])
    chosen = [0]
    rows = poses.tolist()
    lx, ly, lth = rows[0]
    for k in range(1, len(rows)):
        x, y, th = rows[k]
        # the distance of the relative pose is the world-frame distance
        turn = (th - lth + math.pi) % (2 * math.pi) - math.pi
        if math.hypot(x - lx, y - ly) >= distance or abs(turn) >= angle:
            chosen.append(k)
            lx, ly, lth = x, y, th
    sel = np.asarray(chosen)
    return Keyframes(idx[sel], scan_stamps[idx[sel]], poses[sel])


#: covariance of a lidar-odometry increment where scan matching failed: the motion is
#: predicted (constant velocity), known to about a metre and half a radian
LOST_COVARIANCE = np.diag([1.0, 1.0, 0.5])


@dataclass(frozen=True)
class LidarOdometry:
    """Keyframes chosen by lidar odometry and the scan match between each consecutive
    pair (``increments[k - 1]``: keyframe ``k`` in keyframe ``k - 1``'s frame)."""

    keyframes: Keyframes
    increments: list[RelativePoseMeasurement]
    #: scans left out because they matched nothing (one at a time: a glitch)
    skipped: int


def lidar_odometry(
    lidar: LidarScans,
    config: LidarConfig,
    distance: float,
    angle: float,
    min_score: float,
) -> LidarOdometry:
    """Keyframes and the increments between them by scan matching alone (a run without
    odometry).

    Every scan is matched against the latest keyframe's scan, prepared once
    (:func:`~perception.lidar.icp.match_reference`), from the previous scan's pose and
    the last step (constant velocity). A scan becomes a keyframe once it has moved
    ``distance`` or turned ``angle`` from the keyframe, or when its match scores below
    ``min_score`` (the view is leaving the keyframe's). Matching every scan against the
    keyframe rather than each against the last does not add up the errors of the steps
    in between.

    A scan that does not match makes the previous scan (which did) the keyframe and is
    tried against it. If that fails too, the scan is left out (a glitch: the next scan
    is matched from the predicted pose); a second failure in a row becomes a keyframe at
    the predicted motion with :data:`LOST_COVARIANCE` (``converged=False``), and the
    matching restarts from it.
    """
    n = len(lidar)
    if n == 0:
        empty = Keyframes(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
        return LidarOdometry(empty, [], 0)
    chosen = [0]
    increments: list[RelativePoseMeasurement] = []
    prev_scan, _ = drop_isolated_returns(lidar.scan(0))
    prev_prep = prepare_scan(prev_scan)
    ref: MatchReference = match_reference(prev_scan, config, prev_prep)
    ref_from_prev = Pose2.identity()  # the previous scan in the keyframe's frame
    last: RelativePoseMeasurement | None = None  # its match, when it can become a keyframe
    step = Pose2.identity()  # the previous scan's motion from the one before
    skipped = 0
    skipping = False
    for i in range(1, n):
        if i % RELEASE_ROWS == 0:
            release_pages(lidar.ranges)  # a mapped run's scans read so far
        scan, _ = drop_isolated_returns(lidar.scan(i))
        prep = prepare_scan(scan)
        m = match_to_reference(ref, scan, ref_from_prev @ step, prep)
        if not m.converged and last is not None:
            chosen.append(i - 1)
            increments.append(last)
            ref = match_reference(prev_scan, config, prev_prep)
            last, ref_from_prev = None, Pose2.identity()
            m = match_to_reference(ref, scan, step, prep)
        if not m.converged and not skipping:
            skipping, skipped = True, skipped + 1
            ref_from_prev = ref_from_prev @ step
            continue
        if not m.converged:
            m = RelativePoseMeasurement(
                ref.stamp, int(scan.stamp), ref_from_prev @ step, LOST_COVARIANCE, m.score, False
            )
        skipping = False
        step = ref_from_prev.inverse() @ m.a_from_b
        rel = m.a_from_b
        moved = math.hypot(rel.x, rel.y) >= distance or abs(rel.theta) >= angle
        if not m.converged or moved or m.score < min_score:
            chosen.append(i)
            increments.append(m)
            ref, last, ref_from_prev = match_reference(scan, config, prep), None, Pose2.identity()
        else:
            last, ref_from_prev = m, rel
        prev_scan, prev_prep = scan, prep
    index = np.asarray(chosen, np.int64)
    poses = np.zeros((index.shape[0], 3))
    for k, inc in enumerate(increments, start=1):
        poses[k] = (Pose2.from_array(poses[k - 1]) @ inc.a_from_b).as_array()
    return LidarOdometry(Keyframes(index, lidar.stamps[index], poses), increments, skipped)


def resolve_sensors(run: Run, requested: str) -> set[str]:
    have = set()
    if run.lidar is not None:
        have.add("lidar")
    if run.cameras:
        have.add("camera")
    if any(s is not None for s in (run.encoders, run.encoder_stream, run.velocities, run.odometry)):
        have.add("odometry")
    if not requested:
        return have
    wanted = {s.strip() for s in requested.split(",") if s.strip()}
    unknown = wanted - set(SENSOR_NAMES)
    if unknown:
        raise UsageError(
            f"--sensors: unknown sensor {sorted(unknown)[0]!r} (choose from {', '.join(SENSOR_NAMES)})"
        )
    missing = wanted - have
    if missing:
        raise UsageError(
            f"--sensors: the run has no {sorted(missing)[0]} stream (it has: {', '.join(sorted(have))})"
        )
    return wanted


@dataclass
class _State:
    """Everything one pipeline run accumulates (kept apart from the stage logic)."""

    backend: Backend
    associator: Associator | None
    known: bool
    truth: GroundTruth | None
    scores: OnlineScores = field(default_factory=OnlineScores)
    extents: LineExtent = field(default_factory=LineExtent)
    radii: RadiusTracker = field(default_factory=RadiusTracker)
    camera: CameraFusion | None = None
    loops: LoopCloser | None = None
    #: the lidar check of loops closed by re-sightings (``[pipeline.loops.place_check]``)
    place_check: PlaceCheck | None = None
    scan_matches: int = 0
    #: the latest keyframes' scans prepared as match references, each with its pose in a
    #: local frame (chained by the consecutive matches): what the next keyframe is matched
    #: against (``[pipeline] scan_match_window`` of them)
    scan_window: deque[tuple[Pose2, MatchReference]] = field(default_factory=deque)
    yaw_rate_factors: int = 0
    degradation: Degradation = field(default_factory=Degradation)
    #: keyframe poses dead-reckoned from the logged velocities, when the wheels are used
    velocity_odom: FloatArray | None = None
    #: the increments between those poses and their covariances
    velocity_inc: tuple[FloatArray, FloatArray] | None = None
    last_belief: Belief | None = None
    heading_bias: HeadingBias | None = None
    wall_ids: IntArray | None = None
    wall_ends: tuple[IntArray, FloatArray] | None = None


class Pipeline:
    """Runs one robot's recording through the whole stack (see the module docstring)."""

    def __init__(self, config: SemslamConfig, progress: ProgressFn | None = None) -> None:
        self.config = config
        self.progress = progress or no_progress

    def make_backend(self) -> Backend:
        return make_backend(self.config.backend)

    def run(self, run: Run) -> PipelineResult:
        cfg = self.config
        timer = StageTimer()
        cpu0 = time.process_time()
        sensors = resolve_sensors(run, cfg.pipeline.sensors)
        if "lidar" not in sensors or run.lidar is None:
            raise UsageError("this run has no lidar stream selected; the lidar pipeline needs one")
        lidar = run.lidar
        with timer.stage("odometry"):
            odom = odometry_trajectory(run, at=lidar.stamps) if "odometry" in sensors else None
            pcfg = cfg.pipeline
            lidar_inc: list[RelativePoseMeasurement] | None = None
            skipped = 0
            if odom is None:
                lo = lidar_odometry(
                    lidar,
                    cfg.lidar,
                    pcfg.keyframe_distance,
                    pcfg.keyframe_angle,
                    pcfg.scan_match_min_score,
                )
                kfs, lidar_inc, skipped = lo.keyframes, lo.increments, lo.skipped
                lost = sum(not m.converged for m in lidar_inc)
                if lost or skipped:
                    log.warning(
                        "lidar odometry: %d of %d scans matched nothing: %d left out, %d "
                        "keyframes at the predicted motion with a wide covariance",
                        skipped + lost,
                        len(lidar),
                        skipped,
                        lost,
                    )
            else:
                kfs = select_keyframes(
                    lidar.stamps, odom, pcfg.keyframe_distance, pcfg.keyframe_angle
                )
        known = cfg.association.mode == "known"
        if known and run.truth is None:
            raise UsageError("association = 'known' needs a run with ground truth identities")
        backend = self.make_backend()
        internal = backend.associates_internally
        st = _State(
            backend,
            None if (known or internal) else Associator.for_backend(cfg.association, cfg.backend),
            known,
            run.truth,
        )
        # scans the lidar odometry left out (its lost keyframes are counted one by one below)
        st.degradation.scan_match_failures += skipped
        if "camera" in sensors and run.cameras:
            from semslam.camera_stage import CameraFusion

            st.camera = CameraFusion.for_run(run, cfg)
        if odom is not None and _odometry_source(run) == "encoders" and run.velocities is not None:
            if len(run.velocities) > 1:
                st.velocity_odom = velocity_poses_at(run.velocities, kfs.stamps)[0]
                st.velocity_inc = self._increments(st.velocity_odom)
        # every keyframe's wheel increment and its covariance at once
        odom_inc = self._increments(kfs.odom) if odom is not None else None
        if cfg.pipeline.loops.enabled:
            st.loops = LoopCloser(cfg.pipeline.loops, cfg.lidar, wide=cfg.pipeline.loops.wide)
            if cfg.pipeline.loops.place_check.enabled and st.associator is not None:
                surface = st.associator.spike_surface
                st.place_check = PlaceCheck(
                    cfg.pipeline.loops.place_check,
                    st.loops,
                    backend,
                    spike_radius=cfg.backend.graph.spike_radius_prior if surface else 0.0,
                )
        noise = cfg.backend.noise
        if noise.odom_heading_bias_gain > 0.0 and odom is not None:
            st.heading_bias = HeadingBias(
                noise.odom_heading_bias_gain, noise.odom_heading_bias_window
            )
        matching = odom is not None and cfg.pipeline.scan_matching
        st.scan_window = deque(maxlen=cfg.pipeline.scan_match_window)
        n = kfs.scan_index.shape[0]
        true_poses = run.truth.trajectory.interpolate(kfs.stamps) if run.truth is not None else None
        # the velocities' pages, read for the keyframes' dead reckoning, go back (a run
        # loaded with ``stream=True`` maps them from its file: :mod:`semslam.core.mapped`)
        if run.velocities is not None:
            release_pages(run.velocities.stamps, run.velocities.linear, run.velocities.angular)
        for k in range(n):
            if k % RELEASE_ROWS == 0:
                # so do the scans' pages read so far (each keyframe's scan is copied out)
                release_pages(lidar.ranges)
            scan, dropped = drop_isolated_returns(lidar.scan(int(kfs.scan_index[k])))
            st.degradation.isolated_returns_dropped += dropped
            # the scan's usable readings, once for the scan matcher and the extractors
            with timer.stage("lidar"):
                prep = prepare_scan(scan)
            with timer.stage("odometry"):
                meas = None if k == 0 else self._increment(kfs, k, odom_inc, lidar_inc)
                st.degradation.scan_match_failures += int(meas is not None and not meas.converged)
                if meas is not None and st.heading_bias is not None:
                    meas = st.heading_bias.correct(meas)
            # lidar odometry next to wheel odometry (without wheels it already is the increment)
            match = None
            step: Pose2 | None = None  # this keyframe's pose from the previous one's
            if meas is not None and matching and st.scan_window:
                with timer.stage("scan_matching"):
                    match = self._scan_match(st, scan, prep, meas)
                step = (match if match is not None else meas).a_from_b
                meas, match = self._check_wheels(st, meas, match, self._second(st, kfs, k))
            if matching:
                with timer.stage("scan_matching"):
                    self._keep_for_matching(st, scan, prep, step)
            with timer.stage("backend"):
                pose_index = backend.add_pose(int(kfs.stamps[k]), meas)
                if k > 0 and cfg.pipeline.yaw_rate:
                    self._add_yaw_rate(st, kfs, k, pose_index, meas, cfg.pipeline)
            if st.associator is not None and meas is not None:
                # the associator gates on the motion since each landmark's last sighting
                st.associator.add_motion(meas.a_from_b.as_array(), meas.covariance)
            if st.heading_bias is not None and meas is not None:
                st.heading_bias.advance(meas)
            if match is not None:
                backend.add_relative(pose_index - 1, pose_index, match, robust=True)
                st.scan_matches += 1
            true_pose = Pose2.from_array(true_poses[k]) if true_poses is not None else None
            if cfg.pipeline.lidar_landmarks:
                with timer.stage("lidar"):
                    obs = with_model_noise(
                        extract_landmarks(scan, cfg.lidar, prep), cfg.backend.noise
                    )
                # a keyframe's observations are not kept: nothing reads them after
                # association, and park's hour held 65 MB of them through the layers stage
                self._landmarks(st, timer, pose_index, obs, true_pose, scan)
            if st.heading_bias is not None and k > 0:
                b = st.last_belief if st.last_belief is not None else backend.belief()
                st.heading_bias.observe(float(b.pose[2]))
            if st.camera is not None:
                with timer.stage("camera"):
                    st.camera.process_until(backend, pose_index, int(kfs.stamps[k]))
                st.degradation.camera_keyframes_featureless += int(
                    st.camera.featureless(pose_index, MIN_CAMERA_FEATURES)
                )
            with timer.stage("backend"):
                backend.update()
            if st.loops is not None:
                with timer.stage("loop_closure"):
                    self._close_loops(st, pose_index, scan)
            if true_pose is not None and true_poses is not None and cfg.backend.name == "ekf":
                # the map frame is the first keyframe's: the truth re-expressed in it, and the
                # error as a plain difference, in the frame of the EKF's covariance
                b = backend.belief()
                truth_in_map = compose_poses(invert_poses(true_poses[0]), true_pose.as_array())[0]
                err = np.asarray(b.pose, np.float64) - truth_in_map
                st.scores.nees.append(nees(err, b.pose_covariance))
            self.progress(k + 1, n)
            if (k + 1) % STATUS_EVERY == 0 and isinstance(self.progress, StatusProgress):
                robot_s = (int(kfs.stamps[k]) - int(lidar.stamps[0])) / 1e9
                self.progress.status(
                    _status_line(st, k + 1, n, robot_s, time.process_time() - cpu0)
                )
        with timer.stage("backend"):
            backend.finish()
            estimate = backend.estimate()
        trajectory = Trajectory(estimate.stamps, estimate.poses)
        assoc = st.associator
        stats: dict[str, Any] = {
            "keyframes": n,
            "scans": len(lidar),
            "odometry_source": _odometry_source(run) if odom is not None else "scan-matching",
            "backend": cfg.backend.name,
            "association": cfg.association.mode if not internal else "internal",
            "sensors": sorted(sensors),
            **estimate.stats,
        }
        stats["scan_matches"] = st.scan_matches
        stats["yaw_rate_factors"] = st.yaw_rate_factors
        if st.heading_bias is not None:
            stats["odometry_heading_bias_rad_per_m"] = st.heading_bias.bias
            stats["odometry_heading_bias_updates"] = st.heading_bias.updates
        cams = [c.stamps for c in run.cameras.values()] if "camera" in sensors else []
        stats.update(st.degradation.report(lidar, cams))
        if assoc is not None:
            stats["association_counts"] = assoc.stats()
        if st.loops is not None:
            stats.update(st.loops.stats())
        if st.place_check is not None:
            stats.update(st.place_check.stats())
        if st.camera is not None:
            stats.update(st.camera.stats())
        if run.truth is not None:
            stats.update(st.scores.report(assoc.final_id if assoc is not None else None, backend))
        return PipelineResult(
            estimate,
            trajectory,
            kfs,
            st.extents.segments(estimate),
            st.radii.medians(),
            timer.as_dict(),
            stats,
            st.camera.descriptors() if st.camera is not None else {},
            st.camera.world_cues(estimate.poses) if st.camera is not None else [],
        )

    def _landmarks(
        self,
        st: _State,
        timer: StageTimer,
        pose_index: int,
        obs: ScanObservations,
        true_pose: Pose2 | None,
        scan: LidarScan | None = None,
    ) -> None:
        """Associate one scan's observations and hand the sightings to the back-end.

        Timed apart: the truth's identities for the online scores (``truth_ids``, only
        runs with truth), the back-end's belief and sightings (``backend``) and the
        association itself (``association``)."""
        backend = st.backend
        p_truth = l_truth = None
        if st.truth is not None and true_pose is not None:
            with timer.stage("truth_ids"):
                if st.wall_ids is None:
                    st.wall_ids = collinear_wall_ids(st.truth.landmarks)
                    st.wall_ends = wall_end_points(st.truth.landmarks)
                lms = st.truth.landmarks
                p_truth = point_truth_ids(true_pose, obs.points, lms, st.wall_ends)
                l_truth = line_truth_ids(true_pose, obs.lines, lms, st.wall_ids)
                st.scores.point_truth.append(p_truth)
                st.scores.line_truth.append(l_truth)
        if st.known:
            assert p_truth is not None and l_truth is not None
            with timer.stage("backend"):
                self._add_known(backend, pose_index, obs, p_truth, l_truth, st.extents)
            st.radii.add(p_truth, obs.points)
            st.scores.point_labels.append(p_truth)
            st.scores.line_labels.append(l_truth)
        elif st.associator is None:  # the back-end associates (FastSLAM)
            if p_truth is not None:  # its labels are read at the end (OnlineScores.report)
                st.scores.internal_poses.append(pose_index)
            with timer.stage("backend"):
                backend.add_point_sightings(pose_index, np.full(len(obs.points), -1), obs.points)
                backend.add_line_sightings(pose_index, np.full(len(obs.lines), -1), obs.lines)
        else:
            with timer.stage("backend"):
                st.last_belief = backend.belief()
            with timer.stage("association"):
                sightings = st.associator.associate(st.last_belief, pose_index, obs)
            if st.place_check is not None and scan is not None:
                with timer.stage("place_check"):
                    sightings = st.place_check.filter(st.last_belief, pose_index, scan, sightings)
            with timer.stage("backend"):
                for pose, ids, rows in sightings.point_groups():
                    backend.add_point_sightings(pose, ids, rows)
                    st.radii.add(ids, rows)
                for pose, ids, lrows in sightings.line_groups():
                    backend.add_line_sightings(pose, ids, lrows)
                    st.extents.add(pose, ids, lrows)
            st.scores.point_labels.append(st.associator.last_point_labels)
            st.scores.line_labels.append(st.associator.last_line_labels)

    def _scan_match(
        self, st: _State, scan: LidarScan, prep: PreparedScan, odom: RelativePoseMeasurement
    ) -> RelativePoseMeasurement | None:
        """Lidar odometry between consecutive keyframes, seeded by the wheel odometry: the
        keyframe's scan against the previous keyframe's, merged with those of the keyframes
        before it in ``scan_window`` (``None`` when the match fails or scores too low)."""
        *older, (last, newest) = st.scan_window
        to_last = last.inverse()
        parts = [(Pose2.identity(), newest)]
        parts += [(to_last @ pose, ref) for pose, ref in reversed(older)]
        m = match_to_reference(merged_reference(parts), scan, odom.a_from_b, prep)
        if not m.converged or m.score < self.config.pipeline.scan_match_min_score:
            st.degradation.scan_match_failures += 1
            return None
        return m

    def _keep_for_matching(
        self, st: _State, scan: LidarScan, prep: PreparedScan, step: Pose2 | None
    ) -> None:
        """Keep the keyframe's scan for the next matches, placed ``step`` (its scan match
        when there was one, else the odometry increment) from the previous keyframe's."""
        if step is None or not st.scan_window:
            st.scan_window.clear()
            pose = Pose2.identity()
        else:
            pose = st.scan_window[-1][0] @ step
        st.scan_window.append((pose, match_reference(scan, self.config.lidar, prep)))

    def _second(self, st: _State, kfs: Keyframes, k: int) -> RelativePoseMeasurement | None:
        """The increment to keyframe ``k`` by the logged velocities (``None`` without)."""
        if st.velocity_inc is None:
            return None
        inc, cov = st.velocity_inc
        a, b = int(kfs.stamps[k - 1]), int(kfs.stamps[k])
        return RelativePoseMeasurement(a, b, Pose2(*inc[k - 1].tolist()), cov[k - 1])

    def _increments(self, poses: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Relative motions between consecutive keyframe poses ``(N - 1, 3)`` and their
        odometry covariances ``(N - 1, 3, 3)``."""
        noise = self.config.backend.noise
        if poses.shape[0] < 2:
            return np.zeros((0, 3)), np.zeros((0, 3, 3))
        inc = between_poses(poses[:-1], poses[1:])
        return inc, odometry_covariances(inc, noise.odom_trans_sigma, noise.odom_rot_sigma)

    @staticmethod
    def _add_yaw_rate(
        st: _State,
        kfs: Keyframes,
        k: int,
        pose_index: int,
        meas: RelativePoseMeasurement | None,
        pcfg: PipelineConfig,
    ) -> None:
        """The logged yaw rate's turn since the previous keyframe, as its own factor
        (when the wheels give the increment: fused with velocity odometry it would count
        the same heading twice)."""
        if st.velocity_odom is None or meas is None or not _models_yaw_rate(st.backend):
            return
        turn = float(wrap_angle(st.velocity_odom[k, 2] - st.velocity_odom[k - 1, 2]))
        if abs(float(wrap_angle(meas.a_from_b.theta - turn))) < 1e-12:
            return  # the wheel check fell back to the velocities: already in the increment
        dt = (int(kfs.stamps[k]) - int(kfs.stamps[k - 1])) / 1e9
        sigma = pcfg.yaw_rate_sigma_per_sqrt_s * dt**0.5 + pcfg.yaw_rate_sigma_floor
        st.backend.add_yaw_rate(pose_index - 1, pose_index, turn, dt, sigma)
        st.yaw_rate_factors += 1

    @staticmethod
    def _check_wheels(
        st: _State,
        odom: RelativePoseMeasurement,
        match: RelativePoseMeasurement | None,
        other: RelativePoseMeasurement | None,
    ) -> tuple[RelativePoseMeasurement, RelativePoseMeasurement | None]:
        """The wheel increment to add and the match to add beside it.

        A good match that contradicts the wheels (slip, an encoder glitch) makes the wheels
        the outlier: the increment becomes the match fused with down-weighted wheels, and
        without a match, the logged velocities (``other``, when the run has both) decide."""
        if match is not None and disagreement(odom, match) > DISAGREEMENT_GATE:
            st.degradation.odometry_disagreements += 1
            return fuse_slipping(odom, match), None
        if match is not None or other is None:
            return odom, match
        # no match to check the wheels with: a second dead-reckoning source can
        if disagreement(odom, other) > DISAGREEMENT_GATE:
            st.degradation.odometry_disagreements += 1
            return other, None
        return odom, None

    def _close_loops(self, st: _State, pose_index: int, scan: LidarScan) -> None:
        loops = st.loops
        assert loops is not None
        # the keyframe's pose before this scan's landmarks were folded in is close enough
        # to look for loop candidates, and saves a second belief() per keyframe
        belief = st.last_belief if st.last_belief is not None else st.backend.belief()
        st.last_belief = None
        loops.add_keyframe(belief.pose, scan, belief.pose_covariance)
        # place recognition (camera) first, then the proximity of the estimated poses
        candidates: list[int] = []
        if st.camera is not None:
            if pose_index % max(1, self.config.pipeline.loops.camera_every) == 0:
                candidates = st.camera.loop_candidates(pose_index)
            else:
                st.camera.keyframe_features.pop(pose_index, None)
        near = loops.proximity_candidate(pose_index, st.backend)
        if near is not None and near not in candidates:
            candidates.append(near)
        for j in candidates[:1]:
            # an accepted closure is folded in by the next keyframe's update, and the loop
            # search refreshes its poses lazily (an update + full estimate per closure made
            # the cost grow with the trajectory length)
            yaw = st.camera.loop_yaw.get(j) if st.camera is not None else None
            loops.try_close(st.backend, j, pose_index, camera_yaw=yaw)

    @staticmethod
    def _increment(
        kfs: Keyframes,
        k: int,
        odom_inc: tuple[FloatArray, FloatArray] | None,
        lidar_inc: Sequence[RelativePoseMeasurement] | None,
    ) -> RelativePoseMeasurement:
        """The odometry increment to keyframe ``k``: the wheels' (dead reckoning), or
        without odometry the lidar odometry's scan match (:func:`lidar_odometry`)."""
        if odom_inc is None:
            assert lidar_inc is not None
            return lidar_inc[k - 1]
        inc, cov = odom_inc
        return RelativePoseMeasurement(
            int(kfs.stamps[k - 1]), int(kfs.stamps[k]), Pose2(*inc[k - 1].tolist()), cov[k - 1]
        )

    @staticmethod
    def _add_known(
        backend: Backend,
        pose: int,
        obs: ScanObservations,
        p_ids: IntArray,
        l_ids: IntArray,
        extents: LineExtent,
    ) -> None:
        keep = np.flatnonzero(p_ids >= 0)
        if keep.size:
            backend.add_point_sightings(pose, p_ids[keep], obs.points.take(keep))
        keep = np.flatnonzero(l_ids >= 0)
        if keep.size:
            lines = obs.lines.take(keep)
            backend.add_line_sightings(pose, l_ids[keep], lines)
            extents.add(pose, l_ids[keep], lines)


def _status_line(st: _State, done: int, total: int, robot_s: float, cpu_s: float) -> str:
    """One line on where a long run is: keyframes done, robot time, CPU seconds and the
    real-time factor on one core so far, the map's size and the back-end's whole-graph
    re-solves (when it counts them)."""
    parts = [
        f"keyframe {done}/{total}",
        f"t {robot_s:.0f} s",
        f"CPU {cpu_s:.0f} s ({robot_s / max(cpu_s, 1e-9):.1f}x)",
    ]
    if st.associator is not None:
        counts = st.associator.stats()
        parts.append(
            f"{counts['landmarks_confirmed']} landmarks, {counts['tentative_active']} tentative"
        )
    recoveries = getattr(st.backend, "recoveries", None)
    if isinstance(recoveries, int):
        parts.append(f"{recoveries} re-solves")
    if st.loops is not None:
        loops = st.loops.stats()
        parts.append(f"loops {loops['loops_accepted']}/{loops['loop_attempts']}")
    return ", ".join(parts)


def with_model_noise(obs: ScanObservations, noise: NoiseConfig) -> ScanObservations:
    """Add the measurement-model noise to the extractor's covariances.

    The extractor's covariance is the fit noise of one scan; what a landmark looks like
    from elsewhere also varies (a cylinder's visible arc moves, a wall's ends are cut by
    occlusion), so the back-end and the association gates see both.
    """
    pts, lines = obs.points, obs.lines
    p_cov = pts.covariance + np.diag([noise.range_sigma**2, noise.bearing_sigma**2])
    l_cov = lines.covariance + np.diag([noise.line_rho_sigma**2, noise.line_alpha_sigma**2])
    # the sums of checked covariances and a constant are new float64 arrays of the same
    # shapes: the records take them as computed (``with_covariance`` would check and copy
    # them again, twice per keyframe), with the same rows otherwise
    points = PointObservations.trusted(pts.kind, pts.range, pts.bearing, pts.radius, p_cov)
    walls = LineObservations.trusted(lines.rho, lines.alpha, lines.endpoints, l_cov)
    return ScanObservations(obs.stamp, points, walls)


def _models_yaw_rate(backend: Backend) -> bool:
    """Whether ``backend`` has a model for yaw-rate factors (the base class ignores them
    with a warning)."""
    return type(backend).add_yaw_rate is not Backend.add_yaw_rate


def _odometry_source(run: Run) -> str:
    if run.encoders is not None or run.encoder_stream is not None:
        return "encoders"
    if run.odometry is not None:
        return "odometry"
    return "velocities"
