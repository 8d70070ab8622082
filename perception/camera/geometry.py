"""Camera geometry: undistortion, bearings, relative pose, stereo, bearing triangulation.

Conventions: pixels are ``(u, v)``; camera frames are OpenCV's (z forward, x right,
y down); :class:`RelativePose` is ``b_from_a`` (``x_b = R x_a + t``) as OpenCV's
``recoverPose`` returns it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.camera.orb import Features, Matches, detect, grey_image, match
from perception.config import CameraConfig
from perception.errors import PerceptionError
from semslam.core.checks import as_array, check_shape
from semslam.core.records import CameraModel
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)

#: iterative undistortion to 1e-10 (the default 5 iterations leave ~1e-5 at EuRoC's distortion)
_UNDISTORT_CRITERIA = (3, 40, 1e-10)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


class GeometryError(PerceptionError):
    """Too few or degenerate correspondences for a geometric estimate."""


def undistort_points(pixels: ArrayLike, camera: CameraModel) -> FloatArray:
    """``(N, 2)`` distorted pixels -> ``(N, 2)`` normalised image coordinates ``(x/z, y/z)``."""
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    out = cv2.undistortPoints(
        p.reshape(-1, 1, 2), camera.K, camera.distortion, criteria=_UNDISTORT_CRITERIA
    )
    return np.asarray(out, np.float64).reshape(-1, 2)


def pixel_rays(pixels: ArrayLike, camera: CameraModel, frame: str = "robot") -> FloatArray:
    """Unit rays ``(N, 3)`` through ``pixels`` in the ``"camera"`` or ``"robot"`` frame."""
    n = undistort_points(pixels, camera)
    rays = np.column_stack([n, np.ones(n.shape[0])])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if frame == "camera":
        return rays
    if frame != "robot":
        raise ValueError(f"frame must be 'camera' or 'robot', got {frame!r}")
    return rays @ camera.robot_from_camera[:3, :3].T


def robot_bearings(pixels: ArrayLike, camera: CameraModel) -> tuple[FloatArray, FloatArray]:
    """Azimuth (wrapped) and elevation (radians) of the pixel rays in the robot frame."""
    r = pixel_rays(pixels, camera, "robot")
    azimuth = wrap_angle(np.arctan2(r[:, 1], r[:, 0]))
    elevation = np.arctan2(r[:, 2], np.hypot(r[:, 0], r[:, 1]))
    return azimuth, elevation


def rotation_angle(rotation: ArrayLike) -> float:
    """The angle (radians, >= 0) of a 3x3 rotation matrix."""
    r = np.asarray(rotation, dtype=np.float64)
    c = (np.trace(r) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, c))))


@dataclass(frozen=True, slots=True)
class RelativePose:
    """Camera motion ``b_from_a`` from an essential matrix: ``x_b = rotation @ x_a + t``.

    ``translation`` is a unit vector (monocular scale is unknown); ``inliers`` counts the
    RANSAC inliers that pass the cheirality check; ``matches`` are those inlier matches.
    """

    rotation: FloatArray
    translation: FloatArray
    inliers: int
    matches: Matches
    #: ratio-tested matches the RANSAC started from
    candidates: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", as_array(self.rotation, (3, 3), "rotation"))
        t = as_array(self.translation, (3,), "translation")
        object.__setattr__(self, "translation", t)

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.candidates if self.candidates else 0.0

    def a_from_b(self) -> FloatArray:
        """4x4 pose of camera ``b`` in camera ``a`` (unit-length translation)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = -self.rotation.T @ self.translation
        return m


def relative_pose_from_features(
    features_a: Features,
    features_b: Features,
    camera: CameraModel,
    config: CameraConfig | None = None,
    camera_b: CameraModel | None = None,
    matches: Matches | None = None,
    pixels_b: FloatArray | None = None,
) -> RelativePose:
    """Essential-matrix RANSAC + cheirality on matched features (see :func:`estimate_relative_pose`).

    ``pixels_b`` optionally replaces the matched keypoints of ``b`` (one row per match,
    e.g. sub-pixel refined by :func:`refine_matches`).
    """
    cfg = config or CameraConfig()
    cam_b = camera_b or camera
    m = matches if matches is not None else match(features_a, features_b, cfg)
    if len(m) < max(5, cfg.min_inliers):
        raise GeometryError(f"relative pose: {len(m)} matches, need {max(5, cfg.min_inliers)}")
    pa = undistort_points(features_a.keypoints[m.pairs[:, 0]], camera)
    kb = features_b.keypoints[m.pairs[:, 1]] if pixels_b is None else pixels_b
    pb = undistort_points(kb, cam_b)
    focal = 0.25 * (camera.fx + camera.fy + cam_b.fx + cam_b.fy)
    eye = np.eye(3)
    try:
        essential, mask = cv2.findEssentialMat(
            pa, pb, eye, cv2.USAC_ACCURATE, cfg.ransac_confidence, cfg.ransac_px / focal
        )
    except cv2.error as err:  # degenerate input can trip OpenCV's internal assertions
        raise GeometryError(
            f"relative pose: essential matrix estimation failed ({err.msg})"
        ) from err
    if essential is None or mask is None or essential.shape != (3, 3):
        # Several solutions come stacked (3k x 3); the first is RANSAC's best.
        if essential is not None and essential.shape[0] >= 3 and essential.shape[1] == 3:
            essential = essential[:3]
        else:
            raise GeometryError("relative pose: essential matrix estimation failed")
    count, rotation, t, pose_mask = cv2.recoverPose(essential, pa, pb, eye, mask=mask.copy())
    inlier = np.asarray(pose_mask).reshape(-1) > 0
    if int(count) < cfg.min_inliers:
        raise GeometryError(
            f"relative pose: {int(count)} inliers after RANSAC, need {cfg.min_inliers}"
        )
    t = np.asarray(t, np.float64).reshape(3)
    t = t / max(float(np.linalg.norm(t)), 1e-12)
    return RelativePose(
        np.asarray(rotation, np.float64), t, int(inlier.sum()), m.subset(inlier), len(m)
    )


