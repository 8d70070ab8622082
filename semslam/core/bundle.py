"""The map bundle: a folder that other tools read without semslam (DESIGN section 5).

::

    manifest.json          schema version, frames, grid, class tables, provenance, members
    layers.npz             every array of the LabelledMap, lossless (the exact round trip)
    map.yaml + map.pgm     nav2 map_server occupancy map (trinary)
    keepout_<platform>.yaml + .pgm   nav2 costmap-filter keepout mask per platform profile
    landmarks.geojson      FeatureCollection of landmarks (Point / LineString)
    regions.geojson        FeatureCollection of region polygons with navigability per platform
    trajectory.tum         the trajectory, TUM format (evo reads it)
    pose_graph.g2o         VERTEX_SE2 / EDGE_SE2

:func:`save_map` writes the folder atomically; :func:`load_map` reads the lossless
``layers.npz`` and validates every other member against it, raising
:class:`MapFormatError` naming the member. Each format has a ``write_X``/``read_X`` pair.

nav2 semantics (map_server's ``loadMapFromFile``): image row 0 is the **maximum** y;
``origin`` is the pose of the lower-left corner of the lower-left pixel; with
``negate: 0`` a pixel of shade ``v`` has ``p = (255 - v) / 255``; in trinary mode
``p > occupied_thresh`` is occupied, ``p < free_thresh`` free, otherwise unknown.
We write free 254, occupied 0 and unknown 128 (``p = 0.502``): the customary 205 gives
``p = 0.196``, which map_server reads as *free* under ``free_thresh: 0.25``.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
from semslam.core.checks import as_array
from semslam.core.classes import CLASS_BY_CODE, OBJECT_CLASSES, TERRAIN_CLASSES, class_table
from semslam.core.errors import MapFormatError, SemslamError
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import (
    NAV_NO,
    NAV_UNKNOWN,
    NAV_YES,
    LabelledMap,
    MapLandmarks,
    PoseGraph,
    SemanticLayers,
)
from semslam.core.observations import LandmarkKind
from semslam.core.png import decode_png
from semslam.core.records import Trajectory
from semslam.core.types import FloatArray, IntArray

__all__ = [
    "BUNDLE_SCHEMA_VERSION",
    "FREE_THRESH",
    "OCCUPIED_THRESH",
    "SUPPORTED_BUNDLE_SCHEMAS",
    "Nav2Map",
    "Region",
    "load_map",
    "load_nav2_map",
    "nav2_cells",
    "read_g2o",
    "read_landmarks_geojson",
    "read_nav2",
    "read_pgm",
    "read_regions_geojson",
    "read_tum",
    "save_map",
    "trinary_from_layers",
    "write_g2o",
    "write_keepout",
    "write_landmarks_geojson",
    "write_nav2",
    "write_pgm",
    "write_regions_geojson",
    "write_tum",
]

BUNDLE_SCHEMA_VERSION = 1
#: versions :func:`load_map` reads (0 is migrated on load)
SUPPORTED_BUNDLE_SCHEMAS = (0, 1)
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.25
#: pixel shades written in trinary mode
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 128
#: nav2 OccupancyGrid cell values
OCC_FREE, OCC_OCCUPIED, OCC_UNKNOWN = 0, 100, -1

MANIFEST = "manifest.json"
LAYERS = "layers.npz"
NAV2_YAML, NAV2_PGM = "map.yaml", "map.pgm"
LANDMARKS = "landmarks.geojson"
REGIONS = "regions.geojson"
TRAJECTORY = "trajectory.tum"
POSE_GRAPH = "pose_graph.g2o"

_PLATFORM_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_KIND_NAMES = {k.value: k.name.lower() for k in LandmarkKind}
_KIND_BY_NAME = {v: k for k, v in _KIND_NAMES.items()}
_NAV_NAMES = {NAV_UNKNOWN: None, NAV_NO: False, NAV_YES: True}


def _fail(member: str, msg: str) -> MapFormatError:
    return MapFormatError(f"{member}: {msg}")


# --- nav2 map.yaml + image ------------------------------------------------------------------


def _fmt(v: float) -> str:
    return repr(float(v))


def write_pgm(path: str | Path, image: NDArray[np.uint8], comment: str = "") -> None:
    """Write an 8-bit binary PGM (P5) atomically. ``image`` row 0 is the top row."""
    if np.asarray(image).ndim != 2:
        raise MapFormatError(f"{path}: a PGM image must be 2-D, got shape {np.shape(image)}")
    atomic_write_bytes(path, _pgm_bytes(image, comment))


def _pgm_bytes(image: NDArray[np.uint8], comment: str = "") -> bytes:
    img = np.ascontiguousarray(image, dtype=np.uint8)
    head = "P5\n" + (f"# {comment}\n" if comment else "") + f"{img.shape[1]} {img.shape[0]}\n255\n"
    return head.encode("ascii") + img.tobytes()


def read_pgm(path: str | Path) -> NDArray[np.uint8]:
    """Read a PGM (binary P5 or ASCII P2, 8 or 16 bit) as 8-bit shades, row 0 at the top."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise MapFormatError(f"{p.name}: cannot read ({err})") from err
    return _decode_pgm(data, p.name)


