"""Procedural textures anchored to the world, so a surface point looks the same from every view.

* Surface materials (walls and cylinders) are periodic grey tiles over surface
  coordinates in metres (along the surface, height), with a mip pyramid so distant
  surfaces do not sparkle; a material's colour is its base colour times the tile.
  The forward camera sees the sides of walls, trunks and canopies through a second
  set of tiles (``TextureBank.side``): each material's pattern mixed with a "dead
  leaves" layer of overlapping rectangles (discs for foliage) of 2-47 cm (panels,
  posters, stains, bark plates). Their corners are strong, asymmetric and unique, so
  ORB keeps re-detecting them, with a stable orientation, in the next frame; the
  noise-like patterns alone gave many weak corners that flicker. The aerial camera
  sees obstacle tops through the original tiles (``TextureBank.levels``).
* The orthophoto is one RGB raster over the world grid (<= 5 cm per cell): each
  terrain class has a colour and a pattern model (slabs, tiles, asphalt speckle,
  grass, gravel, sand ripples, water, stairs treads, roofs) evaluated at world
  coordinates. A fine grain tile adds detail below the raster's cell size.

Everything is derived from ``World.texture_seed``: same world, same pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from datasets_synthetic.world import WALL_TEXTURES, World
from semslam.core.classes import TERRAIN_CLASSES, class_code, object_code
from semslam.core.types import FloatArray

TILE = 512
GRAIN_LO, GRAIN_AMP = 0.85, 0.3
LOD_BIAS = 0.75
#: metres covered by one surface material tile
TILE_METRES = 4.0


def periodic_noise(rng: np.random.Generator, n: int, beta: float, fmin: float = 0.0) -> FloatArray:
    """Tileable ``(n, n)`` noise with a ``1/f^beta`` spectrum, scaled to [0, 1]."""
    f = np.fft.fftfreq(n)
    k = np.hypot(*np.meshgrid(f, f))
    k[0, 0] = 1.0
    spec = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) / k**beta
    spec[k < fmin] = 0
    spec[0, 0] = 0
    img = np.fft.ifft2(spec).real
    lo, hi = np.percentile(img, [1, 99])
    return np.clip((img - lo) / max(hi - lo, 1e-12), 0.0, 1.0)


def _spots(rng: np.random.Generator, n: int, freq: float, thresh: float) -> FloatArray:
    """Blobs with crisp edges (good corners for feature detectors)."""
    band = periodic_noise(rng, n, 1.0, fmin=freq)
    return (band > thresh).astype(np.float64)


def _dead_leaves(
    rng: np.random.Generator,
    n: int,
    count: int,
    size: tuple[float, float],
    discs: bool = False,
) -> FloatArray:
    """A tileable ``(n, n)`` "dead leaves" image in [0, 1]: ``count`` rectangles (or
    ellipses) of log-uniform size in texels, uniform grey levels, painted in order
    (later ones cover earlier ones), wrapping around the tile's edges."""
    lo, hi = np.log(size[0]), np.log(size[1])
    side = np.exp(rng.uniform(lo, hi, count))
    aspect = np.exp(rng.uniform(-0.7, 0.7, count))
    hh = np.maximum(np.rint(side * aspect), 1).astype(np.int64)
    ww = np.maximum(np.rint(side / aspect), 1).astype(np.int64)
    r0 = rng.integers(0, n, count)
    c0 = rng.integers(0, n, count)
    val = rng.uniform(0.0, 1.0, count)
    canvas = np.full(n * n, 0.5)
    chunk = 512
    for a in range(0, count, chunk):
        h, w = hh[a : a + chunk], ww[a : a + chunk]
        area = h * w
        rid = np.repeat(np.arange(h.size), area)
        off = np.arange(int(area.sum())) - np.repeat(np.cumsum(area) - area, area)
        dy, dx = off // w[rid], off % w[rid]
        if discs:
            ey = (dy + 0.5) / h[rid] - 0.5
            ex = (dx + 0.5) / w[rid] - 0.5
            keep = ey * ey + ex * ex <= 0.25
            rid, dy, dx = rid[keep], dy[keep], dx[keep]
        flat = ((r0[a + rid] + dy) % n) * n + (c0[a + rid] + dx) % n
        # ``rid`` ascends, so with repeated indices the later shape is the one kept
        canvas[flat] = val[a + rid]
    return canvas.reshape(n, n)


