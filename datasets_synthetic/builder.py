"""Build a :class:`World` from shapes: terrain regions are painted in order (later wins)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from datasets_synthetic.errors import SimulationError
from datasets_synthetic.geometry import (
    fill_disc,
    fill_ellipse,
    fill_polygon,
    fill_polyline,
    rect,
    segment_distance,
)
from datasets_synthetic.world import WALL_TEXTURES, World
from semslam.core.classes import class_code, object_code
from semslam.core.grid import GridSpec
from semslam.core.types import FloatArray


class WorldBuilder:
    def __init__(
        self,
        name: str,
        xmin: float,
        ymin: float,
        xmax: float,
        ymax: float,
        base: str = "grass",
        resolution: float = 0.05,
        texture_seed: int = 0,
    ) -> None:
        self.name = name
        self.grid = GridSpec.covering(xmin, ymin, xmax, ymax, resolution)
        self.terrain = np.full(self.grid.shape, class_code(base), dtype=np.uint8)
        self.texture_seed = texture_seed
        self._walls: list[tuple[float, float, float, float, float, int, int]] = []
        self._cyl: list[tuple[float, float, float, float, int, float]] = []
        self._bld: list[tuple[FloatArray, float]] = []

    # --- terrain ---------------------------------------------------------------------

    def polygon(self, poly: ArrayLike, terrain: str) -> None:
        fill_polygon(self.terrain, self.grid, poly, class_code(terrain))

    def box(self, x0: float, y0: float, x1: float, y1: float, terrain: str) -> None:
        self.polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], terrain)

    def disc(self, cx: float, cy: float, r: float, terrain: str) -> None:
        fill_disc(self.terrain, self.grid, cx, cy, r, class_code(terrain))

    def ellipse(self, cx: float, cy: float, ax: float, ay: float, terrain: str) -> None:
        fill_ellipse(self.terrain, self.grid, cx, cy, ax, ay, class_code(terrain))

    def path(self, points: ArrayLike, width: float, terrain: str, closed: bool = False) -> None:
        fill_polyline(self.terrain, self.grid, points, width, class_code(terrain), closed)

    # --- objects ---------------------------------------------------------------------

    def wall(
        self,
        x1: float,
        y1: float,
        x2: float,
        y2: float,
        height: float = 2.5,
        cls: str = "wall",
        texture: str = "plaster",
    ) -> None:
        if math.hypot(x2 - x1, y2 - y1) < 1e-6:
            return
        self._walls.append((x1, y1, x2, y2, height, object_code(cls), WALL_TEXTURES.index(texture)))

    def wall_line(
        self,
        points: ArrayLike,
        height: float = 2.5,
        cls: str = "wall",
        texture: str = "plaster",
        closed: bool = False,
        doors: ArrayLike | None = None,
    ) -> None:
        """Walls along a polyline; ``doors`` are ``(x, y, width)`` gaps cut out of them."""
        p = np.asarray(points, dtype=np.float64)
        n = p.shape[0]
        pairs = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if closed else [])
        gaps = np.asarray(doors if doors is not None else np.zeros((0, 3)), float).reshape(-1, 3)
        for i, j in pairs:
            a, b = p[i], p[j]
            length = float(np.hypot(*(b - a)))
            d = (b - a) / length
            cuts: list[tuple[float, float]] = []
            for gx, gy, gw in gaps:
                if segment_distance(np.array(gx), np.array(gy), *a, *b) < 0.05:
                    t = float(np.dot(np.array([gx, gy]) - a, d))
                    cuts.append((t - gw / 2, t + gw / 2))
            t0 = 0.0
            for c0, c1 in sorted(cuts):
                if c0 > t0:
                    s, e = a + d * t0, a + d * c0
                    self.wall(s[0], s[1], e[0], e[1], height, cls, texture)
                t0 = max(t0, c1)
            if t0 < length:
                s = a + d * t0
                self.wall(s[0], s[1], b[0], b[1], height, cls, texture)

    def cylinder(
        self,
        x: float,
        y: float,
        radius: float,
        height: float,
        cls: str = "tree",
        canopy: float = 0.0,
    ) -> None:
        self._cyl.append((x, y, radius, height, object_code(cls), canopy))

    def building(self, poly: ArrayLike, height: float, texture: str = "brick") -> None:
        p = np.asarray(poly, dtype=np.float64)
        self.polygon(p, "building")
        self._bld.append((p, height))
        self.wall_line(p, height=height, cls="building", texture=texture, closed=True)

    def bench(self, x: float, y: float, angle: float) -> None:
        corners = rect(x, y, 1.6, 0.5, angle)
        self.wall_line(corners, height=0.45, cls="bench", texture="wood", closed=True)

    @property
    def n_cylinders(self) -> int:
        return len(self._cyl)

    def terrain_at(self, xy: ArrayLike) -> int:
        q = np.asarray(xy, dtype=np.float64).reshape(1, 2)
        cell = self.grid.world_to_cell(q)
        if not self.grid.contains(cell)[0]:
            return 0
        return int(self.terrain[cell[0, 0], cell[0, 1]])

    def clear_of_objects(self, x: float, y: float, margin: float) -> bool:
        """True when ``(x, y)`` is at least ``margin`` from every cylinder and wall so far."""
        for cx, cy, r, _h, _c, _k in self._cyl:
            if math.hypot(x - cx, y - cy) < r + margin:
                return False
        for x1, y1, x2, y2, *_ in self._walls:
            if float(segment_distance(np.array(x), np.array(y), x1, y1, x2, y2)) < margin:
                return False
        return True

    # --- result ----------------------------------------------------------------------

    def _corners(self, walls: FloatArray, cls: FloatArray) -> FloatArray:
        keep = np.isin(cls, [object_code("wall"), object_code("building")])
        w = walls[keep]
        found: list[tuple[float, float]] = []
        seen: set[tuple[int, int]] = set()
        if w.shape[0] == 0:
            return np.zeros((0, 2))
        d = w[:, 2:] - w[:, :2]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        L2 = np.sum((w[:, 2:] - w[:, :2]) ** 2, axis=1)
        for i in range(w.shape[0]):
            for end in (w[i, :2], w[i, 2:]):
                t = np.clip(np.sum((end - w[:, :2]) * (w[:, 2:] - w[:, :2]), axis=1) / L2, 0, 1)
                proj = w[:, :2] + t[:, None] * (w[:, 2:] - w[:, :2])
                dist = np.hypot(*(proj - end).T)
                cross = np.abs(d[i, 0] * d[:, 1] - d[i, 1] * d[:, 0])
                hit = (dist <= 0.02) & (cross >= 0.5)
                hit[i] = False
                if not hit.any():
                    continue
                key = (round(end[0] * 20), round(end[1] * 20))
                if key not in seen:
                    seen.add(key)
                    found.append((float(end[0]), float(end[1])))
        return np.array(found, dtype=np.float64).reshape(-1, 2)

    def build(self) -> World:
        if not self._walls and not self._cyl:
            raise SimulationError(f"world {self.name}: has no walls and no cylinders")
        w = np.array(self._walls, dtype=np.float64).reshape(-1, 7)
        c = np.array(self._cyl, dtype=np.float64).reshape(-1, 6)
        verts = np.concatenate([p for p, _ in self._bld]) if self._bld else np.zeros((0, 2))
        offsets = np.concatenate([[0], np.cumsum([p.shape[0] for p, _ in self._bld])]).astype(
            np.int64
        )
        return World(
            name=self.name,
            grid=self.grid,
            terrain=self.terrain,
            walls=w[:, :4],
            wall_height=w[:, 4],
            wall_cls=w[:, 5].astype(np.int16),
            wall_texture=w[:, 6].astype(np.int16),
            cyl_xy=c[:, :2],
            cyl_radius=c[:, 2],
            cyl_height=c[:, 3],
            cyl_cls=c[:, 4].astype(np.int16),
            cyl_canopy=c[:, 5],
            corners=self._corners(w[:, :4], w[:, 5]),
            bld_vertices=verts,
            bld_offsets=offsets,
            bld_height=np.array([h for _, h in self._bld], dtype=np.float64),
            texture_seed=self.texture_seed,
        )
