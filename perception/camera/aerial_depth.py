"""Height of what a downward camera sees, from the motion between two of its frames.

Motion stereo by a plane sweep: the camera looks straight down (gimbal-stabilised), so a
horizontal plane ``h`` metres above the ground maps the pixels of frame A onto frame B by
an affine map (the depth of the plane below each camera is the same at every pixel);
for each candidate height the second image is warped onto the first and compared with
zero-mean normalised cross-correlation over a window. A pixel's height is the candidate
of the best score, refined by a parabola through its neighbours, kept when the score is
high, unique (no other candidate away from it nearly as good) and the window textured.

The candidates are spaced uniformly in inverse depth (one step moves a pixel by about
``step_px`` pixels of the half-resolution image along the epipolar direction), from
the ground (``height_min``) up to ``min_depth_m`` below the higher camera. Work is done
at half resolution: the heights come out on that grid (:class:`HeightMap`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from semslam.core.errors import UsageError
from semslam.core.records import CameraModel
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

#: correlation window (pixels of the half-resolution image, odd)
WINDOW_PX = 9
#: a height is kept when its window's correlation is at least this
MIN_SCORE = 0.8
#: ... and every candidate more than ``UNIQUE_STEPS`` away scores at most this below it
UNIQUE_MARGIN = 0.05
UNIQUE_STEPS = 2
#: ... and the window's grey-level standard deviation is at least this (0..255)
MIN_TEXTURE = 3.0
#: candidate spacing along the epipolar direction (half-resolution pixels)
STEP_PX = 1.5
#: the sweep stops this far below the higher camera (m)
MIN_DEPTH_M = 4.0
#: and starts this far below the ground (m): the ground's own candidates on both sides
HEIGHT_MIN_M = -1.0
#: a baseline shorter than this (m) measures no height
MIN_BASELINE_M = 0.5


@dataclass(frozen=True, slots=True)
class HeightMap:
    """Heights (m above the ground) on the half-resolution pixel grid of frame A.

    ``height`` is NaN where nothing was measured; ``score`` is the best correlation (NaN
    where no candidate saw the pixel in both frames). Pixel ``(i, j)`` of the grid is
    the full-resolution point ``(u, v) = (2 j + 0.5, 2 i + 0.5)``.
    """

    height: FloatArray
    score: FloatArray

    @property
    def measured(self) -> np.ndarray:
        return np.isfinite(self.height)

    def pixels(self) -> FloatArray:
        """``(rows * cols, 2)`` full-resolution ``(u, v)`` of every grid pixel, row-major."""
        rows, cols = self.height.shape
        v, u = np.mgrid[0:rows, 0:cols]
        return np.column_stack([2.0 * u.ravel() + 0.5, 2.0 * v.ravel() + 0.5])


def half_grey(image: np.ndarray) -> np.ndarray:
    """The half-resolution float32 grey image the sweep works on (from RGB or grey)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return cv2.pyrDown(img.astype(np.float32))


def _affine(model: CameraModel, a_from_b: Pose2, depth_a: float, depth_b: float) -> FloatArray:
    """2x3 map from a half-resolution pixel of A to B's, for a plane ``depth_a`` below
    A's camera and ``depth_b`` below B's."""
    fx, fy = model.fx / 2.0, model.fy / 2.0
    cx, cy = (model.cx + 0.5) / 2.0 - 0.5, (model.cy + 0.5) / 2.0 - 0.5
    c, s = math.cos(a_from_b.theta), math.sin(a_from_b.theta)
    tf, tl = a_from_b.x, a_from_b.y
    # robot frame of A: forward = -(v - cy) / fy * d, left = -(u - cx) / fx * d
    # (forward_b, left_b) = R(-theta) ((forward, left) - t); u_b = cx - fx left_b / d_b
    # forward = a0 + a1 v, left = b0 + b1 u
    a0, a1 = cy / fy * depth_a - tf, -depth_a / fy
    b0, b1 = cx / fx * depth_a - tl, -depth_a / fx
    # forward_b = c fwd + s left ; left_b = -s fwd + c left
    k = 1.0 / depth_b
    # u_b = cx - fx k (-s (a0 + a1 v) + c (b0 + b1 u))
    row_u = [-fx * k * c * b1, fx * k * s * a1, cx - fx * k * (-s * a0 + c * b0)]
    # v_b = cy - fy k (c (a0 + a1 v) + s (b0 + b1 u))
    row_v = [-fy * k * s * b1, -fy * k * c * a1, cy - fy * k * (c * a0 + s * b0)]
    return np.array([row_u, row_v], np.float64)


