"""The occupancy grid: tiled log-odds storage, vectorised ray casting, per-submap grids.

Scans are inserted into **submaps**: a submap holds the scans of ``scans_per_submap``
consecutive poses, ray-cast in the frame of its anchor (the pose of its first scan), in
a :class:`TiledLogOdds` whose tiles are allocated only where rays pass, so memory grows
with the explored area, not with the world's bounding box. :meth:`SubmapOccupancy.compose`
resamples every submap into one world grid with the **current** (e.g. loop-closed) anchor
poses; a submap is re-ray-cast only when its poses moved relative to its own anchor by
more than a tolerance, so a loop closure does not force a full recompute.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapping.config import LayersConfig
from mapping.errors import MappingError
from mapping.layers._raycast import add_clipped, neighbour_min, scan_window, touched_tiles
from semslam.core.checks import as_array
from semslam.core.grid import GridSpec
from semslam.core.mapped import RELEASE_ROWS, release_pages
from semslam.core.records import LidarScan, LidarSpec
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray


class TiledLogOdds:
    """Sparse log-odds storage: square ``tile x tile`` float32 tiles keyed by tile index.

    Cell ``(r, c)`` covers ``x in [c*res, (c+1)*res)``, ``y in [r*res, (r+1)*res)`` of the
    grid's own frame (indices may be negative).
    """

    __slots__ = ("lo_max", "lo_min", "resolution", "tile", "tiles")

    def __init__(
        self, resolution: float, tile: int = 64, lo_min: float = -4.0, lo_max: float = 4.0
    ) -> None:
        if tile <= 0:
            raise MappingError(f"tile size must be positive, got {tile}")
        self.resolution = float(resolution)
        self.tile = int(tile)
        self.lo_min = float(lo_min)
        self.lo_max = float(lo_max)
        self.tiles: dict[tuple[int, int], NDArray[np.float32]] = {}

    @property
    def memory_bytes(self) -> int:
        return sum(t.nbytes for t in self.tiles.values())

    def add_window(self, row0: int, col0: int, delta: NDArray[np.float32]) -> None:
        """Add ``delta`` (a dense window whose cell (0, 0) is ``(row0, col0)``) and clamp.

        Only tiles the window's non-zero cells touch are allocated.
        """
        t = self.tile
        delta = np.ascontiguousarray(delta, np.float32)
        if delta.size == 0:
            return
        touched = touched_tiles(delta, row0, col0, t)
        tr0, tc0 = row0 // t, col0 // t
        for i, j in np.argwhere(touched).tolist():
            key = (tr0 + i, tc0 + j)
            tile_arr = self.tiles.get(key)
            if tile_arr is None:
                tile_arr = np.zeros((t, t), np.float32)
                self.tiles[key] = tile_arr
            add_clipped(
                tile_arr, key[0] * t, key[1] * t, delta, row0, col0, self.lo_min, self.lo_max
            )

    def bounds(self) -> tuple[int, int, int, int] | None:
        """``(row0, col0, rows, cols)`` of the tiles in use, or None when empty."""
        if not self.tiles:
            return None
        keys = np.array(list(self.tiles), np.int64)
        r0, c0 = keys.min(axis=0) * self.tile
        r1, c1 = (keys.max(axis=0) + 1) * self.tile
        return int(r0), int(c0), int(r1 - r0), int(c1 - c0)

    def dense(self) -> tuple[int, int, NDArray[np.float32]]:
        """``(row0, col0, array)``: the tiles in use pasted into one dense array."""
        b = self.bounds()
        if b is None:
            return 0, 0, np.zeros((0, 0), np.float32)
        r0, c0, rows, cols = b
        out = np.zeros((rows, cols), np.float32)
        t = self.tile
        for (tr, tc), arr in self.tiles.items():
            out[tr * t - r0 : (tr + 1) * t - r0, tc * t - c0 : (tc + 1) * t - c0] = arr
        return r0, c0, out


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """A composed occupancy grid: clamped log-odds over ``grid`` and the touched cells."""

    grid: GridSpec
    log_odds: NDArray[np.float32]
    observed: NDArray[np.bool_]

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "log_odds",
            as_array(self.log_odds, self.grid.shape, "occupancy.log_odds", np.float32),
        )
        object.__setattr__(
            self, "observed", as_array(self.observed, self.grid.shape, "occupancy.observed", bool)
        )

    @property
    def p_occupied(self) -> NDArray[np.float32]:
        """P(occupied) = logistic(log-odds); 0.5 where unobserved."""
        return (1.0 / (1.0 + np.exp(-self.log_odds))).astype(np.float32)


#: a no-return beam with a valid return this many beams either side clears only up to
#: the nearest of those returns (dropouts: grazing incidence, dark surfaces)
DROPOUT_NEIGHBOURS = 2


def _no_return_reach(
    r: FloatArray, valid: NDArray[np.bool_], angles: FloatArray, range_max: float
) -> FloatArray:
    """Per beam, how far a no-return beam may clear: ``range_max``, or the nearest valid
    return among its :data:`DROPOUT_NEIGHBOURS` neighbours either side (neighbours wrap
    around only for a full-circle scan)."""
    n = r.shape[0]
    rv = np.where(valid, r, np.inf)
    if n < 2 or DROPOUT_NEIGHBOURS <= 0:
        return np.full(n, range_max)
    a = np.asarray(angles, np.float64)
    full = abs(abs(a[-1] - a[0]) * n / (n - 1) - 2 * np.pi) < 1e-6
    nb = neighbour_min(rv, min(DROPOUT_NEIGHBOURS, n - 1), bool(full))
    return np.where(np.isfinite(nb), np.minimum(nb, range_max), range_max)


def cast_scan(
    storage: TiledLogOdds,
    sensor_pose: ArrayLike,
    angles: FloatArray,
    ranges: FloatArray,
    range_min: float,
    range_max: float,
    config: LayersConfig,
) -> None:
    """Ray-cast one scan into ``storage`` from ``sensor_pose`` (x, y, theta of the lidar
    in the storage frame), all beams at once.

    Cells along each beam get ``log_odds_miss`` once per scan, the end cell of a valid
    return gets ``log_odds_hit`` (a hit wins over a miss in the same scan). Beams with no
    return (inf or at/after ``range_max``) clear free space when
    ``config.clear_no_return``: up to ``range_max``, or, when a beam within
    :data:`DROPOUT_NEIGHBOURS` of it returned, only up to the nearest such return (a lone
    missing beam among returns is a dropout on that surface, not open space: clearing it
    to ``range_max`` marked the ground behind walls free). NaN beams are ignored.
    """
    px, py, th = (float(v) for v in np.asarray(sensor_pose, np.float64))
    angles = np.ascontiguousarray(angles, np.float64).reshape(-1)
    ranges = np.ascontiguousarray(ranges, np.float64).reshape(-1)
    if angles.shape != ranges.shape:
        raise MappingError(f"cast_scan: {ranges.shape[0]} ranges but {angles.shape[0]} angles")
    r0, c0, h, w, delta_flat = scan_window(
        px,
        py,
        th,
        angles,
        ranges,
        float(range_min),
        float(range_max),
        storage.resolution,
        storage.resolution * config.ray_step,
        bool(config.clear_no_return),
        DROPOUT_NEIGHBOURS,
        config.log_odds_miss,
        config.log_odds_hit,
    )
    if h == 0:
        return
    storage.add_window(r0, c0, delta_flat.reshape(h, w))


def _relative(anchor: FloatArray, poses: FloatArray) -> FloatArray:
    """``anchor^-1 * poses`` for (3,) anchor and (N, 3) poses."""
    c, s = math.cos(anchor[2]), math.sin(anchor[2])
    dx, dy = poses[:, 0] - anchor[0], poses[:, 1] - anchor[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[:, 2] - anchor[2])], 1)


def _compose(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a * b`` for (3,) a and (N, 3) b."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.stack(
        [
            a[0] + c * b[:, 0] - s * b[:, 1],
            a[1] + s * b[:, 0] + c * b[:, 1],
            wrap_angle(a[2] + b[:, 2]),
        ],
        1,
    )


@dataclass(slots=True)
class _Submap:
    anchor_index: int
    #: pose indices of the scans in this submap, and their ranges (kept for re-casting,
    #: in the dtype they came in: a float32 row of the run's lidar is not copied)
    indices: list[int] = field(default_factory=list)
    ranges: list[FloatArray] = field(default_factory=list)
    #: anchor_from_robot of each scan at the time it was cast
    relative: list[FloatArray] = field(default_factory=list)
    storage: TiledLogOdds | None = None


class SubmapOccupancy:
    """Occupancy mapping with per-submap local grids composed on demand.

    ``insert(index, world_from_robot, ranges)`` adds the scan of pose ``index`` (indices
    increase); ``compose(poses)`` builds the world grid from the current estimate of every
    pose (``poses[index]`` is ``world_from_robot``).
    """

    def __init__(
        self,
        lidar: LidarSpec,
        config: LayersConfig | None = None,
        scans_per_submap: int | None = None,
    ) -> None:
        self.lidar = lidar
        self.config = config or LayersConfig()
        self.scans_per_submap = int(scans_per_submap or self.config.scans_per_submap)
        if self.scans_per_submap <= 0:
            raise MappingError("scans_per_submap must be positive")
        self._angles = lidar.angles()
        rl = lidar.robot_from_lidar
        self._robot_from_lidar = np.array([rl.x, rl.y, rl.theta])
        self.submaps: list[_Submap] = []
        self._anchors: dict[int, FloatArray] = {}
        self._last_index = -1
        #: number of scans ray-cast so far (including re-casts), for tests and benchmarks
        self.casts = 0

    def _new_storage(self) -> TiledLogOdds:
        c = self.config
        return TiledLogOdds(c.resolution, c.tile_size, c.log_odds_min, c.log_odds_max)

    def _cast(
        self, storage: TiledLogOdds, anchor_from_robot: FloatArray, ranges: FloatArray
    ) -> None:
        sensor = _compose(anchor_from_robot, self._robot_from_lidar[None, :])[0]
        cast_scan(
            storage,
            sensor,
            self._angles,
            ranges,
            self.lidar.range_min,
            self.lidar.range_max,
            self.config,
        )
        self.casts += 1

    def insert(self, index: int, world_from_robot: ArrayLike, ranges: ArrayLike) -> None:
        pose = np.asarray(as_array(world_from_robot, (3,), "world_from_robot"), np.float64)
        r = _ranges_row(ranges)
        if r.shape[0] != self.lidar.beams:
            raise MappingError(f"scan has {r.shape[0]} beams, the lidar spec {self.lidar.beams}")
        if index <= self._last_index:
            raise MappingError(f"pose indices must increase: {index} after {self._last_index}")
        self._last_index = index
        if not self.submaps or len(self.submaps[-1].indices) >= self.scans_per_submap:
            self.submaps.append(_Submap(index, storage=self._new_storage()))
            self._anchors[index] = pose
        sm = self.submaps[-1]
        anchor = self._anchors[sm.anchor_index]
        rel = _relative(anchor, pose[None, :])[0]
        assert sm.storage is not None
        self._cast(sm.storage, rel, r)
        sm.indices.append(index)
        sm.ranges.append(r)
        sm.relative.append(rel)

    @property
    def memory_bytes(self) -> int:
        return sum(sm.storage.memory_bytes for sm in self.submaps if sm.storage is not None)

    def _refresh(self, sm: _Submap, poses: FloatArray) -> None:
        """Re-cast a submap whose poses moved relative to its anchor beyond tolerance."""
        idx = np.asarray(sm.indices)
        rel_now = _relative(poses[sm.anchor_index], poses[idx])
        rel_then = np.asarray(sm.relative)
        dt = np.hypot(*(rel_now[:, :2] - rel_then[:, :2]).T).max()
        da = np.abs(wrap_angle(rel_now[:, 2] - rel_then[:, 2])).max()
        if dt <= self.config.recast_translation and da <= self.config.recast_rotation:
            return
        storage = self._new_storage()
        for k, rr in enumerate(sm.ranges):
            self._cast(storage, rel_now[k], rr)
        sm.storage = storage
        sm.relative = list(rel_now)

    def compose(self, poses: ArrayLike, grid: GridSpec | None = None) -> OccupancyGrid:
        """The world occupancy grid with the current ``poses`` ``(N, 3)``.

        Each submap is placed with its anchor's current pose (nearest-neighbour resampling
        of its local cells; log-odds of overlapping submaps add, then clamp). ``grid``
        defaults to the smallest grid covering every submap.
        """
        p = np.asarray(as_array(poses, (None, 3), "poses"), np.float64)
        if self._last_index >= p.shape[0]:
            raise MappingError(
                f"compose: {p.shape[0]} poses given but pose {self._last_index} was inserted"
            )
        res = self.config.resolution
        # the corners first, from each submap's tile bounds; each submap's dense window
        # is then made and pasted one at a time (holding every window at once cost as
        # much as the tiles again: 58 MB on the hour-long park run)
        placed: list[tuple[_Submap, FloatArray, int, int]] = []
        corners_w: list[FloatArray] = []
        for sm in self.submaps:
            self._refresh(sm, p)
            assert sm.storage is not None
            b = sm.storage.bounds()
            if b is None:
                continue
            r0, c0, h, w = b
            anchor = p[sm.anchor_index]
            corners = (
                np.array([[c0, r0], [c0 + w, r0], [c0, r0 + h], [c0 + w, r0 + h]], np.float64) * res
            )
            corners_w.append(_transform(anchor, corners))
            placed.append((sm, anchor, r0, c0))
        if grid is None:
            if not corners_w:
                grid = GridSpec(res, 0.0, 0.0, 1, 1)
            else:
                allc = np.concatenate(corners_w)
                lo, hi = allc.min(axis=0), allc.max(axis=0)
                grid = GridSpec.covering(lo[0], lo[1], hi[0], hi[1], res)
        total = np.zeros(grid.shape, np.float32)
        seen = np.zeros(grid.shape, bool)
        for (sm, anchor, r0, c0), cw in zip(placed, corners_w, strict=True):
            assert sm.storage is not None
            _, _, arr = sm.storage.dense()
            _paste(total, seen, grid, anchor, r0, c0, arr, cw, res)
        np.clip(total, self.config.log_odds_min, self.config.log_odds_max, out=total)
        return OccupancyGrid(grid, total, seen)


def _transform(pose: FloatArray, pts: FloatArray) -> FloatArray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack(
        [pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]], 1
    )


def _paste(
    total: NDArray[np.float32],
    seen: NDArray[np.bool_],
    grid: GridSpec,
    anchor: FloatArray,
    r0: int,
    c0: int,
    arr: NDArray[np.float32],
    corners_w: FloatArray,
    local_res: float,
) -> None:
    lo, hi = corners_w.min(axis=0), corners_w.max(axis=0)
    res = grid.resolution
    cmin = max(0, math.floor((lo[0] - grid.origin_x) / res))
    cmax = min(grid.cols, math.ceil((hi[0] - grid.origin_x) / res))
    rmin = max(0, math.floor((lo[1] - grid.origin_y) / res))
    rmax = min(grid.rows, math.ceil((hi[1] - grid.origin_y) / res))
    if cmin >= cmax or rmin >= rmax:
        return
    xs = grid.origin_x + (np.arange(cmin, cmax) + 0.5) * res - anchor[0]
    ys = grid.origin_y + (np.arange(rmin, rmax) + 0.5) * res - anchor[1]
    c, s = math.cos(anchor[2]), math.sin(anchor[2])
    # local = R^T (world - t), separable into row and column terms
    lx = c * xs[None, :] + s * ys[:, None]
    ly = -s * xs[None, :] + c * ys[:, None]
    inv = 1.0 / local_res
    lc = np.floor(lx * inv).astype(np.int64) - c0
    lr = np.floor(ly * inv).astype(np.int64) - r0
    h, w = arr.shape
    inside = (lc >= 0) & (lc < w) & (lr >= 0) & (lr < h)
    vals = np.zeros(lx.shape, np.float32)
    vals[inside] = arr[lr[inside], lc[inside]]
    total[rmin:rmax, cmin:cmax] += vals
    seen[rmin:rmax, cmin:cmax] |= vals != 0


def _ranges_row(ranges: ArrayLike) -> FloatArray:
    """One scan's ranges as a flat floating-point array: a float32 or float64 row as it
    is (a view: :func:`cast_scan` works in float64, which holds every float32 exactly),
    anything else converted to float64."""
    r = np.asarray(ranges)
    if r.dtype not in (np.float32, np.float64):
        r = r.astype(np.float64)
    return r.reshape(-1)


def build_occupancy(
    poses: ArrayLike,
    scans: Sequence[LidarScan] | ArrayLike,
    lidar: LidarSpec,
    config: LayersConfig | None = None,
    grid: GridSpec | None = None,
    rows: ArrayLike | None = None,
) -> OccupancyGrid:
    """One call: ray-cast scan ``i`` from ``poses[i]`` (world_from_robot) and compose.

    ``scans`` is a list of :class:`LidarScan` or an ``(N, beams)`` ranges array; with
    ``rows``, scan ``i`` is ``scans[rows[i]]`` (the keyframes' rows of a whole run's
    ranges, read in place instead of copied out).
    """
    p = as_array(poses, (None, 3), "poses")
    if isinstance(scans, Sequence) and scans and isinstance(scans[0], LidarScan):
        ranges = np.stack([np.asarray(s.ranges, np.float64) for s in scans])  # type: ignore[union-attr]
    else:
        ranges = np.asarray(scans)
        if ranges.ndim != 2:
            raise MappingError(f"ranges: expected shape (N, beams), got {ranges.shape}")
    if rows is None:
        index = np.arange(ranges.shape[0])
    else:
        index = np.asarray(rows).reshape(-1)
        if index.dtype.kind not in "iu":
            raise MappingError(f"rows: expected integer scan indices, got {index.dtype}")
        if index.size and (index.min() < 0 or index.max() >= ranges.shape[0]):
            raise MappingError(f"rows: scan indices must lie in [0, {ranges.shape[0]})")
    if index.shape[0] != p.shape[0]:
        raise MappingError(f"{p.shape[0]} poses but {index.shape[0]} scans")
    occ = SubmapOccupancy(lidar, config)
    for i in range(p.shape[0]):
        if i % RELEASE_ROWS == 0:
            # ranges mapped from a run's file: the pages read so far go back
            release_pages(ranges)
        occ.insert(i, p[i], ranges[index[i]])
    release_pages(ranges)
    return occ.compose(p, grid)
