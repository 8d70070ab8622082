"""The world model: walls, cylinders, poles, corners, building footprints and a terrain raster.

* walls: segments ``(x1, y1, x2, y2)`` with a height, an object class (wall, bench,
  building) and a surface texture id;
* cylinders: centre, radius, height, object class (tree, pillar, post, pole) and, for
  trees, a canopy radius (seen from above); ``pole`` cylinders are thin and make spike
  landmarks;
* corners: points where walls meet (spike landmarks; the lidar sees the walls);
* buildings: footprint polygons with a roof height (their outline is also in ``walls``);
* terrain: a ``uint8`` raster of terrain class codes (``semslam.core.classes``) over
  ``grid`` at <= 5 cm per cell. The orthophoto colour is procedural, anchored to the
  world and derived from the terrain and ``texture_seed`` (see :mod:`.textures`).

``World.save(path)`` writes one ``.npz`` file; :func:`read_world` reads it back and
raises :class:`WorldFormatError` naming the file and the field.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.errors import WorldFormatError
from semslam.core.atomic import atomic_write_bytes
from semslam.core.checks import as_array
from semslam.core.classes import object_code
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec
from semslam.core.observations import LandmarkKind
from semslam.core.truth import LandmarkTable
from semslam.core.types import FloatArray, IntArray

WORLD_SCHEMA_VERSION = 1
#: the world raster must be at least this fine (m per cell)
MAX_WORLD_RESOLUTION = 0.05

#: wall surface textures (ids stored in files; append only)
WALL_TEXTURES: tuple[str, ...] = ("plaster", "brick", "wood", "concrete", "glass", "hedge")
#: cylinders of these classes are spikes (thin), the rest cylinder landmarks
SPIKE_CLASSES: tuple[str, ...] = ("pole",)

_ARRAY_FIELDS: dict[str, tuple[tuple[int | None, ...], Any]] = {
    "terrain": ((None, None), np.uint8),
    "walls": ((None, 4), np.float64),
    "wall_height": ((None,), np.float64),
    "wall_cls": ((None,), np.int16),
    "wall_texture": ((None,), np.int16),
    "cyl_xy": ((None, 2), np.float64),
    "cyl_radius": ((None,), np.float64),
    "cyl_height": ((None,), np.float64),
    "cyl_cls": ((None,), np.int16),
    "cyl_canopy": ((None,), np.float64),
    "corners": ((None, 2), np.float64),
    "bld_vertices": ((None, 2), np.float64),
    "bld_offsets": ((None,), np.int64),
    "bld_height": ((None,), np.float64),
}


@dataclass(frozen=True, slots=True)
class World:
    name: str
    grid: GridSpec
    terrain: NDArray[np.uint8]
    walls: FloatArray
    wall_height: FloatArray
    wall_cls: IntArray
    wall_texture: IntArray
    cyl_xy: FloatArray
    cyl_radius: FloatArray
    cyl_height: FloatArray
    cyl_cls: IntArray
    cyl_canopy: FloatArray
    corners: FloatArray
    bld_vertices: FloatArray
    bld_offsets: IntArray
    bld_height: FloatArray
    texture_seed: int = 0
    #: derived rasters (orthophoto, pyramids), computed on first use
    _cache: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (0 < self.grid.resolution <= MAX_WORLD_RESOLUTION + 1e-12):
            raise ShapeError(
                f"world {self.name}: raster resolution must be <= {MAX_WORLD_RESOLUTION} m, got {self.grid.resolution}"
            )
        object.__setattr__(
            self, "terrain", as_array(self.terrain, self.grid.shape, "world.terrain", np.uint8)
        )
        nw = np.asarray(self.walls).reshape(-1, 4).shape[0]
        nc = np.asarray(self.cyl_xy).reshape(-1, 2).shape[0]
        nb = np.asarray(self.bld_height).reshape(-1).shape[0]
        shapes = {
            "walls": (nw, 4),
            "wall_height": (nw,),
            "wall_cls": (nw,),
            "wall_texture": (nw,),
            "cyl_xy": (nc, 2),
            "cyl_radius": (nc,),
            "cyl_height": (nc,),
            "cyl_cls": (nc,),
            "cyl_canopy": (nc,),
            "corners": (None, 2),
            "bld_vertices": (None, 2),
            "bld_offsets": (nb + 1,),
            "bld_height": (nb,),
        }
        for name, shape in shapes.items():
            value = getattr(self, name)
            if name in ("walls", "cyl_xy", "corners", "bld_vertices"):
                value = np.asarray(value, dtype=np.float64).reshape(-1, int(shape[1] or 0))
            object.__setattr__(
                self, name, as_array(value, shape, f"world.{name}", _ARRAY_FIELDS[name][1])
            )
        off = self.bld_offsets
        if off[0] != 0 or off[-1] != self.bld_vertices.shape[0] or np.any(np.diff(off) < 3):
            raise ShapeError(
                "world.bld_offsets: must start at 0, end at the vertex count, step >= 3"
            )

    # --- derived views ---------------------------------------------------------------

    def buildings(self) -> Iterator[tuple[FloatArray, float]]:
        """``(footprint (V, 2), roof height)`` of every building."""
        for i in range(self.bld_height.shape[0]):
            a, b = int(self.bld_offsets[i]), int(self.bld_offsets[i + 1])
            yield self.bld_vertices[a:b], float(self.bld_height[i])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the raster."""
        x0, x1, y0, y1 = self.grid.extent
        return x0, y0, x1, y1

    def cylinder_kind(self) -> IntArray:
        spikes = np.isin(self.cyl_cls, [object_code(c) for c in SPIKE_CLASSES])
        return np.where(spikes, int(LandmarkKind.SPIKE), int(LandmarkKind.CYLINDER)).astype(np.int8)

    @property
    def n_walls(self) -> int:
        return int(self.walls.shape[0])

    @property
    def n_cylinders(self) -> int:
        return int(self.cyl_xy.shape[0])

    def landmark_table(self) -> LandmarkTable:
        """Every landmark with its id: walls ``0..W-1``, then cylinders and poles, then corners.

        The ids match ``GroundTruth.beam_hits``.
        """
        nw, nc, nk = self.n_walls, self.n_cylinders, int(self.corners.shape[0])
        n = nw + nc + nk
        kind = np.concatenate(
            [
                np.full(nw, int(LandmarkKind.LINE), np.int8),
                self.cylinder_kind(),
                np.full(nk, int(LandmarkKind.SPIKE), np.int8),
            ]
        )
        cls = np.concatenate(
            [self.wall_cls, self.cyl_cls, np.full(nk, object_code("corner"), np.int16)]
        )
        xy = np.concatenate([self.walls[:, :2], self.cyl_xy, self.corners]).reshape(n, 2)
        xy2 = np.concatenate([self.walls[:, 2:], self.cyl_xy, self.corners]).reshape(n, 2)
        radius = np.concatenate([np.zeros(nw), self.cyl_radius, np.zeros(nk)])
        corner_h = np.full(nk, float(self.wall_height.max()) if nw else 0.0)
        height = np.concatenate([self.wall_height, self.cyl_height, corner_h])
        return LandmarkTable(np.arange(n, dtype=np.int64), kind, cls, xy, xy2, radius, height)

    def terrain_at(self, xy: FloatArray) -> NDArray[np.uint8]:
        """Terrain class at ``(N, 2)`` world points (0, unknown, outside the raster)."""
        cells = self.grid.world_to_cell(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        ok = self.grid.contains(cells)
        out = np.zeros(cells.shape[0], dtype=np.uint8)
        out[ok] = self.terrain[cells[ok, 0], cells[ok, 1]]
        return out

    # --- files -----------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        meta = {
            "schema_version": WORLD_SCHEMA_VERSION,
            "kind": "semslam-world",
            "name": self.name,
            "grid": self.grid.as_dict(),
            "texture_seed": int(self.texture_seed),
        }
        arrays = {k: getattr(self, k) for k in _ARRAY_FIELDS}
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            meta=np.array(json.dumps(meta, sort_keys=True)),
            **{k: arrays[k] for k in sorted(arrays)},
        )
        return buf.getvalue()

    def save(self, path: str | Path) -> Path:
        """Write the world to one ``.npz`` file atomically."""
        target = Path(path)
        atomic_write_bytes(target, self.to_bytes())
        return target


