"""Quality of the semantic layers on simulator runs (JSON lines; figures, not asserts).

    .venv/bin/python bench/bench_layer_quality.py [--worlds office,park,plaza,campus]
        [--seeds 0,1,2] [--duration 60] [--aerial] [--no-ground] [--colour] [--learned]
        [--pipeline [--cues-every N]] [--crowns disc|volume]

Ground: ``semslam.layers_stage.layers_from_true_poses`` (true poses and landmarks, so the
figures are the layers', not SLAM's), ground-camera cues classified by the shipped patch
model (and, with ``--colour``, by the mean-colour model for comparison), landmark
heights known and unknown; with ``--learned`` the same cues also go through the ONNX
cell classifier (``"classifier": "onnx"`` lines) instead of the rules. ``--pipeline``: the
ground pipeline's own maps (``"platform_run": "ground_pipeline"``), as ``semslam run``
writes them and ``semslam eval`` scores them, with ``terrain_miou_boundary_void1`` beside
the strict mIoU: the cells within one truth cell of a truth class boundary left out
(``terrain_confusion(..., boundary_void=1)``; pooled as ``"cells":
"observed_boundary_void1"``). Aerial (``--aerial``): the whole aerial pipeline
(``semslam.facade.map_from_run``) on a simulated aerial run, scored as ``semslam eval``
scores it (truth through the trajectory alignment); ``--crowns volume`` redraws its
camera with the trees as solids (``datasets_synthetic.aerial.with_crowns``). Each line
carries the issue-7 figures: navigability accuracy per platform (unknown counts wrong),
false-navigable rate, terrain mIoU (``over="union"``), the fraction of observed cells
decided, and CPU seconds. The aerial lines' ``navigable_coverage`` also scores the cells
decided at confidence >= 0.75 apart (``confident``, ``accuracy_confident``,
``false_navigable_confident``): for the aerial platform of an aerial map, the cells whose
airspace the camera saw (docs/layers.md, section 6).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from datasets_synthetic.simulate import simulate  # noqa: E402
from mapping.config import LayersConfig  # noqa: E402
from mapping.layers import (  # noqa: E402
    assemble_layers,
    class_iou,
    false_navigable_rate,
    navigable_accuracy,
    navigable_coverage,
    terrain_confusion,
    terrain_miou,
)
from mapping.layers.metrics import LOW_CONFIDENCE, terrain_scored_fraction  # noqa: E402
from perception.regions import classify_onnx  # noqa: E402
from semslam.core.classes import TERRAIN_CLASSES  # noqa: E402
from semslam.core.cues import TERRAIN_EVIDENCE  # noqa: E402
from semslam.core.labelled_map import SemanticLayers  # noqa: E402
from semslam.core.run import Run  # noqa: E402
from semslam.layers_stage import label_scores, layers_from_true_poses  # noqa: E402


def _r(v: float) -> float:
    return round(float(v), 4)


#: confusion counts summed over seeds: (run platform, world, cells, classifier) -> C x C
POOLED: dict[tuple[str, str, str, str], Any] = {}


def _pool(key: tuple[str, str, str, str], rows: dict[str, dict[str, int]]) -> None:
    import numpy as np

    code = {c.name: c.code for c in TERRAIN_CLASSES}
    n = len(TERRAIN_CLASSES)
    m = POOLED.setdefault(key, np.zeros((n, n), np.int64))
    for t, preds in rows.items():
        for p, k in preds.items():
            m[code[t], code[p]] += k


def print_pooled() -> None:
    """One line per (run platform, world, cells, classifier): the terrain mIoU of the
    confusion summed over the seeds (as segmentation benchmarks pool a data set)."""
    names = [c.name for c in TERRAIN_CLASSES]
    for (platform_run, world, cells, classifier), conf in POOLED.items():
        iou = class_iou(conf)
        print(
            json.dumps(
                {
                    "bench": "layer_quality_pooled",
                    "platform_run": platform_run,
                    "world": world,
                    "cells": cells,
                    "classifier": classifier,
                    "terrain_miou": _r(sum(iou.values()) / len(iou)) if iou else None,
                    "terrain_iou": {names[c]: _r(v) for c, v in iou.items()},
                }
            ),
            flush=True,
        )


def scores(layers: SemanticLayers, run: Run) -> dict[str, Any]:
    t = run.truth
    assert t is not None
    acc = navigable_accuracy(layers, t.grid, t.navigable)
    fnr = false_navigable_rate(layers, t.grid, t.navigable)
    cov = navigable_coverage(layers, t.grid, t.navigable)
    return {
        "navigable_accuracy": {k: _r(v) for k, v in acc.items()},
        "false_navigable_rate": {k: _r(v) for k, v in fnr.items()},
        "decided": {k: _r(v["decided"]) for k, v in cov.items()},
        "terrain_miou": _r(terrain_miou(layers, t.grid, t.terrain)),
        "terrain_miou_confident": _r(
            terrain_miou(layers, t.grid, t.terrain, min_confidence=LOW_CONFIDENCE)
        ),
        "terrain_confident_fraction": _r(
            terrain_scored_fraction(layers, t.grid, t.terrain, LOW_CONFIDENCE)
        ),
        "terrain_miou_truth_classes": _r(terrain_miou(layers, t.grid, t.terrain, over="truth")),
        "terrain_miou_with_occupied": _r(
            terrain_miou(layers, t.grid, t.terrain, include_occupied=True)
        ),
        **terrain_breakdown(layers, run),
    }


def terrain_breakdown(
    layers: SemanticLayers,
    run: Run,
    truth_from_map: tuple[float, float, float] | None = None,
    boundary_void: int = 0,
) -> dict[str, Any]:
    """IoU per class and the confusion rows (true class -> {predicted class: cells}) of
    the cells the terrain mIoU scores (without the truth cells within ``boundary_void``
    cells of a truth class boundary, when > 0)."""
    t = run.truth
    assert t is not None
    conf = terrain_confusion(layers, t.grid, t.terrain, truth_from_map, boundary_void=boundary_void)
    names = [c.name for c in TERRAIN_CLASSES]
    rows = {
        names[i]: {names[j]: int(conf[i, j]) for j in range(len(names)) if conf[i, j]}
        for i in range(len(names))
        if conf[i].sum()
    }
    return {
        "terrain_iou": {names[c]: _r(v) for c, v in class_iou(conf).items()},
        "terrain_confusion": rows,
    }


def ground(world: str, seed: int, duration: float, colour: bool, learned: bool) -> None:
    run = simulate(world, "ground", duration_s=duration, seed=seed)
    models: list[tuple[str, str | None]] = [("patch_mlp", "default")]
    if colour:
        models.append(("mean_colour", None))
    for label, model in models:
        # heights change only the aerial figures: once, with the shipped cues
        for heights in (True, False) if model == "default" else (True,):
            c0 = time.process_time()
            layers, cues = layers_from_true_poses(run, landmark_heights=heights, patch_model=model)
            cpu = time.process_time() - c0
            t = run.truth
            assert t is not None
            # the cells a camera patch covered: evidence > 0, except the filled cells,
            # which carry exactly terrain_fill_evidence (direct evidence is a sum of
            # footprint-diluted weights and may be smaller than that)
            ev = cues.cue(TERRAIN_EVIDENCE)
            fill = np.float32(LayersConfig().terrain_fill_evidence)
            seen = (ev > 0) & (np.abs(ev - fill) > 1e-7)
            camera = dataclasses.replace(layers, observed=layers.observed & seen)
            sc = scores(layers, run)
            camera_rows = terrain_breakdown(camera, run)["terrain_confusion"]
            head = {
                "bench": "layer_quality",
                "platform_run": "ground",
                "world": world,
                "seed": seed,
                "duration_s": duration,
                "terrain_cues": label,
            }
            record = {
                **head,
                "landmark_heights": heights,
                **sc,
                "terrain_miou_camera_cells": _r(terrain_miou(camera, t.grid, t.terrain)),
                "camera_confusion": camera_rows,
                "cpu_s": round(cpu, 2),
            }
            print(json.dumps(record), flush=True)
            if heights:
                _pool(("ground", world, "observed", label), sc["terrain_confusion"])
                _pool(("ground", world, "camera", label), camera_rows)
            if learned and model == "default" and heights:
                # the learned alternative on the same cues (README: learned vs rules)
                c0 = time.process_time()
                onnx_layers = assemble_layers(cues, classify_onnx(cues))
                cpu = time.process_time() - c0
                record = {
                    **head,
                    "classifier": "onnx",
                    "landmark_heights": heights,
                    **scores(onnx_layers, run),
                    "cpu_s": round(cpu, 2),
                }
                print(json.dumps(record), flush=True)


def pipeline_map(
    world: str,
    seed: int,
    duration: float,
    platform: str,
    cues_every: int | None = None,
    crowns: str = "disc",
) -> None:
    """The whole pipeline (``semslam.facade.map_from_run``: estimated poses, the
    pipeline's own camera cues) on a simulated run, scored as ``semslam eval`` scores it.
    ``cues_every`` overrides ``pipeline.terrain_cues_every`` (ground runs); ``crowns``
    is how the aerial camera draws the trees (``datasets_synthetic.aerial.DownRenderer``)."""
    from datasets_synthetic import load_world
    from datasets_synthetic.aerial import with_crowns
    from semslam.config import SemslamConfig
    from semslam.evaluation import ate
    from semslam.facade import map_from_run

    run = simulate(world, platform, duration_s=duration, seed=seed)
    if platform == "aerial" and crowns != "disc":
        run = with_crowns(run, load_world(world), crowns)
    cfg = SemslamConfig()
    if cues_every is not None:
        cfg = dataclasses.replace(
            cfg, pipeline=dataclasses.replace(cfg.pipeline, terrain_cues_every=cues_every)
        )
    c0 = time.process_time()
    m = map_from_run(run, cfg).map
    cpu = time.process_time() - c0
    s = label_scores(m, run)
    assert run.truth is not None
    _, _, t_from_e = ate(m.trajectory, run.truth.trajectory)
    tf = (t_from_e.x, t_from_e.y, t_from_e.theta)
    s.update(terrain_breakdown(m.layers, run, tf))
    # the same without the cells astride a truth class boundary (one cell either side)
    void = terrain_breakdown(m.layers, run, tf, boundary_void=1)
    iou = void["terrain_iou"]
    s["terrain_miou_boundary_void1"] = _r(sum(iou.values()) / len(iou)) if iou else None
    label = "aerial" if platform == "aerial" else "ground_pipeline"
    _pool((label, world, "observed", "patch_mlp"), s["terrain_confusion"])
    _pool((label, world, "observed_boundary_void1", "patch_mlp"), void["terrain_confusion"])
    print(
        json.dumps(
            {
                "bench": "layer_quality",
                "platform_run": label,
                "world": world,
                "seed": seed,
                "duration_s": duration,
                "terrain_cues": "patch_mlp",
                "terrain_cues_every": cfg.pipeline.terrain_cues_every,
                **({"crowns": crowns} if platform == "aerial" else {}),
                **s,
                "cpu_s": round(cpu, 2),
            }
        ),
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default="office,park,plaza,campus")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--aerial", action="store_true", help="also the aerial pipeline")
    ap.add_argument("--no-ground", action="store_true", help="skip the ground runs")
    ap.add_argument("--colour", action="store_true", help="also the mean-colour cues")
    ap.add_argument(
        "--learned", action="store_true", help="also the ONNX cell classifier on the same cues"
    )
    ap.add_argument(
        "--pipeline",
        action="store_true",
        help="also the ground pipeline's own maps (what semslam run writes)",
    )
    ap.add_argument(
        "--cues-every",
        type=int,
        default=None,
        help="pipeline.terrain_cues_every for --pipeline (default: the configuration's)",
    )
    ap.add_argument(
        "--crowns",
        choices=("disc", "volume"),
        default="disc",
        help="how the aerial camera draws the trees (--aerial; default: the simulator's)",
    )
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    for world in [w for w in args.worlds.split(",") if w]:
        for seed in seeds:
            if not args.no_ground:
                ground(world, seed, args.duration, args.colour, args.learned)
            if args.pipeline:
                pipeline_map(world, seed, args.duration, "ground", args.cues_every)
            if args.aerial and world != "office":
                pipeline_map(world, seed, args.duration, "aerial", crowns=args.crowns)
    print_pooled()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