def _side_tiles(rng: np.random.Generator, tiles: dict[str, FloatArray]) -> dict[str, FloatArray]:
    """The forward camera's side tiles: each material's pattern (30 %) mixed with its own
    dead-leaves layer (70 %)."""
    out: dict[str, FloatArray] = {}
    for name in MATERIALS:
        leaves = _dead_leaves(rng, TILE, 3000, (3.0, 60.0), discs=name in ("leaves", "hedge"))
        out[name] = np.clip(0.3 * tiles[name] + 0.7 * leaves + 0.035, 0.0, 1.0)
    return out


def _pyramid(tile: FloatArray, levels: int) -> list[FloatArray]:
    out = [tile]
    for _ in range(levels - 1):
        t = out[-1]
        out.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return out


def _coords(n: int, metres: float) -> tuple[FloatArray, FloatArray]:
    c = (np.arange(n) + 0.5) * metres / n
    u, z = np.meshgrid(c, c)
    return u, z


def _material_tiles(rng: np.random.Generator) -> dict[str, FloatArray]:
    n, S = TILE, TILE_METRES
    u, z = _coords(n, S)
    fbm = periodic_noise(rng, n, 1.4)
    fine = periodic_noise(rng, n, 0.6)
    spots = _spots(rng, n, 0.02, 0.62)
    small = _spots(rng, n, 0.06, 0.65)
    tiles: dict[str, FloatArray] = {}
    # unique, non-repeating marks at mid scales: stable corners for feature detectors
    decal = _spots(rng, n, 0.01, 0.6)
    dots = _spots(rng, n, 0.025, 0.68)
    marks = 0.3 * decal + 0.2 * dots
    # brick: 0.25 x 0.0625 m, running bond, mortar lines, per-brick tint
    row = np.floor(z / 0.0625)
    shift = (row % 2) * 0.125
    col = np.floor((u + shift) / 0.25)
    tint = (np.sin(row * 12.9898 + col * 78.233) * 43758.5453) % 1.0
    mortar = ((z % 0.0625) < 0.01) | (((u + shift) % 0.25) < 0.012)
    tiles["brick"] = np.where(mortar, 0.8, 0.4 + 0.3 * tint + 0.1 * fine) - 0.6 * marks
    tiles["plaster"] = 0.6 + 0.2 * fbm - 0.8 * marks + 0.05 * fine
    grain = periodic_noise(rng, n, 1.2)
    grain = 0.5 * (grain + np.roll(grain, 3, axis=0))
    plank = (u % 0.2) < 0.008
    tiles["wood"] = np.where(plank, 0.3, 0.45 + 0.3 * grain) - 0.7 * marks
    joints = ((u % 1.0) < 0.01) | ((z % 0.5) < 0.01)
    tiles["concrete"] = np.where(joints, 0.3, 0.5 + 0.25 * fbm + 0.1 * fine) - 0.7 * marks
    frame = ((u % 1.0) < 0.08) | ((z % 1.0) < 0.08)
    tiles["glass"] = np.where(frame, 0.9, 0.15 + 0.35 * z / S + 0.2 * fbm + 0.6 * marks)
    tiles["hedge"] = 0.2 + 0.3 * fine + 0.3 * small + 0.6 * marks
    tiles["bark"] = 0.3 + 0.35 * np.roll(grain.T, 5, axis=1) + 0.2 * spots - 0.6 * marks
    tiles["leaves"] = 0.15 + 0.45 * small + 0.2 * fine + 0.5 * marks
    tiles["metal"] = np.where((z % 0.5) < 0.05, 0.9, 0.45 + 0.2 * fine) - 0.5 * marks
    tiles["pillar"] = 0.55 + 0.25 * fbm - 0.8 * marks
    return {k: np.clip(v, 0.0, 1.0) for k, v in tiles.items()}


