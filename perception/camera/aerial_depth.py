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
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from semslam.core.errors import UsageError
from semslam.core.records import CameraModel
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

#: the sweep works on images this many times smaller each way (a power of 2)
SCALE = 2
#: correlation window (pixels of the reduced image, odd)
WINDOW_PX = 9
#: a height is kept when its window's correlation is at least this
MIN_SCORE = 0.8
#: ... and every candidate more than ``UNIQUE_STEPS`` away scores at most this below it
UNIQUE_MARGIN = 0.05
UNIQUE_STEPS = 2
#: ... and the window's grey-level standard deviation is at least this (0..255)
#: (1: a crown's shaded side is faint; at 3, 37 % of the pixels 5-10 m up told nothing
#: and their patches were taken for ground, at 1 15 %, with the same height errors)
MIN_TEXTURE = 1.0
#: candidate spacing along the epipolar direction (half-resolution pixels)
STEP_PX = 2.0
#: the sweep stops this far below the higher camera (m)
MIN_DEPTH_M = 4.0
#: and starts this far below the ground (m): the ground's own candidates on both sides
HEIGHT_MIN_M = -1.0
#: a pixel whose window correlates at least this well at the ground's height is ground
#: (park seed 2, volume crowns, 11 frames: 83 % of the ground's pixels, 0.1 % of those
#: 10-30 m up, 4 % of those 5-10 m up); below ``NOT_GROUND_SCORE`` it is not ground
GROUND_SCORE = 0.75
NOT_GROUND_SCORE = 0.5
#: a measured height within this of the ground (m) is the ground
GROUND_BAND_M = 1.0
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
    #: the correlation at the ground's own height (0), NaN where no view saw the pixel
    ground_score: FloatArray | None = None

    @property
    def measured(self) -> np.ndarray:
        return np.isfinite(self.height)

    def surface(self) -> FloatArray:
        """The height of what each pixel shows: the measured height, else 0 where the
        pixel's window correlates at the ground's height (``GROUND_SCORE``: the ground,
        whose candidate was not unique, as on a repeating texture), else NaN."""
        g = (
            self.ground_score
            if self.ground_score is not None
            else np.full_like(self.height, np.nan)
        )
        with np.errstate(invalid="ignore"):
            ground = g >= GROUND_SCORE
        return np.where(self.measured, self.height, np.where(ground, 0.0, np.nan))

    def not_ground(self) -> np.ndarray:
        """Pixels shown not to be ground: textured and seen in a view, their window
        correlating at the ground's height below ``NOT_GROUND_SCORE``, and no height
        near the ground measured (a crown's shaded side, which the sweep cannot place)."""
        if self.ground_score is None:
            return np.zeros(self.height.shape, bool)
        with np.errstate(invalid="ignore"):
            low = self.ground_score < NOT_GROUND_SCORE
            near_ground = self.height <= GROUND_BAND_M
        return low & ~near_ground

    def pixels(self) -> FloatArray:
        """``(rows * cols, 2)`` full-resolution ``(u, v)`` of every grid pixel, row-major."""
        rows, cols = self.height.shape
        v, u = np.mgrid[0:rows, 0:cols]
        c = 0.5 * (SCALE - 1)
        return np.column_stack([SCALE * u.ravel() + c, SCALE * v.ravel() + c])


def half_grey(image: np.ndarray) -> np.ndarray:
    """The reduced float32 grey image the sweep works on (from RGB or grey): ``SCALE``
    times smaller each way (a Gaussian pyramid)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    out: np.ndarray = img.astype(np.float32)
    for _ in range(int(math.log2(SCALE))):
        out = np.asarray(cv2.pyrDown(out), np.float32)
    return out


def _shape(model: CameraModel) -> tuple[int, int]:
    """The reduced image's shape (``cv2.pyrDown`` rounds up)."""
    h, w = model.height, model.width
    for _ in range(int(math.log2(SCALE))):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def _affine(model: CameraModel, a_from_b: Pose2, depth_a: float, depth_b: float) -> FloatArray:
    """2x3 map from a half-resolution pixel of A to B's, for a plane ``depth_a`` below
    A's camera and ``depth_b`` below B's."""
    fx, fy = model.fx / SCALE, model.fy / SCALE
    cx, cy = (model.cx + 0.5) / SCALE - 0.5, (model.cy + 0.5) / SCALE - 0.5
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