def read_world(path: str | Path) -> World:
    """Load a world file; every defect raises :class:`WorldFormatError` naming file and field."""
    p = Path(path)
    if not p.is_file():
        raise WorldFormatError(f"{p}: no such world file")
    try:
        with np.load(p, allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as err:
        raise WorldFormatError(f"{p}: truncated or not a world file ({err})") from err
    if "meta" not in members:
        raise WorldFormatError(f"{p}: missing field 'meta'")
    try:
        meta = json.loads(str(members["meta"]))
    except (ValueError, TypeError) as err:
        raise WorldFormatError(f"{p}: field 'meta' is not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise WorldFormatError(f"{p}: field 'meta' must be a JSON object")
    if meta.get("kind") != "semslam-world":
        raise WorldFormatError(f"{p}: field 'meta.kind' must be 'semslam-world'")
    version = meta.get("schema_version")
    if version != WORLD_SCHEMA_VERSION:
        raise WorldFormatError(
            f"{p}: unsupported field 'meta.schema_version' {version!r} (this semslam reads {WORLD_SCHEMA_VERSION})"
        )
    for key in ("name", "grid", "texture_seed"):
        if key not in meta:
            raise WorldFormatError(f"{p}: missing field 'meta.{key}'")
    try:
        grid = GridSpec.from_dict(meta["grid"])
    except (ShapeError, TypeError, AttributeError) as err:
        raise WorldFormatError(f"{p}: field 'meta.grid' is invalid ({err})") from err
    kwargs: dict[str, Any] = {}
    for name, (shape, dtype) in _ARRAY_FIELDS.items():
        if name not in members:
            raise WorldFormatError(f"{p}: missing field {name!r}")
        arr = members[name]
        if arr.ndim != len(shape) or any(
            s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)
        ):
            raise WorldFormatError(f"{p}: field {name!r} has shape {arr.shape}")
        if np.dtype(dtype).kind == "f" and arr.dtype.kind in "fiu":
            if not np.all(np.isfinite(arr)):
                raise WorldFormatError(f"{p}: field {name!r} contains NaN or inf")
        elif np.dtype(dtype).kind != arr.dtype.kind and arr.dtype.kind not in "iu":
            raise WorldFormatError(f"{p}: field {name!r} has dtype {arr.dtype}")
        kwargs[name] = arr
    try:
        return World(
            name=str(meta["name"]), grid=grid, texture_seed=int(meta["texture_seed"]), **kwargs
        )
    except (ShapeError, ValueError, TypeError) as err:
        field_name = str(err).split(":")[0].replace("world.", "")
        raise WorldFormatError(f"{p}: field {field_name!r} is invalid ({err})") from err
