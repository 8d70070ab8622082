"""Align and merge labelled maps whose relative poses are unknown.

Alignment (:func:`align_maps`), for any rotation and little overlap:

1. *Features*: point landmarks (cylinders, spikes, visual points) plus **corners**
   derived from pairs of nearly perpendicular wall / building-outline segments that meet,
   each with a *class group* (tree; structure = wall, building, corner; post = pillar,
   post, pole; ...) so a ground lidar's trunk matches an aerial camera's canopy disc and a
   wall matches a building outline, but a tree never matches a wall corner.
2. *Hypotheses by geometric hashing*: every feature with two of its ``neighbours``
   nearest features forms a triangle; its side lengths and orientation are invariant to
   rigid motion. Triangles with the same class groups and side lengths within
   ``signature_tolerance`` give candidate correspondences, each a rigid transform (Kabsch).
3. *RANSAC scoring*: each hypothesis is scored by the number of source features landing
   within ``inlier_distance`` of a target feature of the same group; the best wins unless
   it has fewer than ``min_matches`` inliers or a clearly different transform scores
   almost as well (``ambiguity_ratio``): then :class:`MappingError`, never a wrong map.
4. *Refinement*: joint weighted least squares over the matched features (closed form,
   weights from the landmark covariances), re-associating with a shrinking gate.

Fusion (:func:`merge_maps`): maps are aligned one by one to the growing merged map (so a
chain A-B-C works when A and C do not overlap). The first map's frame is the merged
frame. Rasters are resampled (nearest cell centre) onto one grid covering every input.

Label fusion rule (per cell, for terrain and for each platform's navigability): every
input that observed the cell votes for its label with weight = its confidence
(``NAV_UNKNOWN`` does not vote). The label with the largest total weight wins; a tie
between navigable and not navigable goes to *not navigable*, a terrain tie to the earlier
input. The fused confidence is ``(1 - prod(1 - c_i)) * W_win / W_total`` over the
winner's supporters ``i``: agreement raises confidence (noisy-OR), conflict lowers it.
Conflicts between kinds of robot: for a platform's navigability, where an input built by
a robot of that platform's kind decided the cell, the other inputs' decisions by a rule in
:data:`VIEWPOINT_RULES` (obstacle footprints, heights unknown or unseen from where they
were) do not vote; their terrain-based decisions do.
The ``rule`` layer comes from the input whose terrain vote was strongest for the winner.
Occupancy is the mean over observing inputs. Matched landmarks are fused by information
(inverse covariance) weighting; their class and radius come from the input with the
smaller position covariance (ties: the earlier input).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from mapping.errors import MappingError
from mapping.layers.metrics import OCCUPIED
from semslam.core.classes import OBJECT_CLASSES, TERRAIN_CLASSES
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import (
    NAV_NO,
    NAV_UNKNOWN,
    LabelledMap,
    MapLandmarks,
    PoseGraph,
    SemanticLayers,
)
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2, compose_poses, fit_points, wrap_angle
from semslam.core.types import FloatArray, IntArray

#: class groups for matching across platforms (index = OBJECT_CLASSES code)
_GROUP_OF_CLASS = {
    "unknown": 0,
    "wall": 1,
    "building": 1,
    "corner": 1,
    "tree": 2,
    "pillar": 3,
    "post": 3,
    "pole": 3,
    "bench": 4,
    "visual": 5,
}
_CLASS_GROUP = np.array([_GROUP_OF_CLASS.get(n, 0) for n in OBJECT_CLASSES], np.int64)
_STRUCTURE = 1
_POINT_KINDS = (int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE), int(LandmarkKind.VISUAL))


@dataclass(frozen=True, slots=True)
class MergeConfig:
    #: nearest features forming triangles with each feature
    neighbours: int = 5
    #: features closer than this to each other are not used as a triangle side (m)
    min_separation: float = 0.5
    max_edge: float = 25.0
    #: side-length tolerance when matching triangles (m)
    signature_tolerance: float = 0.15
    #: a transformed source feature within this of a target feature is an inlier (m)
    inlier_distance: float = 0.25
    #: final association gate of the refinement (m)
    refine_gate: float = 0.15
    #: inliers an alignment needs, at least: a handful of landmarks (trees a ground robot
    #: passed) fix a rigid transform; a chance coincidence of this many is far rarer
    min_matches: int = 5
    #: same-class features of one map closer than this are one landmark (m)
    duplicate_distance: float = 0.3
    #: refuse when a different transform has at least this fraction of the best's inliers
    ambiguity_ratio: float = 0.7
    #: hypotheses differing by more than this are "different" (m, rad)
    distinct_translation: float = 1.0
    distinct_rotation: float = math.radians(5.0)
    max_hypotheses: int = 20000
    #: Hough bins (m, rad) and how many of the most voted bins are verified
    vote_translation: float = 1.0
    vote_rotation: float = math.radians(3.0)
    verify: int = 300
    #: corners: wall pairs within this angle of perpendicular whose ends meet within ``corner_gap``
    corner_angle: float = math.radians(15.0)
    corner_gap: float = 1.0
    #: lines are fused when within this angle and midpoint-to-line distance
    line_angle: float = math.radians(5.0)
    line_distance: float = 0.3
    #: merged grid resolution (default: the finest input's)
    resolution: float | None = None
    #: camera-only (aerial) maps: their metric scale comes from an altimeter and dead
    #: reckoning (percent-level errors), so their alignment estimates a scale within
    #: this of 1 (a similarity); lidar maps are metric and stay rigid
    max_scale_error: float = 0.03
    #: structure (obstacle outlines: a lidar map's occupied cells, the edges of a
    #: camera map's building terrain), thinned to one point per ``structure_spacing``
    #: cell; a transformed source point within ``structure_distance`` of a target point
    #: agrees
    structure_spacing: float = 0.2
    structure_distance: float = 0.3
    #: outline points within this of the map's own point landmarks are left out (m)
    structure_clearance: float = 1.0
    #: a hypothesis with fewer than ``min_matches`` landmark inliers is accepted on the
    #: structure when it has ``structure_min_matches`` landmark inliers and at least
    #: ``structure_min_points`` agreeing structure points, spread over two directions
    #: (the smaller principal spread at least ``structure_min_width``: one straight wall
    #: leaves a slide along it free), which are ``structure_min_ratio`` of the target's
    #: structure points within ``structure_coverage`` of the source's
    structure_min_matches: int = 2
    structure_min_points: int = 50
    structure_min_width: float = 1.0
    structure_min_ratio: float = 0.6
    structure_coverage: float = 5.0
    #: free space: a hypothesis with ``free_space_min_matches`` to ``min_matches - 1``
    #: landmark inliers is accepted when no feature of either map lands where the other
    #: map's lidar saw free space (every cell within ``free_space_radius`` observed and
    #: free), and every clearly different hypothesis with 2 or more inliers does
    free_space_min_matches: int = 3
    free_space_radius: float = 0.5
    use_free_space: bool = True
    #: agreeing structure points worth one matched landmark in the score
    structure_per_match: int = 25
    #: weight of one structure correspondence in the refinement: position error
    #: ``structure_sigma`` per axis in each map, neighbouring points correlated over
    #: ``structure_correlation`` points
    structure_sigma: float = 0.1
    structure_correlation: float = 5.0
    #: a camera-only map aligned on 2-4 landmarks and the outlines: its scale is fitted
    #: (jointly with the outlines' offset, :func:`fit_with_outlines`) only when the
    #: evidence determines it to this (1 sigma); otherwise it stays 1, with the reason
    scale_max_sigma: float = 0.004
    #: ... and only when it differs from 1 by this many sigmas
    scale_min_z: float = 2.0
    #: outline normals: the obstacle / free field is smoothed over this (m)
    structure_normal_sigma: float = 0.3
    #: ``merge_maps`` aligns on the structure too (False: landmarks alone)
    use_structure: bool = True
    seed: int = 0


@dataclass(frozen=True, slots=True)
class Alignment:
    """``target_from_source`` and the evidence for it."""

    target_from_source: Pose2
    #: ``(M, 2)`` matched feature indices ``[target, source]`` (into :func:`features` order)
    matches: IntArray
    rms: float
    hypotheses: int
    runner_up_inliers: int
    #: source metres per target metre: ``target = T(scale * source)`` (1 for rigid)
    scale: float = 1.0
    #: structure points that agree at the result (0 without structure)
    structure_matches: int = 0
    #: accepted on a few landmarks and the maps' free space (see :func:`align_maps`)
    free_space: bool = False
    #: why a camera-only map's scale stayed 1 ("" when fitted, or for a rigid map)
    scale_note: str = ""
    #: the source's outlines lie this far out of the obstacles from the target's (m;
    #: fitted when aligned on the outlines, :func:`fit_with_outlines`)
    outline_offset: float = 0.0


# --- features ---------------------------------------------------------------------------


def features(
    lms: MapLandmarks, config: MergeConfig | None = None
) -> tuple[FloatArray, IntArray, FloatArray]:
    """Alignment features of a landmark set: ``(xy (N, 2), group (N,), weight (N,))``."""
    cfg = config or MergeConfig()
    kind = lms.kind.astype(np.int64)
    cls = np.clip(lms.cls.astype(np.int64), 0, len(OBJECT_CLASSES) - 1)
    point = np.isin(kind, _POINT_KINDS)
    xy = [lms.xy[point]]
    grp = [_CLASS_GROUP[cls[point]]]
    w = [1.0 / np.maximum(np.trace(lms.covariance[point], axis1=1, axis2=2), 1e-6)]
    corners = wall_corners(lms, cfg)
    if corners.shape[0]:
        xy.append(corners)
        grp.append(np.full(corners.shape[0], _STRUCTURE))
        w.append(np.full(corners.shape[0], float(np.median(w[0])) if w[0].size else 1.0))
    return _dedupe(np.concatenate(xy), np.concatenate(grp), np.concatenate(w), cfg)


def _dedupe(
    xy: FloatArray, grp: IntArray, w: FloatArray, cfg: MergeConfig
) -> tuple[FloatArray, IntArray, FloatArray]:
    """One feature per physical landmark: same-group features closer than
    ``duplicate_distance`` are one (their weighted mean). A map whose SLAM did not
    re-associate a landmark on a revisit holds it several times; each copy would count
    as another inlier and make a one-tree coincidence look like a five-tree match."""
    if xy.shape[0] < 2 or cfg.duplicate_distance <= 0:
        return xy, grp, w
    pp = cKDTree(xy).query_pairs(cfg.duplicate_distance, output_type="ndarray")
    pp = pp[grp[pp[:, 0]] == grp[pp[:, 1]]] if pp.size else pp
    if pp.size == 0:
        return xy, grp, w
    n = xy.shape[0]
    adj = sparse.coo_matrix((np.ones(pp.shape[0]), (pp[:, 0], pp[:, 1])), shape=(n, n))
    _, lab = csgraph.connected_components(adj, directed=False)
    m = int(lab.max()) + 1
    ws = np.bincount(lab, weights=w, minlength=m).astype(np.float64)
    mx = np.bincount(lab, weights=w * xy[:, 0], minlength=m) / ws
    my = np.bincount(lab, weights=w * xy[:, 1], minlength=m) / ws
    g = np.zeros(m, np.int64)
    g[lab] = grp
    return np.stack([mx, my], axis=1), g, ws


def wall_corners(lms: MapLandmarks, config: MergeConfig | None = None) -> FloatArray:
    """Intersections of nearly perpendicular line landmarks whose segments (nearly) meet."""
    cfg = config or MergeConfig()
    line = lms.kind == LandmarkKind.LINE
    a, b = lms.xy[line], lms.xy2[line]
    n = a.shape[0]
    out = []
    d = b - a
    length = np.linalg.norm(d, axis=1)
    for i in range(n):
        for j in range(i + 1, n):
            if length[i] < 1e-6 or length[j] < 1e-6:
                continue
            cosang = abs(float(d[i] @ d[j])) / (length[i] * length[j])
            if cosang > math.sin(cfg.corner_angle):
                continue
            m = np.array([d[i], -d[j]]).T
            try:
                t, s = np.linalg.solve(m, a[j] - a[i])
            except np.linalg.LinAlgError:
                continue
            gi, gj = cfg.corner_gap / length[i], cfg.corner_gap / length[j]
            if -gi <= t <= 1 + gi and -gj <= s <= 1 + gj:
                # the corner must be near an end of both segments
                if min(abs(t), abs(t - 1)) <= gi and min(abs(s), abs(s - 1)) <= gj:
                    out.append(a[i] + t * d[i])
    return np.array(out, float).reshape(-1, 2)


_BUILDING = [c.name for c in TERRAIN_CLASSES].index("building")


@dataclass(frozen=True)
class Structure:
    """A map's obstacle outlines (:func:`structure_points`) and where it looked: the
    share of a target's outline that a source explains is counted where the source
    observed."""

    points: FloatArray
    grid: GridSpec
    observed: NDArray[np.bool_]
    #: the map's layers and the smoothing of :func:`outward_normals` (used on first use
    #: of :attr:`normals`: most merges align on landmarks and never need them)
    layers: SemanticLayers | None = None
    normal_sigma: float = 0.3

    @functools.cached_property
    def normals(self) -> FloatArray:
        """``(N, 2)`` unit normals of the outline at :attr:`points`, pointing out of the
        obstacle (towards the free space or other terrain beside it); zero where the
        outline has no direction (a post seen from all sides) or without layers."""
        if self.layers is None:
            return np.zeros_like(self.points)
        return outward_normals(self.layers, self.points, self.normal_sigma)

    def sees(self, xy: FloatArray) -> NDArray[np.bool_]:
        """Whether points ``(N, 2)`` of this map's frame fall in observed cells."""
        rc = self.grid.world_to_cell(xy)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < self.grid.rows) & (rc[:, 1] >= 0)
        ok &= rc[:, 1] < self.grid.cols
        out = np.zeros(xy.shape[0], bool)
        out[ok] = self.observed[rc[ok, 0], rc[ok, 1]]
        return out