def sweep_heights(
    grey_a: np.ndarray,
    grey_b: np.ndarray,
    model: CameraModel,
    a_from_b: Pose2,
    altitude_a: float,
    altitude_b: float,
    *,
    min_depth_m: float = MIN_DEPTH_M,
    height_min_m: float = HEIGHT_MIN_M,
    min_score: float = MIN_SCORE,
) -> HeightMap:
    """Heights of frame A's pixels seen again in frame B (see the module docstring).

    ``grey_a``, ``grey_b``: :func:`half_grey` of the two frames; ``a_from_b``: B's pose
    in A's robot frame (the visual odometry's step); ``altitude_a``/``_b``: each
    camera's height above the ground (m).
    """
    h, w = grey_a.shape
    if grey_b.shape != (h, w) or (h, w) != ((model.height + 1) // 2, (model.width + 1) // 2):
        raise UsageError(
            f"aerial depth: images of {grey_a.shape} and {grey_b.shape} do not match the "
            f"{model.width}x{model.height} camera at half resolution"
        )
    if not (altitude_a > min_depth_m and altitude_b > min_depth_m):
        raise UsageError(
            f"aerial depth: altitudes {altitude_a:.2f} / {altitude_b:.2f} m must exceed "
            f"the sweep's minimum depth {min_depth_m} m"
        )
    nan = np.full((h, w), np.nan)
    baseline = math.hypot(a_from_b.x, a_from_b.y)
    if baseline < MIN_BASELINE_M:
        return HeightMap(nan, nan.copy())
    # inverse depth below A: from the lowest candidate to min depth below the higher camera
    lift = altitude_b - altitude_a
    inv_lo = 1.0 / (altitude_a - height_min_m)
    inv_hi = 1.0 / max(min_depth_m, min_depth_m - lift)
    f_half = 0.5 * model.fx
    n = max(2, math.ceil((inv_hi - inv_lo) * f_half * baseline / STEP_PX) + 1)
    inv = np.linspace(inv_lo, inv_hi, n)
    win = (WINDOW_PX, WINDOW_PX)
    a = grey_a.astype(np.float32)
    mean_a = cv2.blur(a, win)
    var_a = np.maximum(cv2.blur(a * a, win) - mean_a * mean_a, 0.0)
    std_a = np.sqrt(var_a)
    var_a_floor = np.maximum(var_a, MIN_TEXTURE**2)
    scores = np.full((n, h, w), -np.inf, np.float32)
    us, vs = np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)
    margin = WINDOW_PX // 2 + 1
    for i, q in enumerate(inv.tolist()):
        depth_a = 1.0 / q
        depth_b = depth_a + lift
        m = _affine(model, a_from_b, depth_a, depth_b)
        # B sampled at m @ (u, v, 1); a window is valid when it maps inside B
        bw = cv2.warpAffine(grey_b, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        ub = m[0, 0] * us[None, :] + m[0, 1] * vs[:, None] + m[0, 2]
        vb = m[1, 0] * us[None, :] + m[1, 1] * vs[:, None] + m[1, 2]
        valid = (ub >= margin) & (ub <= w - 1 - margin) & (vb >= margin) & (vb <= h - 1 - margin)
        mean_b = cv2.blur(bw, win)
        var_b = cv2.blur(bw * bw, win) - mean_b * mean_b
        cov = cv2.blur(a * bw, win) - mean_a * mean_b
        # a flat window correlates with nothing (its variance floored at the texture's)
        zncc = cov / np.sqrt(var_a_floor * np.maximum(var_b, MIN_TEXTURE**2))
        scores[i] = np.where(valid, zncc, -np.inf)
    best = np.argmax(scores, axis=0)
    rr, cc = np.mgrid[0:h, 0:w]
    top = scores[best, rr, cc]
    # sub-step refinement: a parabola through the neighbours (in inverse depth)
    lo = np.clip(best - 1, 0, n - 1)
    hi = np.clip(best + 1, 0, n - 1)
    s0, s2 = scores[lo, rr, cc], scores[hi, rr, cc]
    inner = (best > 0) & (best < n - 1) & np.isfinite(s0) & np.isfinite(s2)
    with np.errstate(invalid="ignore", divide="ignore"):
        den = s0 - 2.0 * top + s2
        off = np.where(inner & (den < 0), 0.5 * (s0 - s2) / den, 0.0)
    # uniqueness: the best score among candidates more than UNIQUE_STEPS away
    for d in range(-UNIQUE_STEPS, UNIQUE_STEPS + 1):
        scores[np.clip(best + d, 0, n - 1), rr, cc] = -np.inf
    second = np.max(scores, axis=0)
    step = inv[1] - inv[0]
    q = inv[best] + np.clip(off, -0.5, 0.5) * step
    height = altitude_a - 1.0 / q
    ok = (
        np.isfinite(top)
        & (top >= min_score)
        & (second <= top - UNIQUE_MARGIN)
        & (std_a >= MIN_TEXTURE)
        & inner
    )
    score = np.where(np.isfinite(top), top, np.nan)
    return HeightMap(np.where(ok, height, np.nan), score.astype(np.float64))


def patch_heights(heights: HeightMap, patch_px: int, min_fraction: float = 0.5) -> FloatArray:
    """Median measured height of each ``patch_px`` square patch of the full-resolution
    image (the patch grid of ``perception.camera.terrain_cues.ground_cues``), NaN where
    less than ``min_fraction`` of its pixels were measured."""
    if patch_px < 2 or patch_px % 2:
        raise UsageError(f"aerial depth: patch size must be an even number >= 2, got {patch_px}")
    q = patch_px // 2
    h = heights.height
    rows, cols = h.shape[0] // q, h.shape[1] // q
    tiles = h[: rows * q, : cols * q].reshape(rows, q, cols, q).transpose(0, 2, 1, 3)
    blocks = tiles.reshape(rows, cols, q * q)
    enough = np.isfinite(blocks).mean(axis=2) >= min_fraction
    out = np.full((rows, cols), np.nan)
    if enough.any():
        out[enough] = np.nanmedian(blocks[enough], axis=1)
    return out
