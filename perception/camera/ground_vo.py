"""Ground-plane visual odometry of the ground robot's forward camera.

The camera sits at a known height with known extrinsics (``CameraModel.robot_from_camera``)
and its lower rows see the ground. A ground pixel back-projected onto the plane ``z = 0``
of the level robot frame (:func:`~perception.camera.aerial_vo.ground_points` at altitude
0) is a *metric* point, so features matched between two frames give the planar motion
``a_from_b`` (x, y, yaw) with its true scale: a distance measurement independent of the
wheels.

Between two frames:

1. ORB features are detected in the pixels whose ground point lies within
   ``ground_vo.max_range_m`` of the robot (so below the horizon with a margin), with the
   odometry's own feature budget and a low FAST threshold (``ground_vo.orb_features``,
   ``orb_fast_threshold``: ground texture has little contrast; with the tracker's
   whole-image features a third of the frame pairs had too few), then matched (ratio
   test, mutual check).
2. RANSAC over two-point rigid fits of the ground points, scored by the reprojection
   into the second image (``ransac_px``): points on walls, trunks or anything else above
   the ground do not move like the ground and drop out.
3. Refinement (``refine_passes``): the second image is warped into the first through the
   ground-plane homography of the current estimate, so a ground patch looks the same in
   both, and Lucas-Kanade tracks the first image's keypoints into the warped image. A
   plain Lucas-Kanade between the two views is biased by the perspective change of the
   patch (the forward motion magnifies its lower rows more than its upper ones: a 3-4 %
   scale error on the simulator's ground at 2-3 m).
4. Gauss-Newton on the reprojection errors in the second image (pixel errors grow
   range-squared on the ground, so near points weigh most, as they should), the inliers
   re-selected with ``refine_px``; covariance ``(sigma_scale s)^2 (J^T J)^-1`` from the
   residual variance ``s^2``, floored.

Failure (``None``): too few matches or inliers, a degenerate inlier spread in the image,
a singular fit. Bad frames (blank, wrong size, out of order) are logged and skipped by
:class:`GroundOdometry`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera.aerial_vo import PlanarMotion, ground_points
from perception.camera.geometry import undistort_points
from perception.camera.loop import inlier_spread
from perception.camera.orb import Features, _detect_grey, frame_grey, match
from perception.config import CameraConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)

#: Lucas-Kanade stopping rule (iterations, pixels) and pyramid levels after the warp
_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
_LK_LEVELS = 1


def ground_homography(camera: CameraModel) -> FloatArray:
    """``pixel ~ H [x, y, 1]``: robot-frame ground points (``z = 0``) to undistorted pixels."""
    cam_from_robot = np.linalg.inv(np.asarray(camera.robot_from_camera, np.float64))
    cols = np.column_stack([cam_from_robot[:3, 0], cam_from_robot[:3, 1], cam_from_robot[:3, 3]])
    return np.asarray(camera.K, np.float64) @ cols


def ground_mask(camera: CameraModel, max_range_m: float) -> NDArray[np.uint8]:
    """``(H, W)`` uint8 mask (255) of the pixels whose ray meets the ground within
    ``max_range_m`` of the robot origin."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    g = ground_points(np.column_stack([u.ravel(), v.ravel()]).astype(np.float64), camera, 0.0)
    reach = np.hypot(g[:, 0], g[:, 1])
    ok = np.isfinite(reach) & (reach <= max_range_m)
    return np.where(ok, 255, 0).astype(np.uint8).reshape(camera.height, camera.width)