@dataclass(frozen=True)
class FreeSpace:
    """Where a lidar map saw free space all around: cells whose every neighbour within
    ``radius`` was observed free (:func:`free_space`). A landmark of the other map that
    lands on such a cell is one this map's lidar would have seen. The raster is computed
    on first use (most merges never need it)."""

    grid: GridSpec
    free: NDArray[np.bool_]
    radius: float

    @functools.cached_property
    def clear(self) -> NDArray[np.bool_]:
        from scipy import ndimage

        k = max(1, math.ceil(self.radius / self.grid.resolution))
        yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
        disk = xx * xx + yy * yy <= k * k
        return np.asarray(ndimage.binary_erosion(self.free, structure=disk, border_value=0), bool)

    def contradicted(self, xy: FloatArray) -> int:
        """How many points ``(N, 2)`` of this map's frame fall on clear cells."""
        rc = self.grid.world_to_cell(xy)
        ok = self.grid.contains(rc)
        return int(self.clear[rc[ok, 0], rc[ok, 1]].sum())


def free_space(m: LabelledMap, config: MergeConfig | None = None) -> FreeSpace | None:
    """A map's :class:`FreeSpace`, or None for a camera-only map (its occupancy is not a
    lidar's: a downward camera cannot tell free ground from a trunk under a canopy)."""
    cfg = config or MergeConfig()
    if _camera_only(m):
        return None
    L = m.layers
    return FreeSpace(L.grid, L.observed & (L.occupancy < 0.25), cfg.free_space_radius)


def _outline(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Cells of ``mask`` with a 4-neighbour outside it (a filled footprint's edge)."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    return mask & ~inner


def structure_points(m: LabelledMap, config: MergeConfig | None = None) -> Structure:
    """Obstacle outlines of a map: the observed occupied cells on the edge of the
    occupied region (what a lidar hit; a filled footprint gives its edge) and the edges
    between observed cells of building terrain and observed cells of other terrain (a
    roof's outline seen by a camera), one point per ``structure_spacing`` cell, except
    within ``structure_clearance`` of the map's point landmarks (the trunks are already
    landmarks). A ground robot's walls and an aerial map's roof edges are the same lines."""
    cfg = config or MergeConfig()
    L = m.layers
    g = L.grid
    pts = [g.cell_to_world(np.argwhere(_outline(L.observed & (L.occupancy > OCCUPIED))))]
    roof = L.observed & (L.terrain == _BUILDING)
    other = L.observed & ~roof
    for dr, dc in ((0, 1), (1, 0)):
        a, b = roof[: g.rows - dr, : g.cols - dc], roof[dr:, dc:]
        oa, ob = other[: g.rows - dr, : g.cols - dc], other[dr:, dc:]
        edge = np.argwhere((a & ob) | (oa & b))
        if edge.size:
            # the midpoint between the two cells: the outline itself
            pts.append(g.cell_to_world(edge) + 0.5 * g.resolution * np.array([dc, dr]))
    xy = np.concatenate(pts).reshape(-1, 2)
    lm = m.landmarks
    trunks = lm.xy[np.isin(lm.kind, _POINT_KINDS)]
    if xy.shape[0] and trunks.shape[0] and cfg.structure_clearance > 0:
        # the obstacle cells of the point landmarks themselves (a trunk's lidar hits, an
        # aerial map's trunk estimate) are evidence the landmarks already give
        far = cKDTree(trunks).query(xy, k=1, distance_upper_bound=cfg.structure_clearance)[0]
        xy = xy[~np.isfinite(far)]
    if xy.shape[0]:
        key = np.floor(xy / cfg.structure_spacing).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        xy = xy[np.sort(first)]
    return Structure(xy, g, np.asarray(L.observed, bool), L, cfg.structure_normal_sigma)


def outward_normals(L: SemanticLayers, xy: FloatArray, sigma_m: float = 0.3) -> FloatArray:
    """Unit normals at outline points ``(N, 2)``: the gradient of the smoothed mask of the
    observed cells that are not obstacles (occupied or building cells), so they point
    from a wall towards the free space the lidar saw it from and from a roof towards the
    terrain around it, on both faces of a lidar's wall band (its far face, next to cells
    never seen, is measured outwards too, one band's width further in). Where the
    gradient is weak (no open side within reach) the normal is 0."""
    from scipy import ndimage

    if xy.shape[0] == 0:
        return np.zeros((0, 2))
    g = L.grid
    obstacle = (L.occupancy > OCCUPIED) | (L.terrain == _BUILDING)
    field = (L.observed & ~obstacle).astype(np.float32)
    rc = np.clip(g.world_to_cell(xy), 0, np.array([g.rows - 1, g.cols - 1]))
    sigma = max(sigma_m / g.resolution, 0.5)
    # the derivative of the Gaussian-smoothed mask, per cell, at the points' cells
    gx = ndimage.gaussian_filter(field, sigma, order=(0, 1))[rc[:, 0], rc[:, 1]]
    gy = ndimage.gaussian_filter(field, sigma, order=(1, 0))[rc[:, 0], rc[:, 1]]
    n = np.stack([gx, gy], axis=1).astype(np.float64)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    # a step from 0 to 1 has a peak derivative of 1 / (sigma sqrt(2 pi)) per cell
    strong = norm[:, 0] >= 0.25 / (sigma * math.sqrt(2 * math.pi))
    return np.where(strong[:, None], n / np.maximum(norm, 1e-12), 0.0)


def _structure_support(
    tree: cKDTree,
    tpts: FloatArray,
    source: Structure,
    th: float,
    t: FloatArray,
    scale: float,
    cfg: MergeConfig,
) -> tuple[int, float, float, int]:
    """At ``target = T(scale * source)``: ``(agreeing source outline points, share of the
    target's outline points inside the source's observed cells that agree, smaller
    principal spread of the agreeing points in m, target outline points inside the
    source's observed cells)``."""
    spts = _apply(th, t, source.points, scale)
    if spts.shape[0] == 0 or tpts.shape[0] == 0:
        return 0, 0.0, 0.0, 0
    c, s = math.cos(th), math.sin(th)
    rel = tpts - t
    back = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], 1) / scale
    inside = source.sees(back)
    n_inside = int(inside.sum())
    d, _ = tree.query(spts, k=1, distance_upper_bound=cfg.structure_distance)
    ok = np.isfinite(d)
    n = int(ok.sum())
    if n < 3:
        return n, 0.0, 0.0, n_inside
    ratio = 0.0
    if inside.any():
        dt, _ = cKDTree(spts).query(tpts[inside], k=1, distance_upper_bound=cfg.structure_distance)
        ratio = float(np.mean(np.isfinite(dt)))
    p = spts[ok] - spts[ok].mean(axis=0)
    width = float(math.sqrt(max(np.linalg.eigvalsh(p.T @ p / n)[0], 0.0)))
    return n, ratio, width, n_inside


