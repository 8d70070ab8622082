"""Camera fusion for the pipeline: ORB tracks become bearing-only visual landmarks, and
keyframe images feed place recognition for loop closure.

Every frame is tracked (tracking needs consecutive frames); the bearings of the frame
nearest a keyframe's stamp are attached to that keyframe. They are measured from the
camera centre (``robot_from_camera``, e.g. 0.15 m ahead of the robot origin) at the
frame's own stamp, which on the simulator is half a scan period (100 ms) away from the
keyframe's: the back-end gets that sensor pose, ``keyframe_from_robot_at_frame *
robot_from_camera``, from the run's odometry (graph back-ends; the others ignore
bearings). Visual landmark ids live in their own range (``VISUAL_ID_BASE`` + track id) so
they never collide with the lidar landmarks' ids.

With ``[camera.ground_vo] enabled``, the keyframes' frames also give ground-plane visual
odometry (``perception.camera.GroundOdometry``): the metric motion between consecutive
keyframes' frames, moved onto the keyframes with the same short odometry links, becomes
a robust relative-pose factor (a distance measurement independent of the wheels).
"""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import numpy as np

from mapping.backend import Backend
from perception.camera.ground_vo import GroundOdometry
from perception.camera.loop import LoopDetector
from perception.camera.orb import Features, detect, orb_lower_bound
from perception.camera.terrain_cues import ground_cues
from perception.camera.tracks import VisualTracker
from perception.config import CameraConfig
from semslam.config import SemslamConfig
from semslam.core.cues import ImageCues
from semslam.core.errors import UsageError
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.odometry import odometry_covariance
from semslam.core.records import CameraFrame, CameraStream, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2, between_poses, compose_poses, invert_poses
from semslam.core.types import FloatArray

if TYPE_CHECKING:
    from mapping.graph.common import GraphBackend

log = logging.getLogger(__name__)

VISUAL_ID_BASE = 1 << 40
#: the ground robot's forward camera is preferred when a run has several
PREFERRED_CAMERAS = ("front", "camera", "cam0")
#: without odometry the motion between a keyframe's stamp and its frame's is unknown:
#: sigmas (m, m, rad) of the camera pose on its keyframe then
UNKNOWN_MOTION_SIGMAS = (0.05, 0.05, 0.02)


def _dead_reckoning(run: Run) -> Trajectory | None:
    """The run's odometry for motions of a fraction of a second: velocities first (over
    100 ms one encoder tick of difference between the wheels is 2.5 mrad of heading on
    the simulator, more than half a bearing sigma), then odometry, then encoders."""
    from semslam.pipeline import odometry_trajectory  # the pipeline imports this module

    # only at the stamps it is asked for: the keyframes' (lidar) and the frames'
    stamps = [c.stamps for c in run.cameras.values()]
    if run.lidar is not None:
        stamps.append(run.lidar.stamps)
    at = np.unique(np.concatenate(stamps)) if stamps else None
    return odometry_trajectory(run, ("velocities", "odometry", "encoders"), at=at)


def _cue_range(run: Run, config: SemslamConfig) -> float | None:
    """How far from the robot terrain cues are worth computing: the camera's cue range,
    capped by the lidar's reach when the run has a lidar (the layers drop cues beyond it,
    ``semslam.layers_stage.within_lidar_reach``: classifying them was wasted work)."""
    limit = config.camera.cues.max_range_m
    if run.lidar is None:
        return None
    return min(limit, float(run.lidar.spec.range_max))


def _sensor_aware(backend: Backend) -> GraphBackend | None:
    """``backend`` as a graph back-end (bearings from a sensor pose), else ``None``."""
    common = sys.modules.get("mapping.graph.common")  # loaded iff a graph back-end exists
    if common is not None and isinstance(backend, common.GraphBackend):
        return cast("GraphBackend", backend)
    return None