@dataclass(frozen=True, slots=True)
class GroundView:
    """What the odometry keeps of one frame: the (undistorted) grey image, its ground
    features, their undistorted pixels and their robot-frame ground points."""

    stamp: int
    grey: NDArray[np.uint8]
    features: Features
    pixels: FloatArray
    ground: FloatArray

    @classmethod
    def build(
        cls,
        stamp: int,
        grey: NDArray[np.uint8],
        camera: CameraModel,
        config: CameraConfig | None = None,
        mask: NDArray[np.uint8] | None = None,
    ) -> GroundView:
        """The ground features of ``grey`` (``mask``: :func:`ground_mask`, computed when
        not given) and their ground points."""
        full = config or CameraConfig()
        cfg = full.ground_vo
        if mask is None:
            mask = ground_mask(camera, cfg.max_range_m)
        detector = replace(
            full, orb_features=cfg.orb_features, orb_fast_threshold=cfg.orb_fast_threshold
        )
        features = _detect_grey(grey, detector, mask)
        distorted = bool(np.any(np.asarray(camera.distortion) != 0))
        if len(features):
            pixels = features.keypoints
            if distorted:
                pixels = undistort_points(pixels, camera) @ np.asarray(camera.K)[:2, :2].T
                pixels = pixels + np.asarray(camera.K)[:2, 2]
            ground = ground_points(features.keypoints, camera, 0.0)
            reach = np.hypot(ground[:, 0], ground[:, 1])
            keep = np.flatnonzero(np.isfinite(reach) & (reach <= cfg.max_range_m))
        else:
            pixels = ground = np.zeros((0, 2))
            keep = np.zeros(0, np.int64)
        if distorted:
            grey = np.asarray(cv2.undistort(grey, camera.K, camera.distortion), np.uint8)
        return cls(int(stamp), grey, features.subset(keep), pixels[keep], ground[keep])

    def __len__(self) -> int:
        return len(self.features)


def _project(hom: FloatArray, points: FloatArray) -> FloatArray:
    h = points @ hom[:, :2].T + hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :2] / h[:, 2:3]


def _two_point_fits(pa: FloatArray, pb: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``b_from_a`` (``(K,)`` angles, ``(K, 2)`` translations) from point pairs
    ``pa[:, 0:2] -> pb[:, 0:2]`` and ``pa[:, 2:4] -> pb[:, 2:4]`` (``(K, 4)`` each)."""
    da = pa[:, 2:4] - pa[:, 0:2]
    db = pb[:, 2:4] - pb[:, 0:2]
    theta = np.arctan2(da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0], np.sum(da * db, axis=1))
    c, s = np.cos(theta), np.sin(theta)
    ma = 0.5 * (pa[:, 0:2] + pa[:, 2:4])
    mb = 0.5 * (pb[:, 0:2] + pb[:, 2:4])
    t = mb - np.column_stack([c * ma[:, 0] - s * ma[:, 1], s * ma[:, 0] + c * ma[:, 1]])
    return theta, t


def _reprojection(
    hom: FloatArray, theta: float, t: FloatArray, ground_a: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Pixels in ``b`` of the ground points of ``a`` under ``b_from_a = (t, theta)``, and
    their ``(N, 2, 3)`` Jacobian with respect to ``(tx, ty, theta)``."""
    c, s = math.cos(theta), math.sin(theta)
    rg = np.column_stack(
        [c * ground_a[:, 0] - s * ground_a[:, 1], s * ground_a[:, 0] + c * ground_a[:, 1]]
    )
    q = rg + t
    h = q @ hom[:, :2].T + hom[:, 2]
    z = h[:, 2:3]
    pix = h[:, :2] / z
    # d pix / d q (N, 2, 2): (A[i, j] z - h_i A[2, j]) / z^2
    dpdq = (hom[None, :2, :2] * z[:, :, None] - h[:, :2, None] * hom[None, 2:3, :2]) / (
        z[:, :, None] ** 2
    )
    dq = np.zeros((ground_a.shape[0], 2, 3))
    dq[:, 0, 0] = 1.0
    dq[:, 1, 1] = 1.0
    dq[:, 0, 2] = -rg[:, 1]
    dq[:, 1, 2] = rg[:, 0]
    return pix, np.einsum("nij,njk->nik", dpdq, dq)


def _gauss_newton(
    hom: FloatArray,
    ground_a: FloatArray,
    pixels_b: FloatArray,
    theta: float,
    t: FloatArray,
    iterations: int = 5,
) -> tuple[float, FloatArray, FloatArray, FloatArray]:
    """Least-squares ``b_from_a`` on the reprojection errors: ``(theta, t, residuals (N, 2),
    J^T J)``."""
    jtj = np.zeros((3, 3))
    for _ in range(iterations):
        pix, jac = _reprojection(hom, theta, t, ground_a)
        r = (pixels_b - pix).reshape(-1)
        j = jac.reshape(-1, 3)
        jtj = j.T @ j
        step = np.linalg.solve(jtj, j.T @ r)
        t = t + step[:2]
        theta += float(step[2])
        if float(np.max(np.abs(step))) < 1e-9:
            break
    pix, jac = _reprojection(hom, theta, t, ground_a)
    j = jac.reshape(-1, 3)
    return theta, t, pixels_b - pix, j.T @ j


def _refit_within(
    hom: FloatArray,
    ground_a: FloatArray,
    tracked: FloatArray,
    ok: NDArray[np.bool_],
    theta: float,
    t: FloatArray,
    gates_px: tuple[float, ...],
    min_inliers: int,
) -> tuple[float, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]] | None:
    """For each gate in turn, the tracked points (``ok``) within it of the current fit
    ``(theta, t)`` refitted by :func:`_gauss_newton`: ``(theta, t, residuals, J^T J,
    inliers)`` of the last, or None when a gate keeps fewer than ``min_inliers``."""
    res: FloatArray = np.zeros((0, 2))
    jtj: FloatArray = np.zeros((3, 3))
    keep = np.zeros(ok.shape, bool)
    for gate in gates_px:
        pix, _ = _reprojection(hom, theta, t, ground_a)
        keep = ok & (np.hypot(*(tracked - pix).T) < gate)
        if int(keep.sum()) < min_inliers:
            return None
        theta, t, res, jtj = _gauss_newton(hom, ground_a[keep], tracked[keep], theta, t)
    return theta, t, res, jtj, keep