def _triangles(
    xy: FloatArray, grp: IntArray, cfg: MergeConfig
) -> tuple[IntArray, FloatArray, NDArray[np.int64]]:
    """``(T, 3)`` vertex indices, ``(T, 3)`` side signatures, ``(T,)`` discrete keys."""
    n = xy.shape[0]
    if n < 3:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
    k = min(cfg.neighbours + 1, n)
    _, idx = cKDTree(xy).query(xy, k=k)
    rows = []
    for c in range(1, k):
        for e in range(c + 1, k):
            rows.append(np.stack([np.arange(n), idx[:, c], idx[:, e]], axis=1))
    tri = np.concatenate(rows)
    p, a, b = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    dpa = np.linalg.norm(a - p, axis=1)
    dpb = np.linalg.norm(b - p, axis=1)
    dab = np.linalg.norm(b - a, axis=1)
    ok = (np.minimum(np.minimum(dpa, dpb), dab) >= cfg.min_separation) & (
        np.maximum(dpa, dpb) <= cfg.max_edge
    )
    swap = dpb < dpa
    tri[swap, 1], tri[swap, 2] = tri[swap, 2].copy(), tri[swap, 1].copy()
    dpa, dpb = np.minimum(dpa, dpb), np.maximum(dpa, dpb)
    p, a, b = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    cross = (a - p)[:, 0] * (b - p)[:, 1] - (a - p)[:, 1] * (b - p)[:, 0]
    key = ((grp[tri[:, 0]] * 8 + grp[tri[:, 1]]) * 8 + grp[tri[:, 2]]) * 2 + (cross > 0)
    sig = np.stack([dpa, dpb, dab], axis=1)
    return tri[ok], sig[ok], key[ok].astype(np.int64)


def _apply(th: float, t: FloatArray, p: FloatArray, scale: float = 1.0) -> FloatArray:
    c, s = math.cos(th) * scale, math.sin(th) * scale
    return np.stack([c * p[:, 0] - s * p[:, 1] + t[0], s * p[:, 0] + c * p[:, 1] + t[1]], axis=1)


@dataclass(frozen=True, slots=True)
class OutlineFit:
    """:func:`fit_with_outlines`' result: ``target = T(scale * source)`` and the outline
    offset, with the scale's 1-sigma (``inf`` where the scale was not fitted)."""

    target_from_source: Pose2
    scale: float
    #: the source outline lies this far out of the obstacle from the target's (m)
    offset: float
    scale_sigma: float
    #: why the scale is 1 ("" when fitted or not asked for)
    scale_note: str = ""


def fit_with_outlines(
    src: FloatArray,
    dst: FloatArray,
    weights: FloatArray,
    outline_src: FloatArray,
    outline_dst: FloatArray,
    outline_normals: FloatArray,
    outline_weight: float,
    start: tuple[Pose2, float],
    estimate_scale: bool = False,
    max_scale_error: float = 0.03,
    max_scale_sigma: float = 0.004,
    min_scale_z: float = 2.0,
    iterations: int = 8,
) -> OutlineFit:
    """Weighted least squares of ``target = s R source + t`` on matched points and outline
    points, with the outlines' offset ``d`` (Gauss-Newton from ``start``).

    Points: ``dst ~ s R src + t``, each axis with information ``weights``. Outline points
    (a source outline point and the nearest target outline point, whose outward unit
    normal is ``outline_normals``): only the distance along the normal is measured,
    ``n . (s R p + t - q) = d`` with information ``outline_weight``, where ``d`` is one
    offset shared by every outline point: a camera's roof edges and a lidar's walls are
    the same lines but not at the same place (the roof's edge pixels, the wall's cells;
    some 0.1-0.2 m), and left out of the model that offset goes into the scale (a
    street's two facades narrow or widen the street). Along facades of several
    directions and extents the outlines still hold scale information that the offset
    does not absorb; two points fix a similarity exactly.

    ``estimate_scale``: ``s`` is fitted, within ``max_scale_error`` of 1, but only when
    the evidence gives it a 1-sigma of ``max_scale_sigma`` or less and it differs from 1
    by ``min_scale_z`` sigmas or more (a scale that the evidence does not tell from 1
    would only add its noise, which 20 m from the matches is centimetres); otherwise it
    is 1 and :attr:`OutlineFit.scale_note` says why. Without outline points ``d`` is 0.
    """
    src, dst = (
        np.asarray(src, np.float64).reshape(-1, 2),
        np.asarray(dst, np.float64).reshape(-1, 2),
    )
    ps, pd = outline_src.reshape(-1, 2), outline_dst.reshape(-1, 2)
    nrm = outline_normals.reshape(-1, 2)
    use = np.linalg.norm(nrm, axis=1) > 0.5
    ps, pd, nrm = ps[use], pd[use], nrm[use]
    w = np.asarray(weights, np.float64).reshape(-1)
    has_d = ps.shape[0] > 0

    def solve(fit_scale: bool, scale0: float) -> tuple[Pose2, float, float, FloatArray]:
        pose, k, d = start[0], scale0, 0.0
        # unknowns: theta, tx, ty, [s], [d]
        cols = 3 + int(fit_scale) + int(has_d)
        info = np.eye(cols) * 1e-12
        for _ in range(iterations):
            c, sn = math.cos(pose.theta), math.sin(pose.theta)
            rot = np.array([[c, -sn], [sn, c]])
            rp = src @ rot.T
            res = k * rp + pose.translation - dst
            jac = np.zeros((2 * src.shape[0], cols))
            jac[0::2, 0], jac[1::2, 0] = -k * rp[:, 1], k * rp[:, 0]
            jac[0::2, 1], jac[1::2, 2] = 1.0, 1.0
            if fit_scale:
                jac[0::2, 3], jac[1::2, 3] = rp[:, 0], rp[:, 1]
            wr = np.repeat(w, 2)
            A = jac.T @ (wr[:, None] * jac)
            b = -jac.T @ (wr * res.reshape(-1))
            if has_d:
                rq = ps @ rot.T
                e = np.sum(nrm * (k * rq + pose.translation - pd), axis=1) - d
                jo = np.zeros((ps.shape[0], cols))
                jo[:, 0] = k * (nrm[:, 1] * rq[:, 0] - nrm[:, 0] * rq[:, 1])
                jo[:, 1], jo[:, 2] = nrm[:, 0], nrm[:, 1]
                if fit_scale:
                    jo[:, 3] = np.sum(nrm * rq, axis=1)
                jo[:, -1] = -1.0
                A += outline_weight * jo.T @ jo
                b -= outline_weight * jo.T @ e
            info = A
            try:
                step = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                break
            pose = Pose2(
                pose.x + step[1], pose.y + step[2], float(wrap_angle(pose.theta + step[0]))
            )
            if fit_scale:
                k += float(step[3])
            if has_d:
                d += float(step[-1])
            if np.max(np.abs(step)) < 1e-9:
                break
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            cov = np.full((cols, cols), np.inf)
        return pose, k, d, cov

    if not estimate_scale:
        pose, k, d, _ = solve(False, 1.0)
        return OutlineFit(pose, 1.0, d, math.inf)
    pose, k, d, cov = solve(True, start[1])
    sigma = float(math.sqrt(max(cov[3, 3], 0.0))) if np.isfinite(cov[3, 3]) else math.inf
    note = ""
    if not sigma <= max_scale_sigma:
        note = (
            f"scale kept at 1: the matched landmarks and outlines determine it to "
            f"{100 * sigma:.2f} % (1 sigma), more than {100 * max_scale_sigma:.2f} %"
        )
    elif abs(k - 1.0) < min_scale_z * sigma:
        note = (
            f"scale kept at 1: the fit, {k:.4f} +- {100 * sigma:.2f} %, is within "
            f"{min_scale_z:g} sigma of 1"
        )
    if note:
        pose, _, d, _ = solve(False, 1.0)
        return OutlineFit(pose, 1.0, d, sigma, note)
    if abs(k - 1.0) > max_scale_error:
        # at the bound: the other unknowns refitted with the scale held there
        k = 1.0 + math.copysign(max_scale_error, k - 1.0)
        pose, _, d, _ = solve(False, k)
    return OutlineFit(pose, k, d, sigma)