#: base colours (RGB, 0..1) of the surface materials
MATERIAL_COLOURS: dict[str, tuple[float, float, float]] = {
    "plaster": (0.92, 0.88, 0.80),
    "brick": (0.78, 0.42, 0.30),
    "wood": (0.70, 0.50, 0.30),
    "concrete": (0.75, 0.75, 0.74),
    "glass": (0.55, 0.70, 0.85),
    "hedge": (0.25, 0.55, 0.20),
    "bark": (0.45, 0.33, 0.22),
    "leaves": (0.30, 0.58, 0.22),
    "metal": (0.55, 0.58, 0.62),
    "pillar": (0.85, 0.83, 0.78),
}
MATERIALS: tuple[str, ...] = tuple(MATERIAL_COLOURS)


@dataclass(frozen=True, slots=True)
class TextureBank:
    #: per level: ``(materials, n, n)`` grey tiles
    levels: list[NDArray[np.float32]]
    colours: NDArray[np.float32]  # (materials, 3)
    grain: list[NDArray[np.float32]]  # fine ground detail tile pyramid (4 m period)
    #: per level: ``(materials, n, n)`` grey tiles of the sides seen by the forward camera
    side: list[NDArray[np.float32]]


def texture_bank(world: World) -> TextureBank:
    cached = world._cache.get("bank")
    if cached is not None:
        return cached
    rng = np.random.default_rng(world.texture_seed + 7919)
    tiles = _material_tiles(rng)
    pyr = [_pyramid(tiles[m], 7) for m in MATERIALS]
    levels = [np.stack([p[k] for p in pyr]).astype(np.float32) for k in range(7)]
    colours = np.array([MATERIAL_COLOURS[m] for m in MATERIALS], dtype=np.float32)
    g = 0.5 * periodic_noise(rng, 512, 0.5) + 0.5 * _spots(rng, 512, 0.05, 0.6)
    grain = [t.astype(np.float32) for t in _pyramid(g, 8)]
    # drawn after the tiles and the grain, which therefore stay as they were
    sides = _side_tiles(rng, tiles)
    spyr = [_pyramid(sides[m], 7) for m in MATERIALS]
    side = [np.stack([p[k] for p in spyr]).astype(np.float32) for k in range(7)]
    bank = TextureBank(levels, colours, grain, side)
    world._cache["bank"] = bank
    return bank


def wall_materials(world: World) -> NDArray[np.int64]:
    return np.array(
        [MATERIALS.index(WALL_TEXTURES[int(t)]) for t in world.wall_texture], dtype=np.int64
    )


def cylinder_materials(world: World) -> NDArray[np.int64]:
    by_cls = {
        object_code("tree"): "bark",
        object_code("pillar"): "pillar",
        object_code("post"): "metal",
        object_code("pole"): "metal",
    }
    return np.array(
        [MATERIALS.index(by_cls.get(int(c), "concrete")) for c in world.cyl_cls], dtype=np.int64
    )


def sample_material(
    bank: TextureBank,
    mat: NDArray[np.int64],
    u: FloatArray,
    z: FloatArray,
    footprint: FloatArray,
) -> NDArray[np.float32]:
    """RGB (N, 3) of materials ``mat`` at surface coordinates ``(u, z)`` metres."""
    texel = TILE_METRES / TILE
    lvl = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6) / texel) + LOD_BIAS), 0, 6).astype(
        np.int64
    )
    grey = np.empty(u.shape[0], dtype=np.float32)
    for k in np.unique(lvl):
        sel = lvl == k
        tiles = bank.levels[int(k)]
        n = tiles.shape[1]
        iu = (np.floor(u[sel] / TILE_METRES * n).astype(np.int64)) % n
        iz = (np.floor(z[sel] / TILE_METRES * n).astype(np.int64)) % n
        grey[sel] = tiles[mat[sel], iz, iu]
    return bank.colours[mat] * (0.25 + 1.1 * grey)[:, None]


