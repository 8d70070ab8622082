"""Per-cell evidence fusion: occupancy, landmark geometry and image cues -> ``CellCues``.

- lidar geometry: P(occupied) and the touched cells from the occupancy grid;
- landmarks (cylinders and walls of a ``MapLandmarks``): rasterised into the obstacle
  layer, with exact centre-to-surface distances near them and their heights if known;
- image cues (``ImageCues``: world points with per-class likelihoods, from the ground
  camera projected to the ground plane or from aerial imagery): per-cell sums of
  weighted log-likelihoods, turned into class probabilities (uniform without evidence);
- the airspace a downward camera saw free (:func:`airspace_seen_free`): for each cell and
  height of a band, how many views had a ray pass through that point on its way to a
  surface below it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from mapping.config import LayersConfig
from mapping.errors import MappingError
from mapping.layers.occupancy import OccupancyGrid
from semslam.core.classes import TERRAIN_CLASSES, class_code, object_code
from semslam.core.cues import (
    DISTANCE_TO_OBSTACLE,
    N_CLASSES,
    OBSERVED,
    OBSTACLE_HEIGHT,
    P_OCCUPIED,
    SLOPE,
    STEP,
    TERRAIN_EVIDENCE,
    CellCues,
    ImageCues,
)
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import MapLandmarks
from semslam.core.observations import LandmarkKind
from semslam.core.records import CameraModel
from semslam.core.types import FloatArray

#: P(occupied) given to cells inside landmark footprints
LANDMARK_P_OCCUPIED = 0.95
#: image points stand for at most this radius (m) of ground when spread over cells
MAX_SPLAT_RADIUS = 0.3
#: footprint radius (m) up to which an image point keeps its full weight
FOOTPRINT_REFERENCE = 0.05
#: landmark footprints count as observed within this distance (m) of lidar-touched cells
LANDMARK_OBSERVED_REACH = 1.0
#: an occupied cell within this distance (m) of a landmark surface is that landmark's
#: return: its clearance comes from the exact landmark geometry, not the cell centre
LANDMARK_EXPLAINS = 0.1
#: terrain patches smaller than this (m^2) take the class of their surroundings
TERRAIN_MIN_REGION = 1.0
#: ... unless their mean top class probability reaches this (a small region seen clearly)
DESPECKLE_CONFIDENCE = 0.85
#: std (m) of the spatial pooling of the class posteriors (pool_terrain)
TERRAIN_POOLING = 0.0
#: scale of the fused class log-odds (calibrate_terrain), fitted on held-out runs
TERRAIN_CALIBRATION = 48.0
#: terrain_continuity: a lag needs this many pairs of seen cells to be measured
CONTINUITY_MIN_PAIRS = 200
#: airspace_seen_free: a ray sees a point free only when the surface it ends on lies at
#: least this far (m) below the point (the motion stereo's heights are good to a few
#: centimetres; a flat roof or a canopy drawn as a disc is no thicker than that, so the
#: band's heights are sampled no farther apart than this, see the function)
AIRSPACE_MARGIN = 1.0
_TREE = object_code("tree")
_UNKNOWN = class_code("unknown")


def visible(
    grid: GridSpec, occupied: NDArray[np.bool_], origin: FloatArray, xy: FloatArray
) -> NDArray[np.bool_]:
    """For each segment ``origin[i] -> xy[i]``: no occupied cell strictly between its ends
    (sampled every half cell; the end cells themselves do not count)."""
    n = xy.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    d = xy - origin
    length = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * grid.resolution
    k = int(np.ceil(length.max() / step)) + 1
    ok = np.ones(n, bool)
    # chunk the (points, samples) lattice to bound memory
    chunk = max(1, 2_000_000 // k)
    ts = np.arange(1, k) * step
    for a in range(0, n, chunk):
        sl = slice(a, min(n, a + chunk))
        L = length[sl]
        u = d[sl] / np.maximum(L, 1e-12)[:, None]
        px = origin[sl, 0:1] + u[:, 0:1] * ts[None, :]
        py = origin[sl, 1:2] + u[:, 1:2] * ts[None, :]
        col = np.floor((px - grid.origin_x) / grid.resolution).astype(np.int64)
        row = np.floor((py - grid.origin_y) / grid.resolution).astype(np.int64)
        inside = (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
        inside &= ts[None, :] < (L[:, None] - grid.resolution)
        hit = np.zeros(row.shape, bool)
        hit[inside] = occupied[row[inside], col[inside]]
        ok[sl] = ~hit.any(axis=1)
    return ok


def airspace_seen_free(
    grid: GridSpec,
    model: CameraModel,
    poses: FloatArray,
    altitudes: FloatArray,
    surfaces: Sequence[NDArray[np.floating[Any]]],
    heights: FloatArray,
    scale: int,
    margin: float = AIRSPACE_MARGIN,
) -> NDArray[np.int32]:
    """How many views of a downward camera saw each point of a band of airspace free:
    ``(len(heights), rows, cols)`` counts over ``grid`` at each of ``heights`` (m above
    the ground).

    Seeing the ground at a cell says nothing of the column above it: the column at
    height ``z`` is seen free only by a ray that passes through ``(cell, z)`` and goes on
    to a surface farther along, lower than ``z``. View ``k`` is the camera at
    ``poses[k]`` (world_from_robot ``(x, y, yaw)``) ``altitudes[k]`` above the ground
    looking through ``model``; ``surfaces[k]`` is the height above the ground of what
    each pixel shows (NaN: not known, which sees nothing free), on a grid ``scale``
    times coarser than the image (block ``(i, j)`` holds the full-resolution pixels
    ``[scale j, scale (j + 1)) x [scale i, scale (i + 1))``). A cell centre at height
    ``z`` is seen free in view ``k`` when it projects into the image and the surface of
    its pixel lies at least ``margin`` below ``z``. A thin surface (a flat roof, a canopy
    drawn as a disc) at height ``h`` over a cell is caught by any sample height within
    ``margin`` above ``h``: the rays through those points end on it.
    """
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    altitudes = np.asarray(altitudes, np.float64).reshape(-1)
    hs = np.asarray(heights, np.float64).reshape(-1)
    if altitudes.shape[0] != poses.shape[0] or len(surfaces) != poses.shape[0]:
        raise MappingError(
            f"airspace: {poses.shape[0]} poses, {altitudes.shape[0]} altitudes and "
            f"{len(surfaces)} surfaces: one of each per view"
        )
    if scale < 1:
        raise MappingError(f"airspace: scale must be >= 1, got {scale}")
    out = np.zeros((hs.size, grid.rows, grid.cols), np.int32)
    rot = np.asarray(model.robot_from_camera, np.float64)
    cam_r, cam_t = rot[:3, :3].T, rot[:3, 3]
    res = grid.resolution
    # the horizontal reach of the image per metre of depth (its corners, any yaw)
    corners = np.array([[0.0, 0.0], [model.width, 0.0], [0.0, model.height]])
    corners = np.vstack([corners, [[model.width, model.height]]])
    rays = np.column_stack(
        [(corners[:, 0] - model.cx) / model.fx, (corners[:, 1] - model.cy) / model.fy]
    )
    reach = float(np.max(np.hypot(rays[:, 0], rays[:, 1])))
    for (x, y, th), alt, surface in zip(poses, altitudes, surfaces, strict=True):
        surf = np.asarray(surface, np.float64)
        rows_px, cols_px = surf.shape
        c, s = math.cos(th), math.sin(th)
        for j, z in enumerate(hs.tolist()):
            depth = alt + cam_t[2] - z
            if depth <= 0.0:
                continue
            r = depth * reach
            win = _window(grid, np.array([x - r, y - r]), np.array([x + r, y + r]))
            if win is None:
                continue
            wr, wc = win
            dx = grid.origin_x + (np.arange(wc.start, wc.stop) + 0.5) * res - x
            dy = grid.origin_y + (np.arange(wr.start, wr.stop) + 0.5) * res - y
            fwd = c * dx[None, :] + s * dy[:, None]
            left = -s * dx[None, :] + c * dy[:, None]
            # the point in the camera frame: R^T (p_robot - t), p_robot = (fwd, left, z - alt)
            p0, p1, p2 = fwd - cam_t[0], left - cam_t[1], (z - alt) - cam_t[2]
            xc = cam_r[0, 0] * p0 + cam_r[0, 1] * p1 + cam_r[0, 2] * p2
            yc = cam_r[1, 0] * p0 + cam_r[1, 1] * p1 + cam_r[1, 2] * p2
            zc = cam_r[2, 0] * p0 + cam_r[2, 1] * p1 + cam_r[2, 2] * p2
            with np.errstate(divide="ignore", invalid="ignore"):
                u = model.fx * xc / zc + model.cx
                v = model.fy * yc / zc + model.cy
            # OpenCV's convention: pixel i's centre is at i, so it covers [i - 0.5, i + 0.5)
            u, v = u + 0.5, v + 0.5
            ok = (zc > 0) & (u >= 0) & (u < model.width) & (v >= 0) & (v < model.height)
            ii = np.clip(np.floor(v / scale), 0, rows_px - 1).astype(np.int64)
            jj = np.clip(np.floor(u / scale), 0, cols_px - 1).astype(np.int64)
            below = np.zeros(ok.shape, bool)
            with np.errstate(invalid="ignore"):
                below[ok] = surf[ii[ok], jj[ok]] <= z - margin
            out[j, wr, wc] += below
    return out


def fuse_image_cues(
    grid: GridSpec,
    image_cues: Sequence[ImageCues],
    smoothing: float = 0.0,
    occupied: NDArray[np.bool_] | None = None,
    footprint_weighting: bool = True,
    support: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``(terrain_probability (C, rows, cols), evidence (rows, cols))`` from image cues.

    Each point adds ``weight * log(likelihood / sum(likelihood))`` to its cell (points
    outside ``grid`` are dropped); a cell's probabilities are the softmax of its sum, or
    uniform where no point fell. A point with a ``radius`` counts in every cell within it
    (a patch's footprint). With ``smoothing`` (m) > 0 the per-cell sums are first
    pooled with a Gaussian of that std over the cells that have evidence. Given an
    ``occupied`` raster, points with an ``origin`` hidden behind an occupied cell are
    dropped. With ``footprint_weighting``, a point with a ``radius`` r weighs
    ``min(1, (FOOTPRINT_REFERENCE / r)^2)`` times its weight: a far patch covering many
    cells says less about each of them than a near one (class boundaries come out
    sharper: plaza camera-cell mIoU 0.80 -> 0.82 over 3 seeds). Given a ``support``
    raster, only its cells take evidence: points whose cell lies outside it are dropped
    and footprints do not spread beyond it (:func:`build_cues` with
    ``image_within_lidar``).
    """
    size = grid.rows * grid.cols
    acc = np.zeros((N_CLASSES, size), np.float64)
    ev = np.zeros(size, np.float64)
    for ic in image_cues:
        if len(ic) == 0:
            continue
        cells = grid.world_to_cell(ic.xy)
        inside = grid.contains(cells)
        if occupied is not None and ic.origin.shape[0] == len(ic):
            inside &= visible(grid, occupied, ic.origin, ic.xy)
        if support is not None:
            rc = cells[inside]
            inside[np.flatnonzero(inside)[~support[rc[:, 0], rc[:, 1]]]] = False
        if not inside.any():
            continue
        flat = cells[inside, 0] * grid.cols + cells[inside, 1]
        lik = ic.likelihood[inside].astype(np.float64)
        lik = lik / np.maximum(lik.sum(axis=1, keepdims=True), 1e-12)
        w = ic.weight[inside]
        if footprint_weighting and ic.radius.shape[0] == len(ic):
            # a patch is one look at the mix of ground in its footprint: its evidence
            # about any one cell is diluted by the area it covers
            w = w * np.minimum(
                1.0, (FOOTPRINT_REFERENCE / np.maximum(ic.radius[inside], 1e-9)) ** 2
            )
        logl = np.log(lik + 1e-6) * w[:, None]
        if ic.radius.shape[0] == len(ic):
            flat, pick = _splat(grid, cells[inside], ic.radius[inside], occupied)
            logl, w = logl[pick], w[pick]
        if support is not None:
            keep = support.ravel()[flat]
            flat, logl, w = flat[keep], logl[keep], w[keep]
        # per cell, this cue's sum (its points in order) added to the total: the same sums
        # as a whole-grid bincount per cue, over the cells it touched only
        cells_hit, at = np.unique(flat, return_inverse=True)
        for k in range(N_CLASSES):
            acc[k, cells_hit] += np.bincount(at, weights=logl[:, k], minlength=cells_hit.size)
        ev[cells_hit] += np.bincount(at, weights=w, minlength=cells_hit.size)
    has = ev > 0
    if smoothing > 0 and has.any():
        sig = smoothing / grid.resolution
        acc = np.stack(
            [ndimage.gaussian_filter(a.reshape(grid.shape), sig, truncate=2.5).ravel() for a in acc]
        )
        acc[:, ~has] = 0.0
    prob = np.full((N_CLASSES, size), 1.0 / N_CLASSES, np.float32)
    if has.any():
        a = acc[:, has]
        a -= a.max(axis=0, keepdims=True)
        e = np.exp(a)
        prob[:, has] = (e / e.sum(axis=0, keepdims=True)).astype(np.float32)
    return prob.reshape(N_CLASSES, *grid.shape), ev.reshape(grid.shape).astype(np.float32)