def _kabsch_many(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Rigid ``dst ~ R src + t`` for stacks ``(H, k, 2)``: rows ``(theta, tx, ty)``."""
    ca, cb = src.mean(axis=1), dst.mean(axis=1)
    a0, b0 = src - ca[:, None], dst - cb[:, None]
    sxx = np.sum(a0[..., 0] * b0[..., 0] + a0[..., 1] * b0[..., 1], axis=1)
    sxy = np.sum(a0[..., 0] * b0[..., 1] - a0[..., 1] * b0[..., 0], axis=1)
    th = np.arctan2(sxy, sxx)
    c, s = np.cos(th), np.sin(th)
    tx = cb[:, 0] - (c * ca[:, 0] - s * ca[:, 1])
    ty = cb[:, 1] - (s * ca[:, 0] + c * ca[:, 1])
    return np.stack([th, tx, ty], axis=1)


def _pairs(xy: FloatArray, cfg: MergeConfig, both: bool) -> tuple[IntArray, FloatArray]:
    """Feature pairs ``(P, 2)`` with ``min_separation <= d <= max_edge`` (``both``: in
    both orders)."""
    if xy.shape[0] < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    pp = cKDTree(xy).query_pairs(cfg.max_edge, output_type="ndarray").astype(np.int64)
    d = np.hypot(*(xy[pp[:, 0]] - xy[pp[:, 1]]).T)
    ok = d >= max(cfg.min_separation, 2.0 * cfg.inlier_distance)
    pp, d = pp[ok], d[ok]
    if not both:
        return pp, d
    return np.concatenate([pp, pp[:, ::-1]]), np.concatenate([d, d])


def _pair_hypotheses(
    txy: FloatArray,
    tg: IntArray,
    sxy: FloatArray,
    sg: IntArray,
    cfg: MergeConfig,
    rng: np.random.Generator,
    estimate_scale: bool = False,
) -> FloatArray:
    """Two-point hypotheses: every source pair against every target pair of the same
    class groups and length (within ``signature_tolerance``).

    Unlike triangles of nearest neighbours, a pair does not depend on which other
    features each map holds, so a sparse map (a ground robot's few trees along its
    route) still matches a dense one (an aerial survey's every canopy).
    """
    # one order on the source side is enough: the target's both orders cover the flip
    tp, td = _pairs(txy, cfg, both=True)
    sp, sd = _pairs(sxy, cfg, both=False)
    if tp.shape[0] == 0 or sp.shape[0] == 0:
        return np.zeros((0, 3))
    tkey = tg[tp[:, 0]] * 64 + tg[tp[:, 1]]
    skey = sg[sp[:, 0]] * 64 + sg[sp[:, 1]]
    order = np.lexsort((td, tkey))
    tp, td, tkey = tp[order], td[order], tkey[order]
    # per source pair: the run ``[a, a + cnt)`` of same-key target pairs of its length
    src_runs, start_runs, count_runs = [], [], []
    for key in np.intersect1d(tkey, skey):
        lo, hi = np.searchsorted(tkey, key, "left"), np.searchsorted(tkey, key, "right")
        si = np.flatnonzero(skey == key)
        # a map of uncertain scale: lengths agree within the scale error too
        tol = cfg.signature_tolerance + (cfg.max_scale_error * sd[si] if estimate_scale else 0.0)
        a = np.searchsorted(td[lo:hi], sd[si] - tol, "left") + lo
        b = np.searchsorted(td[lo:hi], sd[si] + tol, "right") + lo
        nz = b > a
        src_runs.append(si[nz])
        start_runs.append(a[nz])
        count_runs.append((b - a)[nz])
    if not src_runs:
        return np.zeros((0, 3))
    src, start, cnt = (np.concatenate(x) for x in (src_runs, start_runs, count_runs))
    total = int(cnt.sum())
    if total == 0:
        return np.zeros((0, 3))
    # the candidates are numbered 0..total-1 run after run; a uniform sample of them is
    # drawn without listing them all (a scale-tolerant match of dense maps has millions)
    flat = (
        np.arange(total)
        if total <= cfg.max_hypotheses
        else np.sort(rng.choice(total, cfg.max_hypotheses, replace=False))
    )
    offset = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    run = np.searchsorted(offset, flat, "right") - 1
    is_ = src[run]
    it = start[run] + (flat - offset[run])
    return _kabsch_many(sxy[sp[is_]], txy[tp[it]])


def align_maps(
    target: MapLandmarks,
    source: MapLandmarks,
    config: MergeConfig | None = None,
    estimate_scale: bool = False,
    structure: tuple[FloatArray, Structure] | None = None,
    free: tuple[FreeSpace | None, FreeSpace | None] | None = None,
    target_normals: Callable[[], FloatArray] | None = None,
) -> Alignment:
    """Estimate ``target_from_source`` from landmarks (any rotation, small overlap).

    ``estimate_scale``: the source's metric scale is uncertain (a camera-only map); the
    refinement then fits a similarity with ``|scale - 1| <= config.max_scale_error``.

    ``structure``: the maps' obstacle outlines, ``(target points, source structure)``
    (:func:`structure_points`). Hypotheses are then scored on them too, one matched
    landmark per ``structure_per_match`` agreeing points, so a ground route that passed
    two to four trees and some buildings aligns (see :class:`MergeConfig` for when the
    structure alone may stand in for the missing landmarks), and the refinement fits the
    agreeing points with the landmarks.

    ``target_normals``: the outward normals of the target's outline points (called only
    when the alignment rests on the outlines); the refinement then measures the outline
    points along them and fits the outlines' offset and, for ``estimate_scale``, the
    scale where the evidence determines it (:func:`fit_with_outlines`).

    ``free``: the maps' lidar free space, ``(target's, source's)`` (:func:`free_space`;
    None for a camera-only map). With ``free_space_min_matches`` landmark inliers (fewer
    than ``min_matches``) a hypothesis is accepted when no feature of either map lands
    where the other one's lidar saw free space all around, and every clearly different
    hypothesis with two or more inliers has one there.

    Raises :class:`MappingError` when no consistent, unambiguous alignment exists.
    """
    cfg = config or MergeConfig()
    txy, tg, tw = features(target, cfg)
    sxy, sg, sw = features(source, cfg)
    if txy.shape[0] < 3 or sxy.shape[0] < 3:
        raise MappingError(
            f"cannot align: need >= 3 point or corner landmarks in each map, got "
            f"{txy.shape[0]} and {sxy.shape[0]}"
        )
    ttri, tsig, tkey = _triangles(txy, tg, cfg)
    stri, ssig, skey = _triangles(sxy, sg, cfg)
    pairs_t: list[IntArray] = []
    pairs_s: list[IntArray] = []
    for key in np.intersect1d(tkey, skey):
        ti = np.flatnonzero(tkey == key)
        si = np.flatnonzero(skey == key)
        tree = cKDTree(tsig[ti])
        hits = tree.query_ball_point(ssig[si], r=cfg.signature_tolerance * math.sqrt(3), p=np.inf)
        for j, h in enumerate(hits):
            if h:
                pairs_t.append(ti[np.asarray(h, np.int64)])
                pairs_s.append(np.full(len(h), si[j], np.int64))
    rng = np.random.default_rng(cfg.seed)
    hyp: list[FloatArray] = []
    if pairs_t:
        pt, ps = np.concatenate(pairs_t), np.concatenate(pairs_s)
        if pt.size > cfg.max_hypotheses:
            pick = rng.choice(pt.size, cfg.max_hypotheses, replace=False)
            pt, ps = pt[pick], ps[pick]
        # one transform per triangle pair (vectorised Kabsch on 3 points)
        hyp.append(_kabsch_many(sxy[stri[ps]], txy[ttri[pt]]))
    hyp.append(_pair_hypotheses(txy, tg, sxy, sg, cfg, rng, estimate_scale))
    hs = np.concatenate(hyp)
    if hs.shape[0] == 0:
        raise MappingError("cannot align: no class-consistent landmark configuration is shared")
    th, tx, ty = hs[:, 0], hs[:, 1], hs[:, 2]
    c, s = np.cos(th), np.sin(th)
    H_all = th.size
    # Hough vote: hypotheses agreeing on the transform fall in the same bin; verify one
    # hypothesis from each of the ``verify`` most voted bins
    bins = np.stack(
        [
            np.floor(tx / cfg.vote_translation),
            np.floor(ty / cfg.vote_translation),
            np.floor(wrap_angle(th) / cfg.vote_rotation),
        ],
        axis=1,
    ).astype(np.int64)
    _, first, votes = np.unique(bins, axis=0, return_index=True, return_counts=True)
    keep = first[np.argsort(-votes, kind="stable")[: cfg.verify]]
    th, tx, ty, c, s = th[keep], tx[keep], ty[keep], c[keep], s[keep]
    # score: source features landing near a same-group target feature
    H, n = th.size, sxy.shape[0]
    px = c[:, None] * sxy[None, :, 0] - s[:, None] * sxy[None, :, 1] + tx[:, None]
    py = s[:, None] * sxy[None, :, 0] + c[:, None] * sxy[None, :, 1] + ty[:, None]
    tree = cKDTree(txy)
    d, j = tree.query(np.stack([px.ravel(), py.ravel()], axis=1), k=1)
    d = d.reshape(H, n)
    j = j.reshape(H, n)
    inl = (d <= cfg.inlier_distance) & (tg[j] == sg[None, :])
    score = inl.sum(axis=1)
    tpts = structure[0] if structure is not None else np.zeros((0, 2))
    spts = structure[1].points if structure is not None else np.zeros((0, 2))
    stree = cKDTree(tpts) if tpts.shape[0] and spts.shape[0] else None
    # locally optimised: a hypothesis from two or three features extrapolates their
    # errors to the others, so each one with 3+ inliers is refitted on its inliers (least
    # squares; a similarity for a map of uncertain scale, from 4 inliers) and scored
    # again, twice; a ground map whose shared trees are each 7-15 cm off kept 4 of its 5
    # shared trees inside the inlier distance without this (park seed 6, 90 s), and an
    # aerial map 2 % off in scale split its 11 shared trees of park seed 2 between
    # rigid hypotheses of 6, 5 and 4 inliers a degree apart
    sc = np.ones(th.size)
    max_err = cfg.max_scale_error if estimate_scale else 0.0
    for h in np.flatnonzero(score >= 3):
        for _ in range(2):
            si = np.flatnonzero(inl[h])
            fit, k = fit_points(
                sxy[si],
                txy[j[h, si]],
                scale=True,
                max_scale_error=max_err if si.size >= 4 else 0.0,
            )
            dq, jq = tree.query(_apply(fit.theta, fit.translation, sxy, k), k=1)
            iq = (dq <= cfg.inlier_distance) & (tg[jq] == sg)
            if iq.sum() <= score[h]:
                break
            th[h], tx[h], ty[h], sc[h] = fit.theta, fit.x, fit.y, k
            c[h], s[h] = math.cos(fit.theta), math.sin(fit.theta)
            inl[h], j[h], score[h] = iq, jq, iq.sum()

    def distinct_from(b: int) -> NDArray[np.bool_]:
        """Hypotheses that place the overlap (the source features ``b`` matched) more
        than ``distinct_translation`` away from where ``b`` does, or turn it by more than
        ``distinct_rotation``. Measured at the source's origin instead, a degree of
        rotation between two fits of the same trees moves a take-off point 30 m away by
        half a metre, and the same alignment looked like its own rival."""
        used = inl[b] if inl[b].any() else np.ones(n, bool)
        ref = sxy[used].mean(axis=0)
        px = sc * (c * ref[0] - s * ref[1]) + tx
        py = sc * (s * ref[0] + c * ref[1]) + ty
        dist_t = np.hypot(px - px[b], py - py[b])
        dist_r = np.abs(np.angle(np.exp(1j * (th - th[b]))))
        out: NDArray[np.bool_] = (dist_t > cfg.distinct_translation) | (
            dist_r > cfg.distinct_rotation
        )
        return out

    best = int(np.argmax(score))
    best_score = int(score[best])
    distinct = distinct_from(best)
    runner = int(score[distinct].max()) if distinct.any() else 0
    on_structure = False
    n_struct = 0
    if best_score < cfg.min_matches and stree is not None and structure is not None:
        # too few shared landmarks (a route that passed two to four trees): the obstacle
        # outlines decide between the hypotheses with a few landmark inliers, one landmark
        # per ``structure_per_match`` agreeing points, where they are many, spread over
        # two directions and agree with most of the target's outline the source observed
        total = np.full(score.size, -1.0)
        ok = np.zeros(score.size, bool)
        for h in np.flatnonzero(score >= cfg.structure_min_matches):
            n_s, ratio, width, _ = _structure_support(
                stree, tpts, structure[1], th[h], np.array([tx[h], ty[h]]), float(sc[h]), cfg
            )
            total[h] = score[h] + n_s / cfg.structure_per_match
            ok[h] = (
                n_s >= cfg.structure_min_points
                and ratio >= cfg.structure_min_ratio
                and width >= cfg.structure_min_width
            )
        if ok.any():
            best = int(np.argmax(np.where(ok, total, -1.0)))
            best_score = int(score[best])
            distinct = distinct_from(best)
            runner_total = float(total[distinct].max()) if distinct.any() else 0.0
            if runner_total >= cfg.ambiguity_ratio * float(total[best]):
                raise MappingError(
                    f"ambiguous alignment: two different transforms match {best_score} "
                    f"landmarks and their outlines ({total[best]:.1f} and {runner_total:.1f} "
                    "matches' worth); refusing to merge"
                )
            runner = int(score[distinct].max()) if distinct.any() else 0
            on_structure = True
            n_struct = int((total[best] - score[best]) * cfg.structure_per_match + 0.5)
    on_free_space = False
    tfree, sfree = free if free is not None else (None, None)
    if (
        best_score < cfg.min_matches
        and not on_structure
        and (tfree is not None or sfree is not None)
    ):
        # a few shared landmarks (a route that passed three or four trees and no
        # building): a hypothesis stands when neither map has a landmark where the other
        # one's lidar saw free space all around, and every clearly different hypothesis
        # with two or more inliers puts one there
        def clean(h: int) -> bool:
            # the matched landmarks are obstacles either way (a map may not have their
            # cells occupied); every other one must not stand on the other's free space
            t_h = np.array([tx[h], ty[h]])
            s_free = ~inl[h]
            t_free = np.ones(txy.shape[0], bool)
            t_free[j[h, inl[h]]] = False
            moved = _apply(th[h], t_h, sxy[s_free], sc[h])
            if tfree is not None and tfree.contradicted(moved):
                return False
            if sfree is not None:
                back = _apply(-th[h], np.zeros(2), txy[t_free] - t_h, 1.0 / sc[h])
                if sfree.contradicted(back):
                    return False
            return True

        cand = np.flatnonzero(score >= 2)
        ok_h = {int(h): clean(int(h)) for h in cand}
        good = [h for h in ok_h if ok_h[h] and score[h] >= cfg.free_space_min_matches]
        if good:
            h0 = max(good, key=lambda h: (int(score[h]), -h))
            d0 = distinct_from(h0)
            rivals = [h for h in ok_h if ok_h[h] and d0[h]]
            if rivals:
                raise MappingError(
                    f"ambiguous alignment: {int(score[h0])} landmarks match with no landmark "
                    f"on the other map's free space, and so do {int(score[rivals[0]])} at a "
                    "different transform; refusing to merge"
                )
            if stree is not None and structure is not None:
                # outlines where both maps have them must not say otherwise (a place with
                # trees at the same spots and other buildings)
                _, ratio, _, n_in = _structure_support(
                    stree, tpts, structure[1], th[h0], np.array([tx[h0], ty[h0]]), sc[h0], cfg
                )
                if n_in >= cfg.structure_min_points and ratio < cfg.structure_min_ratio:
                    raise MappingError(
                        f"no consistent alignment: {int(score[h0])} landmarks match, but the "
                        f"obstacle outlines disagree ({100 * ratio:.0f} % of "
                        f"{n_in} agree); refusing to merge"
                    )
            best, best_score, distinct = h0, int(score[h0]), d0
            runner = int(score[distinct].max()) if distinct.any() else 0
            on_free_space = True
    if best_score < cfg.min_matches and not (on_structure or on_free_space):
        raise MappingError(
            f"no consistent alignment: the best hypothesis matches {best_score} landmarks "
            f"(need {cfg.min_matches}"
            + (
                f", or {cfg.structure_min_matches} with agreeing obstacle outlines"
                if stree is not None
                else ""
            )
            + (
                f", or {cfg.free_space_min_matches} and none on the other map's free space"
                if (tfree is not None or sfree is not None)
                else ""
            )
            + "); the maps may not overlap"
        )
    if runner >= cfg.ambiguity_ratio * best_score and not (on_structure or on_free_space):
        raise MappingError(
            f"ambiguous alignment: two different transforms match {best_score} and {runner} "
            "landmarks; refusing to merge"
        )
    # refinement: weighted least squares with re-association, shrinking gate
    theta, t = float(th[best]), np.array([tx[best], ty[best]])
    scale = float(sc[best])
    # the gate shrinks from the scoring's inlier distance to ``refine_gate``, but never
    # below the set of matches the hypothesis was accepted on: maps whose own landmarks
    # are 10-20 cm off (a ground map's trees after a long loop) keep their matches
    gates = np.linspace(cfg.inlier_distance, cfg.refine_gate, 4)
    matches = np.zeros((0, 2), np.int64)
    # the landmarks a hypothesis needs: fewer where the structure vouched for it
    need = (
        cfg.structure_min_matches
        if on_structure
        else cfg.free_space_min_matches
        if on_free_space
        else cfg.min_matches
    )
    # one structure correspondence: both maps' position errors, correlated neighbours
    w_struct = 1.0 / (2.0 * 2.0 * cfg.structure_sigma**2 * cfg.structure_correlation)
    tnormals = target_normals() if on_structure and target_normals is not None else None
    scale_note, offset = "", 0.0
    for gate in np.concatenate([gates, np.full(4, cfg.refine_gate)]):
        p = _apply(theta, t, sxy, scale)
        dd, jj = tree.query(p, k=1)
        ok = (dd <= gate) & (tg[jj] == sg)
        # one source per target: keep the closest
        order = np.argsort(dd[ok])
        si = np.flatnonzero(ok)[order]
        ti = jj[ok][order]
        _, first = np.unique(ti, return_index=True)
        si, ti = si[first], ti[first]
        if si.size < need and matches.shape[0] >= need:
            break
        src, dst = sxy[si], txy[ti]
        w = 1.0 / (1.0 / sw[si] + 1.0 / tw[ti])
        if on_structure and stree is not None:
            # the structure points that agree pull too (nearest target point)
            ds, js = stree.query(_apply(theta, t, spts, scale), k=1)
            sok = ds <= cfg.structure_distance
            n_struct = int(sok.sum())
            src = np.concatenate([src, spts[sok]])
            dst = np.concatenate([dst, tpts[js[sok]]])
            w = np.concatenate([w, np.full(n_struct, w_struct)])
        if si.size < min(need, 3) or src.shape[0] < 3:
            break
        if on_structure and tnormals is not None:
            # landmarks and outlines, distances along the target's outline normals, the
            # outlines' offset fitted, a camera-only map's scale where they determine it
            of = fit_with_outlines(
                sxy[si],
                txy[ti],
                2.0 * w[: si.size],
                spts[sok],
                tpts[js[sok]],
                tnormals[js[sok]],
                1.0 / (2.0 * cfg.structure_sigma**2 * cfg.structure_correlation),
                (Pose2(float(t[0]), float(t[1]), theta), scale),
                estimate_scale,
                cfg.max_scale_error,
                cfg.scale_max_sigma,
                cfg.scale_min_z,
            )
            theta, t, scale = (
                of.target_from_source.theta,
                of.target_from_source.translation,
                of.scale,
            )
            scale_note, offset = of.scale_note, of.offset
        else:
            # a scale needs spread: below 4 matches (or rigid maps) it stays 1
            spread = si.size >= 4
            fit, scale = fit_points(
                src, dst, w, scale=True, max_scale_error=max_err if spread else 0.0
            )
            theta, t = fit.theta, fit.translation
            scale_note = (
                f"scale kept at 1: {si.size} matched landmarks (a scale needs 4)"
                if estimate_scale and not spread
                else ""
            )
        new = np.stack([ti, si], axis=1)
        if new.shape == matches.shape and np.array_equal(new, matches) and gate == cfg.refine_gate:
            break
        matches = new
    if matches.shape[0] < need:
        raise MappingError(
            f"no consistent alignment: refinement kept {matches.shape[0]} matches (need {need})"
        )
    res = _apply(theta, t, sxy[matches[:, 1]], scale) - txy[matches[:, 0]]
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    return Alignment(
        Pose2(float(t[0]), float(t[1]), theta),
        matches,
        rms,
        H_all,
        runner,
        scale,
        n_struct,
        on_free_space,
        scale_note,
        offset,
    )


# --- landmarks --------------------------------------------------------------------------


def transform_landmarks(
    lms: MapLandmarks, target_from_source: Pose2, scale: float = 1.0
) -> MapLandmarks:
    """Landmarks moved by ``target = T(scale * source)``."""
    T = target_from_source
    R = T.as_matrix()[:2, :2]
    return MapLandmarks(
        lms.ids,
        lms.kind,
        lms.cls,
        T.transform_points(scale * lms.xy),
        T.transform_points(scale * lms.xy2),
        lms.radius * scale,
        scale**2 * (R @ lms.covariance @ R.T),
        lms.descriptor,
        lms.has_descriptor,
    )


def _fuse_landmarks(
    base: MapLandmarks, new: MapLandmarks, cfg: MergeConfig
) -> tuple[MapLandmarks, int]:
    """Fuse ``new`` (already in ``base``'s frame) into ``base``; returns (fused, matched)."""
    b = {k: np.array(getattr(base, k)) for k in MapLandmarks.__slots__}
    bgrp = _CLASS_GROUP[np.clip(base.cls.astype(np.int64), 0, len(OBJECT_CLASSES) - 1)]
    ngrp = _CLASS_GROUP[np.clip(new.cls.astype(np.int64), 0, len(OBJECT_CLASSES) - 1)]
    used = np.zeros(len(new), bool)
    taken = np.zeros(len(base), bool)
    matched = 0
    bpoint = np.flatnonzero(np.isin(base.kind, _POINT_KINDS))
    npoint = np.flatnonzero(np.isin(new.kind, _POINT_KINDS))
    if bpoint.size and npoint.size:
        tree = cKDTree(base.xy[bpoint])
        d, j = tree.query(new.xy[npoint], k=1)
        for order in np.argsort(d):
            ni, bi = npoint[order], bpoint[j[order]]
            if d[order] > cfg.refine_gate or taken[bi] or bgrp[bi] != ngrp[ni]:
                continue
            taken[bi] = used[ni] = True
            matched += 1
            Pb, Pn = b["covariance"][bi], new.covariance[ni]
            Ib, In = np.linalg.pinv(Pb + np.eye(2) * 1e-12), np.linalg.pinv(Pn + np.eye(2) * 1e-12)
            P = np.linalg.inv(Ib + In)
            b["xy"][bi] = b["xy2"][bi] = P @ (Ib @ b["xy"][bi] + In @ new.xy[ni])
            if np.trace(Pn) < np.trace(Pb):
                b["cls"][bi], b["radius"][bi] = new.cls[ni], new.radius[ni]
            b["covariance"][bi] = 0.5 * (P + P.T)
            if new.has_descriptor[ni] and not b["has_descriptor"][bi]:
                b["descriptor"][bi], b["has_descriptor"][bi] = new.descriptor[ni], True
    # lines: same group, parallel, close: extend the base segment over both
    bl = np.flatnonzero(base.kind == LandmarkKind.LINE)
    for ni in np.flatnonzero(new.kind == LandmarkKind.LINE):
        p0, p1 = new.xy[ni], new.xy2[ni]
        dn = p1 - p0
        ln = np.linalg.norm(dn)
        if ln < 1e-9:
            continue
        for bi in bl:
            if taken[bi] or bgrp[bi] != ngrp[ni]:
                continue
            q0, q1 = b["xy"][bi], b["xy2"][bi]
            db = q1 - q0
            lb = np.linalg.norm(db)
            u = db / max(lb, 1e-12)
            if abs(u[0] * dn[1] - u[1] * dn[0]) / ln > math.sin(cfg.line_angle):
                continue
            nrm = np.array([-u[1], u[0]])
            mid = 0.5 * (p0 + p1)
            if abs(float((mid - q0) @ nrm)) > cfg.line_distance:
                continue
            s = np.array([0.0, lb, float((p0 - q0) @ u), float((p1 - q0) @ u)])
            if min(s[2], s[3]) > lb + cfg.corner_gap or max(s[2], s[3]) < -cfg.corner_gap:
                continue
            b["xy"][bi], b["xy2"][bi] = q0 + s.min() * u, q0 + s.max() * u
            taken[bi] = used[ni] = True
            matched += 1
            break
    fused = MapLandmarks(*(b[k] for k in MapLandmarks.__slots__))
    rest = np.flatnonzero(~used)
    extra = MapLandmarks(*(getattr(new, k)[rest] for k in MapLandmarks.__slots__))
    return MapLandmarks.concat([fused, extra]), matched


# --- rasters ----------------------------------------------------------------------------


def _merged_grid(
    maps: Sequence[LabelledMap],
    transforms: Sequence[Pose2],
    res: float,
    scales: Sequence[float] | None = None,
) -> GridSpec:
    pts = []
    sc = scales or [1.0] * len(maps)
    for m, T, k in zip(maps, transforms, sc, strict=True):
        x0, x1, y0, y1 = m.grid.extent
        box = k * np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        pts.append(T.transform_points(box))
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    # on the reference map's cell lattice (its frame is the merged one): at its resolution
    # each of its cells is one merged cell, read back unshifted
    ref = maps[0].grid
    o = np.array([ref.origin_x, ref.origin_y])
    lo = o + np.floor((lo - o) / res + 1e-9) * res
    return GridSpec.covering(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), res)


