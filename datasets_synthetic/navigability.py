"""The truth navigability rules: one module holds every constant (the map-layers code
classifies to match exactly these rules; see docs/simulation.md).

Ground: a cell is navigable when its terrain class is one of
:data:`GROUND_NAVIGABLE_TERRAIN` **and** the distance from the cell centre to the
nearest obstacle (wall segment, cylinder or pole disc, bench, building footprint) is
greater than :data:`GROUND_ROBOT_RADIUS`. Water, steep, stairs, building and obstacle
cells are never ground-navigable (they are not in the list).

Aerial: every cell is navigable except the cells inside an obstacle taller than
:data:`AERIAL_MIN_ALTITUDE` (tall buildings, tall walls, and tall trees: for a tree the
obstacle is its canopy disc). Terrain does not
matter for aerial robots.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.geometry import mark_in_polygon, mark_near_disc, mark_near_segment
from semslam.core.classes import class_code
from semslam.core.grid import GridSpec

if TYPE_CHECKING:
    from datasets_synthetic.world import World

#: terrain classes a ground robot can drive on
GROUND_NAVIGABLE_TERRAIN: tuple[str, ...] = ("floor", "pavement", "road", "grass", "gravel", "sand")
GROUND_NAVIGABLE_CODES: tuple[int, ...] = tuple(class_code(n) for n in GROUND_NAVIGABLE_TERRAIN)
#: the ground robot's radius (m): cells closer than this to an obstacle are not navigable
GROUND_ROBOT_RADIUS = 0.3
#: the aerial robot's minimum flying altitude (m): only taller obstacles block it
AERIAL_MIN_ALTITUDE = 10.0
#: half the thickness (m) given to a wall when "inside" it is asked (walls are segments)
WALL_HALF_THICKNESS = 0.05

PLATFORMS = ("ground", "aerial")


def terrain_on_grid(world: World, grid: GridSpec) -> NDArray[np.uint8]:
    """The world's terrain class at every cell centre of ``grid`` (0 outside the world)."""
    xs, ys = grid.cell_centres()
    cells = world.grid.world_to_cell(np.stack([xs.ravel(), ys.ravel()], axis=1))
    ok = world.grid.contains(cells)
    out = np.zeros(xs.size, dtype=np.uint8)
    out[ok] = world.terrain[cells[ok, 0], cells[ok, 1]]
    return out.reshape(grid.shape)


def obstacle_near_mask(world: World, grid: GridSpec, dist: float) -> NDArray[np.bool_]:
    """True where the cell centre is within ``dist`` of an obstacle (or inside one)."""
    near = np.zeros(grid.shape, dtype=bool)
    for x1, y1, x2, y2 in world.walls:
        mark_near_segment(near, grid, float(x1), float(y1), float(x2), float(y2), dist)
    for (cx, cy), r in zip(world.cyl_xy, world.cyl_radius, strict=True):
        mark_near_disc(near, grid, float(cx), float(cy), float(r), dist)
    for poly, _h in world.buildings():
        mark_in_polygon(near, grid, poly)
    return near


def ground_navigable(
    world: World, grid: GridSpec, radius: float = GROUND_ROBOT_RADIUS
) -> NDArray[np.uint8]:
    """1 where the ground robot (a disc of ``radius``) may stand with its centre there."""
    terrain = terrain_on_grid(world, grid)
    ok = np.isin(terrain, np.array(GROUND_NAVIGABLE_CODES, dtype=np.uint8))
    ok &= ~obstacle_near_mask(world, grid, radius)
    return ok.astype(np.uint8)


def aerial_navigable(
    world: World, grid: GridSpec, min_altitude: float = AERIAL_MIN_ALTITUDE
) -> NDArray[np.uint8]:
    """1 everywhere except inside obstacles taller than ``min_altitude``."""
    blocked = np.zeros(grid.shape, dtype=bool)
    for (x1, y1, x2, y2), h in zip(world.walls, world.wall_height, strict=True):
        if h > min_altitude:
            mark_near_segment(
                blocked, grid, float(x1), float(y1), float(x2), float(y2), WALL_HALF_THICKNESS
            )
    tops = np.maximum(world.cyl_radius, world.cyl_canopy)
    for (cx, cy), r, h in zip(world.cyl_xy, tops, world.cyl_height, strict=True):
        if h > min_altitude:
            mark_near_disc(blocked, grid, float(cx), float(cy), float(r), 0.0)
    for poly, h in world.buildings():
        if h > min_altitude:
            mark_in_polygon(blocked, grid, poly)
    return (~blocked).astype(np.uint8)


def navigable_rasters(world: World, grid: GridSpec) -> dict[str, NDArray[np.uint8]]:
    return {"ground": ground_navigable(world, grid), "aerial": aerial_navigable(world, grid)}
