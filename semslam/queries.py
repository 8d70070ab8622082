"""Labelled queries over a :class:`~semslam.core.labelled_map.LabelledMap`.

:class:`MapQuery` precomputes its indexes once (flattened rasters, a KD-tree of point
landmarks) and builds the heavier ones (distance transforms, connected components,
regions) on first use, so it can sit inside a planner's loop::

    >>> from semslam.queries import MapQuery, synthetic_park
    >>> park, truth = synthetic_park()
    >>> q = MapQuery(park)
    >>> q.label_at([[10.0, 5.0]]).names.tolist()
    ['pavement']
    >>> q.is_navigable([[1e6, 0.0]]).names.tolist()       # outside the map
    ['unknown']

Point queries take a ``(2,)`` point or an ``(N, 2)`` array of world points (metres) and
answer arrays of length ``N``. Points outside the map, and NaN points, answer
"unknown" rather than raising.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.classes import CLASS_BY_CODE, CLASS_BY_NAME, OBJECT_CLASSES
from semslam.core.errors import ShapeError, UsageError
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import (
    NAV_NO,
    NAV_UNKNOWN,
    NAV_YES,
    LabelledMap,
    MapLandmarks,
    SemanticLayers,
)
from semslam.core.observations import LandmarkKind
from semslam.core.records import NS_PER_S, Trajectory
from semslam.core.truth import GroundTruth, LandmarkTable
from semslam.core.types import BoolArray, FloatArray, IntArray

__all__ = [
    "LabelAnswer",
    "LandmarkSet",
    "MapQuery",
    "NavAnswer",
    "NearestLandmarks",
    "PathResult",
    "QueryError",
    "Region",
    "RuleAnswer",
    "landmark_kind_code",
    "object_class_code",
    "open_map",
    "synthetic_park",
]

NAV_NAMES = {NAV_UNKNOWN: "unknown", NAV_NO: "no", NAV_YES: "yes"}

#: terrain code -> name, for every uint8 code (codes not in the table read "class_<n>")
_TERRAIN_NAMES = np.array(
    [CLASS_BY_CODE[c].name if c in CLASS_BY_CODE else f"class_{c}" for c in range(256)]
)
_NAV_NAME_TABLE = np.array(["unknown", "no", "yes"])  # indexed by state + 1
_SQRT2 = math.sqrt(2.0)


class QueryError(UsageError):
    """A query was asked in a way that cannot be answered (unknown class, platform...)."""


# --- answers ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LabelAnswer:
    """Terrain labels at ``N`` points.

    ``code``: TERRAIN_CLASSES code (0, "unknown", outside the map or for NaN points);
    ``confidence`` in [0, 1] (0 outside); ``inside``: the point lies on the map.
    """

    code: NDArray[np.uint8]
    confidence: FloatArray
    inside: BoolArray

    @property
    def names(self) -> NDArray[np.str_]:
        """Class names, ``"unknown"`` outside the map."""
        return _TERRAIN_NAMES[self.code]

    def __len__(self) -> int:
        return int(self.code.shape[0])


@dataclass(frozen=True, slots=True)
class NavAnswer:
    """Navigability for ``platform`` at ``N`` points.

    ``state``: NAV_UNKNOWN (-1, also outside the map and for NaN), NAV_NO (0), NAV_YES (1);
    ``confidence`` in [0, 1] (0 where unknown); ``navigable``: ``state == NAV_YES``.
    """

    platform: str
    state: NDArray[np.int8]
    confidence: FloatArray
    inside: BoolArray

    @property
    def navigable(self) -> BoolArray:
        return self.state == NAV_YES

    @property
    def known(self) -> BoolArray:
        return self.state != NAV_UNKNOWN

    @property
    def names(self) -> NDArray[np.str_]:
        """``"yes"``, ``"no"`` or ``"unknown"`` per point."""
        return _NAV_NAME_TABLE[self.state.astype(np.intp) + 1]

    def __len__(self) -> int:
        return int(self.state.shape[0])


@dataclass(frozen=True, slots=True)
class RuleAnswer:
    """Which rule decided each of ``N`` cells.

    ``index`` into ``rule_names`` (-1: no rule, or outside the map); ``names`` reads
    ``"none"`` for cells no rule decided and ``"unknown"`` outside the map.
    """

    index: NDArray[np.int16]
    inside: BoolArray
    rule_names: tuple[str, ...]

    @property
    def names(self) -> NDArray[np.str_]:
        table = np.array([*self.rule_names, "none", "unknown"])
        idx = np.where(self.index >= 0, self.index, len(self.rule_names)).astype(np.intp)
        idx[~self.inside] = len(self.rule_names) + 1
        return table[idx]

    def __len__(self) -> int:
        return int(self.index.shape[0])


@dataclass(frozen=True, slots=True)
class LandmarkSet:
    """A selection of the map's landmarks, sorted by ``distance`` when a point was given.

    ``index`` indexes ``LabelledMap.landmarks``; ``distance`` is from the query point to
    the landmark's centre (points) or to the nearest point of the segment (walls), NaN
    when no point was given.
    """

    index: IntArray
    ids: IntArray
    kind: IntArray
    cls: IntArray
    xy: FloatArray
    xy2: FloatArray
    radius: FloatArray
    distance: FloatArray

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def class_names(self) -> list[str]:
        return [_object_name(int(c)) for c in self.cls]

    @property
    def kind_names(self) -> list[str]:
        return [LandmarkKind(int(k)).name.lower() for k in self.kind]

    def records(self) -> list[dict[str, Any]]:
        """JSON-ready rows: id, kind, class, x, y (x2, y2 for walls), radius, distance."""
        out = []
        for i in range(len(self)):
            row: dict[str, Any] = {
                "id": int(self.ids[i]),
                "kind": LandmarkKind(int(self.kind[i])).name.lower(),
                "class": _object_name(int(self.cls[i])),
                "x": float(self.xy[i, 0]),
                "y": float(self.xy[i, 1]),
                "radius": float(self.radius[i]),
            }
            if int(self.kind[i]) == LandmarkKind.LINE:
                row["x2"] = float(self.xy2[i, 0])
                row["y2"] = float(self.xy2[i, 1])
            d = float(self.distance[i])
            row["distance"] = None if math.isnan(d) else d
            out.append(row)
        return out


@dataclass(frozen=True, slots=True)
class NearestLandmarks:
    """The nearest landmark to each of ``N`` points: ``index`` into ``LabelledMap.landmarks``
    and ``ids`` (-1 where there is none, or for NaN points, with ``distance`` inf)."""

    index: IntArray
    ids: IntArray
    distance: FloatArray

    @property
    def found(self) -> BoolArray:
        return self.index >= 0

    def __len__(self) -> int:
        return int(self.index.shape[0])


@dataclass(frozen=True, slots=True)
class Region:
    """A connected component (4-connected) of cells with equal terrain class and equal
    navigability for every platform.

    ``bbox`` is ``(xmin, ymin, xmax, ymax)``; ``navigable`` maps platform to
    NAV_UNKNOWN / NAV_NO / NAV_YES.
    """

    id: int
    cls: int
    name: str
    navigable: Mapping[str, int]
    cells: int
    area: float
    centroid: tuple[float, float]
    bbox: tuple[float, float, float, float]

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "class": self.name,
            "class_code": self.cls,
            "navigable": {p: NAV_NAMES[s] for p, s in self.navigable.items()},
            "cells": self.cells,
            "area_m2": self.area,
            "centroid": list(self.centroid),
            "bbox": list(self.bbox),
        }


@dataclass(frozen=True, slots=True)
class PathResult:
    """The answer of :meth:`MapQuery.path`.

    ``found`` False comes with a ``reason`` (e.g. "goal is outside the map") and an empty
    polyline. ``points`` is the ``(K, 2)`` polyline in world coordinates from ``start`` to
    ``goal``; ``length`` its length in metres; ``cost`` the A* cost (length weighted by
    the clearance penalty); ``min_clearance`` the smallest distance (m) from a path cell
    to a non-navigable cell; ``expanded`` the number of cells the search settled;
    ``method`` is ``"astar"``, or ``"dijkstra"`` when A* ran past its expansion budget and
    scipy's compiled Dijkstra finished the search (the same costs, so the same optimum).
    """

    found: bool
    reason: str
    platform: str
    points: FloatArray
    length: float
    cost: float
    min_clearance: float
    expanded: int
    method: str = "astar"

    def as_dict(self) -> dict[str, Any]:
        return {
            "found": self.found,
            "reason": self.reason,
            "platform": self.platform,
            "length_m": self.length if self.found else None,
            "cost": self.cost if self.found else None,
            "min_clearance_m": self.min_clearance if self.found else None,
            "expanded": self.expanded,
            "method": self.method,
            "points": self.points.tolist(),
        }


# --- helpers ----------------------------------------------------------------------------------


def _object_name(code: int) -> str:
    return OBJECT_CLASSES[code] if 0 <= code < len(OBJECT_CLASSES) else f"class_{code}"


def _as_points(xy: ArrayLike, name: str = "xy") -> FloatArray:
    try:
        p = np.asarray(xy, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ShapeError(f"{name}: cannot convert to float64: {err}") from err
    if p.ndim == 1 and p.shape[0] == 2:
        p = p.reshape(1, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ShapeError(f"{name}: expected shape (2,) or (N, 2), got {tuple(p.shape)}")
    return p


def _terrain_code(cls: int | str) -> int:
    if isinstance(cls, str):
        if cls not in CLASS_BY_NAME:
            raise QueryError(f"unknown terrain class {cls!r} (known: {', '.join(CLASS_BY_NAME)})")
        return CLASS_BY_NAME[cls].code
    code = int(cls)
    if not 0 <= code <= 255:
        raise QueryError(f"terrain class code must be in 0..255, got {code}")
    return code


def object_class_code(cls: int | str) -> int:
    """An OBJECT_CLASSES code from a name (``"tree"``...) or a code; QueryError if unknown."""
    if isinstance(cls, str):
        if cls not in OBJECT_CLASSES:
            raise QueryError(f"unknown landmark class {cls!r} (known: {', '.join(OBJECT_CLASSES)})")
        return OBJECT_CLASSES.index(cls)
    return int(cls)


def landmark_kind_code(kind: LandmarkKind | int | str) -> int:
    """A LandmarkKind value from a name (``"cylinder"``...) or a number; QueryError if unknown."""
    if isinstance(kind, str):
        try:
            return int(LandmarkKind[kind.upper()])
        except KeyError:
            known = ", ".join(k.name.lower() for k in LandmarkKind)
            raise QueryError(f"unknown landmark kind {kind!r} (known: {known})") from None
    try:
        return int(LandmarkKind(int(kind)))
    except ValueError:
        raise QueryError(f"unknown landmark kind {kind!r}") from None


def _segment_distance(p: FloatArray, a: FloatArray, d: FloatArray, dd: FloatArray) -> FloatArray:
    """Distances ``(N, M)`` from points ``p`` (N, 2) to segments ``a + t d`` (M, 2)."""
    rel = p[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nmk,mk->nm", rel, d) / np.where(dd > 0, dd, 1.0)[None, :], 0.0, 1.0)
    diff = rel - t[:, :, None] * d[None, :, :]
    return np.sqrt(np.einsum("nmk,nmk->nm", diff, diff))


@dataclass(slots=True)
class _Planner:
    """Per-platform path-planning indexes (built on first :meth:`MapQuery.path`)."""

    passable: BoolArray
    clearance: FloatArray  # metres to the nearest non-navigable cell
    component: NDArray[np.int32]  # 4-connected component id, 0: not passable
    #: padded (1 cell), flattened: half the cost multiplier (>= 1) of each cell
    half_weight: list[float] = field(repr=False)
    padded_passable: bytearray = field(repr=False)
    padded_blocked: bytearray = field(repr=False)
    padded_width: int = 0
    #: the same step costs as a sparse graph over padded cells, built on first fallback
    graph: Any = field(default=None, repr=False)

    def build_graph(self) -> Any:
        """CSR matrix of every 8-connected step (both directions, no corner cutting)."""
        if self.graph is not None:
            return self.graph
        import scipy.sparse

        W = self.padded_width
        ok = np.frombuffer(bytes(self.padded_passable), dtype=np.uint8).astype(bool)
        half = np.asarray(self.half_weight)
        u_all = np.flatnonzero(ok)
        nbr = np.empty((8, u_all.shape[0]), np.int32)
        keep = np.empty((8, u_all.shape[0]), bool)
        val = np.empty((8, u_all.shape[0]))
        hu = half[u_all]
        for k, (off, a, b) in enumerate(
            (
                (1, 0, 0),
                (-1, 0, 0),
                (W, 0, 0),
                (-W, 0, 0),
                (W + 1, 1, W),
                (W - 1, -1, W),
                (-W + 1, 1, -W),
                (-W - 1, -1, -W),
            )
        ):
            v = u_all + off
            nbr[k] = v
            kk = ok[v]
            if a:
                kk &= ok[u_all + a] & ok[u_all + b]
            keep[k] = kk
            np.add(hu, half[v], out=val[k])
            if a:
                val[k] *= _SQRT2
        n = ok.shape[0]
        counts = np.zeros(n, np.int64)
        counts[u_all] = keep.sum(axis=0)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        kt = keep.T  # row-major over cells: each cell's edges are contiguous
        self.graph = scipy.sparse.csr_matrix((val.T[kt], nbr.T[kt], indptr), shape=(n, n))
        return self.graph


# --- the query object -------------------------------------------------------------------------


class MapQuery:
    """Labelled queries over one :class:`LabelledMap`; build once, query many times.

    >>> from semslam.queries import MapQuery, synthetic_park
    >>> q = MapQuery(synthetic_park()[0])
    >>> trees = q.landmarks(cls="tree", near=(20.0, 20.0), radius=5.0)
    >>> bool(np.all(trees.distance <= 5.0))
    True
    >>> r = q.path((4.0, 6.0), (50.0, 34.0))
    >>> r.found, round(r.length) > 50
    (True, True)

    ``clearance`` (m) and ``clearance_weight`` shape the path cost: a step through a cell
    at distance ``d`` from the nearest non-navigable cell costs its length times
    ``1 + clearance_weight * max(0, 1 - d / clearance)``. A* gives up after
    ``astar_budget`` expansions and lets scipy's compiled Dijkstra finish (bounded time
    on long paths across cluttered maps; see :class:`PathResult`.method).
    """

    __slots__ = (
        "_grid",
        "_inv_res",
        "_line_a",
        "_line_d",
        "_line_dd",
        "_line_idx",
        "_planners",
        "_point_idx",
        "_region_label",
        "_regions",
        "_trees",
        "astar_budget",
        "clearance",
        "clearance_weight",
        "map",
    )

    def __init__(
        self,
        labelled_map: LabelledMap,
        clearance: float = 1.0,
        clearance_weight: float = 3.0,
        astar_budget: int = 30_000,
    ) -> None:
        if not (clearance > 0 and math.isfinite(clearance)):
            raise QueryError(f"clearance must be a positive number of metres, got {clearance}")
        if not (clearance_weight >= 0 and math.isfinite(clearance_weight)):
            raise QueryError(f"clearance_weight must be >= 0, got {clearance_weight}")
        self.map = labelled_map
        self.clearance = float(clearance)
        self.clearance_weight = float(clearance_weight)
        self.astar_budget = int(astar_budget)
        self._grid: GridSpec = labelled_map.grid
        self._inv_res = 1.0 / self._grid.resolution
        lm = labelled_map.landmarks
        is_line = lm.kind == LandmarkKind.LINE
        self._point_idx: IntArray = np.flatnonzero(~is_line)
        self._line_idx: IntArray = np.flatnonzero(is_line)
        self._line_a: FloatArray = lm.xy[self._line_idx]
        self._line_d: FloatArray = lm.xy2[self._line_idx] - self._line_a
        self._line_dd: FloatArray = np.einsum("mk,mk->m", self._line_d, self._line_d)
        #: KD-trees of point landmarks by (kind, cls) filter; (None, None) is built now
        self._trees: dict[tuple[int | None, int | None], tuple[Any, IntArray]] = {}
        self._tree(None, None)
        self._planners: dict[str, _Planner] = {}
        self._regions: list[Region] | None = None
        self._region_label: NDArray[np.int32] | None = None

    # -- cells --------------------------------------------------------------------------------

    @property
    def layers(self) -> SemanticLayers:
        return self.map.layers

    @property
    def platforms(self) -> tuple[str, ...]:
        return self.map.layers.platforms

    def _cells(self, xy: ArrayLike) -> tuple[NDArray[np.intp], BoolArray]:
        """Flat cell indices (0 where outside) and the inside mask of ``N`` points."""
        p = _as_points(xy)
        g = self._grid
        cx = (p[:, 0] - g.origin_x) * self._inv_res
        cy = (p[:, 1] - g.origin_y) * self._inv_res
        with np.errstate(invalid="ignore"):
            # NaN fails every comparison; truncation equals floor for the inside points
            inside = (cx >= 0) & (cx < g.cols) & (cy >= 0) & (cy < g.rows)
            flat = cy.astype(np.intp) * g.cols + cx.astype(np.intp)
        flat *= inside
        return flat, inside

    def _check_platform(self, platform: str) -> None:
        if platform not in self.map.layers.navigable:
            known = ", ".join(self.platforms) or "none"
            raise QueryError(f"unknown platform {platform!r} (this map has: {known})")

    # -- point queries ------------------------------------------------------------------------

    def label_at(self, xy: ArrayLike) -> LabelAnswer:
        """Terrain class at each point.

        >>> q = MapQuery(synthetic_park()[0])
        >>> q.label_at([[10.0, 5.0], [float("nan"), 0.0]]).names.tolist()
        ['pavement', 'unknown']
        """
        flat, inside = self._cells(xy)
        layers = self.map.layers
        code = layers.terrain.reshape(-1)[flat]
        conf = layers.terrain_confidence.reshape(-1)[flat]
        code[~inside] = 0
        conf[~inside] = 0.0
        return LabelAnswer(code, conf, inside)

    def is_navigable(self, xy: ArrayLike, platform: str = "ground") -> NavAnswer:
        """Navigability for ``platform`` and its confidence at each point.

        >>> q = MapQuery(synthetic_park()[0])
        >>> a = q.is_navigable([[10.0, 5.0], [39.0, 24.0]], platform="ground")
        >>> a.names.tolist(), a.navigable.tolist()
        (['yes', 'no'], [True, False])
        """
        self._check_platform(platform)
        flat, inside = self._cells(xy)
        layers = self.map.layers
        state = layers.navigable[platform].reshape(-1)[flat]
        conf = layers.navigable_confidence[platform].reshape(-1)[flat]
        state[~inside] = NAV_UNKNOWN
        conf[~inside] = 0.0
        conf[state == NAV_UNKNOWN] = 0.0
        return NavAnswer(platform, state, conf, inside)

    def rule_at(self, xy: ArrayLike) -> RuleAnswer:
        """The rule that decided each cell (index into ``layers.rule_names``).

        >>> q = MapQuery(synthetic_park()[0])
        >>> q.rule_at([[39.0, 24.0]]).names.tolist()
        ['water']
        """
        flat, inside = self._cells(xy)
        index = self.map.layers.rule.reshape(-1)[flat]
        index[~inside] = -1
        return RuleAnswer(index, inside, self.map.layers.rule_names)

    def describe(self, xy: ArrayLike, platform: str | None = None) -> dict[str, Any]:
        """Everything known about one point, JSON-ready (what ``semslam query --at`` prints)."""
        p = _as_points(xy)
        if p.shape[0] != 1:
            raise ShapeError(f"describe: expected one point, got {p.shape[0]}")
        platforms = self.platforms if platform is None else (platform,)
        label = self.label_at(p)
        rule = self.rule_at(p)
        inside = bool(label.inside[0])
        nav: dict[str, Any] = {}
        for plat in platforms:
            a = self.is_navigable(p, plat)
            nav[plat] = {
                "navigable": str(a.names[0]),
                "confidence": round(float(a.confidence[0]), 4),
            }
        x, y = (float(v) for v in p[0])
        return {
            "x": None if math.isnan(x) else x,
            "y": None if math.isnan(y) else y,
            "inside": inside,
            "label": str(label.names[0]),
            "label_code": int(label.code[0]),
            "label_confidence": round(float(label.confidence[0]), 4),
            "rule": str(rule.names[0]),
            "navigable": nav,
            "region": int(self.region_at(p)[0]),
        }

    # -- landmarks ----------------------------------------------------------------------------

    def _tree(self, kind: int | None, cls: int | None) -> tuple[Any, IntArray]:
        key = (kind, cls)
        hit = self._trees.get(key)
        if hit is not None:
            return hit
        from scipy.spatial import cKDTree

        lm = self.map.landmarks
        idx = self._point_idx
        mask = np.ones(idx.shape[0], bool)
        if kind is not None:
            mask &= lm.kind[idx] == kind
        if cls is not None:
            mask &= lm.cls[idx] == cls
        idx = idx[mask]
        tree = cKDTree(lm.xy[idx]) if idx.size else None
        self._trees[key] = (tree, idx)
        return tree, idx

    def landmarks(
        self,
        kind: LandmarkKind | int | str | None = None,
        cls: int | str | None = None,
        near: ArrayLike | None = None,
        radius: float | None = None,
    ) -> LandmarkSet:
        """Landmarks filtered by kind (``"cylinder"``, ``"spike"``, ``"line"``, ``"visual"``),
        object class (``"tree"``, ``"wall"``...) and distance from ``near``.

        With ``near`` and ``radius``: those within ``radius`` metres (KD-tree for points,
        segment distance for walls), nearest first. With ``near`` alone: all, nearest first.

        >>> q = MapQuery(synthetic_park()[0])
        >>> trees = q.landmarks(cls="tree", near=(20.0, 20.0), radius=5.0)   # trees within 5 m
        >>> len(trees) > 0 and bool(np.all(np.diff(trees.distance) >= 0))
        True
        """
        lm = self.map.landmarks
        k = None if kind is None else landmark_kind_code(kind)
        c = None if cls is None else object_class_code(cls)
        if radius is not None and near is None:
            raise QueryError("landmarks: radius needs a point (near=(x, y))")
        if radius is not None and not (radius >= 0):
            raise QueryError(f"landmarks: radius must be >= 0, got {radius}")
        if near is None:
            mask = np.ones(len(lm), bool)
            if k is not None:
                mask &= lm.kind == k
            if c is not None:
                mask &= lm.cls == c
            chosen = np.flatnonzero(mask)
            return self._subset(lm, chosen, np.full(chosen.shape[0], np.nan))
        p = _as_points(near, "near")
        if p.shape[0] != 1:
            raise ShapeError(f"near: expected one point, got {p.shape[0]}")
        if not np.all(np.isfinite(p)):
            return self._subset(lm, np.zeros(0, np.int64), np.zeros(0))
        parts: list[IntArray] = []
        dists: list[FloatArray] = []
        if k is None or k != LandmarkKind.LINE:
            tree, idx = self._tree(k, c)
            if tree is not None:
                if radius is None:
                    hit = np.arange(idx.shape[0])
                else:
                    hit = np.asarray(tree.query_ball_point(p[0], radius), dtype=np.intp)
                if hit.size:
                    pts = tree.data[hit]
                    parts.append(idx[hit])
                    dists.append(np.hypot(pts[:, 0] - p[0, 0], pts[:, 1] - p[0, 1]))
        if (k is None or k == LandmarkKind.LINE) and self._line_idx.size:
            lidx = self._line_idx
            keep = np.ones(lidx.shape[0], bool) if c is None else lm.cls[lidx] == c
            if keep.any():
                d = _segment_distance(
                    p, self._line_a[keep], self._line_d[keep], self._line_dd[keep]
                )[0]
                inr = np.ones(d.shape[0], bool) if radius is None else d <= radius
                parts.append(lidx[keep][inr])
                dists.append(d[inr])
        if not parts:
            return self._subset(lm, np.zeros(0, np.int64), np.zeros(0))
        sel: IntArray = np.concatenate(parts) if len(parts) > 1 else parts[0]
        dist = np.concatenate(dists) if len(dists) > 1 else dists[0]
        order = np.argsort(dist, kind="stable")
        return self._subset(lm, sel[order], dist[order])

    @staticmethod
    def _subset(lm: MapLandmarks, sel: IntArray, dist: FloatArray) -> LandmarkSet:
        return LandmarkSet(
            sel,
            lm.ids[sel],
            lm.kind[sel],
            lm.cls[sel],
            lm.xy[sel],
            lm.xy2[sel],
            lm.radius[sel],
            dist,
        )

    def nearest_landmark(
        self,
        xy: ArrayLike,
        cls: int | str | None = None,
        kind: LandmarkKind | int | str | None = None,
    ) -> NearestLandmarks:
        """The nearest landmark (optionally of one class / kind) to each point.

        >>> q = MapQuery(synthetic_park()[0])
        >>> n = q.nearest_landmark([[20.0, 20.0], [float("nan"), 1.0]], cls="tree")
        >>> n.found.tolist()
        [True, False]
        """
        lm = self.map.landmarks
        p = _as_points(xy)
        k = None if kind is None else landmark_kind_code(kind)
        c = None if cls is None else object_class_code(cls)
        n = p.shape[0]
        best = np.full(n, np.inf)
        index = np.full(n, -1, np.int64)
        ok = np.all(np.isfinite(p), axis=1)
        q = p[ok]
        if k is None or k != LandmarkKind.LINE:
            tree, idx = self._tree(k, c)
            if tree is not None and q.shape[0]:
                d, j = tree.query(q)
                best[ok] = d
                index[ok] = idx[j]
        if (k is None or k == LandmarkKind.LINE) and self._line_idx.size and q.shape[0]:
            lidx = self._line_idx
            keep = np.ones(lidx.shape[0], bool) if c is None else lm.cls[lidx] == c
            if keep.any():
                a, dv, dd = self._line_a[keep], self._line_d[keep], self._line_dd[keep]
                lsel = lidx[keep]
                okw = np.flatnonzero(ok)
                chunk = max(1, 2_000_000 // max(1, lsel.shape[0]))
                for s in range(0, okw.shape[0], chunk):
                    rows = okw[s : s + chunk]
                    dist = _segment_distance(p[rows], a, dv, dd)
                    j = np.argmin(dist, axis=1)
                    dmin = dist[np.arange(rows.shape[0]), j]
                    better = dmin < best[rows]
                    best[rows[better]] = dmin[better]
                    index[rows[better]] = lsel[j[better]]
        ids = np.where(index >= 0, lm.ids[np.maximum(index, 0)] if len(lm) else -1, -1)
        return NearestLandmarks(index, ids.astype(np.int64), best)

    # -- regions ------------------------------------------------------------------------------

    def _build_regions(self) -> None:
        from scipy import ndimage

        layers = self.map.layers
        g = self._grid
        plats = self.platforms
        key = layers.terrain.astype(np.int64)
        for plat in plats:
            key = key * 3 + (layers.navigable[plat].astype(np.int64) + 1)
        label = np.zeros(g.shape, np.int32)
        four = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])
        offset = 0
        for value in np.unique(key):
            lab, count = ndimage.label(key == value, structure=four)
            mask = lab > 0
            label[mask] = lab[mask] + offset
            offset += int(count)
        self._region_label = label
        flat = label.reshape(-1)
        cells = np.bincount(flat, minlength=offset + 1)
        xs, ys = g.cell_centres()
        sx = np.bincount(flat, weights=xs.reshape(-1), minlength=offset + 1)
        sy = np.bincount(flat, weights=ys.reshape(-1), minlength=offset + 1)
        boxes = ndimage.find_objects(label)
        terrain = layers.terrain.reshape(-1)
        order = np.argsort(flat, kind="stable")
        starts = np.searchsorted(flat[order], np.arange(offset + 1))
        first = order[np.minimum(starts, flat.shape[0] - 1)]
        res = g.resolution
        regions = []
        for rid in range(1, offset + 1):
            cell = int(first[rid])
            sl = boxes[rid - 1]
            n = int(cells[rid])
            regions.append(
                Region(
                    id=rid,
                    cls=int(terrain[cell]),
                    name=str(_TERRAIN_NAMES[terrain[cell]]),
                    navigable={p: int(layers.navigable[p].reshape(-1)[cell]) for p in plats},
                    cells=n,
                    area=n * res * res,
                    centroid=(float(sx[rid] / n), float(sy[rid] / n)),
                    bbox=(
                        g.origin_x + sl[1].start * res,
                        g.origin_y + sl[0].start * res,
                        g.origin_x + sl[1].stop * res,
                        g.origin_y + sl[0].stop * res,
                    ),
                )
            )
        self._regions = regions

    def regions(
        self,
        cls: int | str | None = None,
        navigable_for: str | None = None,
        min_area: float = 0.0,
    ) -> list[Region]:
        """Connected regions of equal terrain class and navigability, largest first.

        ``navigable_for="ground"`` keeps the regions navigable (NAV_YES) for that platform.

        >>> q = MapQuery(synthetic_park()[0])
        >>> [r.name for r in q.regions(cls="water")]
        ['water']
        """
        if navigable_for is not None:
            self._check_platform(navigable_for)
        if self._regions is None:
            self._build_regions()
        assert self._regions is not None
        code = None if cls is None else _terrain_code(cls)
        out = [
            r
            for r in self._regions
            if (code is None or r.cls == code)
            and (navigable_for is None or r.navigable[navigable_for] == NAV_YES)
            and r.area >= min_area
        ]
        out.sort(key=lambda r: (-r.cells, r.id))
        return out

    def region_at(self, xy: ArrayLike) -> NDArray[np.int32]:
        """The :class:`Region` id at each point (-1 outside the map)."""
        if self._region_label is None:
            self._build_regions()
        assert self._region_label is not None
        flat, inside = self._cells(xy)
        rid = self._region_label.reshape(-1)[flat]
        rid[~inside] = -1
        return rid

    def area(self, cls: int | str) -> float:
        """Total area (m^2) of cells labelled ``cls``.

        >>> q = MapQuery(synthetic_park()[0])
        >>> q.area("water") > 100.0
        True
        """
        code = _terrain_code(cls)
        n = int(np.count_nonzero(self.map.layers.terrain == code))
        return n * self._grid.resolution**2

    # -- paths --------------------------------------------------------------------------------

    def _planner(self, platform: str) -> _Planner:
        hit = self._planners.get(platform)
        if hit is not None:
            return hit
        from scipy import ndimage

        passable = self.map.layers.navigable[platform] == NAV_YES
        res = self._grid.resolution
        clear = ndimage.distance_transform_edt(np.pad(passable, 1))[1:-1, 1:-1] * res
        # diagonal steps never cut corners, so 4-connected components are exactly the
        # cells one can reach from each other
        component, _ = ndimage.label(passable)
        weight = 1.0 + self.clearance_weight * np.clip(1.0 - clear / self.clearance, 0.0, 1.0)
        padded = np.pad(weight, 1, constant_values=np.inf)
        pad_pass = np.pad(passable, 1)
        planner = _Planner(
            passable=passable,
            clearance=clear,
            component=component.astype(np.int32),
            half_weight=(0.5 * padded).reshape(-1).tolist(),
            padded_passable=bytearray(pad_pass.astype(np.uint8).tobytes()),
            padded_blocked=bytearray((~pad_pass).astype(np.uint8).tobytes()),
            padded_width=self._grid.cols + 2,
        )
        self._planners[platform] = planner
        return planner

    def path(
        self, start: ArrayLike, goal: ArrayLike, platform: str = "ground", smooth: bool = True
    ) -> PathResult:
        """A* over cells navigable (NAV_YES) for ``platform``, 8-connected without cutting
        corners, with a clearance cost from the distance transform.

        The polyline keeps the grid path's turning points; with ``smooth`` (the default)
        straight shortcuts replace staircases where they keep at least the clearance of
        the stretch they replace (see :meth:`_shortcut`). ``cost`` is the grid path's.

        Returns a :class:`PathResult`; when there is no path ``found`` is False and
        ``reason`` says why (outside the map, not navigable, not connected).

        >>> q = MapQuery(synthetic_park()[0])
        >>> q.path((4.0, 6.0), (39.0, 24.0)).reason     # the goal is in the pond
        'goal (39, 24) is not navigable for ground (water, rule water)'
        """
        self._check_platform(platform)
        s = _as_points(start, "start")
        t = _as_points(goal, "goal")
        if s.shape[0] != 1 or t.shape[0] != 1:
            raise ShapeError("path: start and goal must be single points")

        def fail(reason: str, expanded: int = 0) -> PathResult:
            return PathResult(
                False,
                reason,
                platform,
                np.zeros((0, 2)),
                math.nan,
                math.nan,
                math.nan,
                expanded,
                "",
            )

        g = self._grid
        cells = []
        for name, p in (("start", s), ("goal", t)):
            flat, inside = self._cells(p)
            where = f"{name} ({p[0, 0]:g}, {p[0, 1]:g})"
            if not np.all(np.isfinite(p)):
                return fail(f"{name} is not a finite point")
            if not inside[0]:
                return fail(f"{where} is outside the map")
            state = int(self.map.layers.navigable[platform].reshape(-1)[flat[0]])
            if state != NAV_YES:
                label = str(self.label_at(p).names[0])
                rule = str(self.rule_at(p).names[0])
                what = "not navigable" if state == NAV_NO else "of unknown navigability"
                return fail(f"{where} is {what} for {platform} ({label}, rule {rule})")
            cells.append(int(flat[0]))
        planner = self._planner(platform)
        comp = planner.component.reshape(-1)
        if comp[cells[0]] != comp[cells[1]]:
            return fail(
                f"start and goal are in different navigable areas for {platform} (no connection)"
            )
        W = g.cols + 2
        ps, pt = ((c // g.cols + 1) * W + c % g.cols + 1 for c in cells)
        method = "astar"
        padded_route, cost, expanded = _astar(planner, ps, pt, self.astar_budget)
        if padded_route is None:
            method = "dijkstra"
            padded_route, cost, expanded = _dijkstra(planner, ps, pt)
        if padded_route is None:  # pragma: no cover - the component check rules this out
            return fail("no path (the search exhausted the navigable area)", expanded)
        route = (padded_route // W - 1) * g.cols + (padded_route % W - 1)
        cost *= g.resolution
        rc = np.stack(np.divmod(route, g.cols), axis=1)
        keep = _turns(rc)
        pts = g.cell_to_world(rc[keep])
        pts[0] = s[0]
        pts[-1] = t[0]
        if pts.shape[0] == 1:
            pts = np.vstack([s, t])
            keep = np.array([0, 0])
        clear = planner.clearance.reshape(-1)
        if smooth and pts.shape[0] > 2:
            pts = self._shortcut(pts, keep, clear[route], clear)
        length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
        min_clear = float(clear[self._cells(_sample(pts, 0.5 * g.resolution))[0]].min())
        return PathResult(True, "found", platform, pts, length, cost, min_clear, expanded, method)

    def _shortcut(
        self, pts: FloatArray, at: IntArray, route_clear: FloatArray, clear: FloatArray
    ) -> FloatArray:
        """Greedy line-of-sight smoothing of the grid path's turning points.

        From each kept point, jump to the furthest later turning point that is reachable in
        a straight line before the first one that is not. A shortcut is taken only if every
        point sampled along it (every half cell) lies in a cell whose clearance is at least
        ``max(1.5 cells, the smallest clearance of the grid path it replaces)``: the cell's
        8 neighbours are navigable (so the segment cannot clip a corner between samples),
        and smoothing never brings the path closer to obstacles than the grid path was.
        """
        res = self._grid.resolution
        floor = 1.5 * res
        out = [pts[0]]
        i, last = 0, pts.shape[0] - 1
        while i < last:
            j = i + 1
            while j < last:
                need = max(floor, float(route_clear[at[i] : at[j + 1] + 1].min()))
                flat, inside = self._cells(_sample(pts[[i, j + 1]], 0.5 * res))
                if not (inside.all() and clear[flat].min() >= need):
                    break
                j += 1
            out.append(pts[j])
            i = j
        return np.asarray(out)


def _turns(rc: IntArray) -> IntArray:
    """Indices of the route cells where the step direction changes (and both ends)."""
    if rc.shape[0] <= 2:
        return np.arange(rc.shape[0])
    step = np.diff(rc, axis=0)
    turn = np.any(step[1:] != step[:-1], axis=1)
    return np.flatnonzero(np.concatenate([[True], turn, [True]]))


def _sample(pts: FloatArray, step: float) -> FloatArray:
    """Points every ``step`` metres (at most) along the polyline ``pts``, ends included."""
    seg = np.diff(pts, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step).astype(np.int64))
    t = np.concatenate([np.arange(k) / k for k in n])
    base = np.repeat(np.arange(seg.shape[0]), n)
    return np.vstack([pts[base] + t[:, None] * seg[base], pts[-1:]])


def _astar(
    planner: _Planner, s: int, t: int, budget: int
) -> tuple[NDArray[np.intp] | None, float, int]:
    """A* between padded cells ``s`` and ``t``; the route (padded flat indices), its cost in
    cells, and the number of expanded cells. Gives up (route None) after ``budget``
    expansions.

    The octile heuristic is admissible because every step weight is >= 1. Ties on ``f``
    go to the smaller ``h``.
    """
    W = planner.padded_width
    half = planner.half_weight
    passable = planner.padded_passable
    blocked = planner.padded_blocked[:]  # closed cells are added as they are expanded
    n = len(blocked)
    gscore = [math.inf] * n
    parent = [-1] * n
    gscore[s] = 0.0
    tr, tc = divmod(t, W)
    d2 = _SQRT2 - 2.0
    sq2 = _SQRT2
    orth = (1, -1, W, -W)
    diag = ((W + 1, 1, W), (W - 1, -1, W), (-W + 1, 1, -W), (-W - 1, -1, -W))
    heap: list[tuple[float, float, int]] = [(0.0, 0.0, s)]
    push, pop = heapq.heappush, heapq.heappop
    expanded = 0
    found = False
    while heap:
        _, _, u = pop(heap)
        if blocked[u]:
            continue
        if u == t:
            found = True
            break
        blocked[u] = 1
        expanded += 1
        if expanded > budget:
            return None, math.inf, expanded
        gu = gscore[u]
        hu = half[u]
        for off in orth:
            v = u + off
            if blocked[v]:
                continue
            ng = gu + hu + half[v]
            if ng < gscore[v]:
                gscore[v] = ng
                parent[v] = u
                vr, vc = divmod(v, W)
                dx = vc - tc if vc > tc else tc - vc
                dy = vr - tr if vr > tr else tr - vr
                h = dx + dy + d2 * (dx if dx < dy else dy)
                push(heap, (ng + h, h, v))
        for off, a, b in diag:
            v = u + off
            if blocked[v] or not passable[u + a] or not passable[u + b]:
                continue
            ng = gu + sq2 * (hu + half[v])
            if ng < gscore[v]:
                gscore[v] = ng
                parent[v] = u
                vr, vc = divmod(v, W)
                dx = vc - tc if vc > tc else tc - vc
                dy = vr - tr if vr > tr else tr - vr
                h = dx + dy + d2 * (dx if dx < dy else dy)
                push(heap, (ng + h, h, v))
    if not found:
        return None, math.inf, expanded
    route = [t]
    while route[-1] != s:
        route.append(parent[route[-1]])
    route.reverse()
    return np.asarray(route, dtype=np.intp), gscore[t], expanded


def _dijkstra(planner: _Planner, s: int, t: int) -> tuple[NDArray[np.intp] | None, float, int]:
    """The same search as :func:`_astar` by scipy's compiled Dijkstra (no budget)."""
    from scipy.sparse import csgraph

    dist, pred = csgraph.dijkstra(
        planner.build_graph(), directed=True, indices=s, return_predecessors=True
    )
    reached = int(np.count_nonzero(np.isfinite(dist)))
    if not math.isfinite(dist[t]):
        return None, math.inf, reached
    route = [t]
    while route[-1] != s:
        route.append(int(pred[route[-1]]))
    route.reverse()
    return np.asarray(route, dtype=np.intp), float(dist[t]), reached