def _vote(
    labels: IntArray,
    conf: FloatArray,
    valid: NDArray[np.bool_],
    tie_code: int | None,
) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int64]]:
    """:func:`_vote_all`, computed in full only where two or more inputs voted."""
    n = labels.shape[0]
    shape = labels.shape[1:]
    count = valid.sum(axis=0)
    first = np.argmax(valid, axis=0)
    label = np.take_along_axis(labels, first[None], axis=0)[0]
    confidence = np.where(
        count > 0, np.clip(np.take_along_axis(conf, first[None], axis=0)[0], 1e-6, 1.0), 0.0
    )
    src = np.where(count > 0, first, -1)
    multi = count > 1
    if n > 1 and multi.any():
        lab_m, conf_m, src_m = _vote_all(
            labels[:, multi], conf[:, multi], valid[:, multi], tie_code
        )
        label[multi], confidence[multi], src[multi] = lab_m, conf_m, src_m
    return label.reshape(shape), confidence.reshape(shape), src.reshape(shape)


def _vote_all(
    labels: IntArray,
    conf: FloatArray,
    valid: NDArray[np.bool_],
    tie_code: int | None,
) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int64]]:
    """Confidence-weighted vote over stacked ``(n_inputs, ...)`` arrays.

    Returns the winning label, its fused confidence and the index of the strongest input
    voting for it (-1 where no input voted). Among labels with equal support the tie code
    wins, then the label whose strongest voter is more confident, then the earlier input.
    """
    n = labels.shape[0]
    c = np.where(valid, np.clip(conf, 1e-6, 1.0), 0.0).astype(np.float32)
    total = c.sum(axis=0)
    shape = labels.shape[1:]
    best_sup = np.full(shape, -1.0, np.float32)
    best_c = np.full(shape, -1.0, np.float32)
    best_tie = np.zeros(shape, bool)
    label = np.zeros(shape, np.int64)
    keep_win = np.ones(shape, np.float32)
    win = np.full(shape, -1, np.int64)
    for i in range(n):
        sup = c[i].copy()
        keep = 1.0 - c[i]
        strongest = c[i].copy()
        for j in range(n):
            if j == i:
                continue
            same = valid[j] & (labels[j] == labels[i])
            sup += np.where(same, c[j], 0.0)
            keep *= np.where(same, 1.0 - c[j], 1.0)
            # the strongest voter for this label (ties: the earlier input)
            strongest = np.where(same & (c[j] > strongest), c[j], strongest)
        is_tie = labels[i] == tie_code if tie_code is not None else np.zeros(shape, bool)
        eq = np.abs(sup - best_sup) <= 1e-6
        better = valid[i] & (
            (sup > best_sup + 1e-6)
            | (eq & is_tie & ~best_tie)
            | (eq & (is_tie == best_tie) & (strongest > best_c))
        )
        best_sup = np.where(better, sup, best_sup)
        best_c = np.where(better, strongest, best_c)
        best_tie = np.where(better, is_tie, best_tie)
        label = np.where(better, labels[i], label)
        keep_win = np.where(better, keep, keep_win)
        win = np.where(better, i, win)
    # the reported source is the strongest voter for the winning label
    src = np.full(shape, -1, np.int64)
    src_c = np.full(shape, -1.0, np.float32)
    for i in range(n):
        mine = valid[i] & (labels[i] == label) & (win >= 0) & (c[i] > src_c)
        src = np.where(mine, i, src)
        src_c = np.where(mine, c[i], src_c)
    anyv = win >= 0
    confidence = np.where(anyv, (1.0 - keep_win) * best_sup / np.maximum(total, 1e-12), 0.0)
    return label, confidence, src