def _splat(
    grid: GridSpec,
    cells: NDArray[np.integer[Any]],
    radius: FloatArray,
    occupied: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Flat cell indices within ``radius`` (m, capped at MAX_SPLAT_RADIUS) of each point's
    cell, and for each the index of its point (every point keeps at least its own cell).
    Given ``occupied``, a cell is left out when the straight line from the point's cell to
    it starts in or passes through an occupied cell (a patch at the foot of a wall does not spread to
    the ground behind it)."""
    res = grid.resolution
    r = np.minimum(radius, MAX_SPLAT_RADIUS) / res
    k = int(np.ceil(r.max())) if r.size else 0
    if k == 0:
        return cells[:, 0] * grid.cols + cells[:, 1], np.arange(cells.shape[0])
    dr, dc = np.mgrid[-k : k + 1, -k : k + 1]
    dr, dc = dr.ravel(), dc.ravel()
    dist = np.hypot(dr, dc)
    order = np.argsort(dist, kind="stable")
    dr, dc, dist = dr[order], dc[order], dist[order]
    # offsets sorted by distance: point i takes the first n_i of them
    n = np.searchsorted(dist, np.maximum(r, 0.0), side="right")
    pick = np.repeat(np.arange(cells.shape[0]), n)
    start = np.cumsum(n) - n
    j = np.arange(pick.shape[0]) - np.repeat(start, n)
    rr = cells[pick, 0] + dr[j]
    cc = cells[pick, 1] + dc[j]
    ok = (rr >= 0) & (rr < grid.rows) & (cc >= 0) & (cc < grid.cols)
    if occupied is not None and occupied.any():
        r0, c0 = cells[pick, 0], cells[pick, 1]
        for f in (0.0, 0.5, 1.0):
            sr = np.clip(np.rint(r0 + f * dr[j]).astype(np.int64), 0, grid.rows - 1)
            sc = np.clip(np.rint(c0 + f * dc[j]).astype(np.int64), 0, grid.cols - 1)
            ok &= ~occupied[sr, sc] | (dist[j] == 0)
    return (rr * grid.cols + cc)[ok], pick[ok]


def terrain_continuity(
    prob: NDArray[np.float32],
    seen: NDArray[np.bool_],
    resolution: float,
    distance: float,
    min_pairs: int = CONTINUITY_MIN_PAIRS,
) -> tuple[FloatArray, FloatArray]:
    """How far terrain classes carry, measured on the map itself: for lags of 1 ..
    ``distance / resolution`` cells along rows and columns, the fraction of pairs of
    ``seen`` cells that lag apart whose most probable classes agree. Returns ``(lags m,
    P(same class))``, non-increasing; a lag with fewer than ``min_pairs`` pairs takes the
    value of the lag before it (1.0 before the first). This is the chance that a cell
    the camera did not see has the class of a seen cell that far away (plaza: 0.76 at
    1 m, 0.52 at 2 m; park: 0.94, 0.87; from the truth rasters)."""
    k_max = max(1, math.ceil(distance / resolution))
    am = np.where(seen, prob.argmax(axis=0), -1)
    rows, cols = np.nonzero(seen)
    if rows.size:
        am = am[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    lags = np.arange(1, k_max + 1)
    same = np.ones(lags.shape[0])
    last = 1.0
    for i, k in enumerate(lags):
        agree = total = 0
        for a, b in ((am[:, :-k], am[:, k:]), (am[:-k], am[k:])):
            if a.size == 0:
                continue
            both = (a >= 0) & (b >= 0)
            total += int(both.sum())
            agree += int((both & (a == b)).sum())
        if total >= min_pairs:
            last = min(last, agree / total)
        same[i] = last
    return lags * resolution, same


def fill_terrain(
    prob: NDArray[np.float32],
    evidence: NDArray[np.float32],
    observed: NDArray[np.bool_],
    resolution: float,
    distance: float,
    fill_evidence: float,
    free: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Observed cells without image evidence take the class probabilities of the nearest
    ``free`` cell with evidence within ``distance`` (m), with ``fill_evidence`` as their
    evidence (terrain is piecewise constant; camera samples are sparse), and
    ``continuity``: for each filled cell the map's own chance that a cell that far from
    the seen one has its class (:func:`terrain_continuity`, over the same seen free
    cells), NaN elsewhere (:func:`discount_fill`). Only free cells are sources: the
    camera evidence on a wall's returns is the wall's (campus: "building" filled into
    the free cells beside facades, a class at IoU 0 on every seed)."""
    has = evidence > 0
    need = observed & ~has
    source = has if free is None else has & free
    none = np.full(evidence.shape, np.nan, np.float32)
    if not source.any() or not need.any():
        return prob, evidence, none
    d, (ri, ci) = ndimage.distance_transform_edt(~source, return_indices=True)
    fill = need & (d * resolution <= distance)
    if not fill.any():
        return prob, evidence, none
    lag, same = terrain_continuity(prob, source, resolution, distance)
    prob = prob.copy()
    evidence = evidence.copy()
    rr, cc = np.nonzero(fill)
    prob[:, rr, cc] = prob[:, ri[rr, cc], ci[rr, cc]]
    evidence[rr, cc] = fill_evidence
    continuity = np.full(evidence.shape, np.nan, np.float32)
    continuity[rr, cc] = np.interp(
        d[rr, cc] * resolution, np.concatenate([[0.0], lag]), np.concatenate([[1.0], same])
    )
    return prob, evidence, continuity


def discount_fill(
    prob: NDArray[np.float32], continuity: NDArray[np.float32], seen: NDArray[np.bool_]
) -> NDArray[np.float32]:
    """Filled cells (finite ``continuity`` s, from :func:`fill_terrain`) keep the class the
    fill gave them (the nearest seen cell's most probable class) at probability s, the
    map's own chance that a class carries that far; the rest is spread evenly over the
    other classes the camera saw on the map (the ``seen`` cells' most probable classes),
    so the class stays the neighbour's (s is never below 1 / classes seen). (Mixing the
    neighbour's posterior instead flipped 86 % of the plaza's filled cells: the nearest
    seen cell is the edge of a far patch's footprint, with a nearly uniform posterior.)"""
    rr, cc = np.nonzero(np.isfinite(continuity))
    if rr.size == 0:
        return prob
    seen_classes = np.bincount(prob[:, seen].argmax(axis=0), minlength=prob.shape[0]) > 0
    seen_classes[_UNKNOWN] = False
    top = prob[:, rr, cc].argmax(axis=0)
    other = np.repeat(seen_classes[:, None].astype(np.float32), top.shape[0], axis=1)
    other[top, np.arange(top.shape[0])] = 0.0
    # one class seen: nothing else to spread over, the rest stays unknown
    other[_UNKNOWN, other.sum(axis=0) <= 0] = 1.0
    other /= other.sum(axis=0, keepdims=True)
    s = continuity[rr, cc]
    k = int(seen_classes.sum())
    if k >= 2:
        # never below chance: k classes seen, a guess is right one time in k (ties go to
        # the neighbour's class)
        s = np.maximum(s, np.float32(1.0 / k + 1e-3))
    other *= 1.0 - s[None, :]
    other[top, np.arange(top.shape[0])] = s
    out = prob.copy()
    out[:, rr, cc] = other
    return out


def calibrate_terrain(
    prob: NDArray[np.float32], has: NDArray[np.bool_], scale: float
) -> NDArray[np.float32]:
    """The class posteriors of the ``has`` cells with their log-odds scaled by ``scale``
    (``softmax(scale * sum of weighted log-likelihoods)``): the fusion's weights set the
    relative say of near and far patches, not the absolute confidence, which is fitted
    on held-out simulator runs (:data:`TERRAIN_CALIBRATION`). The most probable class
    does not change."""
    if scale == 1.0 or not has.any():
        return prob
    logp = np.log(np.maximum(prob[:, has], 1e-30)) * scale
    logp -= logp.max(axis=0, keepdims=True)
    e = np.exp(logp)
    out = prob.copy()
    out[:, has] = (e / e.sum(axis=0, keepdims=True)).astype(np.float32)
    return out


def despeckle_terrain(
    prob: NDArray[np.float32],
    evidence: NDArray[np.float32],
    resolution: float,
    min_area: float,
    max_confidence: float = DESPECKLE_CONFIDENCE,
) -> NDArray[np.float32]:
    """Terrain is piecewise constant over metres: an 8-connected patch of cells (with
    evidence) of one most probable class that covers less than ``min_area`` (m^2) and
    whose mean top probability is below ``max_confidence`` is a misread, not a region;
    its cells take the class probabilities of the nearest cell with evidence outside
    such patches. (The strict mIoU counts a dozen misread cells of a class absent from
    the truth as a whole class at IoU 0. On the simulator runs every such patch was
    wrong, with a median top probability of 0.67-0.76; the toy world's genuine small
    obstacle regions are seen at 0.87-0.93.)"""
    has = evidence > 0
    if min_area <= 0 or not has.any():
        return prob
    rows, cols = np.nonzero(has)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    sub_has = has[r0:r1, c0:c1]
    sub = prob[:, r0:r1, c0:c1]
    am = np.where(sub_has, sub.argmax(axis=0), -1)
    mx = sub.max(axis=0)
    min_cells = min_area / resolution**2
    small = np.zeros(sub_has.shape, bool)
    eight = np.ones((3, 3), bool)
    for code in np.unique(am[sub_has]):
        lab, n = ndimage.label(am == code, structure=eight)
        if n == 0:
            continue
        size = np.bincount(lab.ravel(), minlength=n + 1)
        # a small patch seen with confidence is a small region, not a misread
        conf = np.bincount(lab.ravel(), weights=mx.ravel(), minlength=n + 1) / np.maximum(size, 1)
        tiny = (size < min_cells) & (conf < max_confidence)
        tiny[0] = False
        small |= tiny[lab]
    keep = sub_has & ~small
    if not small.any() or not keep.any():
        return prob
    _, (ri, ci) = ndimage.distance_transform_edt(~keep, return_indices=True)
    out = prob.copy()
    rr, cc = np.nonzero(small)
    out[:, rr + r0, cc + c0] = prob[:, ri[rr, cc] + r0, ci[rr, cc] + c0]
    return out


def pool_terrain(
    prob: NDArray[np.float32],
    evidence: NDArray[np.float32],
    resolution: float,
    sigma: float,
    floor: float = -8.0,
) -> NDArray[np.float32]:
    """Spatial regularisation of the class posteriors of the cells with evidence: their
    log-probabilities (clipped at ``floor``, so no single over-confident cell dominates)
    averaged with a Gaussian of ``sigma`` (m) over the neighbouring cells with evidence,
    weighted by ``min(evidence, 1)``. Terrain is piecewise constant over metres; what
    this removes is speckle (a few cells of a class that a patch got wrong, which the
    strict mIoU counts as a whole wrong class) and ragged fill boundaries."""
    has = evidence > 0
    if sigma <= 0 or not has.any():
        return prob
    w = np.where(has, np.minimum(evidence, 1.0), 0.0).astype(np.float32)
    sig = sigma / resolution
    den = ndimage.gaussian_filter(w, sig, truncate=2.5)
    logp = np.maximum(np.log(np.maximum(prob, 1e-12)), floor) * w[None]
    num = np.stack([ndimage.gaussian_filter(a, sig, truncate=2.5) for a in logp])
    z = num[:, has] / np.maximum(den[has], 1e-9)[None]
    z -= z.max(axis=0, keepdims=True)
    e = np.exp(z)
    out = prob.copy()
    out[:, has] = (e / e.sum(axis=0, keepdims=True)).astype(np.float32)
    return out


def _segment_distance(px: FloatArray, py: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    d = b - a
    L2 = float(d @ d)
    if L2 == 0.0:
        return np.hypot(px - a[0], py - a[1])
    t = np.clip(((px - a[0]) * d[0] + (py - a[1]) * d[1]) / L2, 0.0, 1.0)
    return np.hypot(px - (a[0] + t * d[0]), py - (a[1] + t * d[1]))


def _window(grid: GridSpec, lo: FloatArray, hi: FloatArray) -> tuple[slice, slice] | None:
    res = grid.resolution
    big = float(grid.rows + grid.cols) * res
    lo = np.maximum(lo, [grid.origin_x - big, grid.origin_y - big])
    hi = np.minimum(hi, [grid.origin_x + big, grid.origin_y + big])
    c0 = max(0, math.floor((lo[0] - grid.origin_x) / res))
    c1 = min(grid.cols, math.ceil((hi[0] - grid.origin_x) / res) + 1)
    r0 = max(0, math.floor((lo[1] - grid.origin_y) / res))
    r1 = min(grid.rows, math.ceil((hi[1] - grid.origin_y) / res) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    return slice(r0, r1), slice(c0, c1)


def obstacle_distance(
    grid: GridSpec,
    circles: ArrayLike = (),
    segments: ArrayLike = (),
    thickness: float = 0.0,
    reach: float = 2.0,
    base: NDArray[np.float32] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Exact distance (m) from each cell centre to the nearest circle ``(x, y, r)`` rows
    or segment ``(x1, y1, x2, y2)`` rows (``thickness`` wide), within ``reach`` of each
    shape (``base``, default ``inf``, elsewhere), and the mask of cells whose centre lies
    inside a shape. Distances inside a shape are 0."""
    dist = np.full(grid.shape, np.inf, np.float32) if base is None else np.array(base, np.float32)
    inside = np.zeros(grid.shape, bool)
    circ = np.asarray(circles, np.float64).reshape(-1, 3)
    segs = np.asarray(segments, np.float64).reshape(-1, 4)
    res = grid.resolution
    for x, y, r in circ:
        win = _window(
            grid, np.array([x - r - reach, y - r - reach]), np.array([x + r + reach, y + r + reach])
        )
        if win is None:
            continue
        rs, cs = win
        px = grid.origin_x + (np.arange(cs.start, cs.stop) + 0.5) * res
        py = grid.origin_y + (np.arange(rs.start, rs.stop) + 0.5) * res
        d = np.hypot(px[None, :] - x, py[:, None] - y) - r
        inside[rs, cs] |= d <= 0
        np.minimum(dist[rs, cs], np.maximum(d, 0.0).astype(np.float32), out=dist[rs, cs])
    half = 0.5 * thickness
    for x1, y1, x2, y2 in segs:
        lo = np.array([min(x1, x2), min(y1, y2)]) - half - reach
        hi = np.array([max(x1, x2), max(y1, y2)]) + half + reach
        win = _window(grid, lo, hi)
        if win is None:
            continue
        rs, cs = win
        px = grid.origin_x + (np.arange(cs.start, cs.stop) + 0.5) * res
        py = grid.origin_y + (np.arange(rs.start, rs.stop) + 0.5) * res
        PX, PY = np.meshgrid(px, py)
        d = _segment_distance(PX, PY, np.array([x1, y1]), np.array([x2, y2])) - half
        inside[rs, cs] |= d <= 0
        np.minimum(dist[rs, cs], np.maximum(d, 0.0).astype(np.float32), out=dist[rs, cs])
    return dist, inside


def _landmark_surface(
    grid: GridSpec, landmarks: MapLandmarks, i: int, wall_thickness: float, reach: float
) -> tuple[tuple[slice, slice], FloatArray, NDArray[np.bool_]] | None:
    """For landmark ``i`` (a cylinder or a wall line), the grid window within ``reach`` of
    it, the distance (m) from each window cell centre to its surface (0 inside; a wall is
    its line) and the footprint mask (cylinder disc; wall line ``wall_thickness`` wide).
    None for other kinds or outside the grid."""
    kind = int(landmarks.kind[i])
    a = np.asarray(landmarks.xy[i], np.float64)
    if kind == LandmarkKind.CYLINDER:
        r = float(landmarks.radius[i])
        win = _window(grid, a - r - reach, a + r + reach)
    elif kind == LandmarkKind.LINE:
        b = np.asarray(landmarks.xy2[i], np.float64)
        half = 0.5 * wall_thickness
        win = _window(grid, np.minimum(a, b) - half - reach, np.maximum(a, b) + half + reach)
    else:
        return None
    if win is None:
        return None
    rs, cs = win
    res = grid.resolution
    px = grid.origin_x + (np.arange(cs.start, cs.stop) + 0.5) * res
    py = grid.origin_y + (np.arange(rs.start, rs.stop) + 0.5) * res
    PX, PY = np.meshgrid(px, py)
    if kind == LandmarkKind.CYLINDER:
        d = np.hypot(PX - a[0], PY - a[1]) - r
        inside = d <= 0
    else:
        d = _segment_distance(PX, PY, a, b)
        inside = d <= half
    return win, np.maximum(d, 0.0).astype(np.float32), inside


def _edt_distance(obstacle: NDArray[np.bool_], res: float) -> NDArray[np.float32]:
    if not obstacle.any():
        return np.full(obstacle.shape, np.inf, np.float32)
    return (ndimage.distance_transform_edt(~obstacle) * res).astype(np.float32)


def _near(mask: NDArray[np.bool_], res: float, reach: float) -> NDArray[np.bool_]:
    """Cells within ``reach`` (m) of a True cell of ``mask``."""
    if not mask.any():
        return np.zeros(mask.shape, bool)
    return np.asarray(ndimage.distance_transform_edt(~mask) * res <= reach)


def build_cues(
    occupancy: OccupancyGrid,
    config: LayersConfig | None = None,
    image_cues: Sequence[ImageCues] = (),
    landmarks: MapLandmarks | None = None,
    landmark_heights: ArrayLike | None = None,
    obstacle_height: ArrayLike | None = None,
    step: ArrayLike | None = None,
    slope: ArrayLike | None = None,
    terrain_pooling: float | None = None,
    terrain_min_region: float | None = None,
    image_within_lidar: bool = False,
) -> CellCues:
    """Fuse everything known about each cell of ``occupancy.grid`` into a ``CellCues``.

    ``distance_to_obstacle`` is the smaller of (a) the centre-to-centre distance to the
    nearest occupied cell that no landmark explains (none within
    :data:`LANDMARK_EXPLAINS` of it) minus ``config.obstacle_distance_margin`` and (b) the
    exact distance to the nearest landmark surface (cylinders: ``xy`` + ``radius``; walls:
    the line ``xy``-``xy2``, which is the measured surface; ``config.wall_thickness`` only
    widens the wall's footprint). A landmark footprint is an obstacle everywhere but
    counts as observed only within :data:`LANDMARK_OBSERVED_REACH` of lidar-touched cells. ``obstacle_height`` is the landmark's
    height inside its footprint (``landmark_heights``, one per landmark, NaN: unknown),
    0 on lidar-free cells and NaN elsewhere, unless given as a raster; around ``tree``
    cylinders it extends over a canopy of ``radius + config.canopy_margin`` (NaN when the
    tree's height is unknown, so that the aerial rules treat it as a possible no-fly zone).
    The fused (and filled) class posteriors are regularised by :func:`pool_terrain` with
    ``terrain_pooling`` (m; default :data:`TERRAIN_POOLING`, 0 disables), then patches
    smaller than ``terrain_min_region`` (m^2; default :data:`TERRAIN_MIN_REGION`, 0
    disables) take their surroundings' class (:func:`despeckle_terrain`).

    ``image_within_lidar``: the image cues come from a camera on the lidar's robot and
    lie within the lidar's reach of it (``semslam.layers_stage.within_lidar_reach``), so
    a cell the lidar never touched was hidden from it, and a ground camera's flat-ground
    projection there shows the face of whatever hid it, not ground: such cells take no
    image evidence (and so are not observed through it). On the pipeline maps they were
    4-35 cells per map, 0-10 % truly navigable except on one office run; on office seed
    2 they were 14 cells behind the outer wall, the only truth `obstacle` cells scored.
    """
    cfg = config or LayersConfig()
    grid = occupancy.grid
    res = grid.resolution
    p_occ = occupancy.p_occupied.copy()
    lidar_observed = occupancy.observed
    observed = lidar_observed.copy()
    occupied = observed & (p_occ > cfg.occupied_threshold)
    height = np.where(observed & ~occupied, 0.0, np.nan).astype(np.float32)
    # exact distance to the landmark surfaces (inf where there is none near)
    land = np.full(grid.shape, np.inf, np.float32)
    if landmarks is not None and len(landmarks):
        heights = (
            np.full(len(landmarks), np.nan)
            if landmark_heights is None
            else np.asarray(landmark_heights, np.float64).reshape(-1)
        )
        if heights.shape[0] != len(landmarks):
            raise MappingError(
                f"landmark_heights: expected {len(landmarks)} values, got {heights.shape[0]}"
            )
        near_seen = _near(lidar_observed, res, LANDMARK_OBSERVED_REACH)
        footprint = np.zeros(grid.shape, bool)
        for i in range(len(landmarks)):
            shape = _landmark_surface(grid, landmarks, i, cfg.wall_thickness, reach=1.5)
            if shape is None:
                continue
            win, d, inside = shape
            lw = land[win]
            np.minimum(lw, d, out=lw)
            footprint[win] |= inside
            hw = height[win]
            hw[inside] = heights[i]
            # the lidar's returns off this landmark carry its height too
            hw[occupied[win] & (d <= LANDMARK_EXPLAINS)] = heights[i]
            kind = int(landmarks.kind[i])
            if (
                kind == LandmarkKind.CYLINDER
                and int(landmarks.cls[i]) == _TREE
                and cfg.canopy_margin > 0
            ):
                # the canopy overhangs the trunk: aerial robots meet the tree there too
                x, y = landmarks.xy[i]
                r = float(landmarks.radius[i]) + cfg.canopy_margin
                _, canopy = obstacle_distance(grid, [[x, y, r]], (), 0.0, reach=0.0)
                canopy &= ~footprint
                h = heights[i]
                if np.isnan(h):
                    height[canopy] = np.nan
                else:
                    height[canopy] = np.fmax(height[canopy], h)
        new = footprint & ~occupied
        p_occ[new] = np.maximum(p_occ[new], LANDMARK_P_OCCUPIED)
        # a landmark's footprint counts as seen only near what the lidar touched (a wall
        # hit once is drawn over its whole length; its far end was never observed)
        observed |= footprint & near_seen
        unexplained = occupied & (land > LANDMARK_EXPLAINS)
        occupied |= footprint
    else:
        unexplained = occupied
    # occupied cells no landmark explains: centre-to-centre distance minus the margin
    # (the surface lies somewhere inside the hit cell)
    edt = _edt_distance(unexplained, res)
    dist = np.minimum(np.maximum(edt - cfg.obstacle_distance_margin, 0.0), land)
    dist[occupied] = 0.0
    dist = dist.astype(np.float32)
    if any(len(ic) for ic in image_cues):
        prob, evidence = fuse_image_cues(
            grid,
            image_cues,
            cfg.terrain_smoothing,
            occupied,
            support=lidar_observed if image_within_lidar else None,
        )
    else:
        # no image evidence (every lidar-only run): fuse_image_cues' uniform prior as a
        # read-only view, which every step below returns unchanged; the cue stack makes
        # the one full copy it keeps (on park's hour 14 classes x 1 M cells: 62 MB less)
        prob = np.broadcast_to(np.float32(1.0 / N_CLASSES), (N_CLASSES, *grid.shape))
        evidence = np.zeros(grid.shape, np.float32)
    observed |= evidence > 0
    min_region = TERRAIN_MIN_REGION if terrain_min_region is None else terrain_min_region
    # misread patches go before the fill (which would spread them) and after it
    prob = despeckle_terrain(prob, evidence, grid.resolution, min_region)
    seen = evidence > 0
    continuity = np.full(grid.shape, np.nan, np.float32)
    if cfg.terrain_fill_distance > 0:
        prob, evidence, continuity = fill_terrain(
            prob,
            evidence,
            observed,
            grid.resolution,
            cfg.terrain_fill_distance,
            cfg.terrain_fill_evidence,
            free=~occupied,
        )
    pool = TERRAIN_POOLING if terrain_pooling is None else terrain_pooling
    prob = pool_terrain(prob, evidence, grid.resolution, pool)
    prob = despeckle_terrain(prob, evidence, grid.resolution, min_region)
    # probabilities that say how often they are right: the fused posteriors calibrated,
    # the filled cells discounted by how far the map's classes carry
    prob = calibrate_terrain(prob, evidence > 0, TERRAIN_CALIBRATION)
    prob = discount_fill(prob, continuity, seen & ~occupied)
    scalars: dict[str, ArrayLike] = {
        P_OCCUPIED: p_occ,
        OBSERVED: observed.astype(np.float32),
        DISTANCE_TO_OBSTACLE: dist,
        OBSTACLE_HEIGHT: height if obstacle_height is None else obstacle_height,
        TERRAIN_EVIDENCE: evidence,
    }
    if step is not None:
        scalars[STEP] = step
    if slope is not None:
        scalars[SLOPE] = slope
    return CellCues(grid, prob, {k: np.asarray(v, np.float32) for k, v in scalars.items()})


def cues_from_truth(
    grid: GridSpec,
    terrain: ArrayLike,
    distance_to_obstacle: ArrayLike,
    obstacle_height: ArrayLike | None = None,
    occupied: ArrayLike | None = None,
) -> CellCues:
    """Noise-free cues from ground-truth rasters (one-hot terrain, every cell observed,
    exact obstacle distances): the input on which the default rules must reproduce the
    truth navigability exactly. ``occupied`` defaults to ``distance_to_obstacle == 0``."""
    t = np.asarray(terrain)
    if t.shape != grid.shape:
        raise MappingError(f"truth terrain: expected shape {grid.shape}, got {t.shape}")
    d = np.asarray(distance_to_obstacle, np.float32)
    occ = (d <= 0) if occupied is None else np.asarray(occupied, bool)
    prob = np.zeros((len(TERRAIN_CLASSES), *grid.shape), np.float32)
    np.put_along_axis(prob, t[None, :, :].astype(np.int64), 1.0, axis=0)
    h = np.where(occ, np.nan, 0.0) if obstacle_height is None else obstacle_height
    return CellCues(
        grid,
        prob,
        {
            P_OCCUPIED: np.where(occ, 1.0, 0.0).astype(np.float32),
            OBSERVED: np.ones(grid.shape, np.float32),
            DISTANCE_TO_OBSTACLE: d,
            OBSTACLE_HEIGHT: np.asarray(h, np.float32),
            TERRAIN_EVIDENCE: np.full(grid.shape, 1000.0, np.float32),
        },
    )