def trilinear_levels(
    footprint: FloatArray, texel: float, top: int
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """Per sample: the finer of the two mip levels to blend and the weight of the coarser
    one (``level + weight`` grows as ``log2(footprint / texel)``, clipped to ``[0, top]``)."""
    lf = np.log2(np.maximum(footprint, 1e-6) / texel) + (LOD_BIAS - 0.5)
    lf = np.clip(lf, 0.0, top - 1e-3)
    l0 = lf.astype(np.int64)
    return l0, (lf - l0).astype(np.float32)


def side_atlas(bank: TextureBank) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Every level of the side tiles in one flat array, and each level's offset into it."""
    return _atlas(bank.side)


def _atlas(levels: Sequence[NDArray[np.float32]]) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    flat = np.concatenate([t.reshape(-1) for t in levels])
    sizes = np.array([t.size for t in levels], dtype=np.int64)
    return flat, np.concatenate([[0], np.cumsum(sizes)[:-1]])


def sample_side(
    bank: TextureBank,
    mat: NDArray[np.int64],
    u: FloatArray,
    z: FloatArray,
    footprint: FloatArray,
) -> NDArray[np.float32]:
    """RGB (N, 3) of the forward camera's side materials at surface coordinates ``(u, z)``
    metres: bilinear within a mip level, blended between the two nearest levels
    (trilinear), so a surface point changes smoothly as the camera approaches it."""
    l0, wt = trilinear_levels(footprint, TILE_METRES / TILE, len(bank.side) - 1)
    return sample_side_levels(bank, side_atlas(bank), mat, u, z, l0, wt)


def sample_side_levels(
    bank: TextureBank,
    atlas: tuple[NDArray[np.float32], NDArray[np.int64]],
    mat: NDArray[np.int64],
    u: FloatArray,
    z: FloatArray,
    l0: NDArray[np.int64],
    wt: NDArray[np.float32],
) -> NDArray[np.float32]:
    """:func:`sample_side` with the levels given (``l0`` and the weight of ``l0 + 1``)."""
    flat, offsets = atlas
    grey = np.zeros(u.shape[0], dtype=np.float32)
    for dl in (0, 1):
        lvl = l0 + dl
        n = TILE >> lvl  # texels per tile side at this level
        scale = (n * (1.0 / TILE_METRES)).astype(u.dtype)
        a = _bilinear_wrapped(flat, offsets[lvl] + mat * (n * n), n, u * scale, z * scale)
        a *= wt if dl else 1.0 - wt
        grey += a
    grey *= 1.1
    grey += 0.25
    out: NDArray[np.float32] = bank.colours[mat] * grey[:, None]
    return out


def sample_grain(
    bank: TextureBank, x: FloatArray, y: FloatArray, footprint: FloatArray
) -> FloatArray:
    period = 4.0
    texel = period / 512
    lvl = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6) / texel) + LOD_BIAS), 0, 7).astype(
        np.int64
    )
    out = np.empty(x.shape[0], dtype=np.float32)
    for k in np.unique(lvl):
        sel = lvl == k
        t = bank.grain[int(k)]
        n = t.shape[0]
        ix = np.floor(x[sel] / period * n).astype(np.int64) % n
        iy = np.floor(y[sel] / period * n).astype(np.int64) % n
        out[sel] = t[iy, ix]
    return out


def _hash2(i: FloatArray, j: FloatArray, seed: int) -> FloatArray:
    return (np.sin(i * 12.9898 + j * 78.233 + seed * 0.1234) * 43758.5453) % 1.0


