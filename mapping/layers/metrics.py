"""Label metrics of ``SemanticLayers`` against ground-truth rasters on any grid.

Truth is resampled onto the map grid by nearest neighbour (each map cell takes the truth
cell under its centre); map cells outside the truth grid are not evaluated. A map built
from estimated poses lives in its own frame (the first pose at the origin): pass
``truth_from_map`` (the SE(2) alignment of the trajectory, ``(x, y, theta)``) to carry the
map's cell centres into the truth frame first. Only cells the map ``observed`` are
evaluated; a NAV_UNKNOWN prediction on an observed cell counts as wrong (see
:func:`navigable_coverage` for how many cells were decided at all).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from semslam.core.classes import TERRAIN_CLASSES
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES, SemanticLayers

#: decisions below this confidence are "low confidence" in :func:`navigable_coverage`
LOW_CONFIDENCE = 0.75
#: cells of the map with P(occupied) above this are obstacles (their terrain is not scored)
OCCUPIED = 0.6
#: number of terrain class codes
N_TERRAIN = len(TERRAIN_CLASSES)
#: ``(x, y, theta)`` of the map frame in the truth frame (None: the same frame)
Transform = tuple[float, float, float] | None


def resample_to(
    target: GridSpec,
    source: GridSpec,
    raster: ArrayLike,
    source_from_target: Transform = None,
) -> tuple[NDArray[np.generic], NDArray[np.bool_]]:
    """``raster`` over ``source`` sampled at the cell centres of ``target``:
    ``(values, inside)``; values outside ``source`` are 0 with ``inside`` False.
    ``source_from_target`` places ``target``'s frame in ``source``'s (default: same)."""
    r = np.asarray(raster)
    xs = target.origin_x + (np.arange(target.cols) + 0.5) * target.resolution
    ys = target.origin_y + (np.arange(target.rows) + 0.5) * target.resolution
    if source_from_target is None or not any(source_from_target):
        cols = np.floor((xs - source.origin_x) / source.resolution).astype(np.int64)
        rows = np.floor((ys - source.origin_y) / source.resolution).astype(np.int64)
        vc = (cols >= 0) & (cols < source.cols)
        vr = (rows >= 0) & (rows < source.rows)
        inside = vr[:, None] & vc[None, :]
        out = r[np.clip(rows, 0, source.rows - 1)][:, np.clip(cols, 0, source.cols - 1)]
        return np.where(inside, out, 0).astype(r.dtype), inside
    tx, ty, th = (float(v) for v in source_from_target)
    c, s = np.cos(th), np.sin(th)
    X = tx + c * xs[None, :] - s * ys[:, None]
    Y = ty + s * xs[None, :] + c * ys[:, None]
    cols2 = np.floor((X - source.origin_x) / source.resolution).astype(np.int64)
    rows2 = np.floor((Y - source.origin_y) / source.resolution).astype(np.int64)
    inside = (cols2 >= 0) & (cols2 < source.cols) & (rows2 >= 0) & (rows2 < source.rows)
    out = r[np.clip(rows2, 0, source.rows - 1), np.clip(cols2, 0, source.cols - 1)]
    return np.where(inside, out, 0).astype(r.dtype), inside


def _evaluated(layers: SemanticLayers, inside: NDArray[np.bool_]) -> NDArray[np.bool_]:
    return layers.observed & inside


def _platform_truth(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_nav: Mapping[str, ArrayLike],
    truth_from_map: Transform,
) -> Iterator[tuple[str, NDArray[np.bool_], NDArray[np.bool_], int]]:
    """For each platform in both the map and the truth: ``(platform, truly navigable,
    evaluated, number evaluated)`` on the map grid."""
    for p in sorted(set(layers.navigable) & set(truth_nav)):
        t, inside = resample_to(layers.grid, truth_grid, truth_nav[p], truth_from_map)
        ev = _evaluated(layers, inside)
        yield p, t.astype(bool), ev, int(ev.sum())


def navigable_accuracy(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_nav: Mapping[str, ArrayLike],
    truth_from_map: Transform = None,
) -> dict[str, float]:
    """Per platform (present in both), the fraction of evaluated cells whose predicted
    navigability (NAV_YES vs not) equals the truth (1 navigable, 0 not). NaN when no
    cell is evaluated."""
    out: dict[str, float] = {}
    for p, truth_yes, ev, n in _platform_truth(layers, truth_grid, truth_nav, truth_from_map):
        pred = layers.navigable[p]
        correct = np.where(truth_yes, pred == NAV_YES, pred == 0)
        out[p] = float(correct[ev].sum()) / n if n else float("nan")
    return out


def false_navigable_rate(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_nav: Mapping[str, ArrayLike],
    truth_from_map: Transform = None,
) -> dict[str, float]:
    """Per platform, the fraction of evaluated cells predicted NAV_YES that are truly not
    navigable (denominator: all evaluated cells, as for the accuracy)."""
    out: dict[str, float] = {}
    for p, truth_yes, ev, n in _platform_truth(layers, truth_grid, truth_nav, truth_from_map):
        bad = (layers.navigable[p] == NAV_YES) & ~truth_yes & ev
        out[p] = float(bad.sum()) / n if n else float("nan")
    return out


def navigable_coverage(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_nav: Mapping[str, ArrayLike],
    truth_from_map: Transform = None,
) -> dict[str, dict[str, float]]:
    """Per platform, over the evaluated cells: ``decided`` (fraction not NAV_UNKNOWN),
    ``accuracy_decided`` (accuracy over the decided cells only, NaN when none),
    ``unknown`` (fraction NAV_UNKNOWN), ``low_confidence`` (fraction decided with a
    confidence below :data:`LOW_CONFIDENCE`, e.g. lidar free space whose terrain no camera
    saw) and ``false_navigable_low_confidence`` (the part of the false-navigable rate that
    comes from those cells); ``confident`` (fraction decided at :data:`LOW_CONFIDENCE` or
    more), ``accuracy_confident`` and ``false_navigable_confident`` (accuracy and
    false-navigable rate over those cells only, NaN when none): the part of the map that
    vouches for itself, e.g. for the aerial platform of an aerial map the cells whose
    airspace the camera saw (clear, or an obstacle's height measured), where the cells
    whose column it never saw are "no" at confidence 0.5. Read with
    :func:`navigable_accuracy`, which counts an unknown cell as wrong: a map that
    abstains everywhere is neither 0 % accurate nor 100 %; these say which, and how much
    of the risk sits in the low-confidence cells."""
    out: dict[str, dict[str, float]] = {}
    for p, truth_yes_all, ev, n in _platform_truth(layers, truth_grid, truth_nav, truth_from_map):
        if n == 0:
            nan = float("nan")
            out[p] = dict.fromkeys(
                (
                    "decided",
                    "accuracy_decided",
                    "unknown",
                    "low_confidence",
                    "false_navigable_low_confidence",
                    "confident",
                    "accuracy_confident",
                    "false_navigable_confident",
                ),
                nan,
            )
            continue
        pred = layers.navigable[p][ev]
        low = layers.navigable_confidence[p][ev] < LOW_CONFIDENCE
        decided = pred != NAV_UNKNOWN
        nd = int(decided.sum())
        truth_yes = truth_yes_all[ev]
        ok = np.where(truth_yes[decided], pred[decided] == NAV_YES, pred[decided] != NAV_YES)
        false_low = (pred == NAV_YES) & low & ~truth_yes
        sure = decided & ~low
        ns = int(sure.sum())
        right = np.where(truth_yes, pred == NAV_YES, pred == NAV_NO)
        false_sure = (pred == NAV_YES) & sure & ~truth_yes
        out[p] = {
            "decided": nd / n,
            "accuracy_decided": float(ok.sum()) / nd if nd else float("nan"),
            "unknown": 1.0 - nd / n,
            "low_confidence": float((decided & low).sum()) / n,
            "false_navigable_low_confidence": float(false_low.sum()) / n,
            "confident": ns / n,
            "accuracy_confident": float((right & sure).sum()) / ns if ns else float("nan"),
            "false_navigable_confident": float(false_sure.sum()) / ns if ns else float("nan"),
        }
    return out


def terrain_confusion(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_terrain: ArrayLike,
    truth_from_map: Transform = None,
    include_occupied: bool = False,
    min_confidence: float = 0.0,
    boundary_void: int = 0,
) -> NDArray[np.int64]:
    """``(C, C)`` confusion counts (row: true class code, column: predicted code) over the
    cells the terrain metrics evaluate: observed, inside the truth, truth class known
    (code != 0) and, unless ``include_occupied``, not occupied in the map (occupancy <=
    :data:`OCCUPIED`): a lidar return off a wall or trunk says nothing of the ground
    under it, and no sensor of the robot sees that ground, so its terrain was not
    observed. The truth rasters give the ground class beneath walls and trunks; the
    office's out-of-bounds band ("obstacle") lies behind the outer wall's returns. With
    ``min_confidence`` > 0 only the cells whose ``terrain_confidence`` reaches it count
    (the classes the map vouches for; :func:`terrain_scored_fraction` says how many).
    With ``boundary_void`` = k > 0 the truth cells within k truth cells of another truth
    class are left out (:func:`truth_boundary_band`; the void border of segmentation
    benchmarks such as PASCAL VOC): where the truth itself is a nearest-neighbour lookup
    of a cell centre through a trajectory alignment good to a few centimetres, the class
    of a cell astride a boundary is the scorer's, not the map's. Not part of the
    headline ``terrain_miou``; reported beside it."""
    ev = _terrain_scored(layers, truth_grid, truth_terrain, truth_from_map, include_occupied)
    t, _ = resample_to(layers.grid, truth_grid, truth_terrain, truth_from_map)
    if min_confidence > 0:
        ev &= layers.terrain_confidence >= min_confidence
    if boundary_void > 0:
        band, _ = resample_to(
            layers.grid,
            truth_grid,
            truth_boundary_band(truth_terrain, boundary_void),
            truth_from_map,
        )
        ev &= ~band.astype(bool)
    k = N_TERRAIN
    tt = t[ev].astype(np.int64)
    pp = np.minimum(layers.terrain[ev].astype(np.int64), k - 1)
    return np.bincount(tt * k + pp, minlength=k * k).reshape(k, k)


def truth_boundary_band(truth_terrain: ArrayLike, cells: int) -> NDArray[np.bool_]:
    """Cells of ``truth_terrain`` with a cell of another class within ``cells`` cells
    (Chebyshev distance: the ``(2 cells + 1)^2`` square around it)."""
    t = np.asarray(truth_terrain)
    if cells <= 0:
        return np.zeros(t.shape, bool)
    size = 2 * int(cells) + 1
    hi = ndimage.maximum_filter(t, size=size, mode="nearest")
    lo = ndimage.minimum_filter(t, size=size, mode="nearest")
    return np.asarray(hi != lo)


def _terrain_scored(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_terrain: ArrayLike,
    truth_from_map: Transform,
    include_occupied: bool,
) -> NDArray[np.bool_]:
    t, inside = resample_to(layers.grid, truth_grid, truth_terrain, truth_from_map)
    ev = _evaluated(layers, inside) & (t != 0)
    if not include_occupied:
        ev &= layers.occupancy <= OCCUPIED
    return ev


def terrain_scored_fraction(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_terrain: ArrayLike,
    min_confidence: float,
    truth_from_map: Transform = None,
    include_occupied: bool = False,
) -> float:
    """The fraction of the cells :func:`terrain_confusion` evaluates whose
    ``terrain_confidence`` reaches ``min_confidence`` (NaN when none is evaluated)."""
    ev = _terrain_scored(layers, truth_grid, truth_terrain, truth_from_map, include_occupied)
    n = int(ev.sum())
    if n == 0:
        return float("nan")
    return float((ev & (layers.terrain_confidence >= min_confidence)).sum()) / n


def class_iou(
    conf: NDArray[np.int64], over: Literal["union", "truth"] = "union"
) -> dict[int, float]:
    """IoU per class code of a confusion matrix (:func:`terrain_confusion`), for the
    classes present in truth or prediction (``"union"``) or in truth only (``"truth"``);
    class 0 (unknown) is never listed (cells predicted unknown lower their true class's
    IoU)."""
    inter = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - np.diag(conf)
    present = union > 0 if over == "union" else conf.sum(1) > 0
    present[0] = False
    return {int(c): float(inter[c] / union[c]) for c in np.flatnonzero(present)}


def terrain_miou(
    layers: SemanticLayers,
    truth_grid: GridSpec,
    truth_terrain: ArrayLike,
    over: Literal["union", "truth"] = "union",
    truth_from_map: Transform = None,
    include_occupied: bool = False,
    min_confidence: float = 0.0,
    boundary_void: int = 0,
) -> float:
    """Mean intersection-over-union of terrain classes over the cells
    :func:`terrain_confusion` evaluates (observed, truth class known, not occupied unless
    ``include_occupied``, terrain confidence at least ``min_confidence``), averaged over the classes present in truth or prediction
    there (``over="union"``, the strict default: a class predicted but absent from the
    truth adds an IoU of 0) or over the classes present in the truth only
    (``over="truth"``; wrongly predicted cells still lower their true class's IoU).
    ``unknown`` is never averaged. ``boundary_void``: see :func:`terrain_confusion`.
    NaN when no cell is evaluated."""
    conf = terrain_confusion(
        layers,
        truth_grid,
        truth_terrain,
        truth_from_map,
        include_occupied,
        min_confidence,
        boundary_void,
    )
    if conf.sum() == 0:
        return float("nan")
    iou = class_iou(conf, over)
    return float(np.mean(list(iou.values()))) if iou else float("nan")