def estimate_relative_pose(
    image_a: NDArray[Any],
    image_b: NDArray[Any],
    camera: CameraModel,
    config: CameraConfig | None = None,
    camera_b: CameraModel | None = None,
    refine: bool = True,
) -> RelativePose:
    """Relative camera motion between two images: ORB, matching, essential-matrix RANSAC.

    With ``refine`` the matched keypoints of ``image_b`` are refined to sub-pixel accuracy
    (:func:`refine_matches`) before the RANSAC.

    ``camera_b`` (default: ``camera``) is the model of the second image, e.g. the right
    camera of a stereo pair. Raises :class:`GeometryError` with too few inliers and
    :class:`~perception.camera.orb.ImageError` for unusable images.
    """
    cfg = config or CameraConfig()
    grey_a = grey_image(image_a, cfg)
    grey_b = grey_image(image_b, cfg)
    fa = detect(grey_a, cfg)
    fb = detect(grey_b, cfg)
    m = match(fa, fb, cfg)
    if not refine:
        return relative_pose_from_features(fa, fb, camera, cfg, camera_b, m)
    m, pixels_b = refine_matches(grey_a, grey_b, fa, fb, m)
    return relative_pose_from_features(fa, fb, camera, cfg, camera_b, m, pixels_b)


def refine_matches(
    grey_a: NDArray[np.uint8],
    grey_b: NDArray[np.uint8],
    features_a: Features,
    features_b: Features,
    matches: Matches,
    window_px: int = 21,
    max_shift_px: float = 2.0,
) -> tuple[Matches, FloatArray]:
    """Sub-pixel positions in ``b`` of matched ORB keypoints (Lucas-Kanade from the match).

    ORB keypoints are localised to about a pixel at their pyramid level; the epipolar
    geometry of a short baseline needs better. Returns the matches that refined within
    ``max_shift_px`` of their ORB position and their refined ``(K, 2)`` pixels in ``b``.
    """
    if len(matches) == 0:
        return matches, np.zeros((0, 2))
    ka = features_a.keypoints[matches.pairs[:, 0]].astype(np.float32).reshape(-1, 1, 2)
    kb = features_b.keypoints[matches.pairs[:, 1]].astype(np.float32).reshape(-1, 1, 2)
    refined, status, _err = cv2.calcOpticalFlowPyrLK(
        grey_a,
        grey_b,
        ka,
        kb.copy(),
        winSize=(window_px, window_px),
        maxLevel=1,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
    )
    refined = np.asarray(refined, np.float64).reshape(-1, 2)
    ok = (np.asarray(status).reshape(-1) == 1) & (
        np.linalg.norm(refined - kb.reshape(-1, 2), axis=1) < max_shift_px
    )
    return matches.subset(ok), refined[ok]


def b_from_a_extrinsics(camera_a: CameraModel, camera_b: CameraModel) -> FloatArray:
    """4x4 ``cam_b_from_cam_a`` from the two ``robot_from_camera`` extrinsics."""
    return np.linalg.inv(camera_b.robot_from_camera) @ camera_a.robot_from_camera


@dataclass(frozen=True, slots=True)
class StereoMatches:
    """Rectified stereo correspondences of a left/right pair.

    ``left`` / ``right`` are rectified pixel coordinates; ``disparity = left_u - right_u``;
    ``points`` are the triangulated 3-D points in the (unrectified) left camera frame;
    ``pairs`` index the left and right :class:`Features`.
    """

    pairs: NDArray[np.int64]
    left: FloatArray
    right: FloatArray
    disparity: FloatArray
    points: FloatArray
    baseline: float

    def __len__(self) -> int:
        return int(self.pairs.shape[0])


