"""Synthetic test imagery: seeded multi-scale textures and their projective warps."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def texture(
    rng: np.random.Generator, height: int, width: int, colour: bool = False
) -> NDArray[np.uint8]:
    """Seeded multi-scale noise with blobs and edges: plenty of ORB corners at every scale."""
    channels = 3 if colour else 1
    acc = np.zeros((height, width, channels), np.float32)
    for scale, weight in ((2, 0.8), (6, 1.0), (18, 1.0), (54, 0.6)):
        h, w = max(2, height // scale), max(2, width // scale)
        noise = rng.random((h, w, channels), dtype=np.float32)
        up = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
        acc += weight * up.reshape(height, width, channels)
    img = acc - acc.min()
    img = 255.0 * img / max(float(img.max()), 1e-6)
    # A few random rectangles add straight edges and corners.
    out = img.astype(np.uint8)
    for _ in range(max(4, (height * width) // 4000)):
        x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        x1, y1 = x0 + int(rng.integers(4, 40)), y0 + int(rng.integers(4, 40))
        col = tuple(int(c) for c in rng.integers(0, 256, channels))
        cv2.rectangle(out, (x0, y0), (x1, y1), col, -1)
    return out[:, :, 0] if channels == 1 else out


def warp(
    image: NDArray[np.uint8], homography: NDArray[np.float64], size: tuple[int, int]
) -> NDArray[np.uint8]:
    """``image`` seen through ``homography`` (destination pixel <- source pixel)."""
    return np.asarray(
        cv2.warpPerspective(
            image, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        ),
        np.uint8,
    )
