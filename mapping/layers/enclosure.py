"""How enclosed a place is: the fraction of directions in which the map holds an obstacle
within a few metres.

A cylinder the lidar sees could be a tree or an indoor pillar; the object class matters
(a tree gets a canopy that aerial robots avoid, "trees within 5 m" must not return
pillars). The terrain under it decides when a camera saw it; a lidar-only map has no
terrain, but a room has walls on every side and a park does not: rays cast from a pillar
meet walls in almost every direction, rays from a tree mostly run into free or unseen
space (other trunks are thin).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.grid import GridSpec
from semslam.core.types import FloatArray

#: rays cast from each place
ENCLOSURE_RAYS = 32
#: how far a ray looks for an obstacle (m): the walls of a 20 m hall from its pillars
ENCLOSURE_REACH = 12.0
#: at least this fraction of the rays meeting an obstacle makes a place enclosed (a hall
#: with a door or two open still passes; a tree beside a building does not)
ENCLOSED_FRACTION = 0.5


def enclosed_fraction(
    grid: GridSpec,
    occupied: NDArray[np.bool_],
    xy: ArrayLike,
    skip: ArrayLike = 0.0,
    reach: float = ENCLOSURE_REACH,
    rays: int = ENCLOSURE_RAYS,
) -> FloatArray:
    """Per point of ``xy`` ``(N, 2)``, the fraction of ``rays`` equally spaced directions
    in which an ``occupied`` cell of ``grid`` lies between ``skip`` (m; per point or one
    value: the object's own radius, so that its cells do not count) and ``reach``.

    Rays are sampled every half cell; leaving the grid counts as meeting nothing."""
    p = np.asarray(xy, np.float64).reshape(-1, 2)
    occ = np.asarray(occupied, bool)
    if occ.shape != grid.shape:
        raise ValueError(f"occupied: expected shape {grid.shape}, got {occ.shape}")
    n = p.shape[0]
    if n == 0 or not occ.any():
        return np.zeros(n)
    start = np.broadcast_to(np.asarray(skip, np.float64), (n,)) + grid.resolution
    step = 0.5 * grid.resolution
    dist = np.arange(0.0, reach, step)  # (S,)
    ang = np.arange(rays) * (2.0 * np.pi / rays)
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (R, 2)
    # (N, R, S) sample points
    d = start[:, None, None] + dist[None, None, :]
    px = p[:, 0, None, None] + dirs[None, :, 0, None] * d
    py = p[:, 1, None, None] + dirs[None, :, 1, None] * d
    col = np.floor((px - grid.origin_x) / grid.resolution).astype(np.int64)
    row = np.floor((py - grid.origin_y) / grid.resolution).astype(np.int64)
    inside = (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
    hit = np.zeros(row.shape, bool)
    hit[inside] = occ[row[inside], col[inside]]
    within = d <= reach
    return np.asarray((hit & within).any(axis=2).mean(axis=1), np.float64)


def enclosed(
    grid: GridSpec,
    occupied: NDArray[np.bool_],
    xy: ArrayLike,
    skip: ArrayLike = 0.0,
) -> NDArray[np.bool_]:
    """Whether each point is enclosed: :data:`ENCLOSED_FRACTION` of the rays meet an
    obstacle within :data:`ENCLOSURE_REACH`."""
    return enclosed_fraction(grid, occupied, xy, skip) >= ENCLOSED_FRACTION


__all__ = ["ENCLOSED_FRACTION", "ENCLOSURE_REACH", "enclosed", "enclosed_fraction"]