def _decode_pgm(data: bytes, name: str) -> NDArray[np.uint8]:
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise _fail(name, f"not a PGM image (magic {magic!r})")
    tokens: list[bytes] = []
    i = 2
    n = len(data)
    while len(tokens) < 3:
        while i < n and data[i : i + 1].isspace():
            i += 1
        if i < n and data[i : i + 1] == b"#":
            while i < n and data[i : i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < n and not data[j : j + 1].isspace() and data[j : j + 1] != b"#":
            j += 1
        if j == i:
            raise _fail(name, "truncated PGM header")
        tokens.append(data[i:j])
        i = j
    try:
        width, height, maxval = (int(t) for t in tokens)
    except ValueError as err:
        raise _fail(name, f"bad PGM header {tokens!r}") from err
    if width <= 0 or height <= 0 or not 0 < maxval < 65536:
        raise _fail(name, f"bad PGM header: {width}x{height}, maxval {maxval}")
    if magic == b"P5":
        i += 1  # exactly one whitespace byte after maxval
        depth = 1 if maxval < 256 else 2
        need = width * height * depth
        if n - i < need:
            raise _fail(name, f"truncated PGM data: {n - i} of {need} bytes")
        raw = np.frombuffer(
            data, dtype=np.uint8 if depth == 1 else ">u2", count=width * height, offset=i
        )
        if maxval == 255:
            return raw.reshape(height, width).copy()
        values = raw.astype(np.float64)
    else:
        try:
            values = np.array(data[i:].split(), dtype=np.float64)
        except ValueError as err:
            raise _fail(name, "bad ASCII PGM data") from err
        if values.size < width * height:
            raise _fail(name, f"truncated PGM data: {values.size} of {width * height} values")
        values = values[: width * height]
    if maxval != 255:
        values = np.round(values * 255.0 / maxval)
    return np.clip(values, 0, 255).astype(np.uint8).reshape(height, width)


def _yaml_scalar(text: str) -> Any:
    t = text.strip()
    if len(t) >= 2 and t[0] == t[-1] and t[0] in "'\"":
        return t[1:-1]
    if t.startswith("[") and t.endswith("]"):
        inner = t[1:-1].strip()
        return [_yaml_scalar(x) for x in inner.split(",")] if inner else []
    low = t.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def parse_simple_yaml(text: str, name: str) -> dict[str, Any]:
    """The flat ``key: value`` YAML of nav2 map files (scalars and ``[a, b, c]`` lists)."""
    out: dict[str, Any] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        stripped = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
        if not stripped or stripped == "---":
            continue
        key, sep, value = stripped.partition(":")
        if not sep or not key.strip():
            raise _fail(name, f"line {lineno}: expected 'key: value', got {line.strip()!r}")
        out[key.strip()] = _yaml_scalar(value)
    return out


def _nav2_yaml_text(image: str, grid: GridSpec, mode: str = "trinary") -> str:
    return (
        f"image: {image}\n"
        f"mode: {mode}\n"
        f"resolution: {_fmt(grid.resolution)}\n"
        f"origin: [{_fmt(grid.origin_x)}, {_fmt(grid.origin_y)}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )


def _occupancy_code(layers: SemanticLayers) -> NDArray[np.uint8]:
    """0 unknown (unseen or between the thresholds), 1 free, 2 occupied."""
    occ = layers.occupancy
    free = (occ < FREE_THRESH).view(np.uint8)
    full = (occ > OCCUPIED_THRESH).view(np.uint8)
    return (free + 2 * full) * layers.observed.view(np.uint8)


_CELLS_BY_CODE = np.array([OCC_UNKNOWN, OCC_FREE, OCC_OCCUPIED], np.int8)
_SHADE_BY_CODE = np.array([PGM_UNKNOWN, PGM_FREE, PGM_OCCUPIED], np.uint8)
#: keepout, indexed by the navigable code's byte: -1 (0xff) unknown, 0 keep out, 1 free
_KEEPOUT_CELLS = np.full(256, OCC_UNKNOWN, np.int8)
_KEEPOUT_CELLS[NAV_NO], _KEEPOUT_CELLS[NAV_YES] = OCC_OCCUPIED, OCC_FREE
_KEEPOUT_SHADES = np.full(256, PGM_UNKNOWN, np.uint8)
_KEEPOUT_SHADES[NAV_NO], _KEEPOUT_SHADES[NAV_YES] = PGM_OCCUPIED, PGM_FREE


def trinary_from_layers(layers: SemanticLayers) -> NDArray[np.int8]:
    """nav2 cell values (0 free, 100 occupied, -1 unknown) over ``layers.grid`` (row 0 = min y)."""
    return _CELLS_BY_CODE[_occupancy_code(layers)]


def _occupancy_image(layers: SemanticLayers) -> NDArray[np.uint8]:
    """The map.pgm pixels (row 0 = maximum y)."""
    return np.ascontiguousarray(_SHADE_BY_CODE[_occupancy_code(layers)][::-1])


def _nav_index(nav: NDArray[np.int8]) -> NDArray[np.uint8]:
    return np.ascontiguousarray(nav, dtype=np.int8).view(np.uint8)


def _keepout_cells(nav: NDArray[np.int8]) -> NDArray[np.int8]:
    """Keepout mask values: not navigable -> 100 (keep out), navigable -> 0, unknown -> -1."""
    return _KEEPOUT_CELLS[_nav_index(nav)]


def _keepout_image(nav: NDArray[np.int8]) -> NDArray[np.uint8]:
    return np.ascontiguousarray(_KEEPOUT_SHADES[_nav_index(nav)][::-1])


def write_nav2(folder: str | Path, layers: SemanticLayers, stem: str = "map") -> tuple[Path, Path]:
    """Write ``<stem>.yaml`` + ``<stem>.pgm`` (trinary occupancy) into ``folder``, atomically."""
    d = Path(folder)
    img = _occupancy_image(layers)
    atomic_write_bytes(d / f"{stem}.pgm", _pgm_bytes(img, "semslam occupancy"))
    atomic_write_text(d / f"{stem}.yaml", _nav2_yaml_text(f"{stem}.pgm", layers.grid))
    return d / f"{stem}.yaml", d / f"{stem}.pgm"


def write_keepout(folder: str | Path, layers: SemanticLayers, platform: str) -> tuple[Path, Path]:
    """Write ``keepout_<platform>.yaml`` + ``.pgm``: a nav2 costmap-filter keepout mask
    (not navigable -> 100 keep out, navigable -> 0, unknown -> -1), atomically."""
    if platform not in layers.navigable:
        raise MapFormatError(f"no navigability layer for platform {platform!r}")
    if not _PLATFORM_RE.match(platform):
        raise MapFormatError(f"platform name {platform!r} is not usable in a file name")
    d = Path(folder)
    stem = f"keepout_{platform}"
    img = _keepout_image(layers.navigable[platform])
    atomic_write_bytes(d / f"{stem}.pgm", _pgm_bytes(img, f"semslam keepout {platform}"))
    atomic_write_text(d / f"{stem}.yaml", _nav2_yaml_text(f"{stem}.pgm", layers.grid))
    return d / f"{stem}.yaml", d / f"{stem}.pgm"


@dataclass(frozen=True, slots=True)
class Nav2Map:
    """A nav2 map as map_server loads it: ``cells`` row 0 = minimum y (OccupancyGrid order)."""

    grid: GridSpec
    cells: NDArray[np.int8]
    #: the image's shades, rows flipped like ``cells`` (row 0 = minimum y)
    shades: NDArray[np.uint8]
    meta: Mapping[str, Any]

    def probability(self) -> FloatArray:
        """map_server's ``p`` per cell: ``(255 - v) / 255`` (``v / 255`` with negate)."""
        v = self.shades.astype(np.float32)
        return (v if int(self.meta.get("negate", 0)) else 255.0 - v) / 255.0


def nav2_cells(
    image: NDArray[np.uint8], mode: str, negate: int, occupied_thresh: float, free_thresh: float
) -> tuple[NDArray[np.int8], FloatArray]:
    """map_server's per-pixel rule; returns cells in image order and ``p`` per shade 0..255.

    Evaluated once per shade (0..255) and looked up, so it is exact and fast.
    """
    shade = np.arange(256, dtype=np.float64)
    p = (shade if negate else 255.0 - shade) / 255.0
    if mode == "raw":
        table = np.clip(shade, -1, 100).astype(np.int8)
    elif mode in ("trinary", "scale"):
        table = np.full(256, OCC_UNKNOWN, dtype=np.int8)
        occ = p > occupied_thresh
        free = p < free_thresh
        if mode == "scale":
            mid = ~occ & ~free
            table[mid] = np.rint(
                99.0 * (p[mid] - free_thresh) / max(occupied_thresh - free_thresh, 1e-12)
            ).astype(np.int8)
        table[occ] = OCC_OCCUPIED
        table[free] = OCC_FREE
    else:
        raise MapFormatError(f"nav2 mode must be trinary, scale or raw, got {mode!r}")
    return table[image], p


def read_nav2(yaml_path: str | Path) -> Nav2Map:
    """Read a nav2 ``map.yaml`` and its image (PGM or PNG) with map_server's rules."""
    yp = Path(yaml_path)
    name = yp.name
    try:
        meta = parse_simple_yaml(yp.read_text(), name)
    except OSError as err:
        raise _fail(name, f"cannot read ({err})") from err
    except UnicodeDecodeError as err:
        raise _fail(name, "not a text file") from err
    for key in ("image", "resolution", "origin", "occupied_thresh", "free_thresh"):
        if key not in meta:
            raise _fail(name, f"missing field {key!r}")
    res, origin = meta["resolution"], meta["origin"]
    if isinstance(res, bool) or not isinstance(res, int | float) or not res > 0:
        raise _fail(name, f"resolution must be a positive number, got {res!r}")
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or not all(isinstance(v, int | float) and math.isfinite(v) for v in origin)
    ):
        raise _fail(name, f"origin must be [x, y, yaw], got {origin!r}")
    if abs(float(origin[2])) > 1e-12:
        raise _fail(name, f"rotated maps (origin yaw {origin[2]}) are not supported")
    mode = str(meta.get("mode", "trinary"))
    negate = meta.get("negate", 0)
    if isinstance(negate, bool) or negate not in (0, 1):
        raise _fail(name, f"negate must be 0 or 1, got {negate!r}")
    thresholds = []
    for key in ("occupied_thresh", "free_thresh"):
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise _fail(name, f"{key} must be a number, got {v!r}")
        thresholds.append(float(v))
    occ_t, free_t = thresholds
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise _fail(name, f"need 0 <= free_thresh <= occupied_thresh <= 1, got {free_t}, {occ_t}")
    img_path = yp.parent / str(meta["image"])
    if not img_path.is_file():
        raise _fail(img_path.name, "missing image file")
    if img_path.suffix.lower() == ".png":
        try:
            image = decode_png(img_path.read_bytes(), img_path.name)
        except SemslamError as err:
            raise _fail(img_path.name, str(err)) from err
        if image.ndim == 3:
            image = np.round(image.astype(np.float64).mean(axis=2)).astype(np.uint8)
    else:
        image = read_pgm(img_path)
    try:
        cells_img, _ = nav2_cells(image, mode, negate, occ_t, free_t)
    except MapFormatError as err:
        raise _fail(name, str(err)) from err
    h, w = image.shape
    grid = GridSpec(float(res), float(origin[0]), float(origin[1]), h, w)
    return Nav2Map(grid, np.ascontiguousarray(cells_img[::-1]), image[::-1], meta)


def load_nav2_map(yaml_path: str | Path, frame: str = "map") -> LabelledMap:
    """Import a nav2 map as a prior :class:`LabelledMap` (occupancy only, no platforms)."""
    nav = read_nav2(yaml_path)
    known = nav.cells != OCC_UNKNOWN
    occ = np.where(nav.cells == OCC_OCCUPIED, 1.0, 0.0)
    if str(nav.meta.get("mode", "trinary")) == "scale":
        occ = np.where(known, nav.probability(), 0.5)
    occ = np.where(known, occ, 0.5)
    shape = nav.grid.shape
    layers = SemanticLayers(
        nav.grid,
        occ.astype(np.float32),
        known,
        np.zeros(shape, np.uint8),
        np.zeros(shape, np.float32),
        {},
        {},
        np.full(shape, -1, np.int16),
        (),
    )
    return LabelledMap(
        layers,
        frame=frame,
        provenance={"inputs": [{"source": "nav2", "file": str(Path(yaml_path).name)}]},
    )


# --- TUM trajectories -----------------------------------------------------------------------


def _stamp_text(ns: int) -> str:
    sign = "-" if ns < 0 else ""
    a = abs(int(ns))
    return f"{sign}{a // 1_000_000_000}.{a % 1_000_000_000:09d}"


def tum_text(poses: ArrayLike, stamps: ArrayLike | None = None) -> str:
    """TUM lines ``t tx ty tz qx qy qz qw``; ``t`` in seconds, or the pose id without stamps."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    half = p[:, 2] / 2.0
    qz, qw = np.sin(half), np.cos(half)
    st = None if stamps is None else np.asarray(stamps, dtype=np.int64)
    for i in range(p.shape[0]):
        t = str(i) if st is None else _stamp_text(int(st[i]))
        lines.append(f"{t} {_fmt(p[i, 0])} {_fmt(p[i, 1])} 0.0 0.0 0.0 {_fmt(qz[i])} {_fmt(qw[i])}")
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, poses: ArrayLike, stamps: ArrayLike | None = None) -> Path:
    """Write a TUM trajectory file atomically (evo's ``evo_traj tum FILE`` reads it)."""
    atomic_write_text(path, tum_text(poses, stamps))
    return Path(path)


def _parse_stamp(tok: str) -> int:
    if "e" in tok.lower():
        return round(float(tok) * 1e9)
    neg = tok.startswith("-")
    whole, _, frac = tok.lstrip("+-").partition(".")
    ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9] or "0")
    return -ns if neg else ns