def _track_warped(
    view_a: GroundView,
    view_b: GroundView,
    hom: FloatArray,
    a_from_b: Pose2,
    points_a: FloatArray,
    window: int,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``points_a`` (pixels of ``a``) tracked into ``b``: ``b`` warped into ``a`` through
    the ground homography of ``a_from_b``, then Lucas-Kanade from ``a`` into the warped
    image. Only the rows the points need are warped. Returns pixels of ``b`` and a mask."""
    h_img, w_img = view_a.grey.shape[:2]
    r0 = max(0, math.floor(points_a[:, 1].min()) - window - 4)
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -r0], [0.0, 0.0, 1.0]])
    # pixel of b -> pixel of a: H M(a_from_b) H^-1
    b_to_a = hom @ a_from_b.as_matrix() @ np.linalg.inv(hom)
    warped = cv2.warpPerspective(
        view_b.grey, shift @ b_to_a, (w_img, h_img - r0), flags=cv2.INTER_LINEAR
    )
    start = (points_a - np.array([0.0, r0])).astype(np.float32).reshape(-1, 1, 2)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        np.ascontiguousarray(view_a.grey[r0:]),
        warped,
        start,
        start.copy(),
        winSize=(window, window),
        maxLevel=_LK_LEVELS,
        criteria=_LK_CRITERIA,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    in_a = np.asarray(tracked, np.float64).reshape(-1, 2) + np.array([0.0, r0])
    ok = np.asarray(status).reshape(-1) > 0
    back = _project(np.linalg.inv(b_to_a), in_a)  # warped pixel (in a) -> pixel of b
    ok &= np.all(np.isfinite(back), axis=1)
    return back, ok


def ground_motion(
    view_a: GroundView,
    view_b: GroundView,
    camera: CameraModel,
    config: CameraConfig | None = None,
    seed: int = 0,
) -> PlanarMotion | None:
    """The robot's planar motion ``a_from_b`` between two ground views, or ``None``."""
    cfg = config or CameraConfig()
    gc = cfg.ground_vo
    if len(view_a) < gc.min_inliers or len(view_b) < gc.min_inliers:
        return None
    m = match(view_a.features, view_b.features, cfg)
    n = len(m)
    if n < gc.min_inliers:
        return None
    hom = ground_homography(camera)
    ga = view_a.ground[m.pairs[:, 0]]
    gb = view_b.ground[m.pairs[:, 1]]
    pix_b = view_b.pixels[m.pairs[:, 1]]
    # RANSAC: two-point rigid fits b_from_a, scored by the reprojection into b
    rng = np.random.default_rng(seed)
    k = gc.ransac_iterations
    first = rng.integers(0, n, k)
    second = (first + rng.integers(1, n, k)) % n
    theta, t = _two_point_fits(
        np.column_stack([ga[first], ga[second]]), np.column_stack([gb[first], gb[second]])
    )
    c, s = np.cos(theta), np.sin(theta)
    q = np.stack(
        [
            c[:, None] * ga[None, :, 0] - s[:, None] * ga[None, :, 1] + t[:, 0:1],
            s[:, None] * ga[None, :, 0] + c[:, None] * ga[None, :, 1] + t[:, 1:2],
        ],
        axis=2,
    )  # (K, N, 2)
    h = q @ hom[:, :2].T + hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.hypot(h[..., 0] / h[..., 2] - pix_b[:, 0], h[..., 1] / h[..., 2] - pix_b[:, 1])
    score = np.sum(np.where(np.isfinite(err), err < gc.ransac_px, False), axis=1)
    best = int(np.argmax(score))
    inl = np.isfinite(err[best]) & (err[best] < gc.ransac_px)
    if int(inl.sum()) < gc.min_inliers:
        return None
    try:
        th, tt, res, jtj = _gauss_newton(hom, ga[inl], pix_b[inl], float(theta[best]), t[best])
        pts_a = view_a.pixels[m.pairs[inl, 0]]
        gnd_a = ga[inl]
        target = pix_b[inl]
        keep = np.ones(int(inl.sum()), bool)
        for _ in range(gc.refine_passes):
            a_from_b = Pose2(tt[0], tt[1], th).inverse()
            tracked, ok = _track_warped(view_a, view_b, hom, a_from_b, pts_a, gc.window_px)
            if int(ok.sum()) < gc.min_inliers:
                return None
            ok &= np.all(np.isfinite(tracked), axis=1)
            # a wide gate first, then the refined inliers within refine_px of the refit
            gates = (max(gc.refine_px, 2.0 * gc.ransac_px), gc.refine_px)
            fit = _refit_within(hom, gnd_a, tracked, ok, th, tt, gates, gc.min_inliers)
            if fit is None:
                return None
            th, tt, res, jtj, keep = fit
            target = tracked
        if gc.refine_passes == 0:
            keep = np.ones(gnd_a.shape[0], bool)
        count = int(keep.sum())
        dof = max(1, 2 * count - 3)
        var = float(np.sum(res * res)) / dof
        cov_b_from_a = var * gc.sigma_scale**2 * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(cov_b_from_a)) and math.isfinite(th)):
        return None
    spread = inlier_spread(target[keep], view_b.features.image_size)
    if spread < gc.min_spread:
        return None
    b_from_a = Pose2(float(tt[0]), float(tt[1]), th)
    a_from_b = b_from_a.inverse()
    # covariance of the inverse: J = -Ad(a_from_b) in SE(2)
    ca, sa = math.cos(a_from_b.theta), math.sin(a_from_b.theta)
    adj = np.array([[ca, -sa, a_from_b.y], [sa, ca, -a_from_b.x], [0.0, 0.0, 1.0]])
    cov = adj @ cov_b_from_a @ adj.T
    cov = 0.5 * (cov + cov.T) + np.diag(
        [gc.min_sigma_xy**2, gc.min_sigma_xy**2, gc.min_sigma_theta**2]
    )
    rms_px = math.sqrt(var)
    return PlanarMotion(a_from_b, cov, count, count / n, spread, rms_px)