def orthophoto(world: World) -> NDArray[np.uint8]:
    """The world's orthophoto ``(rows, cols, 3)`` (row 0 is the minimum y), cached."""
    cached = world._cache.get("ortho")
    if cached is not None:
        return cached
    g = world.grid
    rng = np.random.default_rng(world.texture_seed + 104729)
    n = 512
    coarse = periodic_noise(rng, n, 1.6).astype(np.float32)  # 25.6 m period at 5 cm
    medium = periodic_noise(rng, n, 1.0).astype(np.float32)  # 6.4 m period
    fine = periodic_noise(rng, n, 0.3).astype(np.float32)  # 1.28 m period at 2.5 mm? (per cell)
    blobs = _spots(rng, n, 0.04, 0.6).astype(np.float32)
    patches = _spots(rng, n, 0.015, 0.6).astype(np.float32)
    x = g.origin_x + (np.arange(g.cols) + 0.5) * g.resolution
    y = g.origin_y + (np.arange(g.rows) + 0.5) * g.resolution

    def field(tile: NDArray[np.float32], period: float) -> NDArray[np.float32]:
        ix = (np.floor(x / period * n).astype(np.int64) % n)[None, :]
        iy = (np.floor(y / period * n).astype(np.int64) % n)[:, None]
        return tile[iy, ix]

    c = field(coarse, 40.0)
    m = field(medium, 8.0)
    f = field(fine, 2.0)
    b = field(blobs, 6.0) - 0.6 * field(patches, 30.0)
    X, Y = x[None, :], y[:, None]
    out = np.zeros((*g.shape, 3), dtype=np.float32)
    terr = world.terrain
    for tc in TERRAIN_CLASSES:
        mask = terr == tc.code
        if not mask.any():
            continue
        base = np.array(tc.colour, dtype=np.float32) / 255.0
        rows, cols = np.nonzero(mask)
        cc, mm, ff, bb = c[rows, cols], m[rows, cols], f[rows, cols], b[rows, cols]
        xx, yy = X[0, cols], Y[rows, 0]
        name = tc.name
        v: FloatArray
        if name in ("pavement", "floor"):
            size = 0.5 if name == "pavement" else 0.6
            i, j = np.floor(xx / size), np.floor(yy / size)
            tint = _hash2(i, j, world.texture_seed)
            joint = ((xx % size) < 0.05) | ((yy % size) < 0.05)
            v = np.where(joint, 0.5, 0.6 + 0.35 * tint + 0.1 * ff) - 0.35 * bb
        elif name == "road":
            v = 0.6 + 0.3 * ff + 0.2 * cc - 0.35 * bb
        elif name == "grass":
            v = 0.5 + 0.25 * mm + 0.15 * ff + 0.45 * bb
        elif name == "gravel":
            v = 0.45 + 0.5 * ff + 0.2 * cc + 0.35 * bb
        elif name == "sand":
            v = 0.75 + 0.15 * np.sin(xx * 9.0 + 3 * mm) + 0.1 * ff + 0.2 * bb
        elif name == "water":
            v = 0.8 + 0.25 * cc + 0.1 * np.sin(yy * 4.0 + 5 * mm)
        elif name == "stairs":
            v = np.where((xx % 0.3) < 0.04, 0.4, 0.85 + 0.15 * ff)
        elif name == "building":
            v = np.where(((xx % 2.0) < 0.1) | ((yy % 2.0) < 0.1), 0.5, 0.8 + 0.3 * mm)
        elif name == "steep":
            v = 0.5 + 0.4 * mm + 0.3 * ff + 0.1 * np.sin(yy * 6.0)
        else:
            v = 0.6 + 0.3 * ff
        out[rows, cols] = base[None, :] * np.asarray(v, dtype=np.float32)[:, None]
    img = np.clip(out * 255.0, 0, 255).astype(np.uint8)
    img.setflags(write=False)
    world._cache["ortho"] = img
    return img


