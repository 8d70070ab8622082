"""The semantic-layers stage of the pipeline: occupancy from the keyframe scans at their
optimised poses, cues (geometry, landmarks, image cues), classification by the rules (or
the ONNX model), and the label scores of ``semslam eval``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from mapping.layers.assemble import assemble_layers
from mapping.layers.evidence import build_cues
from mapping.layers.metrics import false_navigable_rate, navigable_accuracy, terrain_miou
from mapping.layers.occupancy import build_occupancy
from perception.regions import classify, classify_onnx, load_rules
from semslam.config import SemslamConfig
from semslam.core.cues import CellCues
from semslam.core.labelled_map import LabelledMap, SemanticLayers
from semslam.core.run import Run
from semslam.mapbuild import map_landmarks
from semslam.pipeline import PipelineResult


def semantic_layers(
    run: Run, result: PipelineResult, config: SemslamConfig, image_cues: Sequence[Any] = ()
) -> SemanticLayers:
    """Layers of a lidar run: keyframe scans ray-cast from the optimised keyframe poses."""
    if run.lidar is None:
        raise ValueError("semantic_layers needs the run's lidar")
    poses = result.estimate.poses
    ranges = run.lidar.ranges[result.keyframes.scan_index]
    occupancy = build_occupancy(poses, ranges, run.lidar.spec, config.layers)
    landmarks = map_landmarks(result.estimate, result.line_segments, result.radii, None)
    cues = build_cues(occupancy, config.layers, image_cues=image_cues, landmarks=landmarks)
    return classify_cues(cues, config)


def classify_cues(cues: CellCues, config: SemslamConfig) -> SemanticLayers:
    layers_cfg = config.layers
    if layers_cfg.classifier == "onnx":
        classification = classify_onnx(cues, layers_cfg.model_file or None)
    else:
        classification = classify(cues, load_rules(layers_cfg.rules_file or None))
    return assemble_layers(cues, classification)


def label_scores(m: LabelledMap, truth: Run) -> dict[str, Any]:
    """``navigable_accuracy`` (per platform), ``false_navigable_rate`` (the largest over
    platforms, and per platform) and ``terrain_miou`` over the cells the map observed."""
    t = truth.truth
    if t is None or not m.layers.observed.any():
        return {}
    acc = navigable_accuracy(m.layers, t.grid, t.navigable)
    fnr = false_navigable_rate(m.layers, t.grid, t.navigable)
    miou = terrain_miou(m.layers, t.grid, t.terrain)
    finite = [v for v in fnr.values() if math.isfinite(v)]
    return {
        "navigable_accuracy": {k: _num(v) for k, v in acc.items()},
        "false_navigable_rate": max(finite) if finite else None,
        "false_navigable_rate_by_platform": {k: _num(v) for k, v in fnr.items()},
        "terrain_miou": _num(miou),
    }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


__all__ = ["classify_cues", "label_scores", "semantic_layers"]