def seeded_ground_motion(
    view_a: GroundView,
    view_b: GroundView,
    camera: CameraModel,
    guess: Pose2,
    config: CameraConfig | None = None,
) -> PlanarMotion | None:
    """The robot's planar motion ``a_from_b`` from a prior guess (the wheels'), or ``None``.

    No feature matching: every ground keypoint of ``a`` is tracked into ``b`` warped
    through the guess's ground homography, then the fit and the warp are refined
    ``max(1, refine_passes)`` times (inliers within ``seed_gate_px`` of the current fit,
    then ``refine_px`` of the refit). Several times the inliers of the matched
    features: the guess replaces the ORB matches, so a keypoint needs no twin in ``b``."""
    cfg = config or CameraConfig()
    gc = cfg.ground_vo
    if len(view_a) < gc.min_inliers or len(view_b) == 0:
        return None
    hom = ground_homography(camera)
    b_from_a = guess.inverse()
    th, tt = b_from_a.theta, np.array([b_from_a.x, b_from_a.y])
    pts_a, gnd_a = view_a.pixels, view_a.ground
    tracked = np.zeros_like(pts_a)
    keep = np.zeros(pts_a.shape[0], bool)
    try:
        for _ in range(max(1, gc.refine_passes)):
            a_from_b = Pose2(tt[0], tt[1], th).inverse()
            tracked, ok = _track_warped(view_a, view_b, hom, a_from_b, pts_a, gc.window_px)
            pix, _ = _reprojection(hom, th, tt, gnd_a)
            ok &= np.all(np.isfinite(pix), axis=1) & np.all(np.isfinite(tracked), axis=1)
            gates = (gc.seed_gate_px, gc.refine_px)
            fit = _refit_within(hom, gnd_a, tracked, ok, th, tt, gates, gc.min_inliers)
            if fit is None:
                return None
            th, tt, res, jtj, keep = fit
        count = int(keep.sum())
        var = float(np.sum(res * res)) / max(1, 2 * count - 3)
        cov_b_from_a = var * gc.sigma_scale**2 * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(cov_b_from_a)) and math.isfinite(th)):
        return None
    spread = inlier_spread(tracked[keep], view_b.features.image_size)
    if spread < gc.min_spread:
        return None
    a_from_b = Pose2(float(tt[0]), float(tt[1]), th).inverse()
    ca, sa = math.cos(a_from_b.theta), math.sin(a_from_b.theta)
    adj = np.array([[ca, -sa, a_from_b.y], [sa, ca, -a_from_b.x], [0.0, 0.0, 1.0]])
    cov = adj @ cov_b_from_a @ adj.T
    cov = 0.5 * (cov + cov.T) + np.diag(
        [gc.min_sigma_xy**2, gc.min_sigma_xy**2, gc.min_sigma_theta**2]
    )
    return PlanarMotion(a_from_b, cov, count, count / len(view_a), spread, math.sqrt(var))


