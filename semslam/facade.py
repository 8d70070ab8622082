"""The library's main entry points: build a labelled map from any supported input.

``build_map(path, config)`` detects the input, runs the right pipeline and returns the
:class:`LabelledMap` with provenance (inputs, per-stage seconds, counts, online scores).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semslam import __version__
from semslam.config import SemslamConfig
from semslam.core.config import to_mapping
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import LabelledMap
from semslam.core.progress import ProgressFn
from semslam.core.records import Trajectory
from semslam.core.run import Run
from semslam.inputs import RUN_FORMATS, detect_format, load_input_run
from semslam.mapbuild import empty_layers, labelled_map, map_landmarks
from semslam.pipeline import Pipeline, PipelineResult


@dataclass(frozen=True)
class BuildResult:
    map: LabelledMap
    pipeline: PipelineResult | None = None


def build_map(
    path: Path,
    config: SemslamConfig | None = None,
    fmt: str = "auto",
    progress: ProgressFn | None = None,
) -> BuildResult:
    """Build a labelled map from a run folder or a pose-graph file at ``path``."""
    cfg = config or SemslamConfig()
    kind = detect_format(path, fmt)
    if kind in RUN_FORMATS:
        return map_from_run(
            load_input_run(path, kind, stream=True), cfg, progress, source=str(path)
        )
    from semslam.graph_inputs import map_from_graph_file

    return BuildResult(map_from_graph_file(path, kind, cfg, progress))


def map_from_run(
    run: Run,
    config: SemslamConfig | None = None,
    progress: ProgressFn | None = None,
    source: str = "",
) -> BuildResult:
    """Run the pipeline on an in-memory run and assemble its labelled map."""
    cfg = config or SemslamConfig()
    t0 = time.perf_counter()
    if run.lidar is None and run.platform == "aerial":
        from semslam.aerial_pipeline import AerialPipeline

        result, layers = AerialPipeline(cfg, progress).run(run)
        timings = dict(result.timings)
    else:
        result = Pipeline(cfg, progress).run(run)
        t1 = time.perf_counter()
        from semslam.layers_stage import semantic_layers

        layers = semantic_layers(run, result, cfg, result.image_cues)
        timings = dict(result.timings)
        timings["layers"] = time.perf_counter() - t1
    landmarks = map_landmarks(
        result.estimate, result.line_segments, result.radii, layers, result.descriptors
    )
    provenance = {
        "semslam_version": __version__,
        "inputs": [
            {
                "robot": run.robot,
                "platform": run.platform,
                "run": source,
                "world": run.world,
                "seed": run.seed,
                "merged_from_input": [0.0, 0.0, 0.0],
            }
        ],
        "duration_s": run.duration_ns() / 1e9,
        "wall_s": time.perf_counter() - t0,
        "stage_seconds": timings,
        "stats": _jsonable(result.stats),
        "config": to_mapping(cfg),
    }
    return BuildResult(
        labelled_map(result.estimate, result.trajectory, layers, landmarks, provenance), result
    )


#: provenance keys that hold wall-clock measurements (they differ from run to run)
TIMING_KEYS = ("wall_s", "stage_seconds")


def without_timings(m: LabelledMap) -> LabelledMap:
    """The same map with the wall-clock timings dropped from its provenance."""
    import dataclasses

    prov = {k: v for k, v in m.provenance.items() if k not in TIMING_KEYS}
    return dataclasses.replace(m, provenance=prov)


def grid_around(points: np.ndarray, resolution: float, margin: float = 2.0) -> GridSpec:
    """A grid covering ``points`` (N, 2) plus a margin."""
    if points.size == 0:
        return GridSpec(resolution, -margin, -margin, 1, 1)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return GridSpec.covering(
        float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), resolution, margin
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    return value


__all__ = ["BuildResult", "Trajectory", "build_map", "empty_layers", "grid_around", "map_from_run"]
