"""Tree canopies in downward (aerial) images: smooth, dark-green, round discs.

A canopy seen from above is a disc of foliage: greener than pavement, gravel or sand and
with far less fine texture than a lawn (leaves blur into a smooth surface at altitude).
The detector thresholds a per-pixel score built from those cues and cleans it
morphologically. A blob is often not a whole disc: canopies are large in the image and
cut by its border, and a higher canopy covers part of a lower one, merging the two into
one blob. So the centres come from the blob *outlines*, not from blob centroids: the
outline points away from the image border are fitted with circles by RANSAC (several per
blob, one after the other), each refined by geometric least squares. A circle is kept
when enough of its rim is seen (``min_coverage`` of the full turn), the blob fills it, and
its centre lies in the image; the centre of a disc cut in half is still exact.
"""

from __future__ import annotations

import math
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
    min_area_px: int = 300
    #: circle radii accepted (pixels)
    min_radius_px: float = 12.0
    max_radius_px: float = 900.0
    #: an outline point within this of a circle is on its rim (pixels)
    rim_tolerance_px: float = 2.0
    #: fraction of the full turn of the rim that must be seen (36 sectors)
    min_coverage: float = 0.4
    #: outline points supporting one circle, at least
    min_rim_points: int = 40
    #: fraction of the circle's in-image area the blob must cover
    min_fill: float = 0.85
    #: outline points this close to the image border are the border's, not the rim's
    border_px: int = 3
    #: the rim must be shaded: brightness just inside it over brightness at 0.6 r, at most
    max_rim_shading: float = 0.85
    #: RANSAC samples per circle and circles per blob, at most
    ransac_iterations: int = 150
    max_circles_per_blob: int = 4
    seed: int = 0


@dataclass(frozen=True, slots=True)
class Canopies:
    """Detected canopies: centres ``(N, 2)`` (u, v), radii ``(N,)`` in pixels, and the
    fraction of each rim seen ``(N,)`` (1 = the whole disc) with the rim fit's RMS (px)."""

    centres: FloatArray
    radii: FloatArray
    coverage: FloatArray
    rms_px: FloatArray

    def __len__(self) -> int:
        return int(self.radii.shape[0])

    @classmethod
    def empty(cls) -> Canopies:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))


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


def _circle_3(p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Circles through point triples ``(S, 3, 2)``: centres ``(S, 2)``, radii ``(S,)``
    (NaN for collinear triples)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2.0 * (
        a[:, 0] * (b[:, 1] - c[:, 1])
        + b[:, 0] * (c[:, 1] - a[:, 1])
        + c[:, 0] * (a[:, 1] - b[:, 1])
    )
    a2, b2, c2 = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
        uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], axis=1)
    r = np.hypot(*(a - centre).T)
    return centre, np.where(np.abs(d) > 1e-9, r, np.nan)


