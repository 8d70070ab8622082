"""Planar geometry helpers: rasterising shapes onto a grid and point-to-shape distances.

Everything is vectorised over cells; shapes are painted only over their bounding box.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.grid import GridSpec
from semslam.core.types import FloatArray


def _bbox_cells(
    grid: GridSpec, xmin: float, ymin: float, xmax: float, ymax: float
) -> tuple[int, int, int, int] | None:
    """``(r0, r1, c0, c1)`` of the cells whose centres may lie in the box (clipped), or None."""
    res = grid.resolution
    c0 = max(0, int(np.floor((xmin - grid.origin_x) / res - 0.5)))
    c1 = min(grid.cols, int(np.ceil((xmax - grid.origin_x) / res + 0.5)))
    r0 = max(0, int(np.floor((ymin - grid.origin_y) / res - 0.5)))
    r1 = min(grid.rows, int(np.ceil((ymax - grid.origin_y) / res + 0.5)))
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


def _centres(grid: GridSpec, r0: int, r1: int, c0: int, c1: int) -> tuple[FloatArray, FloatArray]:
    xs = grid.origin_x + (np.arange(c0, c1) + 0.5) * grid.resolution
    ys = grid.origin_y + (np.arange(r0, r1) + 0.5) * grid.resolution
    return xs[None, :], ys[:, None]


def points_in_polygon(x: FloatArray, y: FloatArray, poly: FloatArray) -> NDArray[np.bool_]:
    """Even-odd test of points (broadcast ``x``, ``y``) against the polygon ``(V, 2)``."""
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    n = poly.shape[0]
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if y1 == y2:
            continue
        cond = (y1 > y) != (y2 > y)
        xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (x < xc)
    return inside


def fill_polygon(raster: NDArray[np.generic], grid: GridSpec, poly: ArrayLike, value: int) -> None:
    """Set the cells whose centres lie inside ``poly`` to ``value`` (in place)."""
    p = np.asarray(poly, dtype=np.float64)
    box = _bbox_cells(grid, p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max())
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    mask = points_in_polygon(xs, ys, p)
    raster[r0:r1, c0:c1][mask] = value


def fill_disc(
    raster: NDArray[np.generic], grid: GridSpec, cx: float, cy: float, radius: float, value: int
) -> None:
    box = _bbox_cells(grid, cx - radius, cy - radius, cx + radius, cy + radius)
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    mask = (xs - cx) ** 2 + (ys - cy) ** 2 <= radius * radius
    raster[r0:r1, c0:c1][mask] = value


def fill_ellipse(
    raster: NDArray[np.generic],
    grid: GridSpec,
    cx: float,
    cy: float,
    ax: float,
    ay: float,
    value: int,
) -> None:
    box = _bbox_cells(grid, cx - ax, cy - ay, cx + ax, cy + ay)
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    mask = ((xs - cx) / ax) ** 2 + ((ys - cy) / ay) ** 2 <= 1.0
    raster[r0:r1, c0:c1][mask] = value


def segment_distance(
    x: FloatArray, y: FloatArray, x1: float, y1: float, x2: float, y2: float
) -> FloatArray:
    """Distance from points (broadcast ``x``, ``y``) to the segment ``(x1, y1)-(x2, y2)``."""
    dx, dy = x2 - x1, y2 - y1
    L2 = dx * dx + dy * dy
    if L2 <= 0.0:
        return np.hypot(x - x1, y - y1)
    t = np.clip(((x - x1) * dx + (y - y1) * dy) / L2, 0.0, 1.0)
    return np.hypot(x - (x1 + t * dx), y - (y1 + t * dy))


def fill_polyline(
    raster: NDArray[np.generic],
    grid: GridSpec,
    points: ArrayLike,
    width: float,
    value: int,
    closed: bool = False,
) -> None:
    """Paint a band of ``width`` around a polyline (a path, a road)."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    half = 0.5 * width
    pairs = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if closed else [])
    for i, j in pairs:
        (x1, y1), (x2, y2) = p[i], p[j]
        box = _bbox_cells(
            grid, min(x1, x2) - half, min(y1, y2) - half, max(x1, x2) + half, max(y1, y2) + half
        )
        if box is None:
            continue
        r0, r1, c0, c1 = box
        xs, ys = _centres(grid, r0, r1, c0, c1)
        mask = segment_distance(xs, ys, x1, y1, x2, y2) <= half
        raster[r0:r1, c0:c1][mask] = value


def mark_near_segment(
    out: NDArray[np.bool_],
    grid: GridSpec,
    x1: float,
    y1: float,
    x2: float,
    y2: float,
    dist: float,
) -> None:
    """``out |= distance(cell centre, segment) <= dist`` (in place)."""
    box = _bbox_cells(
        grid, min(x1, x2) - dist, min(y1, y2) - dist, max(x1, x2) + dist, max(y1, y2) + dist
    )
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    out[r0:r1, c0:c1] |= segment_distance(xs, ys, x1, y1, x2, y2) <= dist


def mark_near_disc(
    out: NDArray[np.bool_], grid: GridSpec, cx: float, cy: float, radius: float, dist: float
) -> None:
    """``out |= distance(cell centre, disc) <= dist`` (in place)."""
    reach = radius + dist
    box = _bbox_cells(grid, cx - reach, cy - reach, cx + reach, cy + reach)
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    out[r0:r1, c0:c1] |= (xs - cx) ** 2 + (ys - cy) ** 2 <= reach * reach


def mark_in_polygon(out: NDArray[np.bool_], grid: GridSpec, poly: ArrayLike) -> None:
    p = np.asarray(poly, dtype=np.float64)
    box = _bbox_cells(grid, p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max())
    if box is None:
        return
    r0, r1, c0, c1 = box
    xs, ys = _centres(grid, r0, r1, c0, c1)
    out[r0:r1, c0:c1] |= points_in_polygon(xs, ys, p)


def rect(cx: float, cy: float, w: float, h: float, angle: float = 0.0) -> FloatArray:
    """Corners ``(4, 2)`` of a rectangle (counter-clockwise) centred at ``(cx, cy)``."""
    c, s = np.cos(angle), np.sin(angle)
    local = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def ellipse(cx: float, cy: float, ax: float, ay: float, n: int = 48) -> FloatArray:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + ax * np.cos(t), cy + ay * np.sin(t)], axis=1)
