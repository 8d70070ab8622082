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

import functools
import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.camera._cue_kernels import patch_features, percentile_ranks
from perception.camera.geometry import pixel_rays
from perception.config import CameraConfig
from semslam.core.checks import as_array
from semslam.core.cues import ImageCues
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from semslam.core.types import BoolArray, FloatArray, IntArray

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
        from perception.regions.patches import patch_likelihood

        path: str | None = model
        if model == "default":
            shipped = _shipped_patch_model()
            if shipped is None:
                log.warning("terrain cues: no shipped patch model; using the mean-colour model")
            path = shipped
        if path is None or len(self) == 0 or self.feature_names != FEATURE_NAMES:
            return ImageCues.from_colour(
                self.xy, self.rgb, sigma=sigma, weight=self.weight, radius=self.radius
            )
        lik = patch_likelihood(self.features, path)
        return ImageCues(self.xy, lik, self.weight, radius=self.radius)

    @classmethod
    def empty(cls, stamp: int) -> GroundCues:
        return cls(int(stamp), np.zeros((0, 2)), np.zeros((0, len(FEATURE_NAMES))), np.zeros(0))


@dataclass(frozen=True, slots=True)
class _PatchGeometry:
    """Where the patches of one camera meet the ground, and what follows from it alone:
    the usable patches (``ok`` over the ``rows x cols`` grid, row-major), their
    robot-frame ``xy``, the viewing-geometry features, radius and weight (of the
    usable patches, in that order)."""

    rows: int
    cols: int
    ok: BoolArray
    xy: FloatArray
    view: FloatArray
    radius: FloatArray
    weight: FloatArray


#: per camera, patch size, ground depth and range (the ground robot's are constant)
_GEOMETRY: dict[tuple[object, ...], _PatchGeometry] = {}
_GEOMETRY_SIZE = 8


def _patch_geometry(
    camera: CameraModel,
    p: int,
    depth: float | FloatArray,
    limit: float,
    known: BoolArray | None = None,
) -> _PatchGeometry:
    """The patches' ground geometry for ``depth`` (the ground's z below the camera
    centre, per patch or one for all)."""
    rows, cols = camera.height // p, camera.width // p
    # ground intersection of the patch centres and of the patches' top corners
    jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
    centres = np.column_stack([(jj.ravel() + 0.5) * p - 0.5, (ii.ravel() + 0.5) * p - 0.5])
    tops = np.column_stack([jj.ravel() * p, ii.ravel() * p]).astype(np.float64)
    tops_r = tops + np.array([p - 1.0, 0.0])
    origin = camera.robot_from_camera[:3, 3]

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
    if known is not None:
        ok &= known
    dist = np.hypot(xy_robot[:, 0], xy_robot[:, 1])
    ok &= dist <= limit
    depth_ok = np.broadcast_to(depth, ok.shape)[ok]
    ray_len = np.hypot(dist[ok], depth_ok)
    # one pixel's ground footprint: range over focal length, stretched by the grazing angle
    incidence = np.abs(depth_ok) / np.maximum(ray_len, 1e-9)
    footprint = ray_len / camera.fx / np.maximum(incidence, 0.05)
    view = np.column_stack([np.log10(footprint), incidence])
    # the patch covers (p px * lateral footprint) x (p px * footprint along the range)
    area = (p * ray_len / camera.fx) * (p * footprint)
    radius = np.sqrt(area / math.pi)
    weight = 1.0 / (1.0 + (ray_len / 4.0) ** 2)
    out = _PatchGeometry(rows, cols, ok, xy_robot[ok], view, radius, weight)
    for a in (out.ok, out.xy, out.view, out.radius, out.weight):
        a.setflags(write=False)
    return out


def _cached_geometry(camera: CameraModel, p: int, depth: float, limit: float) -> _PatchGeometry:
    """:func:`_patch_geometry` of one depth for all patches, remembered for the last
    few cameras and depths (a ground camera's is the same for every frame)."""
    key = (
        camera.width,
        camera.height,
        float(camera.fx),
        float(camera.fy),
        float(camera.cx),
        float(camera.cy),
        camera.distortion.tobytes(),
        camera.robot_from_camera.tobytes(),
        p,
        float(depth),
        float(limit),
    )
    geo = _GEOMETRY.get(key)
    if geo is None:
        geo = _patch_geometry(camera, p, depth, limit)
        if len(_GEOMETRY) >= _GEOMETRY_SIZE:
            del _GEOMETRY[next(iter(_GEOMETRY))]
        _GEOMETRY[key] = geo
    return geo