class GroundOdometry:
    """Forward-camera ground odometry: ``process(frame) -> RelativePoseMeasurement | None``.

    The measurement is the robot's ``a_from_b`` from the previous good frame
    (``stamp_a``) to this one (``stamp_b``); its ``score`` is the inlier ratio. A frame
    pair without enough support returns ``None`` (``failures`` counts them) and the new
    frame becomes the reference. Bad frames (blank, wrong size, out of order) are logged
    and skipped.
    """

    def __init__(self, camera: CameraModel, config: CameraConfig | None = None) -> None:
        self.camera = camera
        self.config = config or CameraConfig()
        self.failures = 0
        self._prev: GroundView | None = None
        self._mask = ground_mask(camera, self.config.ground_vo.max_range_m)

    def reset(self) -> None:
        """Forget the reference frame (the next frame starts afresh)."""
        self._prev = None

    @property
    def reference_stamp(self) -> int | None:
        """The stamp of the frame the next motion starts from (``None``: none yet)."""
        return None if self._prev is None else self._prev.stamp

    def process(
        self, frame: CameraFrame, guess: Pose2 | None = None
    ) -> RelativePoseMeasurement | None:
        """The motion from the reference frame to ``frame``; with ``guess`` (the robot's
        ``a_from_b`` by other means, e.g. the wheels) the keypoints are tracked from it
        (:func:`seeded_ground_motion`) instead of matched."""
        stamp = int(frame.stamp)
        cam, cfg = self.camera, self.config
        last = None if self._prev is None else self._prev.stamp
        grey = frame_grey(frame, last, cam, cfg, "ground odometry")
        if grey is None:
            return None
        view = GroundView.build(stamp, grey, cam, cfg, self._mask)
        prev, self._prev = self._prev, view
        if prev is None:
            return None
        if guess is not None:
            motion = seeded_ground_motion(prev, view, cam, guess, cfg)
        else:
            motion = ground_motion(prev, view, cam, cfg)
        if motion is None:
            self.failures += 1
            log.debug("ground odometry: no motion estimate for frame at %d ns", stamp)
            return None
        return RelativePoseMeasurement(
            prev.stamp, stamp, motion.a_from_b, motion.covariance, motion.inlier_ratio
        )