def ortho_pyramid(world: World, levels: int = 6) -> list[NDArray[np.float32]]:
    cached = world._cache.get("ortho_pyr")
    if cached is not None:
        return cached
    base = orthophoto(world).astype(np.float32)
    pyr = [base]
    for _ in range(levels - 1):
        t = pyr[-1]
        h, w = (t.shape[0] // 2) * 2, (t.shape[1] // 2) * 2
        t = t[:h, :w]
        pyr.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    world._cache["ortho_pyr"] = pyr
    return pyr


def sample_ground(
    world: World, x: FloatArray, y: FloatArray, footprint: FloatArray
) -> NDArray[np.float32]:
    """Orthophoto RGB (N, 3) float 0..255 at world points, mip-mapped by ``footprint`` (m)."""
    pyr = ortho_pyramid(world)
    g = world.grid
    res = g.resolution
    lvl = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6) / res) + LOD_BIAS), 0, len(pyr) - 1)
    lvl = lvl.astype(np.int64)
    out = np.empty((x.shape[0], 3), dtype=np.float32)
    for k in np.unique(lvl):
        sel = lvl == k
        t = pyr[int(k)]
        r = res * (1 << int(k))
        fx = (x[sel] - g.origin_x) / r - 0.5
        fy = (y[sel] - g.origin_y) / r - 0.5
        if k == 0:
            x0 = np.clip(np.floor(fx).astype(np.int64), 0, t.shape[1] - 2)
            y0 = np.clip(np.floor(fy).astype(np.int64), 0, t.shape[0] - 2)
            ax = np.clip(fx - x0, 0, 1)[:, None].astype(np.float32)
            ay = np.clip(fy - y0, 0, 1)[:, None].astype(np.float32)
            out[sel] = (1 - ay) * ((1 - ax) * t[y0, x0] + ax * t[y0, x0 + 1]) + ay * (
                (1 - ax) * t[y0 + 1, x0] + ax * t[y0 + 1, x0 + 1]
            )
        else:
            ix = np.clip(np.rint(fx).astype(np.int64), 0, t.shape[1] - 1)
            iy = np.clip(np.rint(fy).astype(np.int64), 0, t.shape[0] - 1)
            out[sel] = t[iy, ix]
    outside = (x < g.origin_x) | (y < g.origin_y) | (x >= g.extent[1]) | (y >= g.extent[3])
    out[outside] = np.array(TERRAIN_CLASSES[class_code("grass")].colour, np.float32) * 0.8
    return out


GroundPlan = list[tuple[int, int, NDArray[np.int64]]]


def _level(footprint: FloatArray, texel: float, top: int) -> NDArray[np.int64]:
    lvl = np.floor(np.log2(np.maximum(footprint, 1e-6) / texel) + LOD_BIAS)
    return np.clip(lvl, 0, top).astype(np.int64)


def ground_plan(world: World, footprint: FloatArray) -> GroundPlan:
    """Group ground pixels of fixed ``footprint`` by (orthophoto level, grain level)."""
    lo = _level(footprint, world.grid.resolution, 5)
    lg = _level(footprint, 4.0 / 512, 7)
    key = lo * 16 + lg
    plan: GroundPlan = []
    for k in np.unique(key):
        plan.append((int(k) // 16, int(k) % 16, np.flatnonzero(key == k)))
    return plan


def sample_ground_plan(
    world: World, bank: TextureBank, plan: GroundPlan, x: FloatArray, y: FloatArray
) -> NDArray[np.float32]:
    """Orthophoto RGB (0..255) times fine grain at world points, by a precomputed plan."""
    pyr = ortho_pyramid(world)
    g = world.grid
    out = np.empty((x.shape[0], 3), dtype=np.float32)
    for lo, lg, idx in plan:
        t = pyr[lo]
        H, W = t.shape[:2]
        tf = t.reshape(-1, 3)
        r = g.resolution * (1 << lo)
        xs, ys = x[idx], y[idx]
        # beyond the raster the world repeats (only the far horizon ever shows it)
        fx = ((xs - g.origin_x) / r - 0.5) % (W - 1)
        fy = ((ys - g.origin_y) / r - 0.5) % (H - 1)
        x0 = fx.astype(np.int64)
        y0 = fy.astype(np.int64)
        if lo == 0:
            ax = (fx - x0).astype(np.float32)[:, None]
            ay = (fy - y0).astype(np.float32)[:, None]
            i00 = y0 * W + x0
            c00, c01 = tf[i00], tf[i00 + 1]
            c10, c11 = tf[i00 + W], tf[i00 + W + 1]
            top = c00 + ax * (c01 - c00)
            rgb = top + ay * (c10 + ax * (c11 - c10) - top)
        else:
            rgb = tf[
                np.minimum(y0 + (fy - y0 > 0.5), H - 1) * W
                + np.minimum(x0 + (fx - x0 > 0.5), W - 1)
            ]
        gt = bank.grain[lg]
        n = gt.shape[0]
        gx = (xs * (n / 4.0)).astype(np.int64) % n
        gy = (ys * (n / 4.0)).astype(np.int64) % n
        out[idx] = rgb * (GRAIN_LO + GRAIN_AMP * gt.ravel()[gy * n + gx])[:, None]
    return out


def ortho_atlas(world: World) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.int64]]:
    """The orthophoto pyramid in one ``(texels, 3)`` array, each level's row offset into
    it and each level's ``(rows, cols)`` (cached)."""
    cached = world._cache.get("ortho_atlas")
    if cached is not None:
        return cached
    pyr = ortho_pyramid(world)
    flat = np.concatenate([t.reshape(-1, 3) for t in pyr])
    shapes = np.array([t.shape[:2] for t in pyr], dtype=np.int64)
    sizes = shapes[:, 0] * shapes[:, 1]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    atlas = (flat, offsets, shapes)
    world._cache["ortho_atlas"] = atlas
    return atlas


