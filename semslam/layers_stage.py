"""The semantic-layers stage of the pipeline: occupancy from the keyframe scans at their
optimised poses, cues (geometry, landmarks, image cues), classification by the rules (or
the ONNX model), and the label scores of ``semslam eval``."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from mapping.layers.assemble import assemble_layers
from mapping.layers.evidence import build_cues
from mapping.layers.metrics import (
    LOW_CONFIDENCE,
    false_navigable_rate,
    navigable_accuracy,
    navigable_coverage,
    terrain_miou,
    terrain_scored_fraction,
)
from mapping.layers.occupancy import build_occupancy
from perception.regions import classify, classify_onnx, load_rules
from semslam.config import SemslamConfig
from semslam.core.cues import CellCues, ImageCues
from semslam.core.labelled_map import LabelledMap, SemanticLayers
from semslam.core.run import Run
from semslam.mapbuild import map_landmarks
from semslam.pipeline import CPU_SUFFIX, PipelineResult


def semantic_layers(
    run: Run, result: PipelineResult, config: SemslamConfig, image_cues: Sequence[Any] = ()
) -> SemanticLayers:
    """Layers of a lidar run: keyframe scans ray-cast from the optimised keyframe poses.

    Built once, after the back-end's final pass. Image cues farther from their camera than
    the lidar reaches are dropped (:func:`within_lidar_reach`). The stage's CPU seconds
    are added to ``result.timings`` as ``layers_cpu`` (the caller times the wall clock).

    It starts by handing what the finished pipeline freed back to the system
    (:func:`release_freed_memory`)."""
    c0 = time.process_time()
    release_freed_memory()
    layers = classify_cues(pipeline_cues(run, result, config, image_cues), config)
    # the cue stack and the classifier's scratch are gone: their pages go back before
    # the bundle's regions and files are made
    release_freed_memory()
    result.timings[f"layers{CPU_SUFFIX}"] = time.process_time() - c0
    return layers


@functools.cache
def _malloc_trim() -> Any:
    """glibc's ``malloc_trim`` (``None`` where the C library has none)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return getattr(libc, "malloc_trim", None)


def release_freed_memory() -> None:
    """Collect garbage and give the C heap's free pages back to the system.

    Once the pipeline has run, its back-end, association and loop search are freed, but
    the C library keeps their pages, while the layers' rasters are mapped afresh: on
    park's hour 130 MB went back (440 -> 310 MB resident) and the layers stage then
    peaked at 451 instead of 476 MB (``semslam run``'s peak is after the pipeline).
    :func:`pipeline_cues` calls it again once the occupancy is composed and
    :func:`semantic_layers` once the layers are classified: on park's hour (18 Dec, 544
    MiB peak, at the bundle's save) the layers stage then stayed within 464 MiB, below
    the pipeline's own 503."""
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def pipeline_cues(
    run: Run, result: PipelineResult, config: SemslamConfig, image_cues: Sequence[Any] = ()
) -> CellCues:
    """The cue stack :func:`semantic_layers` classifies: occupancy of the keyframe scans
    at their optimised poses, the map's landmarks, and the image cues within the lidar's
    reach of their camera, on the cells the lidar touched (``build_cues(...,
    image_within_lidar=True)``: a cell within its reach that it never touched was hidden
    from it, and the camera's flat-ground projection there shows what hid it)."""
    if run.lidar is None:
        raise ValueError("semantic_layers needs the run's lidar")
    poses = result.estimate.poses
    # the keyframes' rows of the run's ranges, read in place (not copied out)
    occupancy = build_occupancy(
        poses, run.lidar.ranges, run.lidar.spec, config.layers, rows=result.keyframes.scan_index
    )
    # the submaps' tiles (50 MB on park's hour) are freed once composed; without giving
    # their pages back the cues and the classification were laid out above them
    release_freed_memory()
    # pillars or trees (a tree's canopy matters to the aerial rules): no terrain yet, so
    # the classes come from how enclosed each cylinder is by what the lidar found occupied
    occupied = occupancy.observed & (occupancy.p_occupied > config.layers.occupied_threshold)
    landmarks = map_landmarks(
        result.estimate,
        result.line_segments,
        result.radii,
        None,
        occupied=(occupancy.grid, occupied),
    )
    near = within_lidar_reach(image_cues, run.lidar.spec.range_max)
    return build_cues(
        occupancy, config.layers, image_cues=near, landmarks=landmarks, image_within_lidar=True
    )


