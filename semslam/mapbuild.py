"""Turning a pipeline result into a :class:`LabelledMap`: landmarks with object classes,
the keyframe trajectory, the pose graph and the semantic layers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.backend import Estimate
from mapping.layers.enclosure import enclosed
from mapping.layers.metrics import OCCUPIED
from semslam.core.classes import CLASS_BY_NAME, object_code
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import LabelledMap, MapLandmarks, PoseGraph, SemanticLayers
from semslam.core.observations import LandmarkKind
from semslam.core.types import FloatArray

#: cylinders thinner than this are posts, not trees or pillars (m)
POST_MAX_RADIUS = 0.08
#: terrain classes under which a cylinder is a pillar (indoors) rather than a tree
INDOOR_TERRAIN = {CLASS_BY_NAME["floor"].code}
#: terrain a camera did not see: a lidar-only map marks a trunk's cells obstacle or unknown
UNSEEN_TERRAIN = {CLASS_BY_NAME["unknown"].code, CLASS_BY_NAME["obstacle"].code}


def object_classes(
    kind: np.ndarray,
    xy: FloatArray,
    radius: FloatArray,
    layers: SemanticLayers | None,
    occupied: tuple[GridSpec, NDArray[np.bool_]] | None = None,
) -> np.ndarray:
    """Object class per landmark by explicit rules: lines are walls, spikes poles, visual
    features visual; cylinders thinner than 8 cm posts, else pillars indoors and trees
    elsewhere. Indoors: the terrain under the cylinder is indoor floor (the layers'
    terrain, where a camera saw it) or, where no camera did, the map's obstacles enclose
    it (:func:`mapping.layers.enclosure.enclosed`; ``occupied`` is the obstacle raster,
    by default the layers' occupied cells)."""
    cls = np.zeros(kind.shape[0], np.int16)
    cls[kind == int(LandmarkKind.LINE)] = object_code("wall")
    cls[kind == int(LandmarkKind.SPIKE)] = object_code("pole")
    cls[kind == int(LandmarkKind.VISUAL)] = object_code("visual")
    cyl = np.flatnonzero(kind == int(LandmarkKind.CYLINDER))
    if cyl.size:
        terr = np.full(cyl.size, CLASS_BY_NAME["unknown"].code)
        if layers is not None:
            cells = layers.grid.world_to_cell(xy[cyl])
            inside = layers.grid.contains(cells)
            terr[inside] = layers.terrain[cells[inside, 0], cells[inside, 1]]
            if occupied is None:
                occupied = (layers.grid, layers.observed & (layers.occupancy > OCCUPIED))
        indoor = np.isin(terr, list(INDOOR_TERRAIN))
        unseen = np.isin(terr, list(UNSEEN_TERRAIN))
        if occupied is not None and unseen.any():
            grid, occ = occupied
            idx = np.flatnonzero(unseen)
            indoor[idx] = enclosed(grid, occ, xy[cyl[idx]], radius[cyl[idx]])
        thin = radius[cyl] < POST_MAX_RADIUS
        cls[cyl] = np.where(
            thin, object_code("post"), np.where(indoor, object_code("pillar"), object_code("tree"))
        )
    return cls


def map_landmarks(
    estimate: Estimate,
    line_segments: Mapping[int, FloatArray],
    radii: Mapping[int, float],
    layers: SemanticLayers | None,
    descriptors: Mapping[int, np.ndarray] | None = None,
    occupied: tuple[GridSpec, NDArray[np.bool_]] | None = None,
) -> MapLandmarks:
    """The estimate's landmarks as map landmarks with object classes
    (:func:`object_classes`; ``occupied`` when there are no layers yet)."""
    lm = estimate.landmarks
    n = len(lm)
    xy = np.zeros((n, 2))
    xy2 = np.zeros((n, 2))
    radius = np.zeros(n)
    cov = np.array(lm.covariance, dtype=np.float64).reshape(n, 2, 2) if n else np.zeros((0, 2, 2))
    keep = np.ones(n, bool)
    for row, lid in enumerate(lm.ids.tolist()):
        if int(lm.kind[row]) == int(LandmarkKind.LINE):
            seg = line_segments.get(lid)
            if seg is None:
                keep[row] = False
                continue
            xy[row], xy2[row] = seg[0], seg[1]
        else:
            xy[row] = xy2[row] = lm.state[row]
            radius[row] = radii.get(lid, 0.0)
    cov = np.where(np.isfinite(cov), cov, 0.0)
    desc = np.zeros((n, 32), np.uint8)
    has = np.zeros(n, bool)
    for row, lid in enumerate(lm.ids.tolist()):
        if descriptors is not None and lid in descriptors:
            desc[row] = descriptors[lid]
            has[row] = True
    kind = np.asarray(lm.kind, np.int8)
    cls = object_classes(kind, xy, radius, layers, occupied)
    sel = np.flatnonzero(keep)
    return MapLandmarks(
        lm.ids[sel],
        kind[sel],
        cls[sel],
        xy[sel],
        xy2[sel],
        radius[sel],
        cov[sel],
        desc[sel],
        has[sel],
    )


def pose_graph(estimate: Estimate) -> PoseGraph:
    return PoseGraph(
        estimate.poses, estimate.edges, estimate.edge_measurements, estimate.edge_information
    )


def empty_layers(
    grid: GridSpec, platforms: tuple[str, ...] = ("ground", "aerial")
) -> SemanticLayers:
    """Layers that know nothing (for maps built from pose graphs with no scans)."""
    shape = grid.shape
    return SemanticLayers(
        grid,
        np.full(shape, 0.5, np.float32),
        np.zeros(shape, bool),
        np.zeros(shape, np.uint8),
        np.zeros(shape, np.float32),
        {p: np.full(shape, -1, np.int8) for p in platforms},
        {p: np.zeros(shape, np.float32) for p in platforms},
        np.full(shape, -1, np.int16),
        (),
    )


def labelled_map(
    estimate: Estimate,
    trajectory: Any,
    layers: SemanticLayers,
    landmarks: MapLandmarks,
    provenance: Mapping[str, Any],
) -> LabelledMap:
    return LabelledMap(layers, landmarks, trajectory, pose_graph(estimate), "map", dict(provenance))


def bundle_regions(layers: SemanticLayers) -> list[Any]:
    """Region polygons for ``regions.geojson``; regions (and holes) too thin to make a
    polygon (fewer than 3 vertices: a one-cell-wide strip) are left out."""
    if not layers.observed.any():
        return []
    import dataclasses

    from mapping.layers.regions import regions_from_layers

    out = []
    for r in regions_from_layers(layers):
        if r.polygon.shape[0] < 3:
            continue
        holes = tuple(h for h in r.holes if h.shape[0] >= 3)
        out.append(r if len(holes) == len(r.holes) else dataclasses.replace(r, holes=holes))
    return out