def _source_cells(
    src: GridSpec, grid: GridSpec, target_from_source: Pose2, scale: float = 1.0
) -> tuple[tuple[slice, slice], NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """For the window of ``grid`` covering ``src``: source row/col of each cell centre
    (``target = T(scale * source)``)."""
    T = target_from_source
    x0, x1, y0, y1 = src.extent
    corners = T.transform_points(scale * np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    lo = grid.world_to_cell(corners.min(axis=0)[None])[0]
    hi = grid.world_to_cell(corners.max(axis=0)[None])[0]
    r0, c0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    r1, c1 = min(int(hi[0]) + 1, grid.rows), min(int(hi[1]) + 1, grid.cols)
    res = grid.resolution
    xs = grid.origin_x + (np.arange(c0, c1) + 0.5) * res - T.x
    ys = grid.origin_y + (np.arange(r0, r1) + 0.5) * res - T.y
    c, s = math.cos(T.theta) / scale, math.sin(T.theta) / scale
    # source = R^T (p - t) / scale
    sx = (c * xs)[None, :] + (s * ys)[:, None]
    sy = (-s * xs)[None, :] + (c * ys)[:, None]
    col = np.floor((sx - src.origin_x) / src.resolution).astype(np.int64)
    row = np.floor((sy - src.origin_y) / src.resolution).astype(np.int64)
    inside = (row >= 0) & (row < src.rows) & (col >= 0) & (col < src.cols)
    np.clip(row, 0, src.rows - 1, out=row)
    np.clip(col, 0, src.cols - 1, out=col)
    return (slice(r0, r1), slice(c0, c1)), row, col, inside


#: navigability rules that say what one robot's sensors could not see from where they
#: were, not what the cell is: obstacles by footprint (a ground lidar's trunk, an aerial
#: camera's canopy disc) and heights unknown or unseen (a ground robot cannot see what
#: stands above it). An input's decision by one of these does not vote for another
#: kind of platform where an input of that platform's own kind decided the cell.
VIEWPOINT_RULES = frozenset(
    {
        "lidar_occupied",
        "too_close_to_obstacle",
        "overhead_of_unknown_height",
        "building_of_unknown_height",
        "airspace_clear",
    }
)


def _platform_kinds(m: LabelledMap) -> set[str] | None:
    """The kinds of robot (``ground``, ``aerial``) whose runs built ``m``; None if unknown."""
    entries = m.provenance.get("inputs") or []
    kinds = {e.get("platform") for e in entries if isinstance(e, dict)}
    if not kinds or None in kinds:
        return None
    return {str(k) for k in kinds}


def _viewpoint_lut(rule_names: Sequence[str], platform: str) -> NDArray[np.bool_]:
    """Per rule index (plus one for "no rule", -1): whether the rule that decided
    ``platform``'s navigability is in :data:`VIEWPOINT_RULES`. Rule names are the layers'
    ``"terrain=...; aerial=...; ground=..."``; other names decide nothing here."""
    out = np.zeros(len(rule_names) + 1, bool)
    for k, name in enumerate(rule_names):
        parts = dict(p.strip().split("=", 1) for p in name.split(";") if "=" in p)
        out[k] = parts.get(platform, "").strip() in VIEWPOINT_RULES
    return out


def _fuse_layers(
    maps: Sequence[LabelledMap],
    transforms: Sequence[Pose2],
    grid: GridSpec,
    scales: Sequence[float] | None = None,
) -> SemanticLayers:
    shape = grid.shape
    n = len(maps)
    platforms = sorted({p for m in maps for p in m.layers.platforms})
    rule_names: list[str] = []
    for m in maps:
        for name in m.layers.rule_names:
            if name not in rule_names:
                rule_names.append(name)
    occ = np.zeros((n, *shape), np.float32)
    seen = np.zeros((n, *shape), bool)
    t_lab = np.zeros((n, *shape), np.int16)
    t_conf = np.zeros((n, *shape), np.float32)
    rules = np.full((n, *shape), -1, np.int16)
    nav_lab = {p: np.full((n, *shape), NAV_UNKNOWN, np.int8) for p in platforms}
    nav_conf = {p: np.zeros((n, *shape), np.float32) for p in platforms}
    viewpoint = {p: np.zeros((n, *shape), bool) for p in platforms}
    kinds = [_platform_kinds(m) for m in maps]
    sc = scales or [1.0] * n
    for i, (m, T) in enumerate(zip(maps, transforms, strict=True)):
        L = m.layers
        win, r, c, inside = _source_cells(L.grid, grid, T, sc[i])
        ok = inside & L.observed[r, c]
        seen[i][win] = ok
        occ[i][win] = L.occupancy[r, c]
        t_lab[i][win] = L.terrain[r, c]
        t_conf[i][win] = L.terrain_confidence[r, c]
        lut = np.array([rule_names.index(x) for x in L.rule_names] + [-1], np.int16)
        rules[i][win] = lut[L.rule[r, c]]
        for p in L.platforms:
            nav_lab[p][i][win] = np.where(ok, L.navigable[p][r, c], NAV_UNKNOWN)
            nav_conf[p][i][win] = L.navigable_confidence[p][r, c]
            ki = kinds[i]
            if ki is not None and p not in ki:
                viewpoint[p][i][win] = _viewpoint_lut(L.rule_names, p)[L.rule[r, c]]
    observed: NDArray[np.bool_] = np.asarray(seen.any(axis=0), dtype=bool)
    cnt = seen.sum(axis=0)
    occupancy = np.where(observed, np.where(seen, occ, 0.0).sum(axis=0) / np.maximum(cnt, 1), 0.5)
    terrain, tconf, tsrc = _vote(t_lab, t_conf, seen, None)
    rule = np.take_along_axis(rules, np.maximum(tsrc, 0)[None], axis=0)[0]
    rule = np.where(tsrc >= 0, rule, -1)
    nav_out, navc_out = {}, {}
    for p in platforms:
        valid = nav_lab[p] != NAV_UNKNOWN
        own = [i for i, ki in enumerate(kinds) if ki is None or p in ki]
        if own and len(own) < n:
            # where a robot of this platform's kind decided, the others' viewpoint-bound
            # decisions (footprints, unseen heights) do not vote
            own_decided = valid[own].any(axis=0)
            valid &= ~(viewpoint[p] & own_decided[None])
        v, cf, _ = _vote(nav_lab[p], nav_conf[p], valid, NAV_NO)
        anyv = valid.any(axis=0)
        nav_out[p] = np.where(anyv, v, NAV_UNKNOWN).astype(np.int8)
        navc_out[p] = np.where(anyv, cf, 0.0).astype(np.float32)
    return SemanticLayers(
        grid,
        occupancy.astype(np.float32),
        observed,
        np.where(observed, terrain, 0).astype(np.uint8),
        np.where(observed, tconf, 0.0).astype(np.float32),
        nav_out,
        navc_out,
        rule.astype(np.int16),
        tuple(rule_names),
    )


# --- the merge --------------------------------------------------------------------------


def _normalise_classes(m: LabelledMap, index: int) -> LabelledMap:
    """Maps may carry the class names their codes refer to (``provenance["object_classes"]``,
    ``provenance["terrain_classes"]``); translate those codes to ours by name or refuse."""
    prov = m.provenance
    lms, layers = m.landmarks, m.layers
    names = prov.get("object_classes")
    if names is not None and list(names) != list(OBJECT_CLASSES[: len(names)]):
        unknown = [n for n in names if n not in OBJECT_CLASSES]
        if unknown:
            raise MappingError(
                f"map {index}: object class {unknown[0]!r} is not in this semslam's class table"
            )
        lut = np.array([OBJECT_CLASSES.index(n) for n in names], np.int64)
        if lms.cls.size and int(lms.cls.max()) >= lut.size:
            raise MappingError(f"map {index}: landmark class code beyond its own class table")
        lms = MapLandmarks(
            lms.ids,
            lms.kind,
            lut[lms.cls.astype(np.int64)],
            lms.xy,
            lms.xy2,
            lms.radius,
            lms.covariance,
            lms.descriptor,
            lms.has_descriptor,
        )
    tnames = prov.get("terrain_classes")
    ours = [c.name for c in TERRAIN_CLASSES]
    if tnames is not None and list(tnames) != ours[: len(tnames)]:
        unknown = [n for n in tnames if n not in ours]
        if unknown:
            raise MappingError(
                f"map {index}: terrain class {unknown[0]!r} is not in this semslam's class table"
            )
        tl = np.arange(256, dtype=np.int64)
        tl[: len(tnames)] = [ours.index(n) for n in tnames]
        layers = SemanticLayers(
            layers.grid,
            layers.occupancy,
            layers.observed,
            tl[layers.terrain.astype(np.int64)].astype(np.uint8),
            layers.terrain_confidence,
            layers.navigable,
            layers.navigable_confidence,
            layers.rule,
            layers.rule_names,
        )
    if lms is m.landmarks and layers is m.layers:
        return m
    return LabelledMap(layers, lms, m.trajectory, m.pose_graph, m.frame, m.provenance)


def _camera_only(m: LabelledMap) -> bool:
    """A map built from aerial (camera + altimeter) runs only: its scale is uncertain."""
    entries = m.provenance.get("inputs") or []
    plats = [e.get("platform") for e in entries if isinstance(e, dict)]
    return bool(plats) and all(p == "aerial" for p in plats)


def _evidence(al: Alignment, cfg: MergeConfig) -> float:
    """Matched landmarks, plus agreeing structure points at ``structure_per_match`` each."""
    return al.matches.shape[0] + al.structure_matches / cfg.structure_per_match


def merge_maps(maps: Sequence[LabelledMap], config: MergeConfig | None = None) -> LabelledMap:
    """Align and merge ``maps`` (any number >= 1) into the frame of ``maps[0]``.

    Raises :class:`MappingError` when a map cannot be aligned consistently to the others.
    """
    cfg = config or MergeConfig()
    if len(maps) == 0:
        raise MappingError("merge needs at least one map")
    ms = [_normalise_classes(m, i) for i, m in enumerate(maps)]
    transforms: list[Pose2 | None] = [Pose2.identity()] + [None] * (len(ms) - 1)
    scales = [1.0] * len(ms)
    scale_free = [_camera_only(m) for m in ms]
    stats: list[dict[str, Any]] = [{"matched_landmarks": 0, "rms": 0.0}] + [{} for _ in ms[1:]]
    merged_lms = ms[0].landmarks
    # obstacle outlines of each map, and of the growing merge in its frame
    structures = [structure_points(m, cfg) for m in ms]
    # lidar free space of each map; the reference's is in the merged frame
    frees = [free_space(m, cfg) if cfg.use_free_space else None for m in ms]
    merged_structure = structures[0].points
    # the merged outline's parts (a map's outline, its rotation into the merged frame),
    # whose normals are computed only if an alignment rests on the outlines
    parts: list[tuple[Structure, float]] = [(structures[0], 0.0)]

    def merged_normals() -> FloatArray:
        out = []
        for st, rot in parts:
            c, sn = math.cos(rot), math.sin(rot)
            out.append(st.normals @ np.array([[c, -sn], [sn, c]]).T)
        return np.concatenate(out).reshape(-1, 2)

    errors: dict[int, str] = {}
    pending = list(range(1, len(ms)))
    while pending:
        best: tuple[int, Alignment] | None = None
        for i in pending:
            try:
                # a camera-only map joining a map with lidar in it: fit its scale
                al = align_maps(
                    merged_lms,
                    ms[i].landmarks,
                    cfg,
                    scale_free[i] and not scale_free[0],
                    (merged_structure, structures[i]) if cfg.use_structure else None,
                    (frees[0], frees[i]),
                    merged_normals,
                )
            except MappingError as err:
                errors[i] = str(err)
                continue
            if best is None or _evidence(al, cfg) > _evidence(best[1], cfg):
                best = (i, al)
        if best is None:
            detail = "; ".join(f"map {i}: {errors[i]}" for i in pending)
            raise MappingError(f"cannot merge: {detail}")
        i, al = best
        transforms[i] = al.target_from_source
        scales[i] = al.scale
        merged_lms, matched = _fuse_landmarks(
            merged_lms, transform_landmarks(ms[i].landmarks, al.target_from_source, al.scale), cfg
        )
        merged_structure = np.concatenate(
            [
                merged_structure,
                al.target_from_source.transform_points(al.scale * structures[i].points),
            ]
        )
        parts.append((structures[i], al.target_from_source.theta))
        stats[i] = {
            "matched_landmarks": int(al.matches.shape[0]),
            "matched_structure_points": al.structure_matches,
            "aligned_on_free_space": al.free_space,
            "fused_landmarks": matched,
            "rms": al.rms,
            "hypotheses": al.hypotheses,
            "runner_up_inliers": al.runner_up_inliers,
            "scale": al.scale,
        }
        if al.scale_note:
            stats[i]["scale_note"] = al.scale_note
        if al.structure_matches and not al.free_space:
            stats[i]["outline_offset_m"] = al.outline_offset
        pending.remove(i)
    Ts = [t for t in transforms if t is not None]
    res = cfg.resolution or min(m.grid.resolution for m in ms)
    grid = _merged_grid(ms, Ts, res, scales)
    layers = _fuse_layers(ms, Ts, grid, scales)
    merged_lms = MapLandmarks(
        np.arange(len(merged_lms), dtype=np.int64),
        merged_lms.kind,
        merged_lms.cls,
        merged_lms.xy,
        merged_lms.xy2,
        merged_lms.radius,
        merged_lms.covariance,
        merged_lms.descriptor,
        merged_lms.has_descriptor,
    )
    # pose graph: the union of every input's graph in the merged frame
    poses, edges, meas, info = [], [], [], []
    offset = 0
    for m, T, k in zip(ms, Ts, scales, strict=True):
        pg = m.pose_graph
        # a similarity scales every translation (poses, measurements; information by 1/k^2)
        sv = np.array([k, k, 1.0])
        if pg.poses.shape[0]:
            poses.append(compose_poses(T.as_array(), pg.poses * sv))
        edges.append(pg.edges + offset)
        meas.append(pg.measurements * sv)
        info.append(pg.information / np.outer(sv, sv)[None])
        offset += pg.poses.shape[0]
    graph = PoseGraph(
        np.concatenate(poses) if poses else np.zeros((0, 3)),
        np.concatenate(edges),
        np.concatenate(meas),
        np.concatenate(info),
    )
    t0 = ms[0].trajectory
    inputs: list[dict[str, Any]] = []
    for k, (m, T) in enumerate(zip(ms, Ts, strict=True)):
        sub = m.provenance.get("inputs") or [{"robot": "unknown", "run": None}]
        for entry in sub:
            e = dict(entry)
            prior = Pose2.from_array(e.get("merged_from_input", [0.0, 0.0, 0.0]))
            prior_scale = float(e.get("scale", 1.0))
            # T(s (P(s_p x))) = (T R_P, T(s t_P)), scale s s_p
            moved = T.transform_points(scales[k] * np.array([[prior.x, prior.y]]))[0]
            tot = Pose2(float(moved[0]), float(moved[1]), float(wrap_angle(T.theta + prior.theta)))
            e.update(stats[k])
            e["merged_from_input"] = [tot.x, tot.y, tot.theta]
            e["scale"] = scales[k] * prior_scale
            e["input_index"] = k
            inputs.append(e)
    provenance = {
        "inputs": inputs,
        "merge": {
            "reference_input": 0,
            "frame": ms[0].frame,
            "label_rule": "confidence-weighted vote; nav ties -> not navigable; "
            "confidence = noisy-OR of supporters x winner weight share; for a platform, "
            "other robots' viewpoint-bound decisions (obstacle footprints, unknown or "
            "unseen heights) do not vote where a robot of that platform decided",
            "landmark_rule": "information-weighted mean; class and radius from the lower-covariance input",
            "trajectory": "the reference input's; every input's pose graph is in pose_graph",
        },
    }
    return LabelledMap(layers, merged_lms, t0, graph, ms[0].frame, provenance)


__all__ = [
    "Alignment",
    "FreeSpace",
    "MergeConfig",
    "OutlineFit",
    "Structure",
    "align_maps",
    "features",
    "fit_with_outlines",
    "free_space",
    "merge_maps",
    "outward_normals",
    "structure_points",
    "transform_landmarks",
]