@dataclass(frozen=True, slots=True)
class OrthoLevels:
    """Per-pixel constants of a bilinear orthophoto lookup at a fixed pyramid level."""

    scale: NDArray[np.float32]  # texels per metre
    shift: NDArray[np.float32]  # texel coordinate of the world origin minus 0.5
    period_x: NDArray[np.float32]  # columns - 1 (the raster repeats beyond its edge)
    period_y: NDArray[np.float32]
    inv_x: NDArray[np.float32]  # 1 / period
    inv_y: NDArray[np.float32]
    cols: NDArray[np.int64]
    rows: NDArray[np.int64]
    offset: NDArray[np.int64]  # the level's first row in the atlas

    @classmethod
    def at(cls, world: World, lvl: NDArray[np.int64]) -> OrthoLevels:
        _, offsets, shapes = ortho_atlas(world)
        g = world.grid
        scale = 1.0 / (g.resolution * (1 << lvl))
        rows, cols = shapes[lvl, 0], shapes[lvl, 1]
        f32 = np.float32
        return cls(
            scale.astype(f32),
            (-g.origin_x * scale - 0.5).astype(f32),
            (cols - 1).astype(f32),
            (rows - 1).astype(f32),
            (1.0 / (cols - 1)).astype(f32),
            (1.0 / (rows - 1)).astype(f32),
            cols,
            rows,
            offsets[lvl],
        )


@dataclass(frozen=True, slots=True)
class GroundLevels:
    """Mip levels of ground pixels of fixed footprints (the forward camera's ground):
    every pixel samples the orthophoto at ``fine`` and, for the pixels ``blend``
    (indices), blends in the next level ``coarse`` by ``weight``; the grain is sampled
    at level ``grain`` (the nearer of its two levels)."""

    fine: OrthoLevels
    blend: NDArray[np.int64]
    coarse: OrthoLevels
    weight: NDArray[np.float32]
    grain: NDArray[np.int64]
    shift_y: NDArray[np.float32]  # as OrthoLevels.shift, for y (fine, then coarse)
    shift_y_coarse: NDArray[np.float32]


def ground_levels(world: World, footprint: FloatArray) -> GroundLevels:
    lo, wo = trilinear_levels(footprint, world.grid.resolution, len(ortho_pyramid(world)) - 1)
    lg, wg = trilinear_levels(footprint, 4.0 / 512, 7)
    blend = np.flatnonzero(wo > 0)
    fine, coarse = OrthoLevels.at(world, lo), OrthoLevels.at(world, lo[blend] + 1)
    oy = world.grid.origin_y
    return GroundLevels(
        fine,
        blend,
        coarse,
        wo[blend],
        lg + (wg > 0.5),
        (-oy * fine.scale - 0.5).astype(np.float32),
        (-oy * coarse.scale - 0.5).astype(np.float32),
    )