def stereo_match(
    image_left: NDArray[Any],
    image_right: NDArray[Any],
    camera_left: CameraModel,
    camera_right: CameraModel,
    config: CameraConfig | None = None,
    max_row_error_px: float = 1.5,
    min_disparity_px: float = 0.5,
) -> StereoMatches:
    """ORB stereo matching on the rectified pair given by the calibrated extrinsics.

    Matches must lie on the same rectified row (within ``max_row_error_px``) with a
    positive disparity; depth is ``f * baseline / disparity``.
    """
    cfg = config or CameraConfig()
    grey_l = grey_image(image_left, cfg)
    grey_r = grey_image(image_right, cfg)
    fl = detect(grey_l, cfg)
    fr = detect(grey_r, cfg)
    right_from_left = b_from_a_extrinsics(camera_left, camera_right)
    size = (camera_left.width, camera_left.height)
    r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(
        camera_left.K,
        camera_left.distortion,
        camera_right.K,
        camera_right.distortion,
        size,
        right_from_left[:3, :3].copy(),
        right_from_left[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    m, right_px = refine_matches(grey_l, grey_r, fl, fr, match(fl, fr, cfg))
    if len(m) == 0:
        raise GeometryError("stereo: no matches")
    ul = cv2.undistortPoints(
        fl.keypoints[m.pairs[:, 0]].reshape(-1, 1, 2),
        camera_left.K,
        camera_left.distortion,
        R=r1,
        P=p1,
        criteria=_UNDISTORT_CRITERIA,
    ).reshape(-1, 2)
    ur = cv2.undistortPoints(
        right_px.reshape(-1, 1, 2),
        camera_right.K,
        camera_right.distortion,
        R=r2,
        P=p2,
        criteria=_UNDISTORT_CRITERIA,
    ).reshape(-1, 2)
    disparity = ul[:, 0] - ur[:, 0]
    ok = (np.abs(ul[:, 1] - ur[:, 1]) <= max_row_error_px) & (disparity >= min_disparity_px)
    f = float(p1[0, 0])
    baseline = float(-p2[0, 3] / p2[0, 0])
    if baseline <= 0:
        raise GeometryError(f"stereo: the right camera is not to the right (baseline {baseline})")
    d = disparity[ok]
    z = f * baseline / d
    rect = np.column_stack(
        [(ul[ok, 0] - p1[0, 2]) * z / f, (ul[ok, 1] - p1[1, 2]) * z / float(p1[1, 1]), z]
    )
    points = rect @ np.asarray(r1)  # rectified -> left camera frame: R1^T x
    return StereoMatches(m.pairs[ok], ul[ok], ur[ok], d, points, baseline)


def triangulate_bearings(
    poses: ArrayLike, bearings: ArrayLike, sigma: float = 0.01, iterations: int = 10
) -> tuple[FloatArray, FloatArray]:
    """Planar point from bearings seen at several poses: ``xy (2,)`` and its 2x2 covariance.

    ``poses`` are ``(K, 3)`` ``world_from_robot`` rows; ``bearings`` ``(K,)`` robot-frame
    azimuths with 1-sigma ``sigma`` (radians). Linear least squares on the ray normals,
    then Gauss-Newton on the wrapped bearing residuals. Raises :class:`GeometryError`
    for fewer than two rays or (near-)parallel rays.
    """
    p = np.asarray(poses, dtype=np.float64)
    check_shape(p, (None, 3), "poses")
    b = np.asarray(bearings, dtype=np.float64).reshape(-1)
    if b.shape[0] != p.shape[0]:
        raise GeometryError(f"triangulate: {p.shape[0]} poses but {b.shape[0]} bearings")
    if p.shape[0] < 2:
        raise GeometryError(f"triangulate: need at least 2 rays, got {p.shape[0]}")
    phi = p[:, 2] + b
    normals = np.column_stack([-np.sin(phi), np.cos(phi)])
    rhs = np.sum(normals * p[:, :2], axis=1)
    ata = normals.T @ normals
    if np.linalg.cond(ata) > 1e8:
        raise GeometryError("triangulate: the rays are parallel")
    xy = np.linalg.solve(ata, normals.T @ rhs)
    info = np.eye(2)
    for _ in range(iterations):
        d = xy[None, :] - p[:, :2]
        r2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
        res = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - phi)
        jac = np.column_stack([-d[:, 1] / r2, d[:, 0] / r2])
        info = jac.T @ jac / sigma**2
        if np.linalg.cond(info) > 1e12:
            raise GeometryError("triangulate: degenerate geometry")
        step = np.linalg.solve(info, -(jac.T @ res) / sigma**2)
        xy = xy + step
        if float(np.linalg.norm(step)) < 1e-9:
            break
    # A point behind every ray is not a solution of the bearing problem.
    d = xy[None, :] - p[:, :2]
    ahead = np.sum(d * np.column_stack([np.cos(phi), np.sin(phi)]), axis=1) > 0
    if not np.all(ahead):
        raise GeometryError("triangulate: the rays do not meet in front of the cameras")
    d = xy[None, :] - p[:, :2]
    r2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    jac = np.column_stack([-d[:, 1] / r2, d[:, 0] / r2])
    info = jac.T @ jac / sigma**2
    return xy, np.linalg.inv(info)
