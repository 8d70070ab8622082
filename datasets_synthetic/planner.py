"""Route planning for the ground robot: loops of waypoints on navigable terrain.

A coarse planning grid marks the cells where the robot (its radius plus a following
margin) fits on ground-navigable terrain. Waypoints are drawn from the largest
connected free region, preferring places near landmarks (the lidar sees only 6 m), and
joined by shortest paths (Dijkstra on the 8-connected grid; the edge cost grows near
obstacles and far from landmarks). The route is the loop ``w0 -> w1 -> ... -> w0``,
driven repeatedly (alternating direction) so that places are revisited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from datasets_synthetic.errors import SimulationError
from datasets_synthetic.navigability import (
    GROUND_ROBOT_RADIUS,
    aerial_navigable,
    ground_navigable,
    terrain_on_grid,
)
from datasets_synthetic.world import World
from semslam.core.classes import class_code
from semslam.core.grid import GridSpec
from semslam.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class PlanningMap:
    grid: GridSpec
    free: NDArray[np.bool_]
    cost: FloatArray


def planning_map(
    world: World, margin: float = 0.25, max_cells: int = 400_000, platform: str = "ground"
) -> PlanningMap:
    x0, y0, x1, y1 = world.bounds
    area = (x1 - x0) * (y1 - y0)
    res = max(0.1, math.sqrt(area / max_cells))
    grid = GridSpec.covering(x0, y0, x1, y1, res)
    if platform == "aerial":
        free = aerial_navigable(world, grid).astype(bool)
        free[[0, -1], :] = False
        free[:, [0, -1]] = False
        free = ndimage.distance_transform_edt(free) * res > margin
    else:
        free = ground_navigable(world, grid, GROUND_ROBOT_RADIUS + margin).astype(bool)
    if not free.any():
        raise SimulationError(f"world {world.name}: no ground-navigable place for the robot")
    # keep the largest connected region
    labels, _n = ndimage.label(free, structure=np.ones((3, 3)))
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    free = labels == int(np.argmax(sizes))
    # obstacle clearance and landmark proximity, in metres
    clear = ndimage.distance_transform_edt(free) * res
    lm = np.ones(grid.shape, dtype=bool)
    pts = np.concatenate([world.cyl_xy, world.walls[:, :2], world.walls[:, 2:]])
    if world.n_walls:
        # sample wall interiors too
        t = np.linspace(0, 1, 9)[1:-1]
        w = world.walls
        inner = w[:, None, :2] * (1 - t)[None, :, None] + w[:, None, 2:] * t[None, :, None]
        pts = np.concatenate([pts, inner.reshape(-1, 2)])
    cells = grid.world_to_cell(pts)
    cells = cells[grid.contains(cells)]
    lm[cells[:, 0], cells[:, 1]] = False
    far = ndimage.distance_transform_edt(lm) * res
    cost = 1.0 + 1.5 * np.exp(-np.maximum(clear - 0.2, 0) / 0.6)
    if platform == "ground":
        # stay where the lidar (6 m) sees landmarks
        cost = cost + 0.8 * np.clip((far - 3.5) / 2.0, 0, 1)
        # robots prefer paved ways to lawns and loose ground
        terrain = terrain_on_grid(world, grid)
        table = np.zeros(256)
        for name, extra in (("grass", 1.0), ("gravel", 0.15), ("sand", 0.8)):
            table[class_code(name)] = extra
        cost = cost + table[terrain]
    return PlanningMap(grid, free, np.where(free, cost, np.inf))


def _graph(pm: PlanningMap) -> sparse.csr_matrix:
    rows, cols = pm.grid.shape
    index = np.arange(rows * cols).reshape(rows, cols)
    src, dst, wgt = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        a = index[r0:r1, c0:c1]
        b = index[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
        fa = pm.free.ravel()[a]
        fb = pm.free.ravel()[b]
        ok = fa & fb
        if dr and dc:
            # no diagonal squeeze between two blocked cells
            ok &= pm.free.ravel()[a + dc] & pm.free.ravel()[a + dr * cols]
        length = math.hypot(dr, dc) * pm.grid.resolution
        ca, cb = pm.cost.ravel()[a[ok]], pm.cost.ravel()[b[ok]]
        w = length * 0.5 * (ca + cb)
        src += [a[ok], b[ok]]
        dst += [b[ok], a[ok]]
        wgt += [w, w]
    n = rows * cols
    return sparse.csr_matrix(
        (np.concatenate(wgt), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
    )


def plan_loop(
    world: World,
    rng: np.random.Generator,
    loop_length: float,
    n_waypoints: int = 6,
    margin: float = 0.25,
    platform: str = "ground",
) -> FloatArray:
    """A closed route ``(N, 2)`` of about ``loop_length`` metres (first point == last)."""
    key = ("plan", platform, margin)
    if key not in world._cache:
        pm0 = planning_map(world, margin, platform=platform)
        world._cache[key] = (pm0, _graph(pm0))
    pm, graph = world._cache[key]
    g = pm.grid
    free_idx = np.flatnonzero(pm.free.ravel())
    cost = pm.cost.ravel()[free_idx]
    weights = 1.0 / cost**8
    start = int(rng.choice(free_idx, p=weights / weights.sum()))
    radius = max(2.0, loop_length / (2 * math.pi) * 1.2)
    xy = g.cell_to_world(np.stack(np.unravel_index(free_idx, g.shape), axis=1))
    sxy = g.cell_to_world(np.array([np.unravel_index(start, g.shape)]))[0]
    # waypoints: around a ring of ``radius`` through the start; its centre lies towards
    # the middle of the free region (so the ring stays inside the world)
    middle = xy.mean(axis=0)
    towards = middle - sxy
    dist_mid = float(np.hypot(*towards))
    if dist_mid < 1e-6:
        phi = rng.uniform(-math.pi, math.pi)
        towards, dist_mid = np.array([math.cos(phi), math.sin(phi)]), 1.0
    phi = math.atan2(towards[1], towards[0]) + rng.uniform(-0.6, 0.6)
    radius = min(radius, max(2.0, 0.5 * dist_mid + 0.25 * radius))
    centre = sxy + radius * np.array([math.cos(phi), math.sin(phi)])
    ang0 = math.atan2(sxy[1] - centre[1], sxy[0] - centre[0])
    wps = [start]
    for k in range(1, n_waypoints):
        a = ang0 + 2 * math.pi * k / n_waypoints
        target = centre + radius * np.array([math.cos(a), math.sin(a)])
        d = np.hypot(*(xy - target).T)
        score = d + 6.0 * (cost - 1.0) + rng.uniform(0, 1.0, d.shape)
        wps.append(int(free_idx[int(np.argmin(score))]))
    wps.append(start)
    limit = 4.0 * loop_length + 20.0
    dist, pred = csgraph.dijkstra(
        graph, indices=np.array(wps[:-1]), return_predecessors=True, limit=limit
    )
    if not np.all(np.isfinite(dist[np.arange(len(wps) - 1), wps[1:]])):
        dist, pred = csgraph.dijkstra(graph, indices=np.array(wps[:-1]), return_predecessors=True)
    route: list[int] = []
    for k in range(len(wps) - 1):
        a, b = wps[k], wps[k + 1]
        if not np.isfinite(dist[k, b]):
            continue
        seg = [b]
        while seg[-1] != a:
            seg.append(int(pred[k, seg[-1]]))
        seg.reverse()
        route += seg if not route else seg[1:]
    if len(route) < 2:
        raise SimulationError(f"world {world.name}: could not plan a route")
    cells = np.stack(np.unravel_index(np.array(route), g.shape), axis=1)
    pts = g.cell_to_world(cells)
    keep = np.concatenate([[True], np.any(np.diff(pts, axis=0) != 0, axis=1)])
    return pts[keep]


def pure_pursuit_target(
    route: FloatArray, cum: FloatArray, s: float, lookahead: float
) -> tuple[float, float]:
    """The route point ``lookahead`` metres beyond arc length ``s`` (wrapping around)."""
    total = float(cum[-1])
    q = (s + lookahead) % total
    i = int(np.searchsorted(cum, q, side="right")) - 1
    i = min(max(i, 0), route.shape[0] - 2)
    seg = cum[i + 1] - cum[i]
    f = 0.0 if seg <= 0 else (q - cum[i]) / seg
    p = route[i] + f * (route[i + 1] - route[i])
    return float(p[0]), float(p[1])
