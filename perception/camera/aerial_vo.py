"""Aerial visual odometry over flat ground, loop closures and an orthomosaic layer.

A downward camera at a known altitude sees the ground plane through a homography.
Between consecutive frames: ORB matching, homography RANSAC on undistorted pixels
(rejects outliers), then the matched inliers are back-projected onto the ground plane
(``z = -altitude`` in the level robot frame) and a rigid planar motion ``a_from_b``
(x, y, yaw) is fitted in closed form (2-D Kabsch); its covariance comes from the
residuals. Keyframes every ``aerial.keyframe_spacing_m`` metres feed a bag-of-words
database; old keyframes that match the current frame (homography inliers, inlier
ratio, spread) give loop-closure measurements.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera.geometry import pixel_rays, undistort_points
from perception.camera.loop import KeyframeDatabase, Vocabulary, inlier_spread
from perception.camera.orb import Features, _detect_grey, frame_grey, match
from perception.config import CameraConfig
from semslam.core.grid import GridSpec
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2, fit_points
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)


def ground_points(pixels: FloatArray, camera: CameraModel, altitude_m: float) -> FloatArray:
    """Robot-frame xy where the pixel rays meet the ground ``altitude_m`` below the robot.

    Assumes a level robot (roll = pitch = 0). Rays that do not point down give NaN.
    """
    rays = pixel_rays(pixels, camera, "robot")
    origin = camera.robot_from_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (-altitude_m - origin[2]) / rays[:, 2]
    s = np.where(s > 0, s, np.nan)
    return origin[None, :2] + s[:, None] * rays[:, :2]


def rigid_fit(points_a: FloatArray, points_b: FloatArray) -> tuple[Pose2, FloatArray, float]:
    """Least-squares ``a_from_b`` with ``points_a ~ R points_b + t``, its 3x3 covariance, RMS.

    The covariance is ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance.
    """
    n = points_a.shape[0]
    a_from_b, _ = fit_points(points_b, points_a)
    c, s = math.cos(a_from_b.theta), math.sin(a_from_b.theta)
    rot = np.array([[c, -s], [s, c]])
    rb = points_b @ rot.T
    res = points_a - (rb + a_from_b.translation)
    dof = max(1, 2 * n - 3)
    var = float(np.sum(res * res)) / dof
    jac = np.zeros((2 * n, 3))
    jac[0::2, 0] = 1.0
    jac[1::2, 1] = 1.0
    jac[0::2, 2] = -rb[:, 1]
    jac[1::2, 2] = rb[:, 0]
    cov = var * np.linalg.inv(jac.T @ jac)
    return a_from_b, cov, math.sqrt(var)


@dataclass(frozen=True, slots=True)
class PlanarMotion:
    """``a_from_b`` between two downward frames with its covariance and support."""

    a_from_b: Pose2
    covariance: FloatArray
    inliers: int
    inlier_ratio: float
    spread: float
    rms_m: float
    #: ``log(altitude_b / altitude_a)`` as the image sees it: the scale of the similarity
    #: between the two views of the ground (its inliers' spread in ``a`` over that in
    #: ``b``), and its 1-sigma; NaN where not measured
    log_zoom: float = math.nan
    log_zoom_sigma: float = math.nan


def image_zoom(points_a: FloatArray, points_b: FloatArray) -> tuple[float, float]:
    """``(log s, sigma)`` of the scale ``s`` of the similarity ``points_a ~ s R points_b + t``
    between two views of a plane parallel to the image (pixels, undistorted).

    A nadir camera sees the ground at ``f / altitude`` pixels per metre, so between two
    views ``s`` is the ratio of their altitudes, whatever the altimeter says. ``s`` is the
    ratio of the two point sets' RMS spreads about their centroids: the pixel noise
    inflates both alike, where a least-squares fit of one onto the other is pulled
    towards 0 by the noise of the other (by ``sigma_px^2 / spread^2``: campus seed 0,
    304 frame pairs, mean error -9.2e-5 per pair against -4.0e-5). ``sigma`` comes from
    the residuals after the rotation: ``rms / (spread sqrt n)`` (normalised errors against
    the truth: median absolute 0.69-0.73, 0.67 expected).
    """
    a0 = points_a - points_a.mean(axis=0)
    b0 = points_b - points_b.mean(axis=0)
    sa, sb = float(np.sum(a0 * a0)), float(np.sum(b0 * b0))
    n = points_a.shape[0]
    if n < 3 or sa <= 0.0 or sb <= 0.0:
        return math.nan, math.nan
    s = math.sqrt(sa / sb)
    th = math.atan2(
        float(np.sum(b0[:, 0] * a0[:, 1] - b0[:, 1] * a0[:, 0])), float(np.sum(b0 * a0))
    )
    c, si = math.cos(th), math.sin(th)
    res = a0 - s * (b0 @ np.array([[c, si], [-si, c]]))
    rms = math.sqrt(float(np.sum(res * res)) / (2 * n))
    spread = math.sqrt(sb / n)
    return math.log(s), max(rms / (spread * math.sqrt(n)), 1e-6)


def planar_motion(
    features_a: Features,
    altitude_a: float,
    features_b: Features,
    altitude_b: float,
    camera: CameraModel,
    config: CameraConfig | None = None,
) -> PlanarMotion | None:
    """Planar motion between two downward frames, or ``None`` (too little support)."""
    cfg = config or CameraConfig()
    ac = cfg.aerial
    m = match(features_a, features_b, cfg)
    if len(m) < max(ac.min_inliers, 8):
        return None
    f = 0.5 * (camera.fx + camera.fy)
    na = undistort_points(features_a.keypoints[m.pairs[:, 0]], camera) * f
    nb = undistort_points(features_b.keypoints[m.pairs[:, 1]], camera) * f
    try:
        hom, mask = cv2.findHomography(
            nb, na, cv2.RANSAC, ac.ransac_px, maxIters=2000, confidence=0.999
        )
    except cv2.error:  # degenerate input can trip OpenCV's internal assertions
        return None
    if hom is None or mask is None:
        return None
    inl = np.asarray(mask).reshape(-1) > 0
    count = int(inl.sum())
    if count < ac.min_inliers:
        return None
    ga = ground_points(features_a.keypoints[m.pairs[inl, 0]], camera, altitude_a)
    gb = ground_points(features_b.keypoints[m.pairs[inl, 1]], camera, altitude_b)
    ok = np.all(np.isfinite(ga), axis=1) & np.all(np.isfinite(gb), axis=1)
    if int(ok.sum()) < ac.min_inliers:
        return None
    pose, cov, rms = rigid_fit(ga[ok], gb[ok])
    cov = cov + np.diag([ac.min_sigma_xy**2, ac.min_sigma_xy**2, ac.min_sigma_theta**2])
    spread = inlier_spread(features_b.keypoints[m.pairs[inl, 1]], features_b.image_size)
    log_zoom, zoom_sigma = image_zoom(na[inl], nb[inl])
    return PlanarMotion(pose, cov, count, count / len(m), spread, rms, log_zoom, zoom_sigma)


@dataclass(frozen=True, slots=True)
class _Keyframe:
    stamp: int
    features: Features
    altitude: float


class AerialOdometry:
    """Downward-camera odometry: ``process(frame, altitude_m) -> RelativePoseMeasurement | None``.

    The measurement is ``a_from_b`` from the previous accepted frame (``stamp_a``) to this
    one (``stamp_b``). Bad frames (blank, wrong size, out of order, bad altitude) are
    logged and skipped; a frame pair without enough support returns ``None`` and the new
    frame becomes the reference. Loop closures found on the way are collected and
    returned by :meth:`take_loop_closures`. :attr:`pose` is the dead-reckoned
    ``odom_from_robot``.
    """

    def __init__(
        self,
        camera: CameraModel,
        config: CameraConfig | None = None,
        vocabulary: Vocabulary | None = None,
        loop_closure: bool = True,
        warn: bool = True,
    ) -> None:
        self.camera = camera
        #: log lost tracking (False: a second pass over a stream already reported)
        self.warn = warn
        self.config = config or CameraConfig()
        self.pose = Pose2.identity()
        self._prev: _Keyframe | None = None
        self._last_stamp: int | None = None
        self._since_keyframe = math.inf
        self._keyframes: dict[int, _Keyframe] = {}
        self._keyframe_pose: dict[int, Pose2] = {}
        self._database = KeyframeDatabase(self.config.loop, vocabulary) if loop_closure else None
        self._loops: list[RelativePoseMeasurement] = []
        #: the motion behind the last measurement :meth:`process` returned (None when it
        #: returned none): its zoom, support and residuals
        self.last_motion: PlanarMotion | None = None

    def take_loop_closures(self) -> list[RelativePoseMeasurement]:
        """Loop closures ``keyframe_from_frame`` found since the last call."""
        out, self._loops = self._loops, []
        return out

    def process(self, frame: CameraFrame, altitude_m: float) -> RelativePoseMeasurement | None:
        stamp = int(frame.stamp)
        cam, cfg = self.camera, self.config
        self.last_motion = None
        grey = frame_grey(frame, self._last_stamp, cam, cfg, "aerial")
        if grey is None:
            return None
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            log.warning("aerial frame at %d ns skipped: altitude %r m", stamp, altitude_m)
            return None
        self._last_stamp = stamp
        feats = _detect_grey(grey, cfg)
        current = _Keyframe(stamp, feats, float(altitude_m))
        prev, self._prev = self._prev, current
        result: RelativePoseMeasurement | None = None
        if prev is not None:
            motion = planar_motion(prev.features, prev.altitude, feats, altitude_m, cam, cfg)
            if motion is None:
                if self.warn:
                    log.warning("aerial odometry: no motion estimate for frame at %d ns", stamp)
                # tracking lost: the new frame starts a fresh keyframe (relocalisation)
                self._since_keyframe = math.inf
            else:
                result = RelativePoseMeasurement(
                    prev.stamp, stamp, motion.a_from_b, motion.covariance, motion.inlier_ratio
                )
                self.last_motion = motion
                self.pose = self.pose @ motion.a_from_b
                self._since_keyframe += math.hypot(motion.a_from_b.x, motion.a_from_b.y)
        if self._database is not None and self._since_keyframe >= cfg.aerial.keyframe_spacing_m:
            self._close_loops(current)
            self._database.add(stamp, feats)
            self._keyframes[stamp] = current
            self._keyframe_pose[stamp] = self.pose
            self._since_keyframe = 0.0
        return result

    def _close_loops(self, current: _Keyframe) -> None:
        assert self._database is not None
        cfg = self.config
        for cand in self._database.query(current.features):
            kf = self._keyframes[cand.keyframe_id]
            motion = planar_motion(
                kf.features, kf.altitude, current.features, current.altitude, self.camera, cfg
            )
            if (
                motion is None
                or motion.inliers < cfg.loop.min_inliers
                or motion.inlier_ratio < cfg.loop.min_inlier_ratio
                or motion.spread < cfg.loop.min_spread
            ):
                continue
            log.info("aerial loop: %d ~ %d (%d inliers)", current.stamp, kf.stamp, motion.inliers)
            self._loops.append(
                RelativePoseMeasurement(
                    kf.stamp, current.stamp, motion.a_from_b, motion.covariance, motion.inlier_ratio
                )
            )


class Orthomosaic:
    """A world-frame colour raster accumulated from downward frames (mean of the samples).

    Cell ``(row, col)`` follows :class:`~semslam.core.grid.GridSpec` (row 0 = minimum y).
    """

    def __init__(self, grid: GridSpec) -> None:
        self.grid = grid
        self._sum = np.zeros((grid.rows, grid.cols, 3), np.float32)
        self._count = np.zeros((grid.rows, grid.cols), np.float32)

    def add(
        self,
        frame: CameraFrame,
        camera: CameraModel,
        world_from_robot: Pose2,
        altitude_m: float,
        margin_px: int = 2,
    ) -> int:
        """Project one frame onto the ground; returns the number of cells it touched."""
        img = np.asarray(frame.image)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.shape[:2] != (camera.height, camera.width) or not (
            math.isfinite(altitude_m) and altitude_m > 0
        ):
            log.warning("orthomosaic: frame at %d ns skipped (size or altitude)", frame.stamp)
            return 0
        w, h = camera.width, camera.height
        corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
        ground = ground_points(corners, camera, altitude_m)
        if not np.all(np.isfinite(ground)):
            return 0
        world = world_from_robot.transform_points(ground)
        g = self.grid
        c0 = max(0, math.floor((world[:, 0].min() - g.origin_x) / g.resolution))
        c1 = min(g.cols, math.ceil((world[:, 0].max() - g.origin_x) / g.resolution) + 1)
        r0 = max(0, math.floor((world[:, 1].min() - g.origin_y) / g.resolution))
        r1 = min(g.rows, math.ceil((world[:, 1].max() - g.origin_y) / g.resolution) + 1)
        if c0 >= c1 or r0 >= r1:
            return 0
        # cell (j, i) of the window -> pixel: a homography through the ground plane
        world_from_cell = np.array(
            [
                [g.resolution, 0.0, g.origin_x + (c0 + 0.5) * g.resolution],
                [0.0, g.resolution, g.origin_y + (r0 + 0.5) * g.resolution],
                [0.0, 0.0, 1.0],
            ]
        )
        robot_from_world = world_from_robot.inverse().as_matrix()
        cam_from_robot = np.linalg.inv(camera.robot_from_camera)
        ground_to_cam = cam_from_robot[:3, :3] @ np.diag([1.0, 1.0, -altitude_m])
        ground_to_cam[:, 2] += cam_from_robot[:3, 3]
        pixel_from_cell = camera.K @ ground_to_cam @ robot_from_world @ world_from_cell
        if np.any(camera.distortion != 0):
            img = np.asarray(cv2.undistort(img, camera.K, camera.distortion), np.uint8)
        size = (c1 - c0, r1 - r0)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        sampled = cv2.warpPerspective(img, pixel_from_cell, size, flags=flags)
        valid = np.zeros((h, w), np.uint8)
        valid[margin_px : h - margin_px, margin_px : w - margin_px] = 1
        mask = (
            cv2.warpPerspective(
                valid, pixel_from_cell, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
            )
            > 0
        )
        self._sum[r0:r1, c0:c1][mask] += sampled[mask].astype(np.float32)
        self._count[r0:r1, c0:c1][mask] += 1.0
        return int(mask.sum())

    @property
    def coverage(self) -> NDArray[np.bool_]:
        return self._count > 0

    def image(self) -> NDArray[np.uint8]:
        """``(rows, cols, 3)`` uint8 mean colour; uncovered cells are 0."""
        out = self._sum / np.maximum(self._count, 1.0)[:, :, None]
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