def _inside(
    m: FloatArray, us: FloatArray, vs: FloatArray, hi: tuple[float, float], lo: float
) -> np.ndarray:
    """Where the affine map ``m`` sends the pixel grid ``(us, vs)`` inside
    ``[lo, hi[0]] x [lo, hi[1]]``: per row, the interval of columns (both coordinates
    are linear in the column), compared once per pixel."""
    u_lo = np.full(vs.shape, -np.inf)
    u_hi = np.full(vs.shape, np.inf)
    for row, top in ((m[0], hi[0]), (m[1], hi[1])):
        c = row[1] * vs.astype(np.float64) + row[2]  # the coordinate at column 0, per row
        a = float(row[0])
        if abs(a) < 1e-12:
            out = (c < lo) | (c > top)
            u_hi[out] = -np.inf
            continue
        e0, e1 = (lo - c) / a, (top - c) / a
        np.maximum(u_lo, np.minimum(e0, e1), out=u_lo)
        np.minimum(u_hi, np.maximum(e0, e1), out=u_hi)
    return (us[None, :] >= u_lo[:, None]) & (us[None, :] <= u_hi[:, None])


@dataclass(frozen=True, slots=True)
class View:
    """A second frame for the sweep: its :func:`half_grey` image, its pose in frame A's
    robot frame (``a_from_b``) and its camera's height above the ground (m)."""

    grey: np.ndarray
    a_from_b: Pose2
    altitude: float


