"""Camera fusion for the pipeline: ORB tracks become bearing-only visual landmarks, and
keyframe images feed place recognition for loop closure.

Every frame is tracked (tracking needs consecutive frames); the bearings of the frame
taken at a keyframe's stamp are attached to that keyframe. Visual landmark ids live in
their own range (``VISUAL_ID_BASE`` + track id) so they never collide with the lidar
landmarks' ids.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mapping.backend import Backend
from perception.camera.loop import LoopDetector
from perception.camera.orb import Features
from perception.camera.terrain_cues import ground_cues
from perception.camera.tracks import VisualTracker
from perception.config import CameraConfig
from semslam.config import SemslamConfig
from semslam.core.cues import ImageCues
from semslam.core.errors import UsageError
from semslam.core.records import CameraStream
from semslam.core.run import Run
from semslam.core.se2 import Pose2

log = logging.getLogger(__name__)

VISUAL_ID_BASE = 1 << 40
#: the ground robot's forward camera is preferred when a run has several
PREFERRED_CAMERAS = ("front", "camera", "cam0")


@dataclass
class CameraFusion:
    stream: CameraStream
    tracker: VisualTracker
    detector: LoopDetector
    #: how far (ns) a frame's stamp may be from a keyframe's to belong to it
    tolerance_ns: int
    next_frame: int = 0
    keyframe_features: dict[int, Features] = field(default_factory=dict)
    _descriptors: dict[int, np.ndarray] = field(default_factory=dict)
    sightings: int = 0
    frames: int = 0
    landmarks: bool = False
    cues_every: int = 2
    camera_config: CameraConfig | None = None
    #: terrain cues per keyframe, in the robot frame (placed with the final poses)
    cues: dict[int, ImageCues] = field(default_factory=dict)

    @classmethod
    def for_run(cls, run: Run, config: SemslamConfig) -> CameraFusion:
        name = next((c for c in PREFERRED_CAMERAS if c in run.cameras), None) or next(
            iter(run.cameras), None
        )
        if name is None:
            raise UsageError("camera fusion needs a camera stream")
        stream = run.cameras[name]
        rate = stream.model.rate_hz or (
            (len(stream) - 1) / ((stream.stamps[-1] - stream.stamps[0]) / 1e9)
            if len(stream) > 1
            else 5.0
        )
        return cls(
            stream,
            VisualTracker(stream.model, config.camera),
            LoopDetector(stream.model, config.camera),
            int(0.5e9 / max(rate, 1e-3)),
            landmarks=config.pipeline.visual_landmarks,
            cues_every=max(1, config.pipeline.terrain_cues_every),
            camera_config=config.camera,
        )

    def process_until(self, backend: Backend, pose_index: int, stamp: int) -> None:
        """Track every frame up to ``stamp``; the one frame nearest the keyframe's stamp
        (within the tolerance) gives the keyframe its features, terrain cues and (when
        enabled) bearing sightings."""
        stamps = self.stream.stamps
        end = int(np.searchsorted(stamps, stamp + self.tolerance_ns, side="right"))
        window = np.arange(self.next_frame, end)
        near = window[np.abs(stamps[window] - stamp) <= self.tolerance_ns]
        chosen = int(near[np.argmin(np.abs(stamps[near] - stamp))]) if near.size else -1
        while self.next_frame < end:
            i = self.next_frame
            self.next_frame += 1
            frame = self.stream.frame(i)
            bearings = self.tracker.process(frame)
            self.frames += 1
            if i != chosen:
                continue
            if self.tracker.last_features is not None:
                self.keyframe_features[pose_index] = self.tracker.last_features
            if pose_index % self.cues_every == 0:
                gc = ground_cues(
                    frame, self.stream.model, Pose2.identity(), 0.0, self.camera_config
                )
                if len(gc):
                    self.cues[pose_index] = gc.to_image_cues()
            if len(bearings) == 0 or not self.landmarks:
                continue
            ids = VISUAL_ID_BASE + bearings.track_id
            backend.add_bearing_sightings(pose_index, ids, bearings.bearing, bearings.sigma)
            self.sightings += len(bearings)
            for lid, desc in zip(ids.tolist(), bearings.descriptor, strict=True):
                self._descriptors.setdefault(lid, desc.copy())

    def loop_candidates(self, pose_index: int) -> list[int]:
        """Older keyframes that look like this one (verified by the detector's geometry)."""
        feats = self.keyframe_features.pop(pose_index, None)
        if feats is None or len(feats) == 0:
            return []
        return [lp.keyframe_id for lp in self.detector.process(pose_index, feats)]

    def world_cues(self, poses: np.ndarray) -> list[ImageCues]:
        """The keyframes' terrain cues placed with the final keyframe poses."""
        out = []
        for k, c in sorted(self.cues.items()):
            if k >= poses.shape[0]:
                continue
            world_from_robot = Pose2.from_array(poses[k])
            origin = world_from_robot.transform_points(c.origin) if c.origin.shape[0] else c.origin
            out.append(
                ImageCues(world_from_robot.transform_points(c.xy), c.likelihood, c.weight, origin)
            )
        return out

    def descriptors(self) -> dict[int, np.ndarray]:
        return dict(self._descriptors)

    def stats(self) -> dict[str, int]:
        return {
            "camera_frames": self.frames,
            "visual_sightings": self.sightings,
            "terrain_cue_frames": len(self.cues),
        }
