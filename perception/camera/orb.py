"""ORB front-end: detection, Hamming matching (ratio test + mutual check).

The only module family that touches ``cv2``. Results are frozen records of numpy arrays
(no ``cv2.KeyPoint`` / ``cv2.DMatch`` objects escape).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera._hamming import knn2_and_back
from perception.config import CameraConfig
from perception.errors import PerceptionError
from semslam.core.checks import as_array
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.types import FloatArray, IntArray

log = logging.getLogger(__name__)

DESCRIPTOR_BYTES = 32


class ImageError(PerceptionError):
    """An image cannot be used (empty, wrong dtype or size, blank)."""


@dataclass(frozen=True, slots=True)
class Features:
    """ORB keypoints of one image.

    ``keypoints`` are ``(N, 2)`` pixel coordinates ``(u, v)`` (distorted, as detected);
    ``angles`` are the keypoint orientations in radians, wrapped to [-pi, pi);
    ``octaves`` the pyramid level; ``descriptors`` ``(N, 32)`` uint8.
    """

    keypoints: FloatArray
    sizes: FloatArray
    angles: FloatArray
    responses: FloatArray
    octaves: IntArray
    descriptors: NDArray[np.uint8]
    #: ``(width, height)`` of the image the features came from
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        n = np.asarray(self.keypoints).reshape(-1, 2).shape[0]
        object.__setattr__(
            self, "keypoints", as_array(np.reshape(self.keypoints, (n, 2)), (n, 2), "keypoints")
        )
        object.__setattr__(self, "sizes", as_array(self.sizes, (n,), "sizes"))
        object.__setattr__(self, "angles", as_array(self.angles, (n,), "angles"))
        object.__setattr__(self, "responses", as_array(self.responses, (n,), "responses"))
        object.__setattr__(self, "octaves", as_array(self.octaves, (n,), "octaves", np.int64))
        object.__setattr__(
            self,
            "descriptors",
            as_array(
                np.reshape(self.descriptors, (n, DESCRIPTOR_BYTES)),
                (n, DESCRIPTOR_BYTES),
                "descriptors",
                np.uint8,
            ),
        )
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @classmethod
    def empty(cls, image_size: tuple[int, int] = (0, 0)) -> Features:
        z = np.zeros(0)
        return cls(
            np.zeros((0, 2)),
            z,
            z,
            z,
            np.zeros(0, np.int64),
            np.zeros((0, 32), np.uint8),
            image_size,
        )

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def subset(self, index: NDArray[Any]) -> Features:
        """The features at ``index`` (integer indices or a boolean mask)."""
        return Features(
            self.keypoints[index],
            self.sizes[index],
            self.angles[index],
            self.responses[index],
            self.octaves[index],
            self.descriptors[index],
            self.image_size,
        )


@dataclass(frozen=True, slots=True)
class Matches:
    """``pairs[k] = (i, j)``: feature ``i`` of ``a`` matches feature ``j`` of ``b``."""

    pairs: IntArray
    #: Hamming distances (bits) of the pairs
    distances: FloatArray

    def __post_init__(self) -> None:
        k = np.asarray(self.pairs).reshape(-1, 2).shape[0]
        object.__setattr__(
            self, "pairs", as_array(np.reshape(self.pairs, (k, 2)), (k, 2), "pairs", np.int64)
        )
        object.__setattr__(self, "distances", as_array(self.distances, (k,), "distances"))

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros((0, 2), np.int64), np.zeros(0))

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def subset(self, index: NDArray[Any]) -> Matches:
        return Matches(self.pairs[index], self.distances[index])


@functools.lru_cache(maxsize=16)
def _orb(features: int, levels: int, scale: float, fast_threshold: int) -> Any:
    return cv2.ORB.create(
        nfeatures=features, scaleFactor=scale, nlevels=levels, fastThreshold=fast_threshold
    )


def _detector(config: CameraConfig) -> Any:
    return _orb(config.orb_features, config.orb_levels, config.orb_scale, config.orb_fast_threshold)


def grey_image(
    image: NDArray[Any],
    config: CameraConfig | None = None,
    expected_size: tuple[int, int] | None = None,
) -> NDArray[np.uint8]:
    """The image as a contiguous 2-D uint8 grey array, or :class:`ImageError`.

    Rejects empty images, wrong dtypes or channel counts, a size different from
    ``expected_size`` (``(width, height)``) and blank images (black, saturated: grey-level
    standard deviation below ``config.min_contrast``).
    """
    cfg = config or CameraConfig()
    img = np.asarray(image)
    if img.size == 0:
        raise ImageError(f"empty image of shape {img.shape}")
    if img.dtype != np.uint8:
        raise ImageError(f"expected a uint8 image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        grey = np.ascontiguousarray(img[:, :, 0])
    elif img.ndim == 2:
        grey = np.ascontiguousarray(img)
    else:
        raise ImageError(f"expected an (H, W) or (H, W, 3) image, got shape {img.shape}")
    if expected_size is not None and (grey.shape[1], grey.shape[0]) != tuple(expected_size):
        raise ImageError(
            f"expected a {expected_size[0]}x{expected_size[1]} image, "
            f"got {grey.shape[1]}x{grey.shape[0]}"
        )
    # Subsampled contrast check: cheap and enough to tell blank frames.
    std = float(np.std(grey[::4, ::4]))
    if std < cfg.min_contrast:
        raise ImageError(f"blank image (grey-level std {std:.2f} < {cfg.min_contrast})")
    return np.asarray(grey, dtype=np.uint8)


def frame_grey(
    frame: CameraFrame,
    last_stamp: int | None,
    camera: CameraModel,
    config: CameraConfig,
    what: str,
) -> NDArray[np.uint8] | None:
    """The grey image of a stream's next ``frame``, or ``None`` with a warning naming
    ``what`` (the front-end) when the frame is not after ``last_stamp`` or its image is
    unusable (:func:`grey_image` against the camera's size): the check every front-end
    makes before it uses a frame."""
    stamp = int(frame.stamp)
    if last_stamp is not None and stamp <= last_stamp:
        log.warning(
            "%s frame at %d ns is not after the previous frame (%d ns): skipped",
            what,
            stamp,
            last_stamp,
        )
        return None
    try:
        return grey_image(frame.image, config, expected_size=(camera.width, camera.height))
    except ImageError as err:
        log.warning("%s frame at %d ns skipped: %s", what, stamp, err)
        return None


def detect(
    image: NDArray[Any], config: CameraConfig | None = None, mask: NDArray[Any] | None = None
) -> Features:
    """ORB keypoints and descriptors of ``image`` (grey or RGB uint8).

    Raises :class:`ImageError` for unusable images (see :func:`grey_image`); an image
    with no corners gives empty :class:`Features`.
    """
    cfg = config or CameraConfig()
    grey = grey_image(image, cfg)
    return _detect_grey(grey, cfg, mask)


def _detect_grey(
    grey: NDArray[np.uint8], cfg: CameraConfig, mask: NDArray[Any] | None = None
) -> Features:
    size = (int(grey.shape[1]), int(grey.shape[0]))
    m = None if mask is None else np.ascontiguousarray(mask, dtype=np.uint8)
    keypoints, descriptors = _detector(cfg).detectAndCompute(grey, m)
    if descriptors is None or len(keypoints) == 0:
        return Features.empty(size)
    level_pts: FloatArray = np.asarray(cv2.KeyPoint.convert(keypoints), np.float64).reshape(-1, 2)
    # one list per attribute: a third less time than a list of per-keypoint tuples
    rows = np.empty((len(keypoints), 4), np.float64)
    rows[:, 0] = [k.size for k in keypoints]
    rows[:, 1] = [k.angle for k in keypoints]
    rows[:, 2] = [k.response for k in keypoints]
    rows[:, 3] = [k.octave for k in keypoints]
    pts = _level_to_image(level_pts, rows[:, 3], size, cfg.orb_scale)
    angles = np.deg2rad(rows[:, 1])
    angles = np.mod(angles + math.pi, 2 * math.pi) - math.pi
    return Features(
        pts, rows[:, 0], angles, rows[:, 2], rows[:, 3].astype(np.int64), descriptors, size
    )


#: OpenCV ORB's ``edgeThreshold`` (its default, which :func:`_orb` keeps): keypoints
#: nearer the image border than this are dropped on every pyramid level
ORB_EDGE = 31


@functools.lru_cache(maxsize=16)
def _fast(threshold: int) -> Any:
    return cv2.FastFeatureDetector.create(threshold, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)


def _level0_quota(features: int, levels: int, scale: float) -> int:
    """A lower bound of the features OpenCV's ORB keeps on its first pyramid level:
    ``round(n (1 - 1/s) / (1 - s^-L))`` (all ``n`` with one level), less one for the
    float rounding of its computation."""
    if levels <= 1:
        return features
    f = 1.0 / scale
    return max(0, math.floor(features * (1.0 - f) / (1.0 - f**levels)) - 1)


def orb_lower_bound(grey: NDArray[np.uint8], config: CameraConfig | None = None) -> int:
    """At least this many features come out of :func:`detect` of the grey image
    ``grey`` (no mask), found for a tenth of its cost.

    OpenCV's ORB runs, on its first pyramid level (the image itself), FAST with the same
    threshold and non-maximum suppression, drops the corners within ``ORB_EDGE`` pixels
    of the border and keeps the best of the rest up to the level's quota (its
    ``retainBest`` never keeps fewer than asked). So the corners FAST finds inside that
    border, up to the quota, are a lower bound of the whole count. The pipeline asks
    only whether a keyframe's image has enough features, and detects the others' when
    they are used (``semslam.camera_stage``); ``tests/perception/camera/test_orb.py``
    checks the bound against :func:`detect`."""
    cfg = config or CameraConfig()
    quota = _level0_quota(cfg.orb_features, cfg.orb_levels, cfg.orb_scale)
    h, w = grey.shape[:2]
    if quota <= 0 or w <= 2 * ORB_EDGE or h <= 2 * ORB_EDGE:
        return 0
    corners = _fast(int(cfg.orb_fast_threshold)).detect(np.ascontiguousarray(grey, np.uint8))
    if not corners:
        return 0
    pts = np.asarray(cv2.KeyPoint.convert(corners), np.float64).reshape(-1, 2)
    inside = (
        (pts[:, 0] >= ORB_EDGE)
        & (pts[:, 1] >= ORB_EDGE)
        & (pts[:, 0] < w - ORB_EDGE)
        & (pts[:, 1] < h - ORB_EDGE)
    )
    return min(int(np.count_nonzero(inside)), quota)


def _level_to_image(
    pts: FloatArray, octaves: FloatArray, size: tuple[int, int], scale: float
) -> FloatArray:
    """Pixel-centre-exact level-0 coordinates of keypoints found on pyramid levels.

    OpenCV's ORB reports ``p_level * scale**level``; the pyramid image of a level is
    ``round(W / scale**level)`` wide, so the exact position of the pixel centre is
    ``(p_level + 0.5) * W / W_level - 0.5``. The difference (up to ~1 px at the top
    levels) is a bias that does not cancel under large rotations (e.g. an aerial loop
    flown in the opposite direction: 4 cm at 25 m altitude).
    """
    level = octaves.astype(np.int64)
    gain_x, gain_y, inv_s = _level_gains(size, scale, int(level.max()) + 1)
    out = np.empty_like(pts)
    out[:, 0] = (pts[:, 0] * inv_s[level] + 0.5) * gain_x[level] - 0.5
    out[:, 1] = (pts[:, 1] * inv_s[level] + 0.5) * gain_y[level] - 0.5
    return out


@functools.lru_cache(maxsize=64)
def _level_gains(
    size: tuple[int, int], scale: float, levels: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per pyramid level: ``W / W_level``, ``H / H_level`` and ``1 / scale**level``."""
    s = scale ** np.arange(levels, dtype=np.float64)
    w, h = size
    out = (w / np.round(w / s), h / np.round(h / s), 1.0 / s)
    for a in out:
        a.setflags(write=False)  # cached: shared between calls
    return out


