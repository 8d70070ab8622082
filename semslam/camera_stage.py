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
from perception.camera.tracks import VisualTracker
from semslam.config import SemslamConfig
from semslam.core.errors import UsageError
from semslam.core.records import CameraStream
from semslam.core.run import Run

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
        )

    def process_until(self, backend: Backend, pose_index: int, stamp: int) -> None:
        """Track every frame up to ``stamp``; attach the keyframe's own frame's bearings."""
        stamps = self.stream.stamps
        while (
            self.next_frame < len(self.stream)
            and stamps[self.next_frame] <= stamp + self.tolerance_ns
        ):
            i = self.next_frame
            self.next_frame += 1
            bearings = self.tracker.process(self.stream.frame(i))
            self.frames += 1
            if abs(int(stamps[i]) - stamp) > self.tolerance_ns:
                continue
            if self.tracker.last_features is not None:
                self.keyframe_features[pose_index] = self.tracker.last_features
            if len(bearings) == 0:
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

    def descriptors(self) -> dict[int, np.ndarray]:
        return dict(self._descriptors)

    def stats(self) -> dict[str, int]:
        return {"camera_frames": self.frames, "visual_sightings": self.sightings}