def fit_circle(points: FloatArray, iterations: int = 10) -> tuple[FloatArray, float]:
    """Geometric least-squares circle (Gauss-Newton from the algebraic Kasa fit)."""
    x, y = points[:, 0], points[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    c = np.array([sol[0] / 2, sol[1] / 2])
    r = math.sqrt(max(sol[2] + c @ c, 1e-9))
    for _ in range(iterations):
        d = points - c
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        res = dist - r
        jac = np.column_stack([-d[:, 0] / dist, -d[:, 1] / dist, -np.ones_like(dist)])
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c = c + step[:2]
        r = r + float(step[2])
        if float(np.abs(step).max()) < 1e-4:
            break
    return c, abs(r)


def _coverage(points: FloatArray, centre: FloatArray) -> float:
    ang = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    sectors = np.floor((ang + math.pi) / (2 * math.pi) * 36).astype(np.int64) % 36
    return float(np.unique(sectors).size) / 36.0


def _fill(mask: NDArray[np.uint8], centre: FloatArray, r: float) -> float:
    """Fraction of the circle's in-image pixels that are canopy pixels (on a sparse sample)."""
    h, w = mask.shape
    step = max(1.0, r / 25.0)
    g = np.arange(-r, r + step, step)
    gx, gy = np.meshgrid(g, g)
    inside = gx * gx + gy * gy <= (0.92 * r) ** 2
    u = np.rint(centre[0] + gx[inside]).astype(np.int64)
    v = np.rint(centre[1] + gy[inside]).astype(np.int64)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if not ok.any():
        return 0.0
    return float(mask[v[ok], u[ok]].mean())


def _rim_shading(grey: FloatArray, rim: FloatArray, centre: FloatArray, r: float) -> float:
    """Median over the seen rim of brightness at ``0.93 r`` over brightness at ``0.6 r``.

    A canopy is shaded darker towards its rim (~0.75 of the brightness at 0.6 r); a circle
    fitted through arcs of several canopies has no such profile.
    """
    h, w = grey.shape
    d = rim - centre
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    vals = []
    for f in (0.93, 0.6):
        q = np.rint(centre + f * r * d).astype(np.int64)
        ok = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        vals.append(
            np.where(ok, grey[np.clip(q[:, 1], 0, h - 1), np.clip(q[:, 0], 0, w - 1)], np.nan)
        )
    ratio = vals[0] / np.maximum(vals[1], 1.0)
    ratio = ratio[np.isfinite(ratio)]
    return float(np.median(ratio)) if ratio.size else math.inf


def _circles_in_outline(
    pts: FloatArray,
    mask: NDArray[np.uint8],
    grey: FloatArray,
    cfg: CanopyConfig,
    rng: np.random.Generator,
) -> list[tuple[FloatArray, float, float, float]]:
    """RANSAC circles on one blob's outline points: ``(centre, radius, coverage, rms)``."""
    h, w = mask.shape
    out: list[tuple[FloatArray, float, float, float]] = []
    rest = pts
    for _ in range(cfg.max_circles_per_blob):
        n = rest.shape[0]
        if n < cfg.min_rim_points:
            break
        pick = rng.integers(0, n, size=(cfg.ransac_iterations, 3))
        centre, r = _circle_3(rest[pick])
        good = np.isfinite(r) & (r >= cfg.min_radius_px) & (r <= cfg.max_radius_px)
        if not good.any():
            break
        centre, r = centre[good], r[good]
        # inlier counts of every hypothesis at once
        d = np.abs(
            np.hypot(
                rest[None, :, 0] - centre[:, None, 0],
                rest[None, :, 1] - centre[:, None, 1],
            )
            - r[:, None]
        )
        counts = (d <= cfg.rim_tolerance_px).sum(axis=1)
        best = int(np.argmax(counts))
        if counts[best] < cfg.min_rim_points:
            break
        inl = d[best] <= cfg.rim_tolerance_px
        c, rad = fit_circle(rest[inl])
        # re-gather the rim with the refined circle, refit once
        dist = np.abs(np.hypot(*(rest - c).T) - rad)
        inl = dist <= cfg.rim_tolerance_px
        if int(inl.sum()) < cfg.min_rim_points:
            rest = rest[~(d[best] <= cfg.rim_tolerance_px)]
            continue
        c, rad = fit_circle(rest[inl])
        res = np.hypot(*(rest[inl] - c).T) - rad
        cov = _coverage(rest[inl], c)
        ok = (
            cfg.min_radius_px <= rad <= cfg.max_radius_px
            and cov >= cfg.min_coverage
            and 0 <= c[0] < w
            and 0 <= c[1] < h
            and _fill(mask, c, rad) >= cfg.min_fill
            and _rim_shading(grey, rest[inl], c, rad) <= cfg.max_rim_shading
        )
        if ok:
            out.append((c, rad, cov, float(np.sqrt(np.mean(res * res)))))
        rest = rest[~inl]
    return out


def detect_canopies(image: NDArray[np.uint8], config: CanopyConfig | None = None) -> Canopies:
    """Canopy discs in one downward image (see the module docstring)."""
    return detect_canopies_with_mask(image, config)[0]


def detect_canopies_with_mask(
    image: NDArray[np.uint8], config: CanopyConfig | None = None
) -> tuple[Canopies, NDArray[np.bool_]]:
    """:func:`detect_canopies` and the canopy pixel mask it worked on (:func:`canopy_mask`;
    all False for an unusable image): the mask also marks canopies no disc was fitted to
    (too little rim seen), which still hide the ground and stand above it."""
    cfg = config or CanopyConfig()
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 8 or img.shape[1] < 8:
        return Canopies.empty(), np.zeros(img.shape[:2], bool)
    mask = canopy_mask(img, cfg).astype(np.uint8)
    h, w = mask.shape
    rng = np.random.default_rng(cfg.seed)
    # a light blur: the shading check compares brightness, not single noisy pixels
    grey = cv2.blur(img.astype(np.float32).mean(axis=2), (5, 5))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    found: list[tuple[FloatArray, float, float, float]] = []
    b = cfg.border_px
    for i in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[i])
        if area < cfg.min_area_px:
            continue
        comp = (labels[y : y + bh, x : x + bw] == i).astype(np.uint8)
        contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            continue
        pts = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
        pts += (x, y)
        # the blob's cut along the image border is not a rim
        keep = (pts[:, 0] > b) & (pts[:, 0] < w - 1 - b) & (pts[:, 1] > b) & (pts[:, 1] < h - 1 - b)
        pts = pts[keep]
        if pts.shape[0] > 2000:  # a very long outline: thin it evenly
            pts = pts[:: pts.shape[0] // 1000]
        found += _circles_in_outline(pts, mask, grey, cfg, rng)
    if not found:
        return Canopies.empty(), mask.astype(bool)
    return Canopies(
        np.array([f[0] for f in found], np.float64),
        np.array([f[1] for f in found], np.float64),
        np.array([f[2] for f in found], np.float64),
        np.array([f[3] for f in found], np.float64),
    ), mask.astype(bool)