def open_map(
    path: str | Path,
    clearance: float = 1.0,
    clearance_weight: float = 3.0,
    astar_budget: int = 30_000,
) -> MapQuery:
    """Load a map bundle (``semslam.core.bundle.load_map``) and index it for queries.

    Raises ``MapFormatError`` (a :class:`SemslamError`) when the bundle is missing or bad.
    """
    from semslam.core.bundle import load_map

    return MapQuery(load_map(path), clearance, clearance_weight, astar_budget)


# --- a synthetic park (for examples, tests and benchmarks) ------------------------------------

PARK_RULES = ("occupied", "water", "stairs", "building", "traversable terrain", "sand")


def synthetic_park(
    width: float = 60.0, height: float = 40.0, resolution: float = 0.1, seed: int = 0
) -> tuple[LabelledMap, GroundTruth]:
    """A labelled map of a small park with its ground truth, built directly (no SLAM).

    Grass with a pavement loop (inset 5 m, 2 m wide) and a road along the bottom edge, a
    pond (water) around ``(0.65 w, 0.6 h)``, a walled building in the upper left, gravel,
    sand and stairs patches, trees (cylinders), posts (spikes), visual landmarks and an
    unobserved corner (upper right). The robot drives the pavement loop once; the map's
    trajectory is the truth plus a slow drift. Navigability: ``ground`` avoids water,
    stairs, the building and occupied cells; ``aerial`` avoids only the building.
    The layout scales with ``width`` and ``height``.
    """
    rng = np.random.default_rng(seed)
    grid = GridSpec.covering(0.0, 0.0, width, height, resolution)
    X, Y = grid.cell_centres()
    W, H = width, height
    code = {c.name: c.code for c in CLASS_BY_CODE.values()}
    terrain = np.full(grid.shape, code["grass"], np.uint8)
    inset, half_w = 5.0, 1.0
    ring_outer = (
        (X > inset - half_w)
        & (X < W - inset + half_w)
        & (Y > inset - half_w)
        & (Y < H - inset + half_w)
    )
    ring_inner = (
        (X > inset + half_w)
        & (X < W - inset - half_w)
        & (Y > inset + half_w)
        & (Y < H - inset - half_w)
    )
    terrain[ring_outer & ~ring_inner] = code["pavement"]
    terrain[Y < 2.5] = code["road"]
    pond_c, pond_r = (0.65 * W, 0.6 * H), (0.12 * W, 0.15 * H)
    pond = ((X - pond_c[0]) / pond_r[0]) ** 2 + ((Y - pond_c[1]) / pond_r[1]) ** 2 <= 1.0
    terrain[pond] = code["water"]
    bx0, bx1, by0, by1 = 0.15 * W, 0.3 * W, 0.5 * H, 0.75 * H
    building = (X >= bx0) & (X <= bx1) & (Y >= by0) & (Y <= by1)
    terrain[building] = code["building"]
    gravel = ((X - 0.45 * W) ** 2 + (Y - 0.3 * H) ** 2) <= (0.06 * min(W, H)) ** 2
    terrain[gravel & ~pond] = code["gravel"]
    sand = (X > 0.8 * W) & (X < 0.9 * W) & (Y > 0.2 * H) & (Y < 0.35 * H)
    terrain[sand] = code["sand"]
    stairs = (X > bx1) & (X < bx1 + 2.0) & (Y > by0 + 1.0) & (Y < by0 + 3.0)
    terrain[stairs] = code["stairs"]
    unobserved = (X > 0.88 * W) & (Y > 0.82 * H)
    terrain[unobserved] = code["unknown"]

    # landmarks: trees on grass away from paths, posts along the loop, walls, visual
    n_trees = max(4, int(W * H / 60))
    cand = rng.uniform([1.0, 3.5], [W - 1.0, H - 1.0], size=(n_trees * 6, 2))
    cc = grid.world_to_cell(cand)
    ok = terrain[cc[:, 0], cc[:, 1]] == code["grass"]
    trees_true = cand[ok][:n_trees]
    tree_r = rng.uniform(0.15, 0.45, trees_true.shape[0])
    loop_len = 2 * (W + H - 4 * inset)
    s_posts = np.arange(0.0, loop_len, 12.0)
    posts_true = _loop_point(s_posts, inset + half_w + 0.3, W, H)
    walls_a = np.array([[bx0, by0], [bx1, by0], [bx1, by1], [bx0, by1]])
    walls_b = np.roll(walls_a, -1, axis=0)
    n_vis = max(4, int(W * H / 150))
    vis_true = rng.uniform([0.0, 0.0], [W, H], size=(n_vis, 2))
    nt, ns, nw = trees_true.shape[0], posts_true.shape[0], 4
    xy = np.vstack([trees_true, posts_true, walls_a, vis_true])
    xy2 = np.vstack([trees_true, posts_true, walls_b, vis_true])
    kind = np.concatenate(
        [
            np.full(nt, LandmarkKind.CYLINDER),
            np.full(ns, LandmarkKind.SPIKE),
            np.full(nw, LandmarkKind.LINE),
            np.full(n_vis, LandmarkKind.VISUAL),
        ]
    )
    cls = np.concatenate(
        [
            np.full(nt, OBJECT_CLASSES.index("tree")),
            np.full(ns, OBJECT_CLASSES.index("post")),
            np.full(nw, OBJECT_CLASSES.index("wall")),
            np.full(n_vis, OBJECT_CLASSES.index("visual")),
        ]
    )
    radius = np.concatenate([tree_r, np.full(ns, 0.05), np.zeros(nw), np.zeros(n_vis)])
    n_lm = xy.shape[0]
    ids = np.arange(n_lm, dtype=np.int64)
    heights = np.concatenate(
        [np.full(nt, 6.0), np.full(ns, 1.2), np.full(nw, 4.0), np.zeros(n_vis)]
    )
    truth_lm = LandmarkTable(ids, kind, cls, xy, xy2, radius, heights)
    noise = rng.normal(0.0, 0.05, size=(n_lm, 2))
    est_xy, est_xy2 = xy + noise, xy2 + noise
    desc = np.zeros((n_lm, 32), np.uint8)
    is_vis = kind == LandmarkKind.VISUAL
    desc[is_vis] = rng.integers(0, 256, size=(int(is_vis.sum()), 32), dtype=np.uint8)
    cov = np.tile(np.eye(2) * 0.05**2, (n_lm, 1, 1))
    map_lm = MapLandmarks(ids, kind, cls, est_xy, est_xy2, radius, cov, desc, is_vis)

    # occupancy: trees, posts and building walls are occupied; the building inside unseen
    occupied = np.zeros(grid.shape, bool)
    pts = np.vstack([trees_true, posts_true])
    rads = np.concatenate([tree_r, np.full(ns, 0.05)])
    pc = grid.world_to_cell(pts)
    reach = math.ceil(0.5 / resolution) + 1
    for (r, c), rad, (px, py) in zip(pc, rads, pts, strict=True):
        r0, r1 = max(0, r - reach), min(grid.rows, r + reach + 1)
        c0, c1 = max(0, c - reach), min(grid.cols, c + reach + 1)
        d = np.hypot(X[r0:r1, c0:c1] - px, Y[r0:r1, c0:c1] - py)
        occupied[r0:r1, c0:c1] |= d <= max(rad, 0.6 * resolution)
    wall_t = 0.3
    in_building = (X > bx0 + wall_t) & (X < bx1 - wall_t) & (Y > by0 + wall_t) & (Y < by1 - wall_t)
    occupied |= building & ~in_building
    observed = ~(unobserved | in_building)
    occupancy = np.where(occupied, 0.95, 0.05).astype(np.float32)
    occupancy[~observed] = 0.5

    # rules, navigability and confidences
    rule = np.full(grid.shape, PARK_RULES.index("traversable terrain"), np.int16)
    rule[terrain == code["sand"]] = PARK_RULES.index("sand")
    rule[pond] = PARK_RULES.index("water")
    rule[stairs] = PARK_RULES.index("stairs")
    rule[building] = PARK_RULES.index("building")
    rule[occupied & ~building] = PARK_RULES.index("occupied")
    rule[unobserved] = -1
    ground = np.full(grid.shape, NAV_YES, np.int8)
    ground[pond | stairs | building | occupied] = NAV_NO
    ground[unobserved] = NAV_UNKNOWN
    aerial = np.full(grid.shape, NAV_YES, np.int8)
    aerial[building] = NAV_NO
    aerial[unobserved] = NAV_UNKNOWN
    tconf = np.clip(0.9 + rng.normal(0.0, 0.03, grid.shape), 0.0, 1.0).astype(np.float32)
    tconf[unobserved] = 0.0
    gconf = np.where(occupied, 0.95, 0.85).astype(np.float32)
    gconf[terrain == code["sand"]] = 0.6
    gconf[unobserved] = 0.0
    aconf = np.where(unobserved, 0.0, 0.9).astype(np.float32)
    layers = SemanticLayers(
        grid,
        occupancy,
        observed,
        terrain,
        tconf,
        {"ground": ground, "aerial": aerial},
        {"ground": gconf, "aerial": aconf},
        rule,
        PARK_RULES,
    )

    # trajectory: one lap of the pavement loop at 1 m/s, 10 Hz; the estimate drifts
    s_traj = np.arange(0.0, loop_len, 0.1)
    true_xy = _loop_point(s_traj, inset, W, H)
    heading = np.arctan2(*np.gradient(true_xy, axis=0)[:, ::-1].T)
    stamps = (np.arange(s_traj.shape[0]) * (NS_PER_S // 10)).astype(np.int64)
    truth_traj = Trajectory(stamps, np.column_stack([true_xy, heading]))
    drift = np.cumsum(rng.normal(0.0, 0.01, size=(s_traj.shape[0], 3)), axis=0)
    drift[:, 2] *= 0.2
    est_traj = Trajectory(stamps, np.column_stack([true_xy, heading]) + drift)
    truth = GroundTruth(
        truth_traj,
        truth_lm,
        grid,
        terrain,
        {
            "ground": (ground == NAV_YES).astype(np.uint8),
            "aerial": (aerial == NAV_YES).astype(np.uint8),
        },
    )
    lmap = LabelledMap(
        layers,
        map_lm,
        est_traj,
        provenance={"inputs": [{"robot": "park", "run": "synthetic_park", "platform": "ground"}]},
    )
    return lmap, truth


def _loop_point(s: FloatArray, inset: float, W: float, H: float) -> FloatArray:
    """Points at arc length ``s`` along the rectangle inset by ``inset`` (counter-clockwise
    from the lower-left corner)."""
    w, h = W - 2 * inset, H - 2 * inset
    s = np.mod(s, 2 * (w + h))
    x = np.select(
        [s < w, s < w + h, s < 2 * w + h],
        [s, np.full_like(s, w), w - (s - w - h)],
        np.zeros_like(s),
    )
    y = np.select(
        [s < w, s < w + h, s < 2 * w + h],
        [np.zeros_like(s), s - w, np.full_like(s, h)],
        h - (s - 2 * w - h),
    )
    return np.column_stack([x + inset, y + inset])