def _bilinear_ortho(
    flat: NDArray[np.float32],
    lv: OrthoLevels,
    shift_y: NDArray[np.float32],
    x: FloatArray,
    y: FloatArray,
) -> NDArray[np.float32]:
    """Bilinear orthophoto RGB at world points, each at its own pyramid level."""
    fx = x * lv.scale
    fx += lv.shift
    fy = y * lv.scale
    fy += shift_y
    # beyond the raster the world repeats (only the far horizon ever shows it)
    fx -= np.floor(fx * lv.inv_x) * lv.period_x
    fy -= np.floor(fy * lv.inv_y) * lv.period_y
    fx0, fy0 = np.floor(fx), np.floor(fy)
    ax = fx - fx0
    ay = fy - fy0
    bx, by = 1.0 - ax, 1.0 - ay
    # (a float32 modulo can round up to the divisor itself)
    x0 = np.minimum(fx0.astype(np.int64), lv.cols - 2)
    y0 = np.minimum(fy0.astype(np.int64), lv.rows - 2)
    i00 = y0 * lv.cols
    i00 += x0
    i00 += lv.offset
    i10 = i00 + lv.cols
    # np.take gathers rows ten times faster than fancy indexing ``flat[i00]``
    out: NDArray[np.float32] = np.take(flat, i00, axis=0)
    out *= (bx * by)[:, None]
    out += np.take(flat, i00 + 1, axis=0) * (ax * by)[:, None]
    out += np.take(flat, i10, axis=0) * (bx * ay)[:, None]
    out += np.take(flat, i10 + 1, axis=0) * (ax * ay)[:, None]
    return out


def grain_atlas(bank: TextureBank) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Every level of the ground grain in one flat array, and each level's offset into it."""
    return _atlas(bank.grain)


def _bilinear_grain(
    atlas: tuple[NDArray[np.float32], NDArray[np.int64]],
    lvl: NDArray[np.int64],
    x: FloatArray,
    y: FloatArray,
) -> NDArray[np.float32]:
    flat, offsets = atlas
    n = 512 >> lvl
    scale = (n * 0.25).astype(np.float32)  # texels per metre (4 m period)
    return _bilinear_wrapped(flat, offsets[lvl], n, x * scale, y * scale)


def _bilinear_wrapped(
    flat: NDArray[np.float32],
    base: ArrayLike,
    n: ArrayLike,
    tu: FloatArray,
    tv: FloatArray,
) -> NDArray[np.float32]:
    """Bilinear lookup at texel coordinates ``(tu, tv)`` in square ``n`` x ``n`` tiles
    (``n`` a power of two, per point or one) stored row-major from offset ``base`` of
    ``flat``; the tile wraps around (it repeats)."""
    fu = tu - np.float32(0.5)
    fv = tv - np.float32(0.5)
    iu, iv = np.floor(fu), np.floor(fv)
    au, av = (fu - iu).astype(np.float32), (fv - iv).astype(np.float32)
    mask = np.asarray(n) - 1
    u0 = iu.astype(np.int64) & mask
    v0 = iv.astype(np.int64) & mask
    u1 = (u0 + 1) & mask
    r0 = base + v0 * n
    r1 = base + ((v0 + 1) & mask) * n
    a = flat[r0 + u0]
    a += au * (flat[r0 + u1] - a)
    b = flat[r1 + u0]
    b += au * (flat[r1 + u1] - b)
    b -= a
    b *= av
    a += b
    out: NDArray[np.float32] = a
    return out


def sample_ground_trilinear(
    world: World,
    bank: TextureBank,
    levels: GroundLevels,
    x: FloatArray,
    y: FloatArray,
    grain: tuple[NDArray[np.float32], NDArray[np.int64]] | None = None,
) -> NDArray[np.float32]:
    """Orthophoto RGB (0..255) times fine grain at world points (float32): bilinear within
    a level, blended between two levels where ``levels`` says so (the forward camera's
    ground; ``grain`` is :func:`grain_atlas`, computed when not given)."""
    flat = ortho_atlas(world)[0]
    rgb = _bilinear_ortho(flat, levels.fine, levels.shift_y, x, y)
    bl = levels.blend
    if bl.size:
        xs, ys = np.take(x, bl), np.take(y, bl)
        c1 = _bilinear_ortho(flat, levels.coarse, levels.shift_y_coarse, xs, ys)
        c0 = np.take(rgb, bl, axis=0)
        c1 -= c0
        c1 *= levels.weight[:, None]
        c1 += c0
        rgb[bl] = c1
    # the grain (a +-15 % modulation) is bilinear at one level: blending two levels
    # changed no ORB figure and cost a millisecond per frame
    q = _bilinear_grain(grain if grain is not None else grain_atlas(bank), levels.grain, x, y)
    q *= GRAIN_AMP
    q += GRAIN_LO
    rgb *= q[:, None]
    return rgb
