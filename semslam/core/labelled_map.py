"""The labelled map: what ``semslam run`` and ``semslam merge`` produce.

A frozen record; its bundle on disk (``LabelledMap.save`` / ``load_map``) lives in
``semslam.core.bundle``. Rasters share one :class:`GridSpec` (row 0 = minimum y).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from semslam.core.checks import as_array
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec
from semslam.core.records import Trajectory
from semslam.core.types import FloatArray, IntArray

#: navigability codes in ``LabelledMap.navigable`` rasters
NAV_UNKNOWN, NAV_NO, NAV_YES = -1, 0, 1


@dataclass(frozen=True, slots=True)
class MapLandmarks:
    """Estimated landmarks. ``kind``: LandmarkKind; ``cls``: OBJECT_CLASSES code.

    Points use ``xy``; lines (walls) are the segment ``xy``-``xy2``. ``covariance`` is
    the 2x2 marginal of the position (of the line's midpoint for walls).
    ``descriptor`` rows are 32-byte ORB descriptors where ``has_descriptor``.
    """

    ids: IntArray
    kind: IntArray
    cls: IntArray
    xy: FloatArray
    xy2: FloatArray
    radius: FloatArray
    covariance: FloatArray
    descriptor: NDArray[np.uint8]
    has_descriptor: NDArray[np.bool_]

    def __post_init__(self) -> None:
        n = np.asarray(self.ids).reshape(-1).shape[0]
        object.__setattr__(self, "ids", as_array(self.ids, (n,), "landmarks.ids", dtype=np.int64))
        object.__setattr__(self, "kind", as_array(self.kind, (n,), "landmarks.kind", dtype=np.int8))
        object.__setattr__(self, "cls", as_array(self.cls, (n,), "landmarks.cls", dtype=np.int16))
        object.__setattr__(self, "xy", as_array(self.xy, (n, 2), "landmarks.xy"))
        object.__setattr__(self, "xy2", as_array(self.xy2, (n, 2), "landmarks.xy2"))
        object.__setattr__(self, "radius", as_array(self.radius, (n,), "landmarks.radius"))
        object.__setattr__(
            self, "covariance", as_array(self.covariance, (n, 2, 2), "landmarks.covariance")
        )
        object.__setattr__(
            self,
            "descriptor",
            as_array(self.descriptor, (n, 32), "landmarks.descriptor", dtype=np.uint8),
        )
        object.__setattr__(
            self,
            "has_descriptor",
            as_array(self.has_descriptor, (n,), "landmarks.has_descriptor", dtype=np.bool_),
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The array fields, in constructor order (files store them as ``landmarks_<name>``)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def concat(cls, parts: Sequence[MapLandmarks]) -> MapLandmarks:
        """All rows of ``parts``, in order."""
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in cls.field_names()))

    @classmethod
    def empty(cls) -> MapLandmarks:
        i = np.zeros(0, np.int64)
        return cls(
            i,
            i,
            i,
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros((0, 2, 2)),
            np.zeros((0, 32), np.uint8),
            np.zeros(0, bool),
        )


@dataclass(frozen=True, slots=True)
class PoseGraph:
    """The optimised pose graph: ``poses`` (N, 3); edges ``(i, j)`` with the measured
    ``i_from_j`` and its 3x3 information matrix (x, y, theta), as g2o's EDGE_SE2."""

    poses: FloatArray
    edges: IntArray
    measurements: FloatArray
    information: FloatArray

    def __post_init__(self) -> None:
        poses = as_array(self.poses, (None, 3), "pose_graph.poses")
        e = np.asarray(self.edges).reshape(-1, 2).shape[0]
        edges = as_array(
            np.asarray(self.edges).reshape(-1, 2), (e, 2), "pose_graph.edges", dtype=np.int64
        )
        if e and (edges.min() < 0 or edges.max() >= poses.shape[0]):
            raise ShapeError("pose_graph.edges: references a pose that does not exist")
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(
            self, "measurements", as_array(self.measurements, (e, 3), "pose_graph.measurements")
        )
        object.__setattr__(
            self, "information", as_array(self.information, (e, 3, 3), "pose_graph.information")
        )

    @classmethod
    def empty(cls) -> PoseGraph:
        return cls(
            np.zeros((0, 3)), np.zeros((0, 2), np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
        )


@dataclass(frozen=True, slots=True)
class SemanticLayers:
    """Per-cell labels over ``grid``.

    ``occupancy``: P(occupied) in [0, 1]; ``observed``: the cell was seen;
    ``terrain``: TERRAIN_CLASSES code; ``terrain_confidence`` in [0, 1];
    ``navigable[platform]``: NAV_UNKNOWN / NAV_NO / NAV_YES, with ``navigable_confidence``;
    ``rule``: index into ``rule_names`` of the rule that decided the cell (-1: none).
    """

    grid: GridSpec
    occupancy: FloatArray
    observed: NDArray[np.bool_]
    terrain: NDArray[np.uint8]
    terrain_confidence: FloatArray
    navigable: Mapping[str, NDArray[np.int8]]
    navigable_confidence: Mapping[str, FloatArray]
    rule: NDArray[np.int16]
    rule_names: tuple[str, ...]

    def __post_init__(self) -> None:
        shape = self.grid.shape
        object.__setattr__(
            self, "occupancy", as_array(self.occupancy, shape, "layers.occupancy", dtype=np.float32)
        )
        object.__setattr__(
            self, "observed", as_array(self.observed, shape, "layers.observed", dtype=np.bool_)
        )
        object.__setattr__(
            self, "terrain", as_array(self.terrain, shape, "layers.terrain", dtype=np.uint8)
        )
        object.__setattr__(
            self,
            "terrain_confidence",
            as_array(self.terrain_confidence, shape, "layers.terrain_confidence", dtype=np.float32),
        )
        if set(self.navigable) != set(self.navigable_confidence):
            raise ShapeError(
                "layers: navigable and navigable_confidence must name the same platforms"
            )
        object.__setattr__(
            self,
            "navigable",
            {
                p: as_array(v, shape, f"layers.navigable.{p}", dtype=np.int8)
                for p, v in self.navigable.items()
            },
        )
        object.__setattr__(
            self,
            "navigable_confidence",
            {
                p: as_array(v, shape, f"layers.navigable_confidence.{p}", dtype=np.float32)
                for p, v in self.navigable_confidence.items()
            },
        )
        rule = as_array(self.rule, shape, "layers.rule", dtype=np.int16)
        if rule.size and int(rule.max()) >= len(self.rule_names):
            raise ShapeError("layers.rule: index beyond rule_names")
        object.__setattr__(self, "rule", rule)
        object.__setattr__(self, "rule_names", tuple(self.rule_names))

    @property
    def platforms(self) -> tuple[str, ...]:
        return tuple(sorted(self.navigable))


@dataclass(frozen=True, slots=True)
class LabelledMap:
    """Landmarks, trajectory, pose graph and semantic layers of one (or a merged) map.

    ``provenance`` is JSON-ready: ``{"inputs": [{"robot", "run", "platform",
    "merged_from_input": [x, y, theta]}], "stage_seconds": {...}, ...}``.
    """

    layers: SemanticLayers
    landmarks: MapLandmarks = field(default_factory=MapLandmarks.empty)
    trajectory: Trajectory = field(
        default_factory=lambda: Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)))
    )
    pose_graph: PoseGraph = field(default_factory=PoseGraph.empty)
    frame: str = "map"
    provenance: Mapping[str, Any] = field(default_factory=dict)

    @property
    def grid(self) -> GridSpec:
        return self.layers.grid

    def save(self, path: str | Path, regions: Sequence[Any] | None = None) -> Path:
        """Write the map bundle (``semslam.core.bundle.save_map``); returns its path."""
        from semslam.core.bundle import save_map

        return save_map(self, path, regions)