def read_tum(path: str | Path) -> tuple[IntArray, FloatArray]:
    """Read a TUM file as ``(stamps_ns, poses (N, 3))`` (yaw from the quaternion)."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise _fail(p.name, f"cannot read ({err})") from err
    stamps: list[int] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        toks = s.replace(",", " ").split()
        if len(toks) != 8:
            raise _fail(p.name, f"line {lineno}: expected 8 columns, got {len(toks)}")
        try:
            stamps.append(_parse_stamp(toks[0]))
            v = [float(t) for t in toks[1:]]
        except ValueError as err:
            raise _fail(p.name, f"line {lineno}: not a number ({err})") from err
        if not all(math.isfinite(x) for x in v):
            raise _fail(p.name, f"line {lineno}: NaN or inf")
        qx, qy, qz, qw = v[3:]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        rows.append([v[0], v[1], yaw])
    st = np.array(stamps, dtype=np.int64)
    if st.size > 1 and np.any(np.diff(st) <= 0):
        i = int(np.flatnonzero(np.diff(st) <= 0)[0])
        raise _fail(p.name, f"timestamps not increasing at row {i + 1}")
    return st, np.array(rows, dtype=np.float64).reshape(-1, 3)


# --- g2o pose graphs ------------------------------------------------------------------------


def g2o_text(graph: PoseGraph) -> str:
    """``VERTEX_SE2 id x y theta`` and ``EDGE_SE2 i j dx dy dtheta`` + information upper triangle."""
    lines = []
    for i, (x, y, th) in enumerate(graph.poses):
        lines.append(f"VERTEX_SE2 {i} {_fmt(x)} {_fmt(y)} {_fmt(th)}")
    iu = np.triu_indices(3)
    for (a, b), m, info in zip(graph.edges, graph.measurements, graph.information, strict=True):
        tri = " ".join(_fmt(v) for v in info[iu])
        lines.append(f"EDGE_SE2 {int(a)} {int(b)} {_fmt(m[0])} {_fmt(m[1])} {_fmt(m[2])} {tri}")
    if graph.poses.shape[0]:
        lines.append("FIX 0")
    return "\n".join(lines) + "\n"


def write_g2o(path: str | Path, graph: PoseGraph) -> Path:
    atomic_write_text(path, g2o_text(graph))
    return Path(path)


def read_g2o(path: str | Path) -> PoseGraph:
    """Read VERTEX_SE2 / EDGE_SE2 lines (others are ignored); vertex ids are renumbered densely."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise _fail(p.name, f"cannot read ({err})") from err
    vid: dict[int, int] = {}
    poses: list[list[float]] = []
    edges: list[tuple[int, int]] = []
    meas: list[list[float]] = []
    infos: list[FloatArray] = []
    raw_edges: list[tuple[int, int, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        toks = line.split()
        if not toks:
            continue
        try:
            if toks[0] == "VERTEX_SE2":
                if len(toks) != 5:
                    raise _fail(p.name, f"line {lineno}: VERTEX_SE2 needs 4 values")
                i = int(toks[1])
                if i in vid:
                    raise _fail(p.name, f"line {lineno}: duplicate vertex {i}")
                vid[i] = len(poses)
                poses.append([float(t) for t in toks[2:5]])
            elif toks[0] == "EDGE_SE2":
                if len(toks) != 12:
                    raise _fail(p.name, f"line {lineno}: EDGE_SE2 needs 11 values")
                a, b = int(toks[1]), int(toks[2])
                v = [float(t) for t in toks[3:]]
                info = np.zeros((3, 3))
                info[np.triu_indices(3)] = v[3:]
                info = info + np.triu(info, 1).T
                raw_edges.append((a, b, lineno))
                meas.append(v[:3])
                infos.append(info)
        except ValueError as err:
            raise _fail(p.name, f"line {lineno}: not a number ({err})") from err
    for a, b, lineno in raw_edges:
        if a not in vid or b not in vid:
            raise _fail(p.name, f"line {lineno}: edge references a missing vertex")
        edges.append((vid[a], vid[b]))
    try:
        return PoseGraph(
            np.array(poses, dtype=np.float64).reshape(-1, 3),
            np.array(edges, dtype=np.int64).reshape(-1, 2),
            np.array(meas, dtype=np.float64).reshape(-1, 3),
            np.array(infos, dtype=np.float64).reshape(-1, 3, 3),
        )
    except SemslamError as err:
        raise _fail(p.name, str(err)) from err


# --- GeoJSON --------------------------------------------------------------------------------


def _object_name(code: int) -> str:
    return OBJECT_CLASSES[code] if 0 <= code < len(OBJECT_CLASSES) else f"class_{code}"


def landmarks_geojson(lms: MapLandmarks, frame: str = "map") -> dict[str, Any]:
    """A FeatureCollection: walls as LineString, cylinders as Point with ``radius``, others Point."""
    feats = []
    for i in range(len(lms)):
        kind = int(lms.kind[i])
        if kind == LandmarkKind.LINE:
            geom = {"type": "LineString", "coordinates": [lms.xy[i].tolist(), lms.xy2[i].tolist()]}
        else:
            geom = {"type": "Point", "coordinates": lms.xy[i].tolist()}
        props: dict[str, Any] = {
            "id": int(lms.ids[i]),
            "kind": _KIND_NAMES.get(kind, str(kind)),
            "class": _object_name(int(lms.cls[i])),
            "class_code": int(lms.cls[i]),
            "radius": float(lms.radius[i]),
            "covariance": lms.covariance[i].tolist(),
            "descriptor": None,
            "descriptor_ref": None,
        }
        if lms.has_descriptor[i]:
            props["descriptor"] = lms.descriptor[i].tobytes().hex()
            props["descriptor_ref"] = {"file": LAYERS, "array": "landmarks_descriptor", "row": i}
        feats.append(
            {"type": "Feature", "id": int(lms.ids[i]), "geometry": geom, "properties": props}
        )
    return {
        "type": "FeatureCollection",
        "semslam:frame": frame,
        "semslam:units": "m",
        "features": feats,
    }


def write_landmarks_geojson(path: str | Path, lms: MapLandmarks, frame: str = "map") -> Path:
    atomic_write_text(path, json.dumps(landmarks_geojson(lms, frame)) + "\n")
    return Path(path)


def _read_collection(path: str | Path) -> list[dict[str, Any]]:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise _fail(p.name, f"cannot read ({err})") from err
    except json.JSONDecodeError as err:
        raise _fail(p.name, f"not valid JSON ({err})") from err
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise _fail(p.name, "not a GeoJSON FeatureCollection")
    feats = doc.get("features")
    if not isinstance(feats, list) or not all(
        isinstance(f, dict) and f.get("type") == "Feature" for f in feats
    ):
        raise _fail(p.name, "'features' must be a list of Feature objects")
    return feats


def read_landmarks_geojson(path: str | Path) -> MapLandmarks:
    """Read what :func:`write_landmarks_geojson` writes (classes by ``class_code``)."""
    name = Path(path).name
    feats = _read_collection(path)
    n = len(feats)
    ids, kind, cls = np.zeros(n, np.int64), np.zeros(n, np.int8), np.zeros(n, np.int16)
    xy, xy2, radius = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
    cov = np.zeros((n, 2, 2))
    desc, has = np.zeros((n, 32), np.uint8), np.zeros(n, bool)
    for i, f in enumerate(feats):
        try:
            pr, geom = f["properties"], f["geometry"]
            ids[i] = int(pr["id"])
            kind[i] = _KIND_BY_NAME[pr["kind"]]
            cls[i] = int(pr["class_code"])
            radius[i] = float(pr["radius"])
            cov[i] = np.asarray(pr["covariance"], dtype=np.float64).reshape(2, 2)
            c = np.asarray(geom["coordinates"], dtype=np.float64)
            if geom["type"] == "LineString":
                xy[i], xy2[i] = c.reshape(2, 2)
            elif geom["type"] == "Point":
                xy[i] = xy2[i] = c.reshape(2)
            else:
                raise ValueError(f"geometry {geom['type']!r}")
            if pr.get("descriptor"):
                desc[i] = np.frombuffer(bytes.fromhex(pr["descriptor"]), np.uint8).reshape(32)
                has[i] = True
        except (KeyError, TypeError, ValueError) as err:
            raise _fail(name, f"feature {i}: bad or missing field ({err})") from err
    try:
        return MapLandmarks(ids, kind, cls, xy, xy2, radius, cov, desc, has)
    except SemslamError as err:
        raise _fail(name, str(err)) from err


@dataclass(frozen=True, slots=True)
class Region:
    """A region polygon: ``exterior`` ring ``(N, 2)`` (not closed), optional ``holes``.

    ``navigable[platform]`` is NAV_UNKNOWN / NAV_NO / NAV_YES; ``rule`` names the rule that
    decided it; ``terrain`` is a TERRAIN_CLASSES code.
    """

    exterior: FloatArray
    terrain: int
    navigable: Mapping[str, int] = field(default_factory=dict)
    rule: str = ""
    confidence: float = 1.0
    holes: tuple[FloatArray, ...] = ()
    id: int = 0

    def __post_init__(self) -> None:
        ext = as_array(self.exterior, (None, 2), "region.exterior")
        if ext.shape[0] < 3:
            raise MapFormatError(f"region {self.id}: a polygon needs >= 3 vertices")
        object.__setattr__(self, "exterior", ext)
        object.__setattr__(
            self, "holes", tuple(as_array(h, (None, 2), "region.hole") for h in self.holes)
        )
        object.__setattr__(self, "navigable", {str(k): int(v) for k, v in self.navigable.items()})


def _ring(a: FloatArray) -> list[list[float]]:
    pts = a.tolist()
    return [*pts, pts[0]]


def regions_geojson(regions: Iterable[Region], frame: str = "map") -> dict[str, Any]:
    feats = []
    for r in regions:
        tc = CLASS_BY_CODE.get(int(r.terrain))
        feats.append(
            {
                "type": "Feature",
                "id": int(r.id),
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [_ring(r.exterior), *(_ring(h) for h in r.holes)],
                },
                "properties": {
                    "id": int(r.id),
                    "class": tc.name if tc else f"class_{r.terrain}",
                    "class_code": int(r.terrain),
                    "navigable": {p: _NAV_NAMES.get(v) for p, v in sorted(r.navigable.items())},
                    "rule": r.rule,
                    "confidence": float(r.confidence),
                },
            }
        )
    return {"type": "FeatureCollection", "semslam:frame": frame, "features": feats}


def write_regions_geojson(path: str | Path, regions: Iterable[Region], frame: str = "map") -> Path:
    atomic_write_text(path, json.dumps(regions_geojson(regions, frame)) + "\n")
    return Path(path)


def read_regions_geojson(path: str | Path) -> list[Region]:
    name = Path(path).name
    out = []
    inv = {None: NAV_UNKNOWN, False: NAV_NO, True: NAV_YES}
    for i, f in enumerate(_read_collection(path)):
        try:
            pr, geom = f["properties"], f["geometry"]
            if geom["type"] != "Polygon":
                raise ValueError(f"geometry {geom['type']!r}, expected Polygon")
            rings = [np.asarray(r, dtype=np.float64)[:-1] for r in geom["coordinates"]]
            out.append(
                Region(
                    rings[0],
                    int(pr["class_code"]),
                    {str(k): inv[v] for k, v in pr["navigable"].items()},
                    str(pr.get("rule", "")),
                    float(pr.get("confidence", 1.0)),
                    tuple(rings[1:]),
                    int(pr.get("id", i)),
                )
            )
        except (KeyError, TypeError, ValueError, IndexError, SemslamError) as err:
            raise _fail(name, f"feature {i}: bad or missing field ({err})") from err
    return out


def _coerce_regions(regions: Sequence[Any] | None) -> list[Region]:
    """Regions as :class:`Region`, mappings or any object with ``polygon`` (or ``exterior``),
    ``terrain``, ``navigable`` and optionally ``rule``, ``holes``, ``confidence``, ``id``
    attributes (e.g. ``mapping.layers.regions.Region``)."""
    if regions is None:
        return []
    out = []
    for i, r in enumerate(regions):
        if isinstance(r, Region):
            out.append(r)
            continue
        src: Any = r

        def get(key: str, default: Any, src: Any = src) -> Any:
            if isinstance(src, Mapping):
                return src.get(key, default)
            return getattr(src, key, default)

        ring = get("exterior", None)
        if ring is None:
            ring = get("polygon", None)
        try:
            if ring is None or get("terrain", None) is None:
                raise KeyError("needs 'exterior' (or 'polygon') and 'terrain'")
            out.append(
                Region(
                    np.asarray(ring, dtype=np.float64),
                    int(get("terrain", 0)),
                    dict(get("navigable", {}) or {}),
                    str(get("rule", "") or ""),
                    float(get("confidence", 1.0)),
                    tuple(np.asarray(h, dtype=np.float64) for h in (get("holes", ()) or ())),
                    int(get("id", i)),
                )
            )
        except (KeyError, TypeError, ValueError, SemslamError) as err:
            raise MapFormatError(f"regions[{i}]: {err}") from err
    return out


# --- layers.npz (lossless) ------------------------------------------------------------------


def _layer_arrays(m: LabelledMap) -> dict[str, np.ndarray]:
    L, lm, tr, pg = m.layers, m.landmarks, m.trajectory, m.pose_graph
    arrays: dict[str, np.ndarray] = {
        "occupancy": L.occupancy,
        "observed": L.observed,
        "terrain": L.terrain,
        "terrain_confidence": L.terrain_confidence,
        "rule": L.rule,
        "trajectory_stamps": tr.stamps,
        "trajectory_poses": tr.poses,
        "pose_graph_poses": pg.poses,
        "pose_graph_edges": pg.edges,
        "pose_graph_measurements": pg.measurements,
        "pose_graph_information": pg.information,
    }
    for k in MapLandmarks.field_names():
        arrays[f"landmarks_{k}"] = getattr(lm, k)
    for i, p in enumerate(L.platforms):
        arrays[f"navigable_{i}"] = L.navigable[p]
        arrays[f"navigable_confidence_{i}"] = L.navigable_confidence[p]
    return arrays


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise _fail(path.name, "missing member")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise _fail(path.name, f"corrupt or truncated ({err})") from err


def _need(arrays: Mapping[str, np.ndarray], key: str, member: str) -> np.ndarray:
    if key not in arrays:
        raise _fail(member, f"missing array {key!r}")
    return arrays[key]


def _build(member: str, fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except MapFormatError:
        raise
    except (SemslamError, ValueError, TypeError, KeyError, IndexError) as err:
        raise _fail(member, str(err)) from err


# --- manifest -------------------------------------------------------------------------------


def _manifest(m: LabelledMap, regions: int, platforms: Sequence[str]) -> dict[str, Any]:
    g = m.grid
    return {
        "schema_version": BUNDLE_SCHEMA_VERSION,
        "kind": "semslam-map",
        "frame": m.frame,
        "frames": {
            "map": m.frame,
            "trajectory": f"{m.frame}_from_base_link poses",
            "convention": "REP-103 (x forward, y left, z up), REP-105 map -> odom -> base_link",
        },
        "units": {"length": "m", "angle": "rad", "time": "ns"},
        "resolution": g.resolution,
        "origin": [g.origin_x, g.origin_y, 0.0],
        "grid": g.as_dict(),
        "terrain_classes": class_table(),
        "object_classes": list(OBJECT_CLASSES),
        "landmark_kinds": {v: k for k, v in _KIND_NAMES.items()},
        "platforms": list(platforms),
        "rule_names": list(m.layers.rule_names),
        "counts": {
            "landmarks": len(m.landmarks),
            "trajectory": len(m.trajectory),
            "pose_graph_poses": int(m.pose_graph.poses.shape[0]),
            "pose_graph_edges": int(m.pose_graph.edges.shape[0]),
            "regions": regions,
        },
        "nav2": {
            "yaml": NAV2_YAML,
            "image": NAV2_PGM,
            "mode": "trinary",
            "occupied_thresh": OCCUPIED_THRESH,
            "free_thresh": FREE_THRESH,
            "pixels": {"free": PGM_FREE, "occupied": PGM_OCCUPIED, "unknown": PGM_UNKNOWN},
        },
        "keepout": {
            p: {
                "yaml": f"keepout_{p}.yaml",
                "image": f"keepout_{p}.pgm",
                "costmap_filter_info": {"type": 0, "base": 0.0, "multiplier": 1.0},
                "rule": "navigable no -> 100 (keep out), yes -> 0, unknown -> -1",
            }
            for p in platforms
        },
        "members": {
            "layers": LAYERS,
            "landmarks": LANDMARKS,
            "regions": REGIONS,
            "trajectory": TRAJECTORY,
            "pose_graph": POSE_GRAPH,
        },
        "provenance": m.provenance,
    }


def save_map(
    map: LabelledMap,
    path: str | Path,
    regions: Sequence[Any] | None = None,
) -> Path:
    """Write the bundle folder atomically and return its path.

    ``regions`` (e.g. from ``mapping.layers``) go to ``regions.geojson``; without them the
    collection is empty.
    """
    target = Path(path)
    platforms = map.layers.platforms
    for p in platforms:
        if not _PLATFORM_RE.match(p):
            raise MapFormatError(f"platform name {p!r} is not usable in a file name")
    regs = _coerce_regions(regions)
    try:
        manifest_text = json.dumps(_manifest(map, len(regs), platforms), indent=2, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise MapFormatError(f"{MANIFEST}: provenance is not JSON-serialisable ({err})") from err
    with atomic_directory(target) as tmp:
        arrays = _layer_arrays(map)
        # straight to the file (no in-memory copy); members in a fixed order
        np.savez(tmp / LAYERS, **{k: arrays[k] for k in sorted(arrays)})  # type: ignore[arg-type]
        grid = map.grid
        (tmp / NAV2_PGM).write_bytes(_pgm_bytes(_occupancy_image(map.layers), "semslam occupancy"))
        (tmp / NAV2_YAML).write_text(_nav2_yaml_text(NAV2_PGM, grid))
        for p in platforms:
            img = _keepout_image(map.layers.navigable[p])
            (tmp / f"keepout_{p}.pgm").write_bytes(_pgm_bytes(img, f"semslam keepout {p}"))
            (tmp / f"keepout_{p}.yaml").write_text(_nav2_yaml_text(f"keepout_{p}.pgm", grid))
        (tmp / LANDMARKS).write_text(json.dumps(landmarks_geojson(map.landmarks, map.frame)) + "\n")
        (tmp / REGIONS).write_text(json.dumps(regions_geojson(regs, map.frame)) + "\n")
        (tmp / TRAJECTORY).write_text(tum_text(map.trajectory.poses, map.trajectory.stamps))
        (tmp / POSE_GRAPH).write_text(g2o_text(map.pose_graph))
        (tmp / MANIFEST).write_text(manifest_text + "\n")
    return target


# --- loading --------------------------------------------------------------------------------


def _read_manifest(root: Path) -> dict[str, Any]:
    mp = root / MANIFEST
    if not root.is_dir():
        raise MapFormatError(f"{root}: no such map bundle folder")
    if not mp.is_file():
        raise _fail(MANIFEST, f"missing member (is {root} a map bundle?)")
    try:
        doc = json.loads(mp.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _fail(MANIFEST, f"not valid JSON ({err})") from err
    if not isinstance(doc, dict):
        raise _fail(MANIFEST, "expected a JSON object")
    return doc


def _schema_version(doc: Mapping[str, Any]) -> Any:
    if "schema_version" in doc:
        return doc["schema_version"]
    return doc.get("version")  # version 0 used "version"


def _class_maps(
    doc: Mapping[str, Any],
) -> tuple[NDArray[np.int64] | None, NDArray[np.int64] | None]:
    """Lookup tables from the bundle's class codes to ours, by name (None: identical)."""
    terrain_lut = object_lut = None
    tt = doc.get("terrain_classes")
    if tt is not None:
        if not isinstance(tt, list):
            raise _fail(MANIFEST, "terrain_classes must be a list")
        ours = {c.name: c.code for c in TERRAIN_CLASSES}
        try:
            pairs = [(int(r["code"]), str(r["name"])) for r in tt]
        except (KeyError, TypeError, ValueError) as err:
            raise _fail(MANIFEST, f"terrain_classes: bad row ({err})") from err
        unknown = [n for _, n in pairs if n not in ours]
        if unknown:
            raise _fail(MANIFEST, f"terrain class {unknown[0]!r} is not in this semslam's table")
        if any(ours[n] != c for c, n in pairs):
            lut = np.arange(256, dtype=np.int64)
            for c, n in pairs:
                if not 0 <= c < 256:
                    raise _fail(MANIFEST, f"terrain class code {c} out of range")
                lut[c] = ours[n]
            terrain_lut = lut
    ot = doc.get("object_classes")
    if ot is not None:
        if not isinstance(ot, list) or not all(isinstance(n, str) for n in ot):
            raise _fail(MANIFEST, "object_classes must be a list of names")
        unknown = [n for n in ot if n not in OBJECT_CLASSES]
        if unknown:
            raise _fail(MANIFEST, f"object class {unknown[0]!r} is not in this semslam's table")
        if list(ot) != list(OBJECT_CLASSES[: len(ot)]):
            object_lut = np.array([OBJECT_CLASSES.index(n) for n in ot], dtype=np.int64)
    return terrain_lut, object_lut


def _migrate_v0(
    doc: dict[str, Any], arrays: dict[str, np.ndarray]
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Version 0 (manifest ``version: 0``): occupancy with -1 for unseen cells, one
    ``navigable_<platform>`` raster per platform, no confidences, rules or pose graph,
    landmarks as ``landmarks_xy``/``_cls``/``_kind``/``_radius`` only."""
    try:
        res = float(doc["resolution"])
        ox, oy = (float(v) for v in doc["origin"][:2])
        rows, cols = (int(v) for v in doc["shape"])
        platforms = [str(p) for p in doc.get("platforms", [])]
    except (KeyError, TypeError, ValueError) as err:
        raise _fail(MANIFEST, f"schema version 0: bad or missing field ({err})") from err
    occ0 = _need(arrays, "occupancy", LAYERS).astype(np.float64)
    observed = occ0 >= 0
    terrain = _need(arrays, "terrain", LAYERS)
    new: dict[str, np.ndarray] = {
        "occupancy": np.where(observed, occ0, 0.5).astype(np.float32),
        "observed": observed,
        "terrain": terrain,
        "terrain_confidence": (terrain != 0).astype(np.float32),
        "rule": np.full(occ0.shape, -1, np.int16),
        "pose_graph_poses": np.zeros((0, 3)),
        "pose_graph_edges": np.zeros((0, 2), np.int64),
        "pose_graph_measurements": np.zeros((0, 3)),
        "pose_graph_information": np.zeros((0, 3, 3)),
    }
    for i, p in enumerate(sorted(platforms)):
        nav = _need(arrays, f"navigable_{p}", LAYERS)
        new[f"navigable_{i}"] = nav
        new[f"navigable_confidence_{i}"] = (nav != NAV_UNKNOWN).astype(np.float32)
    xy = _need(arrays, "landmarks_xy", LAYERS).reshape(-1, 2)
    n = xy.shape[0]
    kind = _need(arrays, "landmarks_kind", LAYERS)
    new.update(
        {
            "landmarks_ids": np.arange(n, dtype=np.int64),
            "landmarks_kind": kind,
            "landmarks_cls": _need(arrays, "landmarks_cls", LAYERS),
            "landmarks_xy": xy,
            "landmarks_xy2": xy.copy(),
            "landmarks_radius": _need(arrays, "landmarks_radius", LAYERS),
            "landmarks_covariance": np.zeros((n, 2, 2)),
            "landmarks_descriptor": np.zeros((n, 32), np.uint8),
            "landmarks_has_descriptor": np.zeros(n, bool),
            "trajectory_stamps": arrays.get("trajectory_stamps", np.zeros(0, np.int64)),
            "trajectory_poses": arrays.get("trajectory_poses", np.zeros((0, 3))),
        }
    )
    prov = doc.get("provenance", {})
    migrated = {
        "schema_version": BUNDLE_SCHEMA_VERSION,
        "frame": str(doc.get("frame", "map")),
        "resolution": res,
        "origin": [ox, oy, 0.0],
        "grid": GridSpec(res, ox, oy, rows, cols).as_dict(),
        "platforms": sorted(platforms),
        "rule_names": [],
        "provenance": {**(prov if isinstance(prov, dict) else {}), "migrated_from_schema": 0},
        "_v0": True,
    }
    return migrated, new


def _check_member_exists(root: Path, name: str) -> Path:
    p = root / name
    if not p.is_file():
        raise _fail(name, "missing member")
    return p


def load_map(path: str | Path) -> LabelledMap:
    """Load and validate a bundle folder (or its ``manifest.json``); errors name the member."""
    root = Path(path)
    if root.name == MANIFEST:
        root = root.parent
    doc = _read_manifest(root)
    version = _schema_version(doc)
    if isinstance(version, bool) or version not in SUPPORTED_BUNDLE_SCHEMAS:
        raise _fail(
            MANIFEST,
            f"unsupported schema version {version!r} (this semslam reads versions "
            f"{', '.join(map(str, SUPPORTED_BUNDLE_SCHEMAS))})",
        )
    arrays = _read_npz(root / LAYERS)
    if version == 0:
        doc, arrays = _migrate_v0(doc, arrays)
    terrain_lut, object_lut = _class_maps(doc)
    for key in ("grid", "platforms", "rule_names", "frame"):
        if key not in doc:
            raise _fail(MANIFEST, f"missing field {key!r}")
    grid = _build(MANIFEST, lambda: GridSpec.from_dict(doc["grid"]))
    res = doc.get("resolution", grid.resolution)
    if res != grid.resolution:
        raise _fail(MANIFEST, f"resolution {res} disagrees with grid.resolution {grid.resolution}")
    platforms = doc["platforms"]
    if not isinstance(platforms, list) or not all(
        isinstance(p, str) and _PLATFORM_RE.match(p) for p in platforms
    ):
        raise _fail(MANIFEST, f"platforms must be a list of names, got {platforms!r}")
    if not isinstance(doc["rule_names"], list):
        raise _fail(MANIFEST, "rule_names must be a list")
    provenance = doc.get("provenance", {})
    if not isinstance(provenance, dict):
        raise _fail(MANIFEST, "provenance must be an object")

    def arr(key: str) -> np.ndarray:
        return _need(arrays, key, LAYERS)

    for key in ("occupancy", "terrain_confidence"):
        a = arr(key)
        if a.dtype.kind != "f":
            raise _fail(LAYERS, f"{key}: expected floating point, got {a.dtype}")
        if a.shape == grid.shape and a.size and (float(a.min()) < 0 or float(a.max()) > 1):
            raise _fail(LAYERS, f"{key}: values outside [0, 1]")
    terrain = arr("terrain")
    if terrain_lut is not None:
        terrain = terrain_lut[terrain.astype(np.int64)].astype(np.uint8)
    layers = _build(
        LAYERS,
        lambda: SemanticLayers(
            grid,
            arr("occupancy"),
            arr("observed"),
            terrain,
            arr("terrain_confidence"),
            {p: arr(f"navigable_{i}") for i, p in enumerate(platforms)},
            {p: arr(f"navigable_confidence_{i}") for i, p in enumerate(platforms)},
            arr("rule"),
            tuple(str(r) for r in doc["rule_names"]),
        ),
    )
    for p in platforms:
        nav = layers.navigable[p]
        if nav.size and (int(nav.min()) < NAV_UNKNOWN or int(nav.max()) > NAV_YES):
            raise _fail(LAYERS, f"navigable {p!r}: values other than -1, 0, 1")
    lm_cls = arr("landmarks_cls")
    if object_lut is not None:
        if lm_cls.size and (lm_cls.min() < 0 or lm_cls.max() >= object_lut.size):
            raise _fail(LAYERS, "landmarks_cls: code outside the bundle's object_classes")
        lm_cls = object_lut[lm_cls.astype(np.int64)]
    landmarks = _build(
        LAYERS,
        lambda: MapLandmarks(
            arr("landmarks_ids"),
            arr("landmarks_kind"),
            lm_cls,
            arr("landmarks_xy"),
            arr("landmarks_xy2"),
            arr("landmarks_radius"),
            arr("landmarks_covariance"),
            arr("landmarks_descriptor"),
            arr("landmarks_has_descriptor"),
        ),
    )
    trajectory = _build(
        LAYERS, lambda: Trajectory(arr("trajectory_stamps"), arr("trajectory_poses"))
    )
    pose_graph = _build(
        LAYERS,
        lambda: PoseGraph(
            arr("pose_graph_poses"),
            arr("pose_graph_edges"),
            arr("pose_graph_measurements"),
            arr("pose_graph_information"),
        ),
    )
    result = LabelledMap(layers, landmarks, trajectory, pose_graph, str(doc["frame"]), provenance)
    if not doc.get("_v0"):
        _validate_exports(root, result, doc)
    return result


def _validate_exports(root: Path, m: LabelledMap, doc: Mapping[str, Any]) -> None:
    """Every non-lossless member must exist, parse and agree with ``layers.npz``."""
    grid = m.grid
    _check_member_exists(root, NAV2_YAML)
    nav = read_nav2(root / NAV2_YAML)
    if not math.isclose(nav.grid.resolution, grid.resolution, rel_tol=1e-12):
        raise _fail(
            NAV2_YAML,
            f"resolution {nav.grid.resolution} does not match the manifest's {grid.resolution}",
        )
    if nav.grid.shape != grid.shape:
        raise _fail(str(nav.meta["image"]), f"image is {nav.grid.shape}, the grid {grid.shape}")
    if not (
        math.isclose(nav.grid.origin_x, grid.origin_x, abs_tol=1e-9)
        and math.isclose(nav.grid.origin_y, grid.origin_y, abs_tol=1e-9)
    ):
        raise _fail(NAV2_YAML, "origin does not match the manifest's")
    if not np.array_equal(nav.cells, trinary_from_layers(m.layers)):
        raise _fail(str(nav.meta["image"]), "cells disagree with layers.npz occupancy")
    for p in m.layers.platforms:
        ky = f"keepout_{p}.yaml"
        _check_member_exists(root, ky)
        mask = read_nav2(root / ky)
        if mask.grid.shape != grid.shape or not math.isclose(
            mask.grid.resolution, grid.resolution, rel_tol=1e-12
        ):
            raise _fail(ky, "mask grid does not match the map's grid")
        if not np.array_equal(mask.cells, _keepout_cells(m.layers.navigable[p])):
            raise _fail(str(mask.meta["image"]), f"keepout mask disagrees with navigable {p!r}")
    _check_member_exists(root, LANDMARKS)
    lms = read_landmarks_geojson(root / LANDMARKS)
    if len(lms) != len(m.landmarks) or not np.array_equal(lms.ids, m.landmarks.ids):
        raise _fail(LANDMARKS, f"{len(lms)} landmarks, layers.npz has {len(m.landmarks)}")
    _check_member_exists(root, REGIONS)
    read_regions_geojson(root / REGIONS)
    _check_member_exists(root, TRAJECTORY)
    stamps, _ = read_tum(root / TRAJECTORY)
    if not np.array_equal(stamps, m.trajectory.stamps):
        raise _fail(TRAJECTORY, f"{stamps.size} poses, layers.npz has {len(m.trajectory)}")
    _check_member_exists(root, POSE_GRAPH)
    pg = read_g2o(root / POSE_GRAPH)
    if pg.poses.shape != m.pose_graph.poses.shape or pg.edges.shape != m.pose_graph.edges.shape:
        raise _fail(POSE_GRAPH, "vertex or edge count disagrees with layers.npz")
