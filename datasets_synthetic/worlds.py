"""Named worlds (office, park, campus, plaza) and procedural worlds from (seed, size, density).

Worlds are built deterministically from fixed seeds and cached per process;
:func:`load_world` also reads world files written by ``World.save``. A procedural
world is named ``procedural-SEED`` or ``procedural-SEED-SIZE-DENSITY`` (size in
metres, density in [0, 1]), e.g. ``procedural-7-80-0.5``.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from datasets_synthetic.builder import WorldBuilder
from datasets_synthetic.errors import SimulationError
from datasets_synthetic.geometry import ellipse, rect
from datasets_synthetic.world import World, read_world
from semslam.core.classes import class_code
from semslam.core.types import FloatArray


def _office() -> World:
    b = WorldBuilder("office", -0.5, -0.5, 40.5, 25.5, base="floor", texture_seed=11)
    b.box(-0.5, -0.5, 40.5, 25.5, "obstacle")
    b.box(0, 0, 40, 25, "floor")
    H = 2.6
    b.wall_line([[0, 0], [40, 0], [40, 25], [0, 25]], H, texture="concrete", closed=True)
    # corridor y in [11, 14] with doors into every room
    south_doors = [[4, 11, 1.2], [12, 11, 1.2], [20, 11, 1.2], [28, 11, 1.2], [36, 11, 1.2]]
    north_doors = [[5, 14, 1.2], [15, 14, 1.2], [25, 14, 1.4], [35, 14, 1.4]]
    b.wall_line([[0, 11], [40, 11]], H, texture="brick", doors=south_doors)
    b.wall_line([[0, 14], [40, 14]], H, texture="brick", doors=north_doors)
    # south rooms, with doors between neighbours (so the robot can drive loops)
    for x, door in ((8, 5.5), (16, None), (24, 3.0), (32, None)):
        doors = [[x, door, 1.0]] if door is not None else None
        b.wall_line([[x, 0], [x, 11]], H, texture="plaster", doors=doors)
    # north rooms: two offices and a hall with pillars
    b.wall_line([[10, 14], [10, 25]], H, texture="wood", doors=[[10, 20, 1.0]])
    b.wall_line([[20, 14], [20, 25]], H, texture="plaster", doors=[[20, 21, 1.2]])
    for px in (25.0, 30.0, 35.0):
        for py in (17.5, 21.5):
            b.cylinder(px, py, 0.25, H, "pillar")
    # stairs in the north-west office and a glass partition with a gap in the hall
    b.box(0, 21.5, 3.5, 25, "stairs")
    b.wall_line([[2, 19.5], [2, 21.5], [3.5, 21.5]], 1.0, texture="wood")
    b.wall_line([[3.5, 18.5], [7.5, 18.5]], 0.8, cls="bench", texture="wood")
    b.wall_line([[14, 3], [14, 8]], 0.9, cls="bench", texture="wood")
    return b.build()


def _trees_along(
    b: WorldBuilder,
    rng: np.random.Generator,
    points: FloatArray,
    spacing: float,
    offset: tuple[float, float],
    closed: bool,
    ok: Callable[[float, float], bool],
) -> None:
    p = np.asarray(points, dtype=np.float64)
    segs = [(p[i], p[i + 1]) for i in range(len(p) - 1)]
    if closed:
        segs.append((p[-1], p[0]))
    for a, c in segs:
        length = float(np.hypot(*(c - a)))
        d = (c - a) / length
        n = np.array([-d[1], d[0]])
        for t in np.arange(spacing / 2, length, spacing):
            side = 1.0 if rng.random() < 0.5 else -1.0
            off = rng.uniform(*offset)
            q = a + d * (t + rng.uniform(-1, 1)) + side * n * off
            r = float(rng.uniform(0.15, 0.5))
            if ok(q[0], q[1]) and b.clear_of_objects(q[0], q[1], r + 2.0):
                b.cylinder(
                    q[0], q[1], r, float(rng.uniform(6, 18)), "tree", r + rng.uniform(1.8, 4)
                )


def _far_from_class(b: WorldBuilder, x: float, y: float, codes: list[int], margin: float) -> bool:
    """True when no cell within ``margin`` of ``(x, y)`` has a terrain class in ``codes``."""
    g = b.grid
    r = math.ceil(margin / g.resolution)
    col = int((x - g.origin_x) / g.resolution)
    row = int((y - g.origin_y) / g.resolution)
    if not (0 <= row < g.rows and 0 <= col < g.cols):
        return False
    win = b.terrain[max(0, row - r) : row + r + 1, max(0, col - r) : col + r + 1]
    return not bool(np.isin(win, codes).any())


def _park() -> World:
    rng = np.random.default_rng(1864)
    b = WorldBuilder("park", 0, 0, 120, 120, base="grass", texture_seed=23)
    # a pond with a sand beach, a steep bank and a gravel playground
    b.ellipse(72, 66, 17, 12, "sand")
    b.ellipse(72, 66, 14, 9, "water")
    b.polygon([[12, 84], [30, 88], [28, 100], [10, 96]], "steep")
    b.disc(42, 42, 7, "gravel")
    outer = np.array(
        [[10, 12], [60, 8], [108, 12], [112, 60], [108, 108], [60, 112], [12, 108], [8, 60]],
        dtype=float,
    )
    pond_loop = ellipse(72, 66, 21, 16, 24)
    diagonal = np.array([[10, 12], [42, 42], [55, 52]], dtype=float)
    cross = np.array([[8, 60], [42, 42], [60, 8]], dtype=float)
    north = np.array([[60, 112], [68, 82]], dtype=float)
    b.path(outer, 3.0, "gravel", closed=True)
    b.path(pond_loop, 2.5, "pavement", closed=True)
    b.path(diagonal, 2.5, "pavement")
    b.path(cross, 2.5, "gravel")
    b.path(north, 2.5, "pavement")
    paths = [(outer, True), (pond_loop, True), (diagonal, False), (cross, False), (north, False)]
    path_codes = [class_code("gravel"), class_code("pavement")]
    bad = [class_code("water"), class_code("steep"), class_code("sand"), *path_codes]

    def ok(x: float, y: float) -> bool:
        return 2 < x < 118 and 2 < y < 118 and _far_from_class(b, x, y, bad, 1.2)

    # benches and lamp posts beside the paths
    for pts, closed in paths:
        segs = [(pts[i], pts[i + 1]) for i in range(len(pts) - 1)]
        if closed:
            segs.append((pts[-1], pts[0]))
        for k, (a, c) in enumerate(segs):
            d = (c - a) / np.linalg.norm(c - a)
            n = np.array([-d[1], d[0]])
            mid = 0.5 * (a + c)
            if k % 2 == 0:
                q = mid + n * 3.0
                if ok(q[0], q[1]):
                    b.bench(q[0], q[1], math.atan2(d[1], d[0]))
            q = a + d * 0.3 * np.linalg.norm(c - a) - n * 2.8
            if ok(q[0], q[1]) and b.clear_of_objects(q[0], q[1], 1.5):
                b.cylinder(q[0], q[1], 0.06, 4.0, "pole")
    for pts, closed in paths:
        _trees_along(b, rng, pts, 5.5, (2.8, 5.0), closed, ok)
    # trees scattered on the lawns
    tries = 0
    while tries < 600 and b.n_cylinders < 200:
        tries += 1
        x, y = rng.uniform(4, 116, size=2)
        r = float(rng.uniform(0.15, 0.6))
        if ok(x, y) and b.clear_of_objects(x, y, r + 2.5):
            b.cylinder(x, y, r, float(rng.uniform(5, 20)), "tree", r + rng.uniform(1.5, 4.5))
    # a small kiosk
    b.building(rect(30, 70, 4, 3), 3.5, "wood")
    return b.build()


def _campus() -> World:
    rng = np.random.default_rng(1209)
    b = WorldBuilder("campus", 0, 0, 200, 150, base="grass", texture_seed=37)
    # a river running north-south, with steep banks
    river = np.array([[96, -2], [100, 40], [97, 75], [102, 110], [99, 152]], dtype=float)
    b.path(river, 14.0, "steep")
    b.path(river, 10.0, "water")
    # roads with sidewalks; the east-west road crosses the river on a bridge
    b.path([[0, 75], [200, 75]], 12.0, "pavement")
    b.path([[60, 0], [60, 150]], 12.0, "pavement")
    b.path([[145, 0], [145, 150]], 12.0, "pavement")
    b.path([[0, 75], [200, 75]], 7.0, "road")
    b.path([[60, 0], [60, 150]], 7.0, "road")
    b.path([[145, 0], [145, 150]], 7.0, "road")
    for y in (69.0, 81.0):
        b.wall(88, y, 108, y, 1.1, "wall", "concrete")
    # footpaths, a gravel car park and a sand court
    b.path([[20, 60], [20, 20], [45, 20]], 3.0, "pavement")
    b.path([[160, 90], [190, 90], [190, 130]], 3.0, "pavement")
    b.path([[66, 120], [90, 120]], 3.0, "gravel")
    b.box(112, 85, 135, 100, "gravel")
    b.box(70, 20, 85, 35, "sand")
    # buildings: (x0, y0, x1, y1, height, texture)
    blds = [
        (8, 88, 30, 112, 12.0, "brick"),
        (34, 92, 52, 134, 22.0, "concrete"),
        (8, 24, 16, 52, 8.0, "brick"),
        (28, 28, 50, 62, 15.0, "glass"),
        (112, 104, 136, 132, 25.0, "concrete"),
        (154, 98, 184, 124, 9.0, "brick"),
        (112, 20, 134, 52, 6.0, "wood"),
        (156, 16, 192, 46, 14.0, "glass"),
    ]
    for x0, y0, x1, y1, h, tex in blds:
        b.building([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], h, tex)
        # entrance stairs in front of the building's road side
        cx = 0.5 * (x0 + x1)
        b.box(cx - 2, y0 - 2.0, cx + 2, y0, "stairs")
    bad = [class_code(c) for c in ("water", "steep", "building", "road", "stairs", "pavement")]

    def ok(x: float, y: float) -> bool:
        return 2 < x < 198 and 2 < y < 148 and _far_from_class(b, x, y, bad, 1.5)

    # trees along the roads, bollards (posts) and lamp poles on the sidewalks
    for road in ([[0, 75], [200, 75]], [[60, 0], [60, 150]], [[145, 0], [145, 150]]):
        pts = np.array(road, dtype=float)
        _trees_along(b, rng, pts, 9.0, (8.5, 10.5), False, ok)
        a, c = pts
        d = (c - a) / np.linalg.norm(c - a)
        n = np.array([-d[1], d[0]])
        for t in np.arange(5, np.linalg.norm(c - a), 12.0):
            for side, cls, r in ((1.0, "pole", 0.06), (-1.0, "post", 0.12)):
                q = a + d * t + side * n * 5.2
                if b.terrain_at(q) == class_code("pavement") and b.clear_of_objects(
                    q[0], q[1], 1.0
                ):
                    b.cylinder(q[0], q[1], r, 4.0 if cls == "pole" else 1.0, cls)
    tries = 0
    while tries < 500 and b.n_cylinders < 260:
        tries += 1
        x, y = rng.uniform(2, 198), rng.uniform(2, 148)
        r = float(rng.uniform(0.2, 0.6))
        if ok(x, y) and b.clear_of_objects(x, y, r + 3.0):
            b.cylinder(x, y, r, float(rng.uniform(6, 16)), "tree", r + rng.uniform(2, 4))
    for x, y, a in ((24, 70, 0.0), (40, 80, 0.0), (125, 80, 0.0), (170, 70, 0.0)):
        if b.clear_of_objects(x, y, 1.5):
            b.bench(x, y, a)
    return b.build()


def _plaza() -> World:
    rng = np.random.default_rng(77)
    b = WorldBuilder("plaza", 0, 0, 60, 60, base="pavement", texture_seed=59)
    b.path([[0, 2], [60, 2]], 4.0, "grass")
    b.path([[0, 58], [60, 58]], 4.0, "grass")
    b.box(4, 4, 56, 56, "pavement")
    # a mosaic of floor, gravel and sand squares: rich ground texture, no lidar landmarks
    for i in range(5, 55, 2):
        for j in range(5, 55, 2):
            if rng.random() < 0.45:
                b.box(i, j, i + 2, j + 2, str(rng.choice(["floor", "gravel", "sand"])))
    b.box(8, 44, 16, 52, "gravel")
    b.disc(30, 30, 3.0, "water")
    b.cylinder(30, 30, 3.0, 0.8, "pillar")  # the fountain's rim
    for x, y in ((12, 12), (48, 12), (48, 48), (12, 30)):
        b.cylinder(x, y, 0.06, 5.0, "pole")
    for x, y in ((20, 48), (40, 14)):
        b.cylinder(x + rng.uniform(-1, 1), y, 0.35, 9.0, "tree", 3.0)
    b.wall_line([[4, 4], [4, 20]], 0.7, texture="concrete")
    b.wall_line([[56, 40], [56, 56], [44, 56]], 0.7, texture="concrete")
    return b.build()


def procedural_world(seed: int, size: float = 60.0, density: float = 0.5) -> World:
    """A random outdoor world: lawns, paved paths, ponds, buildings, trees and poles."""
    if not (10.0 <= size <= 400.0):
        raise SimulationError(f"procedural world: size must be in [10, 400] m, got {size}")
    if not (0.0 <= density <= 1.0):
        raise SimulationError(f"procedural world: density must be in [0, 1], got {density}")
    rng = np.random.default_rng(seed)
    name = f"procedural-{seed}-{size:g}-{density:g}"
    b = WorldBuilder(name, 0, 0, size, size, base="grass", texture_seed=1000 + seed)
    area = size * size
    for _ in range(max(1, int(area / 2500))):
        cx, cy = rng.uniform(0.15, 0.85, 2) * size
        ax, ay = rng.uniform(3, 8, 2)
        b.ellipse(cx, cy, ax + 1.5, ay + 1.5, str(rng.choice(["sand", "gravel"])))
        b.ellipse(cx, cy, ax, ay, "water")
    hub = np.array([size / 2, size / 2])
    for _ in range(3 + int(area / 1500)):
        p = rng.uniform(0.05, 0.95, 2) * size
        b.path([hub, p], 3.0, str(rng.choice(["pavement", "gravel", "road"])))
    bad = [class_code(c) for c in ("water", "pavement", "gravel", "road", "building", "sand")]
    for _ in range(int(area / 1200 * density)):
        x0, y0 = rng.uniform(0.05, 0.85, 2) * size
        w, h = rng.uniform(5, 14, 2)
        poly = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])
        centre = poly.mean(axis=0)
        if _far_from_class(b, centre[0], centre[1], bad, max(w, h) / 2 + 2):
            b.building(poly, float(rng.uniform(4, 25)), str(rng.choice(["brick", "concrete"])))
    n_trees = int(area / 60 * density) + 5
    tries = 0
    while tries < 20 * n_trees and b.n_cylinders < n_trees:
        tries += 1
        x, y = rng.uniform(1, size - 1, 2)
        r = float(rng.uniform(0.12, 0.5))
        if _far_from_class(b, x, y, bad, 1.5) and b.clear_of_objects(x, y, r + 2.0):
            if rng.random() < 0.15:
                b.cylinder(x, y, 0.06, 4.0, "pole")
            else:
                b.cylinder(x, y, r, float(rng.uniform(4, 18)), "tree", r + rng.uniform(1.5, 3.5))
    return b.build()


_NAMED: dict[str, Callable[[], World]] = {
    "office": _office,
    "park": _park,
    "campus": _campus,
    "plaza": _plaza,
}
_PROCEDURAL = re.compile(r"^procedural-(\d+)(?:-([0-9.]+)-([0-9.]+))?$")


def world_names() -> list[str]:
    """The named worlds :func:`load_world` builds (procedural worlds are extra)."""
    return list(_NAMED)


@functools.lru_cache(maxsize=8)
def _build(name: str) -> World:
    if name in _NAMED:
        return _NAMED[name]()
    m = _PROCEDURAL.match(name)
    assert m is not None
    size = float(m.group(2)) if m.group(2) else 60.0
    density = float(m.group(3)) if m.group(3) else 0.5
    return procedural_world(int(m.group(1)), size, density)


def load_world(name_or_path: str | Path | World) -> World:
    """A named world, a procedural world (``procedural-SEED[-SIZE-DENSITY]``) or a world file."""
    if isinstance(name_or_path, World):
        return name_or_path
    text = str(name_or_path)
    if isinstance(name_or_path, str) and (text in _NAMED or _PROCEDURAL.match(text)):
        return _build(text)
    path = Path(name_or_path)
    if path.suffix == ".npz" or path.exists() or "/" in text:
        return read_world(path)
    raise SimulationError(
        f"unknown world {text!r}: use one of {', '.join(world_names())}, "
        "procedural-SEED[-SIZE-DENSITY], or a world file path"
    )


__all__ = ["load_world", "procedural_world", "world_names"]