@dataclass
class DeferredFeatures:
    """A keyframe's grey image whose ORB features are detected when first asked for
    (:meth:`features`); ``at_least`` of them are certain without detecting them
    (``perception.camera.orb_lower_bound``: FAST on the image itself, a tenth of ORB's
    cost). Most keyframes' features are never used: the pipeline queries the loop
    detector with every ``loops.camera_every``-th keyframe only, and of the others asks
    only whether the image has features (``camera_keyframes_featureless``)."""

    grey: np.ndarray
    at_least: int
    config: CameraConfig
    _features: Features | None = None

    def features(self) -> Features:
        if self._features is None:
            self._features = detect(self.grey, self.config)
        return self._features


@dataclass
class CameraFusion:
    stream: CameraStream
    tracker: VisualTracker
    detector: LoopDetector
    #: how far (ns) a frame's stamp may be from a keyframe's to belong to it
    tolerance_ns: int
    next_frame: int = 0
    #: features of the keyframes' frames (those of the frame before when a frame is
    #: bad), detected at once or when asked for (:meth:`featureless`,
    #: :meth:`loop_candidates`); the pipeline pops them once used
    keyframe_features: dict[int, Features | DeferredFeatures] = field(default_factory=dict)
    #: keyframes whose index is a multiple of this have their features detected at once
    #: (the pipeline's loop queries, ``loops.camera_every``); 0: none
    eager_every: int = 0
    #: the relative yaw of each loop candidate of the last :meth:`loop_candidates` call
    loop_yaw: dict[int, float] = field(default_factory=dict)
    _descriptors: dict[int, np.ndarray] = field(default_factory=dict)
    sightings: int = 0
    frames: int = 0
    landmarks: bool = False
    cues_every: int = 2
    camera_config: CameraConfig | None = None
    #: terrain cues farther than this (m) from the robot are not computed (None: the
    #: camera configuration's ``cues.max_range_m``); the lidar's reach on a lidar run
    cue_range: float | None = None
    #: terrain cues per keyframe, in the robot frame (placed with the final poses)
    cues: dict[int, ImageCues] = field(default_factory=dict)
    #: dead reckoning for the motion between a keyframe's stamp and its frame's
    odometry: Trajectory | None = None
    odom_sigmas: tuple[float, float] = (0.05, 0.1)
    #: ground-plane visual odometry between consecutive keyframes' frames (None: off)
    ground_vo: GroundOdometry | None = None
    #: (pose index, keyframe stamp) of the frame the ground odometry last took
    _vo_last: tuple[int, int] | None = None
    vo_factors: int = 0
    vo_failures: int = 0
    vo_rejected: int = 0
    #: the features of the last good frame (the tracker's, or not detected yet)
    _last: Features | DeferredFeatures | None = None
    #: the keyframe holding the last deferred entry (dropped at the next keyframe unless
    #: the pipeline popped it: nothing reads an older keyframe's features)
    _deferred_at: int | None = None

    @classmethod
    def for_run(cls, run: Run, config: SemslamConfig) -> CameraFusion:
        name = next((c for c in PREFERRED_CAMERAS if c in run.cameras), None) or next(
            iter(run.cameras), None
        )
        if name is None:
            raise UsageError("camera fusion needs a camera stream")
        stream = run.cameras[name]
        wanted = {s.strip() for s in config.pipeline.sensors.split(",") if s.strip()}
        odometry = _dead_reckoning(run) if not wanted or "odometry" in wanted else None
        noise = config.backend.noise
        rate = stream.model.rate_hz or (
            (len(stream) - 1) / ((stream.stamps[-1] - stream.stamps[0]) / 1e9)
            if len(stream) > 1
            else 5.0
        )
        vo = config.camera.ground_vo
        loops = config.pipeline.loops
        return cls(
            stream,
            VisualTracker(stream.model, config.camera),
            LoopDetector(stream.model, config.camera),
            int(0.5e9 / max(rate, 1e-3)),
            landmarks=config.pipeline.visual_landmarks,
            cues_every=max(1, config.pipeline.terrain_cues_every),
            camera_config=config.camera,
            cue_range=_cue_range(run, config),
            odometry=odometry,
            odom_sigmas=(noise.odom_trans_sigma, noise.odom_rot_sigma),
            eager_every=max(1, loops.camera_every) if loops.enabled else 0,
            # the odometry moves the frames' motion onto the keyframes: without it, off
            ground_vo=(
                GroundOdometry(stream.model, config.camera)
                if vo.enabled and odometry is not None
                else None
            ),
        )

    def camera_on_keyframe(
        self, keyframe_stamp: int, frame_stamp: int
    ) -> tuple[FloatArray, FloatArray]:
        """``keyframe_from_camera`` as ``[x, y, theta]`` (the camera centre at the frame's
        stamp, heading of the robot then: bearings are robot-frame azimuths) and its 3x3
        covariance from the odometry between the two stamps."""
        m = self.stream.model.robot_from_camera
        robot_from_camera = np.array([m[0, 3], m[1, 3], 0.0])
        if self.odometry is None:
            cov = np.diag(np.square(UNKNOWN_MOTION_SIGMAS))
            return robot_from_camera, cov
        ends = self.odometry.interpolate(np.array([keyframe_stamp, frame_stamp], np.int64))
        keyframe_from_robot = between_poses(ends[0], ends[1]).reshape(3)
        trans, rot = self.odom_sigmas
        cov = odometry_covariance(keyframe_from_robot, trans, rot)
        out = compose_poses(keyframe_from_robot, robot_from_camera).reshape(3)
        return out, cov

    def process_until(self, backend: Backend, pose_index: int, stamp: int) -> None:
        """Track every frame up to ``stamp``; the one frame nearest the keyframe's stamp
        (within the tolerance) gives the keyframe its features, terrain cues and (when
        enabled) bearing sightings.

        Without visual landmarks the tracks serve nothing: only that one frame is read
        (park 120 s: tracking was 60 % of the camera stage), and its features are
        detected when they are used (:class:`DeferredFeatures`)."""
        stamps = self.stream.stamps
        end = int(np.searchsorted(stamps, stamp + self.tolerance_ns, side="right"))
        window = np.arange(self.next_frame, end)
        near = window[np.abs(stamps[window] - stamp) <= self.tolerance_ns]
        chosen = int(near[np.argmin(np.abs(stamps[near] - stamp))]) if near.size else -1
        if not self.landmarks:
            self.next_frame = max(self.next_frame, end)
            if chosen >= 0:
                frame = self.stream.frame(chosen)
                self._detect(pose_index, frame)
                self.frames += 1
                self._keyframe_frame(pose_index, frame)
                self._ground_odometry(backend, pose_index, stamp, frame)
            return
        while self.next_frame < end:
            i = self.next_frame
            self.next_frame += 1
            frame = self.stream.frame(i)
            bearings = self.tracker.process(frame)
            self._last = self.tracker.last_features
            self.frames += 1
            if i != chosen:
                continue
            self._keyframe_frame(pose_index, frame)
            self._ground_odometry(backend, pose_index, stamp, frame)
            if len(bearings) == 0:
                continue
            ids = VISUAL_ID_BASE + bearings.track_id
            graph = _sensor_aware(backend)
            if graph is not None:
                sensor, cov = self.camera_on_keyframe(stamp, int(frame.stamp))
                graph.add_bearing_sightings(
                    pose_index,
                    ids,
                    bearings.bearing,
                    bearings.sigma,
                    robot_from_sensor=sensor,
                    sensor_covariance=cov,
                )
            else:
                backend.add_bearing_sightings(pose_index, ids, bearings.bearing, bearings.sigma)
            self.sightings += len(bearings)
            for lid, desc in zip(ids.tolist(), bearings.descriptor, strict=True):
                self._descriptors.setdefault(lid, desc.copy())

    def _detect(self, pose_index: int, frame: CameraFrame) -> None:
        """The keyframe frame's features: detected now for a keyframe the pipeline will
        query the loop detector with, else deferred. A bad frame (logged) keeps the last
        good frame's."""
        if self.eager_every > 0 and pose_index % self.eager_every == 0:
            feats = self.tracker.detect(frame)
            if feats is not None:
                self._last = feats
            return
        grey = self.tracker.accept(frame)
        if grey is not None:
            cfg = self.tracker.config
            self._last = DeferredFeatures(grey, orb_lower_bound(grey, cfg), cfg)

    def featureless(self, pose_index: int, minimum: int) -> bool:
        """Whether keyframe ``pose_index`` has fewer than ``minimum`` features (none
        recorded counts as none); detects them only when the lower bound is short."""
        entry = self.keyframe_features.get(pose_index)
        if entry is None:
            return True
        if isinstance(entry, DeferredFeatures):
            if entry.at_least >= minimum:
                return False
            entry = entry.features()
        return len(entry) < minimum

    def _ground_odometry(
        self, backend: Backend, pose_index: int, stamp: int, frame: CameraFrame
    ) -> None:
        """The ground odometry of this keyframe's frame; with the previous keyframe's
        frame it gives a relative-pose factor between the two keyframes."""
        if self.ground_vo is None or self.odometry is None:
            return
        last, self._vo_last = self._vo_last, (pose_index, stamp)
        if last is not None and last[0] != pose_index - 1:
            self.ground_vo.reset()  # a keyframe without a frame between: start afresh
        failures = self.ground_vo.failures
        guess = None
        ref = self.ground_vo.reference_stamp
        if (self.camera_config or CameraConfig()).ground_vo.seeded and ref is not None:
            p = self.odometry.interpolate(np.array([ref, int(frame.stamp)], np.int64))
            guess = Pose2.from_array(between_poses(p[0], p[1]).reshape(3))
        meas = self.ground_vo.process(frame, guess)
        self.vo_failures += self.ground_vo.failures - failures
        if meas is None or last is None or last[0] != pose_index - 1:
            return
        factor = self.on_keyframes(meas, last[1], stamp)
        if factor is None:
            self.vo_rejected += 1
            return
        backend.add_relative(pose_index - 1, pose_index, factor, robust=True)
        self.vo_factors += 1

    def on_keyframes(
        self, meas: RelativePoseMeasurement, stamp_a: int, stamp_b: int
    ) -> RelativePoseMeasurement | None:
        """``meas`` (between two frames' stamps) as ``keyframe_a_from_keyframe_b``: the
        odometry's short links from each keyframe to its frame, composed around it.
        ``None`` when it disagrees with the wheels (a wall or trunk taken for ground)."""
        assert self.odometry is not None
        gc = (self.camera_config or CameraConfig()).ground_vo
        at = np.array([stamp_a, meas.stamp_a, stamp_b, meas.stamp_b], np.int64)
        p = self.odometry.interpolate(at)
        wheels = between_poses(p[1], p[3]).reshape(3)
        vo = meas.a_from_b.as_array()
        step = float(np.hypot(wheels[0], wheels[1]))
        off = float(np.hypot(vo[0] - wheels[0], vo[1] - wheels[1]))
        turn = abs(float(Pose2.from_array(between_poses(wheels, vo).reshape(3)).theta))
        if off > gc.max_disagreement * step + gc.max_disagreement_m or turn > 0.05 + 0.1 * abs(
            float(wheels[2])
        ):
            return None
        vo_cov = np.asarray(meas.covariance, np.float64)
        link_a = between_poses(p[0], p[1]).reshape(3)
        link_b = between_poses(p[2], p[3]).reshape(3)
        a_from_b = compose_poses(compose_poses(link_a, vo), invert_poses(link_b)).reshape(3)
        # the two links nearly cancel (the same wheels over the same short time): what is
        # left uncertain is their difference
        trans, rot = self.odom_sigmas
        change = between_poses(link_a, link_b).reshape(3)
        # the camera's covariance (of a right perturbation of the frames' motion) onto the
        # keyframes: (link_a vo exp(xi) link_b^-1) = a_from_b exp(Ad(link_b) xi)
        c, s = math.cos(float(link_b[2])), math.sin(float(link_b[2]))
        adj = np.array([[c, -s, float(link_b[1])], [s, c, -float(link_b[0])], [0.0, 0.0, 1.0]])
        cov = adj @ vo_cov @ adj.T + odometry_covariance(change, trans, rot, floor=1e-4)
        # the factor is for the distance: widened across the direction of travel and in
        # heading (the keyframe's x axis is the direction of travel of a wheeled robot)
        cov = cov + np.diag([0.0, gc.factor_lateral_sigma_m**2, gc.factor_heading_sigma**2])
        return RelativePoseMeasurement(
            stamp_a, stamp_b, Pose2.from_array(a_from_b), cov, meas.score
        )

    def _keyframe_frame(self, pose_index: int, frame: CameraFrame) -> None:
        """The keyframe's features (the last good frame's) and, every ``cues_every``-th
        keyframe, its terrain cues."""
        if self._deferred_at is not None:
            if isinstance(self.keyframe_features.get(self._deferred_at), DeferredFeatures):
                del self.keyframe_features[self._deferred_at]
            self._deferred_at = None
        if self._last is not None:
            self.keyframe_features[pose_index] = self._last
            if isinstance(self._last, DeferredFeatures):
                self._deferred_at = pose_index
        if pose_index % self.cues_every == 0:
            gc = ground_cues(
                frame,
                self.stream.model,
                Pose2.identity(),
                0.0,
                self.camera_config,
                max_range_m=self.cue_range,
            )
            if len(gc):
                ic = gc.to_image_cues()
                # the camera's position (robot frame) lets the fusion drop ground points
                # hidden behind lidar obstacles and those beyond the lidar's reach
                eye = np.asarray(self.stream.model.robot_from_camera, np.float64)[:2, 3]
                self.cues[pose_index] = ImageCues(
                    ic.xy, ic.likelihood, ic.weight, origin=eye[None, :], radius=ic.radius
                )

    def loop_candidates(self, pose_index: int) -> list[int]:
        """Older keyframes that look like this one (verified by the detector's geometry)."""
        entry = self.keyframe_features.pop(pose_index, None)
        feats = entry.features() if isinstance(entry, DeferredFeatures) else entry
        self.loop_yaw = {}
        if feats is None or len(feats) == 0:
            return []
        loops = self.detector.process(pose_index, feats)
        # the verified relative heading of each, for a heading-only loop (semslam.loops)
        self.loop_yaw = {lp.keyframe_id: lp.yaw for lp in loops}
        return [lp.keyframe_id for lp in loops]

    def world_cues(self, poses: np.ndarray) -> list[ImageCues]:
        """The keyframes' terrain cues placed with the final keyframe poses."""
        out = []
        for k, c in sorted(self.cues.items()):
            if k >= poses.shape[0]:
                continue
            world_from_robot = Pose2.from_array(poses[k])
            origin = world_from_robot.transform_points(c.origin) if c.origin.shape[0] else c.origin
            # the patch footprint radius travels with the cue (a rigid motion keeps it)
            out.append(
                ImageCues(
                    world_from_robot.transform_points(c.xy),
                    c.likelihood,
                    c.weight,
                    origin,
                    radius=c.radius,
                )
            )
        return out

    def descriptors(self) -> dict[int, np.ndarray]:
        return dict(self._descriptors)

    def stats(self) -> dict[str, int]:
        return {
            "camera_frames": self.frames,
            "visual_sightings": self.sightings,
            "terrain_cue_frames": len(self.cues),
            **(
                {
                    "ground_vo_factors": self.vo_factors,
                    "ground_vo_failures": self.vo_failures,
                    "ground_vo_rejected": self.vo_rejected,
                }
                if self.ground_vo is not None
                else {}
            ),
        }
