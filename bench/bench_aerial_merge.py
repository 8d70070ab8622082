"""Aerial run and ground + aerial merge on pipeline-built maps. One JSON object per line.

    .venv/bin/python bench/bench_aerial_merge.py [--world park] [--seeds 7] [--duration 120]

For each seed: simulate a ground robot (lidar only) and its aerial companion (same seed
and duration: it surveys the area the ground robot drives), build both maps with the
pipelines, merge them (relative pose unknown) and compare the merge's transform with the
truth (:mod:`mapping.merge.evaluate`).

- ``aerial_run``: the aerial pipeline's real-time factor on the saved run (robot time /
  CPU time of this process, and / wall time), its canopy trees and their error after the trajectory's
  alignment onto the truth;
- ``merge``: merge CPU and wall time, trees matched, alignment error (m, deg), or the
  refusal message when the maps share too few trees.

CPU time (``time.process_time``) is the figure to compare on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scipy.spatial import cKDTree  # noqa: E402

from datasets_synthetic.simulate import simulate  # noqa: E402
from mapping.errors import MappingError  # noqa: E402
from mapping.merge import merge_maps  # noqa: E402
from mapping.merge.evaluate import alignment_errors, world_from_map  # noqa: E402
from semslam.core.classes import object_code  # noqa: E402
from semslam.core.labelled_map import LabelledMap  # noqa: E402
from semslam.core.run import Run, load_run  # noqa: E402
from semslam.facade import map_from_run  # noqa: E402


def _timed_map(run: Run) -> tuple[LabelledMap, float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    m = map_from_run(run).map
    return m, time.process_time() - c0, time.perf_counter() - w0


def tree_error(m: LabelledMap, run: Run) -> tuple[int, float]:
    """Trees of the map and their median distance to the nearest true tree (aligned)."""
    assert run.truth is not None
    w = world_from_map(m.trajectory, run.truth.trajectory)
    tree = m.landmarks.cls == object_code("tree")
    if not tree.any():
        return 0, math.nan
    xy = w.transform_points(m.landmarks.xy[tree])
    lt = run.truth.landmarks
    truth = lt.xy[lt.cls == object_code("tree")]
    return int(tree.sum()), float(np.median(cKDTree(truth).query(xy)[0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="park")
    ap.add_argument("--seeds", default="7")
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args()
    for seed in [int(s) for s in args.seeds.split(",")]:
        from datasets_synthetic.config import SimulationConfig

        ground = simulate(args.world, "ground", args.duration, seed, SimulationConfig(camera=False))
        # written and read back as `semslam run` does: the simulator's camera stream is
        # lazy, and timing the pipeline on it would time the renderer too
        with tempfile.TemporaryDirectory() as tmp:
            simulate(args.world, "aerial", args.duration, seed).save(Path(tmp) / "aerial")
            aerial = load_run(Path(tmp) / "aerial")
            amap, cpu, wall = _timed_map(aerial)
            n_trees, err = tree_error(amap, aerial)
        gmap, _, _ = _timed_map(ground)
        print(
            json.dumps(
                {
                    "bench": "aerial_run",
                    "world": args.world,
                    "seed": seed,
                    "duration_s": args.duration,
                    "frames": len(next(iter(aerial.cameras.values()))),
                    "cpu_s": round(cpu, 2),
                    "wall_s": round(wall, 2),
                    "rtf_cpu": round(args.duration / cpu, 2),
                    "rtf_wall": round(args.duration / wall, 2),
                    "trees": n_trees,
                    "tree_median_error_m": round(err, 4),
                }
            ),
            flush=True,
        )
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            merged = merge_maps([gmap, amap])
        except MappingError as e:
            print(
                json.dumps({"bench": "merge", "world": args.world, "seed": seed, "refused": str(e)})
            )
            continue
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        assert ground.truth is not None and aerial.truth is not None
        ae = alignment_errors(
            merged, [gmap, amap], [ground.truth.trajectory, aerial.truth.trajectory]
        )[0]
        entry = next(e for e in merged.provenance["inputs"] if e.get("input_index") == 1)
        print(
            json.dumps(
                {
                    "bench": "merge",
                    "world": args.world,
                    "seed": seed,
                    "cpu_s": round(cpu, 3),
                    "wall_s": round(wall, 3),
                    "matched_trees": entry.get("matched_landmarks"),
                    "alignment_error_m": round(ae.translation_m, 4),
                    "alignment_error_deg": round(ae.rotation_deg, 4),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