@functools.lru_cache(maxsize=1)
def _hue_tables() -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per 8-bit hue and saturation: the saturation (0..1) and the cosine and sine of the
    hue, computed by numpy as the per-pixel arrays were (float32)."""
    levels = np.arange(256, dtype=np.float32)
    hue = levels * (2 * math.pi / 256.0)
    out = (np.cos(hue), np.sin(hue), levels / 255.0)
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _percentile_ranks(n: int) -> tuple[IntArray, FloatArray]:
    return percentile_ranks(n, (10.0, 90.0))


_SHIPPED_MODEL: list[str] = []


def _shipped_patch_model() -> str | None:
    """The shipped patch model's path, None while it is missing (remembered once found:
    the package resources' lookup cost more than the cues' classification)."""
    if not _SHIPPED_MODEL:
        from perception.regions.patches import patch_model_path

        path = patch_model_path()
        if not path.is_file():
            return None
        _SHIPPED_MODEL.append(str(path))
    return _SHIPPED_MODEL[0]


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
    depth = -altitude_m - float(camera.robot_from_camera[2, 3])
    if patch_height_m is None:
        geo = _cached_geometry(camera, p, depth, limit)
    else:
        lift = np.asarray(patch_height_m, np.float64)
        if lift.shape != (rows, cols):
            raise ValueError(
                f"ground_cues.patch_height_m: expected shape {(rows, cols)}, got {lift.shape}"
            )
        geo = _patch_geometry(
            camera,
            p,
            depth + np.nan_to_num(lift.ravel(), nan=0.0),
            limit,
            np.isfinite(lift.ravel()),
        )
    if geo.xy.shape[0] == 0:
        return GroundCues.empty(frame.stamp)
    # per-patch statistics (compiled: perception.camera._cue_kernels) of the patch rows
    # that hold a usable patch only (the sky and the ground beyond ``limit`` cost
    # nothing), with one pixel of context above and below for the derivative filters
    okr = geo.ok.reshape(rows, cols)
    used = np.flatnonzero(okr.any(axis=1))
    r0, r1 = int(used[0]), int(used[-1]) + 1
    top_px, bottom_px = r0 * p, r1 * p
    pad0 = 1 if top_px > 0 else 0
    pad1 = 1 if r1 < rows else 0
    patch_rows, patch_cols = np.nonzero(okr[r0:r1])
    colour = np.ascontiguousarray(img[top_px:bottom_px, : cols * p])
    hsv = cv2.cvtColor(colour, cv2.COLOR_RGB2HSV_FULL)
    g_ctx = grey[top_px - pad0 : bottom_px + pad1, : cols * p].astype(np.float32)
    inner = slice(pad0, pad0 + bottom_px - top_px)
    gx = np.ascontiguousarray(cv2.Sobel(g_ctx, cv2.CV_32F, 1, 0, ksize=3)[inner] / 8.0)
    gy = np.ascontiguousarray(cv2.Sobel(g_ctx, cv2.CV_32F, 0, 1, ksize=3)[inner] / 8.0)
    lap = np.ascontiguousarray(cv2.Laplacian(g_ctx, cv2.CV_32F, ksize=1)[inner])
    cos_t, sin_t, sat_t = _hue_tables()
    ranks, gammas = _percentile_ranks(p * p)
    q = 4 if p % 4 == 0 and p >= 8 else 1
    stats = patch_features(
        colour,
        hsv,
        np.ascontiguousarray(grey[top_px:bottom_px, : cols * p]),
        gx,
        gy,
        lap,
        patch_rows.astype(np.int64),
        patch_cols.astype(np.int64),
        p,
        cos_t,
        sin_t,
        sat_t,
        ranks,
        gammas,
        q,
    )
    feats = np.column_stack([stats, geo.view])
    world = world_from_robot.transform_points(geo.xy)
    return GroundCues(int(frame.stamp), world, feats, geo.weight.copy(), radius=geo.radius.copy())