def within_lidar_reach(image_cues: Sequence[ImageCues], reach: float) -> list[ImageCues]:
    """The ground camera's cues within ``reach`` (m) of the camera that saw them.

    Beyond the lidar's range a cell has terrain from the camera but no measured geometry
    (``camera_only_geometry_unseen``: navigable at low confidence, obstacles unseen).
    With the camera's 8 m cue range those cells were 17 % of an office map and 566
    false-navigable cells (office seed 3, 60 s: ground accuracy 0.955 -> 0.964,
    false-navigable 1.9 % -> 0.29 %, aerial 0.79 -> 0.95 when they are dropped; park,
    plaza, campus likewise, see docs/layers.md). Cues without a camera origin are kept."""
    out: list[ImageCues] = []
    for c in image_cues:
        if c.origin.shape[0] != len(c):
            out.append(c)
            continue
        keep = np.hypot(*(c.xy - c.origin).T) <= reach
        if keep.all():
            out.append(c)
        elif keep.any():
            radius = c.radius[keep] if c.radius.shape[0] else c.radius
            out.append(
                ImageCues(c.xy[keep], c.likelihood[keep], c.weight[keep], c.origin[keep], radius)
            )
    return out


def layers_from_true_poses(
    run: Run,
    config: SemslamConfig | None = None,
    *,
    camera: bool = True,
    cue_every: int = 2,
    max_range_m: float = 5.0,
    landmark_heights: bool = True,
    patch_model: str | None = "default",
) -> tuple[SemanticLayers, CellCues]:
    """Layers of a simulated ground run built from its TRUE poses and landmarks (the
    layers alone, without SLAM errors): every lidar scan ray-cast on the truth grid,
    ground-camera cues of every ``cue_every``-th frame (``patch_model``: the terrain
    patch classifier, None for the mean-colour model), and the true walls and cylinders the lidar hit,
    with (``landmark_heights``) or without their heights. Used by the layer benchmarks,
    figures and the simulated-world tests."""
    from perception.camera.terrain_cues import ground_cues
    from semslam.core.labelled_map import MapLandmarks
    from semslam.core.observations import LandmarkKind
    from semslam.core.se2 import Pose2

    cfg = config or SemslamConfig()
    truth = run.truth
    if run.lidar is None or truth is None:
        raise ValueError("layers_from_true_poses needs a simulated run with lidar and truth")
    poses = truth.trajectory.interpolate(run.lidar.stamps)
    occ = build_occupancy(poses, run.lidar.ranges, run.lidar.spec, cfg.layers, grid=truth.grid)
    cues_in: list[ImageCues] = []
    if camera and "front" in run.cameras:
        cam = run.cameras["front"]
        cam_poses = truth.trajectory.interpolate(cam.stamps)
        for i in range(0, len(cam), max(1, cue_every)):
            gc = ground_cues(
                cam.frame(i), cam.model, Pose2.from_array(cam_poses[i]), max_range_m=max_range_m
            )
            ic = gc.to_image_cues(patch_model)
            origin = cam_poses[i][None, :2]
            cues_in.append(ImageCues(ic.xy, ic.likelihood, ic.weight, origin, ic.radius))
    lt = truth.landmarks
    sel = (lt.kind == LandmarkKind.LINE) | (lt.kind == LandmarkKind.CYLINDER)
    if truth.beam_hits is not None:
        # only what the lidar saw: a mapping robot knows nothing of the other walls and trees
        sel &= np.isin(lt.ids, np.unique(truth.beam_hits))
    n = int(sel.sum())
    lm = MapLandmarks(
        lt.ids[sel],
        lt.kind[sel],
        lt.cls[sel],
        lt.xy[sel],
        lt.xy2[sel],
        lt.radius[sel],
        np.zeros((n, 2, 2)),
        np.zeros((n, 32), np.uint8),
        np.zeros(n, bool),
    )
    heights = lt.height[sel] if landmark_heights else None
    # the cues reach max_range_m (5 m) from the camera, within the 6 m lidar's reach
    within = max_range_m <= run.lidar.spec.range_max
    cues = build_cues(
        occ, cfg.layers, cues_in, landmarks=lm, landmark_heights=heights, image_within_lidar=within
    )
    return classify_cues(cues, cfg), cues


