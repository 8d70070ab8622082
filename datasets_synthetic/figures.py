"""Top-down pictures of worlds with robot paths (numpy only), for the documentation.

    .venv/bin/python -m datasets_synthetic.figures docs/img

writes ``world_<name>.png`` for every named world: the orthophoto, walls (black),
trunks, poles and posts (dark dots), tree canopies (shaded), roofs, and a ground
robot's path (red, start in white) and an aerial robot's path (blue).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.geometry import points_in_polygon
from datasets_synthetic.textures import orthophoto
from datasets_synthetic.world import World
from semslam.core.atomic import atomic_write_bytes
from semslam.core.classes import object_code
from semslam.core.png import encode_png
from semslam.core.types import FloatArray


def _stamp(
    img: NDArray[np.uint8],
    rr: NDArray[np.int64],
    cc: NDArray[np.int64],
    rgb: tuple[int, int, int],
    width: int = 1,
) -> None:
    h, w = img.shape[:2]
    for dr in range(-(width // 2), width - width // 2):
        for dc in range(-(width // 2), width - width // 2):
            r, c = rr + dr, cc + dc
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            img[r[ok], c[ok]] = rgb


def world_figure(
    world: World,
    paths: list[tuple[FloatArray, tuple[int, int, int]]] | None = None,
    max_px: int = 900,
) -> NDArray[np.uint8]:
    """An RGB picture (north up) of ``world`` with ``paths`` drawn as ``(points, colour)``."""
    ortho = orthophoto(world)
    g = world.grid
    step = max(1, int(np.ceil(max(g.rows, g.cols) / max_px)))
    img = np.ascontiguousarray(ortho[::step, ::step]).copy()
    res = g.resolution * step
    h, w = img.shape[:2]

    def to_px(xy: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        c = np.floor((xy[:, 0] - g.origin_x) / res).astype(np.int64)
        r = np.floor((xy[:, 1] - g.origin_y) / res).astype(np.int64)
        return r, c

    ys = g.origin_y + (np.arange(h) + 0.5) * res
    xs = g.origin_x + (np.arange(w) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    # roofs
    for poly, _h in world.buildings():
        mask = points_in_polygon(X, Y, poly)
        img[mask] = (0.6 * img[mask] + 0.4 * np.array([150, 80, 70])).astype(np.uint8)
    # canopies and trunks
    tree = world.cyl_cls == object_code("tree")
    for (cx, cy), r, can, is_tree in zip(
        world.cyl_xy, world.cyl_radius, world.cyl_canopy, tree, strict=True
    ):
        rad = max(float(can), float(r)) if is_tree else float(r)
        box = (np.abs(X - cx) <= rad + res) & (np.abs(Y - cy) <= rad + res)
        if not box.any():
            continue
        d = np.hypot(X[box] - cx, Y[box] - cy)
        sub = img[box]
        if is_tree:
            inside = d <= rad
            sub[inside] = (0.45 * sub[inside] + 0.55 * np.array([40, 100, 35])).astype(np.uint8)
        core = d <= max(float(r), 1.2 * res)
        sub[core] = (60, 35, 20) if is_tree else (20, 20, 20)
        img[box] = sub
    # walls
    for x1, y1, x2, y2 in world.walls:
        n = int(np.hypot(x2 - x1, y2 - y1) / (0.5 * res)) + 2
        t = np.linspace(0, 1, n)
        rr, cc = to_px(np.stack([x1 + t * (x2 - x1), y1 + t * (y2 - y1)], axis=1))
        _stamp(img, rr, cc, (10, 10, 10), 2)
    for pts, colour in paths or []:
        p = np.asarray(pts, dtype=np.float64)
        if p.shape[0] < 2:
            continue
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        q = np.arange(0.0, s[-1], 0.5 * res)
        dense = np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1)
        rr, cc = to_px(dense)
        _stamp(img, rr, cc, colour, 2)
        r0, c0 = to_px(p[:1])
        _stamp(img, r0, c0, (255, 255, 255), 7)
        _stamp(img, r0, c0, colour, 3)
    return img[::-1]  # north up


def write_doc_figures(out_dir: str | Path, duration_s: float = 300.0) -> list[Path]:
    from datasets_synthetic.simulate import simulate
    from datasets_synthetic.worlds import load_world, world_names

    out = Path(out_dir)
    written = []
    cfg = SimulationConfig(camera=False)
    for name in world_names():
        world = load_world(name)
        ground = simulate(world, "ground", duration_s, 0, cfg)
        aerial = simulate(world, "aerial", min(duration_s, 120.0), 0, cfg)
        paths = [
            (aerial.truth.trajectory.poses[:, :2], (40, 90, 230)),  # type: ignore[union-attr]
            (ground.truth.trajectory.poses[::50, :2], (230, 30, 30)),  # type: ignore[union-attr]
        ]
        path = out / f"world_{name}.png"
        atomic_write_bytes(path, encode_png(world_figure(world, paths), level=6))
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_doc_figures(sys.argv[1] if len(sys.argv) > 1 else "docs/img"):
        print(p)