def _words(desc: NDArray[np.uint8]) -> NDArray[np.uint64]:
    """``(N, B)`` uint8 descriptors as ``(N, ceil(B / 8))`` uint64 words (a view for ORB's
    32 bytes; other widths are padded with zero bytes, which add no distance)."""
    d = np.ascontiguousarray(desc, dtype=np.uint8)
    if d.shape[1] % 8:
        d = np.pad(d, ((0, 0), (0, 8 - d.shape[1] % 8)))
    return d.view(np.uint64)


def match_descriptors(
    desc_a: NDArray[np.uint8], desc_b: NDArray[np.uint8], config: CameraConfig | None = None
) -> Matches:
    """Hamming matching of two descriptor sets: ratio test, distance cap, mutual check."""
    cfg = config or CameraConfig()
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise PerceptionError(
            f"descriptors of shapes {desc_a.shape} and {desc_b.shape} cannot be matched"
        )
    if desc_a.shape[0] == 0 or desc_b.shape[0] == 0:
        return Matches.empty()
    best, second, best_train, back = knn2_and_back(_words(desc_a), _words(desc_b))
    keep = best <= cfg.max_hamming
    if desc_b.shape[0] >= 2:
        keep &= best < cfg.ratio * second
    qi: IntArray = np.flatnonzero(keep)
    tj = best_train[qi]
    if cfg.mutual and qi.size:
        # mutual: the query is also the best match of its train feature
        mutual = back[tj] == qi
        qi, tj = qi[mutual], tj[mutual]
    else:
        # Without the mutual check, keep only the best query per train feature.
        order = np.lexsort((best[qi], tj))
        qi, tj = qi[order], tj[order]
        first = np.ones(tj.shape[0], bool)
        first[1:] = tj[1:] != tj[:-1]
        qi, tj = qi[first], tj[first]
    return Matches(np.stack([qi, tj], axis=1), best[qi].astype(np.float64))


def match(
    features_a: Features, features_b: Features, config: CameraConfig | None = None
) -> Matches:
    """Match ORB features of two images (see :func:`match_descriptors`)."""
    return match_descriptors(features_a.descriptors, features_b.descriptors, config)