def classify_cues(cues: CellCues, config: SemslamConfig) -> SemanticLayers:
    layers_cfg = config.layers
    if layers_cfg.classifier == "onnx":
        classification = classify_onnx(cues, layers_cfg.model_file or None)
    else:
        classification = classify(cues, load_rules(layers_cfg.rules_file or None))
    return assemble_layers(cues, classification)


def label_scores(m: LabelledMap, truth: Run) -> dict[str, Any]:
    """``navigable_accuracy`` (per platform; an unknown cell counts as wrong),
    ``false_navigable_rate`` (the largest over platforms, and per platform),
    ``terrain_miou`` over the cells the map observed (free cells whose class a camera
    saw or the fill inferred from the nearest seen one), ``terrain_miou_confident`` over
    those of them whose class the map states at a confidence of at least
    ``LOW_CONFIDENCE`` (0.75) and ``terrain_confident_fraction`` (how many they are; see
    docs/layers.md, "What the terrain scores count"), and ``navigable_coverage`` per
    platform (fraction of observed cells decided, accuracy over those).

    The map lives in the frame of its estimate: the truth is looked up through the
    trajectory's SE(2) alignment (``truth_from_estimate`` of the ATE), not on raw map
    coordinates."""
    t = truth.truth
    if t is None or not m.layers.observed.any():
        return {}
    tf: tuple[float, float, float] | None = None
    if len(m.trajectory):
        from semslam.evaluation import ate

        _, _, t_from_e = ate(m.trajectory, t.trajectory)
        tf = (t_from_e.x, t_from_e.y, t_from_e.theta)
    acc = navigable_accuracy(m.layers, t.grid, t.navigable, tf)
    fnr = false_navigable_rate(m.layers, t.grid, t.navigable, tf)
    cov = navigable_coverage(m.layers, t.grid, t.navigable, tf)
    miou = terrain_miou(m.layers, t.grid, t.terrain, truth_from_map=tf)
    miou_confident = terrain_miou(
        m.layers, t.grid, t.terrain, truth_from_map=tf, min_confidence=LOW_CONFIDENCE
    )
    confident = terrain_scored_fraction(m.layers, t.grid, t.terrain, LOW_CONFIDENCE, tf)
    finite = [v for v in fnr.values() if math.isfinite(v)]
    return {
        "navigable_accuracy": {k: _num(v) for k, v in acc.items()},
        "false_navigable_rate": max(finite) if finite else None,
        "false_navigable_rate_by_platform": {k: _num(v) for k, v in fnr.items()},
        "navigable_coverage": {k: {name: _num(v) for name, v in d.items()} for k, d in cov.items()},
        "terrain_miou": _num(miou),
        "terrain_miou_confident": _num(miou_confident),
        "terrain_confident_fraction": _num(confident),
    }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


__all__ = [
    "classify_cues",
    "label_scores",
    "layers_from_true_poses",
    "pipeline_cues",
    "release_freed_memory",
    "semantic_layers",
    "within_lidar_reach",
]