def sweep_heights(
    grey_a: np.ndarray,
    model: CameraModel,
    altitude_a: float,
    views: Sequence[View],
    *,
    min_depth_m: float = MIN_DEPTH_M,
    height_min_m: float = HEIGHT_MIN_M,
    min_score: float = MIN_SCORE,
) -> HeightMap:
    """Heights of frame A's pixels seen again in ``views`` (see the module docstring):
    each candidate's correlation is averaged over the views that see the pixel's window
    (a view less than ``MIN_BASELINE_M`` from A is left out).

    Several baselines (multi-baseline stereo): a texture that repeats along the motion
    (the simulator's material tiles repeat every 4 m) matches itself at a wrong height
    that depends on the baseline, so averaging two baselines keeps only the true height.
    ``grey_a``: :func:`half_grey` of frame A; ``altitude_a``: its camera's height above
    the ground (m).
    """
    h, w = grey_a.shape
    if (h, w) != _shape(model) or any(v.grey.shape != (h, w) for v in views):
        raise UsageError(
            f"aerial depth: images of {grey_a.shape} and "
            f"{[v.grey.shape for v in views]} do not match the "
            f"{model.width}x{model.height} camera at half resolution"
        )
    if not views or min(altitude_a, *(v.altitude for v in views)) <= min_depth_m:
        raise UsageError(
            f"aerial depth: needs at least one view, and altitudes "
            f"{[altitude_a, *(v.altitude for v in views)]} above the sweep's minimum depth "
            f"{min_depth_m} m"
        )
    nan = np.full((h, w), np.nan)
    # a view too near A (hovering, turning on the spot) measures nothing
    views = [v for v in views if math.hypot(v.a_from_b.x, v.a_from_b.y) >= MIN_BASELINE_M]
    if not views:
        return HeightMap(nan, nan.copy(), nan.copy())
    baseline = max(math.hypot(v.a_from_b.x, v.a_from_b.y) for v in views)
    # inverse depth below A: from the lowest candidate to min depth below every camera
    lifts = [v.altitude - altitude_a for v in views]
    inv_lo = 1.0 / (altitude_a - height_min_m)
    inv_hi = 1.0 / max(min_depth_m, min_depth_m - min(lifts))
    n = max(2, math.ceil((inv_hi - inv_lo) * model.fx / SCALE * baseline / STEP_PX) + 1)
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

    def correlation(depth_a: float) -> np.ndarray:
        """The views' mean correlation of every pixel at ``depth_a`` below A (-inf
        where a window leaves a view)."""
        total = np.zeros((h, w), np.float32)
        seen = np.zeros((h, w), np.float32)
        for view, lift in zip(views, lifts, strict=True):
            m = _affine(model, view.a_from_b, depth_a, depth_a + lift)
            # B sampled at m @ (u, v, 1); a window is valid when it maps inside B
            bw = cv2.warpAffine(view.grey, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            valid = _inside(m, us, vs, (w - 1 - margin, h - 1 - margin), margin)
            mean_b = cv2.blur(bw, win)
            var_b = np.asarray(cv2.blur(bw * bw, win), np.float32)
            var_b -= mean_b * mean_b
            cov = np.asarray(cv2.blur(a * bw, win), np.float32)
            cov -= mean_a * mean_b
            # a flat window correlates with nothing (its variance floored at the
            # texture's); in place: cov / sqrt(var_a_floor * max(var_b, floor))
            np.maximum(var_b, MIN_TEXTURE**2, out=var_b)
            np.multiply(var_a_floor, var_b, out=var_b)
            np.sqrt(var_b, out=var_b)
            np.divide(cov, var_b, out=cov)
            cov[~valid] = 0.0
            total += cov
            seen += valid
        with np.errstate(invalid="ignore", divide="ignore"):
            np.divide(total, seen, out=total)
        total[seen == 0] = -np.inf
        return total

    for i, q in enumerate(inv.tolist()):
        scores[i] = correlation(1.0 / q)
    on_ground = correlation(altitude_a)
    ground_score = np.where(
        np.isfinite(on_ground) & (std_a >= MIN_TEXTURE), on_ground, np.nan
    ).astype(np.float64)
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
    return HeightMap(np.where(ok, height, np.nan), score.astype(np.float64), ground_score)


def patch_heights(
    heights: HeightMap, patch_px: int, min_fraction: float = 0.25, unknown: float = 0.0
) -> FloatArray:
    """The height of what each ``patch_px`` square patch of the full-resolution image
    shows (the patch grid of ``perception.camera.terrain_cues.ground_cues``): over the
    patch's pixels that say something (:meth:`HeightMap.surface` or
    :meth:`HeightMap.not_ground`), the median raised height when most of them are
    raised (above ``GROUND_BAND_M``), 0 when most are ground, NaN when most are shown
    not to be ground with no height measured; ``unknown`` when fewer than
    ``min_fraction`` of its pixels say anything (0: the ground, as without stereo; NaN:
    no claim where its content lies)."""
    if patch_px < SCALE or patch_px % SCALE:
        raise UsageError(
            f"aerial depth: patch size must be a multiple of {SCALE} pixels, got {patch_px}"
        )
    q = patch_px // SCALE
    surf = heights.surface()
    rows, cols = surf.shape[0] // q, surf.shape[1] // q

    def tiles(a: np.ndarray) -> np.ndarray:
        t = a[: rows * q, : cols * q].reshape(rows, q, cols, q).transpose(0, 2, 1, 3)
        return t.reshape(rows, cols, q * q)

    h = tiles(surf)
    with np.errstate(invalid="ignore"):
        raised = h > GROUND_BAND_M
        ground = h <= GROUND_BAND_M
    against = tiles(heights.not_ground()) & ~raised & ~ground
    n_raised, n_ground, n_against = raised.sum(2), ground.sum(2), against.sum(2)
    told = n_raised + n_ground + n_against
    enough = told >= min_fraction * q * q
    out = np.where(enough, 0.0, unknown)
    lifted = (n_raised * 2 > told) & enough
    if lifted.any():
        out[lifted] = np.nanmedian(np.where(raised, h, np.nan)[lifted], axis=1)
    hidden = (n_against * 2 > told) & enough
    out[hidden] = np.nan
    return out
