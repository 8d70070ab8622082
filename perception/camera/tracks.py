"""Ground-camera feature tracking: ORB tracks -> visual landmarks as robot-frame bearings.

:class:`VisualTracker` matches each frame's ORB features against the live tracks
(ratio test, mutual check, a flow gate and an epipolar RANSAC), continues matched tracks
under their id and starts new tracks from the unmatched features. A track is reported
(once it has been seen ``tracking.min_length`` times) as a bearing: the azimuth, in the
robot frame, of the undistorted pixel ray rotated by ``robot_from_camera``. The ray starts
at the camera centre (``robot_from_camera[:2, 3]`` in the robot frame).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera.geometry import robot_bearings, undistort_points
from perception.camera.orb import Features, _detect_grey, frame_grey, match_descriptors
from perception.config import CameraConfig
from semslam.core.observations import BearingObservations
from semslam.core.records import NS_PER_S, CameraFrame, CameraModel
from semslam.core.types import FloatArray, IntArray

log = logging.getLogger(__name__)


def empty_bearings(stamp: int) -> BearingObservations:
    """No sightings at ``stamp``."""
    return BearingObservations(
        int(stamp), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 32), np.uint8)
    )


class VisualTracker:
    """Stateful ORB tracker of one camera: ``process(frame) -> BearingObservations``.

    Bad frames (empty, blank, wrong size, out of order) are logged and skipped: the
    result is empty and the tracks are kept for the next good frame.
    """

    def __init__(self, camera: CameraModel, config: CameraConfig | None = None) -> None:
        self.camera = camera
        self.config = config or CameraConfig()
        self._next_id = 0
        self._last_stamp: int | None = None
        self._ids: IntArray = np.zeros(0, np.int64)
        self._pixels: FloatArray = np.zeros((0, 2))
        self._last_desc: NDArray[np.uint8] = np.zeros((0, 32), np.uint8)
        self._rep_desc: NDArray[np.uint8] = np.zeros((0, 32), np.uint8)
        self._length: IntArray = np.zeros(0, np.int64)
        self._missed: IntArray = np.zeros(0, np.int64)
        #: features of the last processed frame (for loop closure / keyframes)
        self.last_features: Features | None = None

    @property
    def track_count(self) -> int:
        """Live tracks (including tracks missed for up to ``tracking.max_missed`` frames)."""
        return int(self._ids.shape[0])

    def reset(self) -> None:
        """Drop every track (ids keep increasing: they are never reused)."""
        keep = np.zeros(self._ids.shape[0], bool)
        self._keep(keep)
        self._last_stamp = None

    def detect(self, frame: CameraFrame) -> Features | None:
        """ORB features of one frame, without tracking: for callers that use only some
        frames' features (the pipeline without visual landmarks), so the frames between
        need not be read. The checks of :meth:`process` (a frame not after the previous
        one, a bad image) skip the frame with a warning and leave :attr:`last_features`
        as it was."""
        grey = self.accept(frame)
        if grey is None:
            return None
        self.last_features = _detect_grey(grey, self.config)
        return self.last_features

    def accept(self, frame: CameraFrame) -> NDArray[np.uint8] | None:
        """The checks of :meth:`detect` without the detection: the frame's grey image
        (the frame now the last one), or ``None`` with a warning for a frame not after
        the previous one or a bad image. :attr:`last_features` is left as it was: a
        caller that detects the features later (``semslam.camera_stage``) keeps them."""
        grey = frame_grey(frame, self._last_stamp, self.camera, self.config, "camera")
        if grey is not None:
            self._last_stamp = int(frame.stamp)
        return grey

    def process(self, frame: CameraFrame) -> BearingObservations:
        stamp = int(frame.stamp)
        cam, cfg = self.camera, self.config
        grey = frame_grey(frame, self._last_stamp, cam, cfg, "camera")
        if grey is None:
            return empty_bearings(stamp)
        gap_frames = 1.0
        if self._last_stamp is not None and cam.rate_hz > 0:
            gap_frames = (stamp - self._last_stamp) * cam.rate_hz / NS_PER_S
            if gap_frames > 2.5:
                log.warning(
                    "camera: %.1f frame periods since the last frame (missing frames)", gap_frames
                )
        self._last_stamp = stamp
        feats = _detect_grey(grey, cfg)
        self.last_features = feats
        n = len(feats)
        assigned: IntArray = np.full(n, -1, np.int64)  # index into the live tracks
        if self._ids.shape[0] and n:
            assigned = self._associate(feats, max(1.0, gap_frames))
        matched_feat = np.flatnonzero(assigned >= 0)
        matched_track = assigned[matched_feat]
        # update continued tracks
        seen = np.zeros(self._ids.shape[0], bool)
        seen[matched_track] = True
        self._pixels[matched_track] = feats.keypoints[matched_feat]
        self._last_desc[matched_track] = feats.descriptors[matched_feat]
        self._length[matched_track] += 1
        self._missed[~seen] += 1
        self._missed[seen] = 0
        keep = self._missed <= cfg.tracking.max_missed
        remap = np.cumsum(keep) - 1
        self._keep(keep)
        matched_track = remap[matched_track]
        # start new tracks from the unmatched features
        new_feat = np.flatnonzero(assigned < 0)
        new_ids = self._next_id + np.arange(new_feat.shape[0], dtype=np.int64)
        self._next_id += int(new_feat.shape[0])
        first_new = self._ids.shape[0]
        self._ids = np.concatenate([self._ids, new_ids])
        self._pixels = np.concatenate([self._pixels, feats.keypoints[new_feat]])
        self._last_desc = np.concatenate([self._last_desc, feats.descriptors[new_feat]])
        self._rep_desc = np.concatenate([self._rep_desc, feats.descriptors[new_feat]])
        self._length = np.concatenate([self._length, np.ones(new_feat.shape[0], np.int64)])
        self._missed = np.concatenate([self._missed, np.zeros(new_feat.shape[0], np.int64)])
        # report the tracks seen now that are long enough
        track_of_feat = np.full(n, -1, np.int64)
        track_of_feat[matched_feat] = matched_track
        track_of_feat[new_feat] = first_new + np.arange(new_feat.shape[0])
        report = np.flatnonzero(self._length[track_of_feat] >= cfg.tracking.min_length)
        azimuth, elevation = robot_bearings(feats.keypoints[report], cam)
        off_horizon = np.abs(elevation) >= cfg.tracking.horizon_band
        report, azimuth = report[off_horizon], azimuth[off_horizon]
        tracks = track_of_feat[report]
        if report.size == 0:
            return empty_bearings(stamp)
        pixels = feats.keypoints[report]
        xn = undistort_points(pixels, cam)[:, 0]
        level_scale = cfg.orb_scale ** feats.octaves[report].astype(np.float64)
        # d(azimuth)/du = 1 / (fx (1 + x^2)) for a camera with a level optical axis
        sigma = cfg.tracking.pixel_sigma * level_scale / (cam.fx * (1.0 + xn * xn))
        order = np.argsort(self._ids[tracks], kind="stable")
        return BearingObservations(
            stamp,
            self._ids[tracks][order],
            azimuth[order],
            sigma[order],
            self._rep_desc[tracks][order],
        )

    def _keep(self, keep: NDArray[np.bool_]) -> None:
        self._ids = self._ids[keep]
        self._pixels = self._pixels[keep]
        self._last_desc = self._last_desc[keep]
        self._rep_desc = self._rep_desc[keep]
        self._length = self._length[keep]
        self._missed = self._missed[keep]

    def _associate(self, feats: Features, gap_frames: float) -> IntArray:
        """Track index of every feature of ``feats`` (-1: none)."""
        cfg = self.config
        cam = self.camera
        m = match_descriptors(self._last_desc, feats.descriptors, cfg)
        assigned = np.full(len(feats), -1, np.int64)
        if len(m) == 0:
            return assigned
        ti, fi = m.pairs[:, 0], m.pairs[:, 1]
        flow = np.linalg.norm(feats.keypoints[fi] - self._pixels[ti], axis=1)
        gate = cfg.tracking.max_flow_px * (gap_frames + self._missed[ti])
        ok = flow <= gate
        ti, fi = ti[ok], fi[ok]
        if ti.shape[0] >= 8:
            pa = undistort_points(self._pixels[ti], cam)
            pb = undistort_points(feats.keypoints[fi], cam)
            moving = np.median(np.linalg.norm(pa - pb, axis=1)) * cam.fx > 0.5
            if moving:
                try:
                    _e, mask = cv2.findEssentialMat(
                        pa,
                        pb,
                        np.eye(3),
                        cv2.RANSAC,
                        0.999,
                        cfg.tracking.ransac_px / cam.fx,
                    )
                except cv2.error:  # degenerate sample (e.g. a numerically flat polynomial)
                    mask = None
                if mask is not None and mask.shape[0] == ti.shape[0]:
                    inl = np.asarray(mask).reshape(-1) > 0
                    if inl.sum() >= 8:
                        ti, fi = ti[inl], fi[inl]
        assigned[fi] = ti
        return assigned
