"""Terrain cues from images: colour and texture statistics of ground pixels, in the world frame.

The image is cut into square patches; each patch whose rays all meet the ground plane
(``altitude_m`` below the level robot frame: 0 for a ground robot whose frame sits on
the ground, the flight altitude for a downward camera) becomes one sample at the world
xy of its centre ray. Features per patch (:data:`FEATURE_NAMES`): the saturation-weighted
circular mean of hue (cos, sin), mean saturation and value (0..1), mean RGB (0..255),
grey-level standard deviation and mean gradient magnitude (0..1); texture statistics:
chromaticity spread, grey 10th/90th percentiles relative to the mean, mean absolute
Laplacian (fine detail), structure-tensor coherence (oriented patterns: joints, treads,
ripples) and the spread of 4 x 4 block means (coarse pattern); viewing geometry: log10 of
the ground footprint of one pixel (m) and the cosine of the incidence angle.

For the ground camera every pixel below the horizon is assumed to be ground: obstacles
near the robot project to wrong places (the layers fuse these cues with lidar geometry).
:meth:`GroundCues.to_image_cues` turns the samples into ``semslam.core.cues.ImageCues``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.camera.geometry import pixel_rays
from perception.config import CameraConfig
from semslam.core.checks import as_array
from semslam.core.cues import ImageCues
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from semslam.core.types import BoolArray, FloatArray

log = logging.getLogger(__name__)

FEATURE_NAMES: tuple[str, ...] = (
    "hue_cos",
    "hue_sin",
    "saturation",
    "value",
    "red",
    "green",
    "blue",
    "grey_std",
    "gradient",
    # texture statistics beyond the mean colour (why: floor and gravel share a hue and
    # differ mostly in pattern; see docs/layers.md)
    "chroma_std",
    "grey_p10",
    "grey_p90",
    "laplacian",
    "coherence",
    "coarse_std",
    # viewing geometry: the renderer's mip level (and so the visible detail) follows the
    # pixel footprint, and the patch classifier must know the scale it looks at
    "log_footprint",
    "incidence",
)


@dataclass(frozen=True, slots=True)
class GroundCues:
    """World-frame image samples of the ground: ``xy (N, 2)``, ``features (N, F)``.

    ``weight`` (0..1] decreases with the distance of the sample from the camera
    (``1 / (1 + (d / 4 m)^2)``): far patches cover more ground with less detail.
    """

    stamp: int
    xy: FloatArray
    features: FloatArray
    weight: FloatArray
    feature_names: tuple[str, ...] = FEATURE_NAMES
    #: ``(N,)`` radius (m) of the disc of ground of the same area as the patch (empty:
    #: unknown); the layers spread the sample over it
    radius: FloatArray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        xy = as_array(self.xy, (None, 2), "ground_cues.xy")
        n = xy.shape[0]
        object.__setattr__(self, "xy", xy)
        object.__setattr__(
            self,
            "features",
            as_array(self.features, (n, len(self.feature_names)), "ground_cues.features"),
        )
        object.__setattr__(self, "weight", as_array(self.weight, (n,), "ground_cues.weight"))
        r = np.asarray(self.radius, np.float64).reshape(-1)
        if r.shape[0] not in (0, n):
            raise ValueError(f"ground_cues.radius: expected shape (0,) or ({n},), got {r.shape}")
        object.__setattr__(self, "radius", r)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def feature(self, name: str) -> FloatArray:
        return self.features[:, self.feature_names.index(name)]

    @property
    def rgb(self) -> FloatArray:
        """``(N, 3)`` mean colour, 0..255."""
        i = self.feature_names.index("red")
        return self.features[:, i : i + 3]

    def to_image_cues(self, model: str | None = "default", sigma: float = 25.0) -> ImageCues:
        """Class likelihoods per sample: the shipped patch classifier over every feature
        (``perception.regions.patches``; ``model`` a path or ``"default"``), or with
        ``model=None`` the mean-colour model ``ImageCues.from_colour`` of ``sigma``."""
        from perception.regions.patches import patch_likelihood, patch_model_path

        if model == "default" and not patch_model_path().is_file():
            log.warning("terrain cues: no shipped patch model; using the mean-colour model")
            model = None
        if model is None or len(self) == 0 or self.feature_names != FEATURE_NAMES:
            return ImageCues.from_colour(
                self.xy, self.rgb, sigma=sigma, weight=self.weight, radius=self.radius
            )
        lik = patch_likelihood(self.features, None if model == "default" else model)
        return ImageCues(self.xy, lik, self.weight, radius=self.radius)

    @classmethod
    def empty(cls, stamp: int) -> GroundCues:
        return cls(int(stamp), np.zeros((0, 2)), np.zeros((0, len(FEATURE_NAMES))), np.zeros(0))


def ground_cues(
    frame: CameraFrame,
    camera: CameraModel,
    world_from_robot: Pose2,
    altitude_m: float = 0.0,
    config: CameraConfig | None = None,
    max_range_m: float | None = None,
    patch_height_m: FloatArray | None = None,
) -> GroundCues:
    """Colour/texture samples of the ground seen in ``frame`` (see the module docstring).

    ``max_range_m`` (default ``config.cues.max_range_m``) bounds the horizontal distance
    of a sample from the robot; pass ``math.inf`` for aerial images. Unusable frames
    (wrong size, blank) give a warning and no samples. ``patch_height_m``: the measured
    height above the ground of what each patch shows (``(rows, cols)`` of the patch
    grid, ``camera.height // patch_px`` by ``camera.width // patch_px``; 0: the ground;
    NaN: not the ground, at a height not measured, so no sample), so that a patch of a
    roof or a crown lands where that surface is, not where its rays would meet the
    ground (the aerial pipeline's motion stereo, ``perception.camera.aerial_depth``).
    """
    cfg = config or CameraConfig()
    p = int(cfg.cues.patch_px)
    limit = cfg.cues.max_range_m if max_range_m is None else max_range_m
    img = np.asarray(frame.image)
    if img.shape[:2] != (camera.height, camera.width) or img.dtype != np.uint8:
        log.warning(
            "ground cues: frame at %d ns skipped (%s %s, expected %dx%d)",
            frame.stamp,
            img.dtype,
            img.shape,
            camera.width,
            camera.height,
        )
        return GroundCues.empty(frame.stamp)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if int(grey.max()) == 0 or int(grey.min()) == 255:
        # a uniform colour is valid terrain; only black or saturated frames are not
        log.warning("ground cues: frame at %d ns skipped: black or saturated", frame.stamp)
        return GroundCues.empty(frame.stamp)
    rows, cols = camera.height // p, camera.width // p
    if rows == 0 or cols == 0:
        return GroundCues.empty(frame.stamp)
    # ground intersection of the patch centres and of the patches' top corners
    jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
    centres = np.column_stack([(jj.ravel() + 0.5) * p - 0.5, (ii.ravel() + 0.5) * p - 0.5])
    tops = np.column_stack([jj.ravel() * p, ii.ravel() * p]).astype(np.float64)
    tops_r = tops + np.array([p - 1.0, 0.0])
    origin = camera.robot_from_camera[:3, 3]
    depth: float | FloatArray = -altitude_m - origin[2]
    if patch_height_m is not None:
        lift = np.asarray(patch_height_m, np.float64)
        if lift.shape != (rows, cols):
            raise ValueError(
                f"ground_cues.patch_height_m: expected shape {(rows, cols)}, got {lift.shape}"
            )
        depth = depth + np.nan_to_num(lift.ravel(), nan=0.0)
        known = np.isfinite(lift.ravel())

    def hit(px: FloatArray) -> tuple[FloatArray, BoolArray]:
        rays = pixel_rays(px, camera, "robot")
        with np.errstate(divide="ignore", invalid="ignore"):
            s = depth / rays[:, 2]
        ok = np.isfinite(s) & (s > 0)
        return origin[None, :2] + np.where(ok, s, 0.0)[:, None] * rays[:, :2], ok

    xy_robot, ok = hit(centres)
    _, ok_tl = hit(tops)
    _, ok_tr = hit(tops_r)
    ok &= ok_tl & ok_tr
    if patch_height_m is not None:
        ok &= known
    dist = np.hypot(xy_robot[:, 0], xy_robot[:, 1])
    ok &= dist <= limit
    if not np.any(ok):
        return GroundCues.empty(frame.stamp)
    # per-patch statistics, in bulk over (rows, p, cols, p) blocks, of the patch rows
    # that hold a usable patch only (the sky and the ground beyond ``limit`` cost
    # nothing), with one pixel of context above and below for the derivative filters
    okr = ok.reshape(rows, cols)
    used = np.flatnonzero(okr.any(axis=1))
    r0, r1 = int(used[0]), int(used[-1]) + 1
    top_px, bottom_px = r0 * p, r1 * p
    pad0 = 1 if top_px > 0 else 0
    pad1 = 1 if r1 < rows else 0
    sel = okr[r0:r1].ravel()
    rows = r1 - r0
    crop = img[top_px:bottom_px, : cols * p].astype(np.float32)
    hsv = cv2.cvtColor(img[top_px:bottom_px, : cols * p], cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    g_ctx = grey[top_px - pad0 : bottom_px + pad1, : cols * p].astype(np.float32)
    inner = slice(pad0, pad0 + bottom_px - top_px)
    g = g_ctx[inner]
    gx = cv2.Sobel(g_ctx, cv2.CV_32F, 1, 0, ksize=3)[inner] / 8.0
    gy = cv2.Sobel(g_ctx, cv2.CV_32F, 0, 1, ksize=3)[inner] / 8.0
    grad = np.sqrt(gx * gx + gy * gy)

    def blocks(a: np.ndarray) -> np.ndarray:
        """``(usable patches, p * p, channels)`` pixels of ``a`` (the cropped rows)."""
        return (
            a.reshape(rows, p, cols, p, -1)
            .transpose(0, 2, 1, 3, 4)
            .reshape(rows * cols, p * p, -1)[sel]
        )

    rgb = blocks(crop).mean(axis=1)
    cb = blocks(crop)
    hb = blocks(hsv)
    hue = hb[:, :, 0] * (2 * math.pi / 256.0)
    sat = hb[:, :, 1] / 255.0
    wsum = np.maximum(sat.sum(axis=1), 1e-6)
    hue_cos = (sat * np.cos(hue)).sum(axis=1) / wsum
    hue_sin = (sat * np.sin(hue)).sum(axis=1) / wsum
    # hue is meaningless without saturation: scale by the mean saturation
    mean_sat = sat.mean(axis=1)
    gb = blocks(g[:, :, None])[:, :, 0]
    gmean = np.maximum(gb.mean(axis=1), 1.0)
    # chromaticity (colour / brightness) varies little inside one material
    chrom = cb / np.maximum(cb.sum(axis=2, keepdims=True), 1.0)
    lap = cv2.Laplacian(g_ctx, cv2.CV_32F, ksize=1)[inner]
    gxx = blocks((gx * gx)[:, :, None])[:, :, 0].mean(axis=1)
    gyy = blocks((gy * gy)[:, :, None])[:, :, 0].mean(axis=1)
    gxy = blocks((gx * gy)[:, :, None])[:, :, 0].mean(axis=1)
    coherence = np.sqrt((gxx - gyy) ** 2 + 4 * gxy**2) / np.maximum(gxx + gyy, 1e-3)
    q = 4 if p % 4 == 0 and p >= 8 else 1
    coarse = gb.reshape(-1, p // q, q, p // q, q).mean(axis=(2, 4)).reshape(gb.shape[0], -1)
    p10, p90 = np.percentile(gb, [10, 90], axis=1)
    feats = np.column_stack(
        [
            hue_cos * mean_sat,
            hue_sin * mean_sat,
            mean_sat,
            hb[:, :, 2].mean(axis=1) / 255.0,
            rgb,
            gb.std(axis=1) / 255.0,
            blocks(grad[:, :, None]).mean(axis=1)[:, 0] / 255.0,
            chrom.std(axis=1).mean(axis=1) * 10.0,
            p10 / gmean,
            p90 / gmean,
            blocks(np.abs(lap)[:, :, None]).mean(axis=1)[:, 0] / 255.0,
            coherence,
            coarse.std(axis=1) / 255.0,
        ]
    )
    depth_ok = np.broadcast_to(depth, ok.shape)[ok]
    ray_len = np.hypot(dist[ok], depth_ok)
    # one pixel's ground footprint: range over focal length, stretched by the grazing angle
    incidence = np.abs(depth_ok) / np.maximum(ray_len, 1e-9)
    footprint = ray_len / camera.fx / np.maximum(incidence, 0.05)
    feats = np.column_stack([feats, np.log10(footprint), incidence])
    # the patch covers (p px * lateral footprint) x (p px * footprint along the range)
    area = (p * ray_len / camera.fx) * (p * footprint)
    radius = np.sqrt(area / math.pi)
    weight = 1.0 / (1.0 + (ray_len / 4.0) ** 2)
    world = world_from_robot.transform_points(xy_robot[ok])
    return GroundCues(int(frame.stamp), world, feats.astype(np.float64), weight, radius=radius)
