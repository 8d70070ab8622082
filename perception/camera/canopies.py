"""Tree canopies in downward (aerial) images: smooth, dark-green, round blobs.

A canopy seen from above is a disc of foliage: greener and darker than the lawn under
it, with far less fine texture (leaves blur into a smooth surface at altitude) and a
shaded rim. The detector thresholds a per-pixel score built from those three cues,
cleans it morphologically, and keeps connected components that are round, whole (not
cut by the image border) and large enough; each gives a centre and a radius in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from semslam.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class CanopyConfig:
    #: local standard deviation window (pixels) for the texture cue
    window: int = 9
    #: a canopy pixel's local grey-level std is below this (lawns are rougher)
    max_texture: float = 14.0
    #: green must dominate: g - max(r, b) above this (0..255)
    min_greenness: float = 20.0
    #: blobs with an area below this (pixels) are noise
    min_area_px: int = 150
    #: area / (pi r^2) of the enclosing circle: discs are close to 1
    min_fill: float = 0.6
    #: blobs touching the border are cut: their centre is unreliable
    border_px: int = 2


@dataclass(frozen=True, slots=True)
class Canopies:
    """Detected canopies: centres ``(N, 2)`` (u, v) and radii ``(N,)`` in pixels."""

    centres: FloatArray
    radii: FloatArray

    def __len__(self) -> int:
        return int(self.radii.shape[0])


def canopy_mask(image: NDArray[np.uint8], config: CanopyConfig | None = None) -> NDArray[np.bool_]:
    cfg = config or CanopyConfig()
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        return np.zeros(img.shape[:2], bool)
    f = img.astype(np.float32)
    grey = f.mean(axis=2)
    k = (cfg.window, cfg.window)
    mean = cv2.blur(grey, k)
    var = np.maximum(cv2.blur(grey * grey, k) - mean * mean, 0.0)
    smooth = np.sqrt(var) < cfg.max_texture
    green = (f[:, :, 1] - np.maximum(f[:, :, 0], f[:, :, 2])) > cfg.min_greenness
    mask = (smooth & green).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    return mask.astype(bool)


def detect_canopies(image: NDArray[np.uint8], config: CanopyConfig | None = None) -> Canopies:
    cfg = config or CanopyConfig()
    mask = canopy_mask(image, cfg).astype(np.uint8)
    h, w = mask.shape
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    centres, radii = [], []
    for i in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[i])
        if area < cfg.min_area_px:
            continue
        b = cfg.border_px
        if x <= b or y <= b or x + bw >= w - b or y + bh >= h - b:
            continue
        ys, xs = np.nonzero(labels[y : y + bh, x : x + bw] == i)
        pts = np.stack([xs + x, ys + y], axis=1).astype(np.float32)
        (_cx, _cy), r = cv2.minEnclosingCircle(pts)
        if r <= 0 or area / (np.pi * r * r) < cfg.min_fill:
            continue
        centres.append(centroids[i])
        radii.append(np.sqrt(area / np.pi))
    if not centres:
        return Canopies(np.zeros((0, 2)), np.zeros(0))
    return Canopies(np.asarray(centres, np.float64), np.asarray(radii, np.float64))
