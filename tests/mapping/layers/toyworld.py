"""A small seeded numpy world for the layer tests: terrain patches, buildings, cylinders
and walls, with the simulator's truth navigability semantics, a 2D lidar and image cues.

Truth (as datasets_synthetic/navigability.py defines it): ground navigable = terrain in
{floor, pavement, road, grass, gravel, sand} and centre distance to the nearest obstacle
(wall, cylinder, building footprint) > 0.3 m; aerial navigable = not inside an obstacle
taller than 10 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mapping.layers.evidence import obstacle_distance
from semslam.core.classes import TERRAIN_CLASSES, class_code
from semslam.core.cues import ImageCues
from semslam.core.grid import GridSpec
from semslam.core.records import LidarSpec

GROUND_OK = ("floor", "pavement", "road", "grass", "gravel", "sand")
WALL_THICKNESS = 0.1


@dataclass(frozen=True)
class ToyWorld:
    grid: GridSpec
    terrain: NDArray[np.uint8]
    #: exact centre-to-surface distance to the nearest obstacle (0 inside)
    distance: NDArray[np.float32]
    #: obstacle height per cell (0 where there is none)
    height: NDArray[np.float32]
    occupied: NDArray[np.bool_]
    nav_ground: NDArray[np.uint8]
    nav_aerial: NDArray[np.uint8]
    circles: NDArray[np.float64]  # (n, 3) x, y, r
    walls: NDArray[np.float64]  # (m, 4)
    buildings: NDArray[np.float64]  # (k, 5) x0, y0, x1, y1, height

    @property
    def truth_nav(self) -> dict[str, NDArray[np.uint8]]:
        return {"ground": self.nav_ground, "aerial": self.nav_aerial}

    def segments(self) -> NDArray[np.float64]:
        """Every surface a lidar beam can hit, as segments (walls, building edges)."""
        segs = [self.walls]
        for x0, y0, x1, y1, _h in self.buildings:
            segs.append(
                np.array([[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]])
            )
        return np.concatenate(segs)


def make_world(seed: int, width: float = 24.0, height: float = 18.0, res: float = 0.1) -> ToyWorld:
    rng = np.random.default_rng(seed)
    grid = GridSpec.covering(0.0, 0.0, width, height, res)
    X, Y = grid.cell_centres()
    terrain = np.full(grid.shape, class_code("floor"), np.uint8)
    patches = ["pavement", "road", "grass", "gravel", "sand", "grass", "water", "steep", "stairs"]
    for name in patches:
        w, h = rng.uniform(2.5, 6.0, 2)
        x0, y0 = rng.uniform(0, width - w), rng.uniform(0, height - h)
        terrain[(X >= x0) & (X < x0 + w) & (Y >= y0) & (Y < y0 + h)] = class_code(name)
    # two buildings: one tall (no-fly), one low
    buildings = []
    for bh in (rng.uniform(15, 30), rng.uniform(3, 8)):
        w, h = rng.uniform(2.5, 4.0, 2)
        x0, y0 = rng.uniform(1, width - w - 1), rng.uniform(1, height - h - 1)
        buildings.append([x0, y0, x0 + w, y0 + h, bh])
    b = np.array(buildings)
    circles = np.stack(
        [
            rng.uniform(1, width - 1, 10),
            rng.uniform(1, height - 1, 10),
            rng.uniform(0.12, 0.45, 10),
        ],
        1,
    )
    walls = []
    for _ in range(3):
        x, y = rng.uniform(2, width - 2), rng.uniform(2, height - 2)
        a = rng.uniform(0, np.pi)
        L = rng.uniform(2, 5)
        walls.append([x, y, x + L * np.cos(a), y + L * np.sin(a)])
    wl = np.array(walls)
    dist, inside = obstacle_distance(grid, circles, wl, WALL_THICKNESS, reach=np.inf)
    hgt = np.zeros(grid.shape, np.float32)
    hgt[inside] = 2.0
    terrain[inside] = class_code("obstacle")
    bsegs = []
    for x0, y0, x1, y1, bh in b:
        bsegs += [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]
        inb = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        terrain[inb] = class_code("building")
        hgt[inb] = bh
    bd, _ = obstacle_distance(grid, (), np.array(bsegs), 0.0, reach=np.inf)
    in_b = terrain == class_code("building")
    bd[in_b] = 0.0
    dist = np.minimum(dist, bd)
    occupied = dist <= 0
    ok = np.isin(terrain, [class_code(c) for c in GROUND_OK])
    nav_g = (ok & (dist > 0.3)).astype(np.uint8)
    nav_a = (hgt <= 10.0).astype(np.uint8)
    return ToyWorld(grid, terrain, dist, hgt, occupied, nav_g, nav_a, circles, wl, b)


def lidar_spec(range_max: float = 6.0, beams: int = 360) -> LidarSpec:
    return LidarSpec(-np.pi, 2 * np.pi / beams, beams, 0.05, range_max, 5.0)


def path(world: ToyWorld, step: float = 0.4) -> NDArray[np.float64]:
    """A lawn-mower path, keeping only poses with clearance (world_from_robot rows)."""
    w = world.grid.cols * world.grid.resolution
    h = world.grid.rows * world.grid.resolution
    rows = []
    for i, y in enumerate(np.arange(1.5, h - 1.0, 3.0)):
        xs = np.arange(1.0, w - 1.0, step)
        if i % 2:
            xs = xs[::-1]
        th = 0.0 if i % 2 == 0 else np.pi
        rows += [[x, y, th] for x in xs]
    p = np.array(rows)
    cells = world.grid.world_to_cell(p[:, :2])
    keep = world.distance[cells[:, 0], cells[:, 1]] > 0.5
    return p[keep]


def scan(
    world: ToyWorld, pose: NDArray[np.float64], spec: LidarSpec, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Ranges of one 360-beam scan (inf: no return), with 1 cm noise."""
    a = spec.angles() + pose[2]
    d = np.stack([np.cos(a), np.sin(a)], 1)
    o = pose[:2]
    best = np.full(a.shape[0], np.inf)
    for cx, cy, r in world.circles:
        oc = o - np.array([cx, cy])
        b = d @ oc
        c = oc @ oc - r * r
        disc = b * b - c
        t = -b - np.sqrt(np.maximum(disc, 0))
        hit = (disc >= 0) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    for x1, y1, x2, y2 in world.segments():
        e = np.array([x2 - x1, y2 - y1])
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        q = np.array([x1, y1]) - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (q[0] * (-e[1]) - q[1] * (-e[0])) / den
            u = (d[:, 0] * q[1] - d[:, 1] * q[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    noisy = best + rng.normal(0, 0.01, best.shape)
    return np.where(best < spec.range_max, noisy, np.inf)


def _noisy_likelihood(
    truth: NDArray[np.uint8], correct: float, rng: np.random.Generator
) -> NDArray[np.float32]:
    n, c = truth.shape[0], len(TERRAIN_CLASSES)
    lik = rng.dirichlet(np.ones(c - 1), size=n) * (1 - correct)
    lik = np.concatenate([np.zeros((n, 1)), lik], 1)
    lik[np.arange(n), truth] += correct
    return lik.astype(np.float32)


def ground_camera_cues(
    world: ToyWorld,
    poses: NDArray[np.float64],
    rng: np.random.Generator,
    reach: float = 6.0,
    fov: float = np.pi,
    correct: float = 0.6,
    every: int = 2,
) -> ImageCues:
    """Ground points in front of the robot (within ``reach`` and ``fov``), with noisy
    per-class likelihoods of the true terrain under them."""
    X, Y = world.grid.cell_centres()
    xy = np.stack([X.ravel(), Y.ravel()], 1)
    t = world.terrain.ravel()
    pts, labs = [], []
    for p in poses[::every]:
        rel = xy - p[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - p[2])))
        sel = np.flatnonzero((dist < reach) & (np.abs(bearing) < fov / 2))
        sel = rng.choice(sel, size=sel.size // 3, replace=False)
        pts.append(xy[sel] + rng.uniform(-0.04, 0.04, (sel.size, 2)))
        labs.append(t[sel])
    P = np.concatenate(pts)
    L = np.concatenate(labs)
    return ImageCues(P, _noisy_likelihood(L, correct, rng), np.ones(P.shape[0]))


def aerial_cues(
    world: ToyWorld, rng: np.random.Generator, correct: float = 0.5, per_cell: int = 2
) -> ImageCues:
    """Per-class likelihood points covering the whole world (an aerial survey)."""
    X, Y = world.grid.cell_centres()
    xy = np.repeat(np.stack([X.ravel(), Y.ravel()], 1), per_cell, axis=0)
    t = np.repeat(world.terrain.ravel(), per_cell)
    xy = xy + rng.uniform(-0.04, 0.04, xy.shape)
    return ImageCues(xy, _noisy_likelihood(t, correct, rng), np.ones(xy.shape[0]))
