"""Benchmarks of the map bundle, merge and localization. Prints one JSON object per line.

    .venv/bin/python bench/bench_bundle.py [--repeat 3]

- ``bundle_save`` / ``bundle_load``: a 100 m x 100 m map at 5 cm (2000 x 2000 cells, two
  platforms, 500 landmarks, 2000 poses); reference: ``np.savez`` / ``np.load`` of the same
  arrays into one file in the same process (``ratio`` = bundle / reference).
- ``merge``: two synthetic park maps (ground + aerial, 20 % overlap, 10 cm cells) of about
  200 landmarks each (the aerial one camera-only, so its scale is fitted too), CPU time
  (``time.process_time``, best of ``--repeat``); also the landmark alignment alone.
- ``localize``: global localization over 120 steps on an 80-tree map.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapping.merge import align_maps, merge_maps  # noqa: E402
from mapping.merge.synthetic import map_pair, truth_transform  # noqa: E402
from semslam.core.bundle import load_map, save_map  # noqa: E402
from semslam.core.grid import GridSpec  # noqa: E402
from semslam.core.labelled_map import LabelledMap, MapLandmarks, PoseGraph, SemanticLayers  # noqa: E402
from semslam.core.records import Trajectory  # noqa: E402


def big_map(seed: int = 0) -> LabelledMap:
    rng = np.random.default_rng(seed)
    shape = (2000, 2000)
    grid = GridSpec(0.05, -50.0, -50.0, *shape)
    occ = rng.random(shape, dtype=np.float32)
    plats = ("aerial", "ground")
    layers = SemanticLayers(
        grid,
        occ,
        rng.random(shape) < 0.9,
        rng.integers(0, 12, shape, dtype=np.uint8),
        rng.random(shape, dtype=np.float32),
        {p: rng.integers(-1, 2, shape, dtype=np.int8) for p in plats},
        {p: rng.random(shape, dtype=np.float32) for p in plats},
        rng.integers(-1, 4, shape).astype(np.int16),
        ("a", "b", "c", "d"),
    )
    n = 500
    lms = MapLandmarks(
        np.arange(n),
        np.zeros(n),
        np.full(n, 2),
        rng.uniform(-50, 50, (n, 2)),
        rng.uniform(-50, 50, (n, 2)),
        rng.uniform(0.1, 0.5, n),
        np.tile(np.eye(2) * 1e-4, (n, 1, 1)),
        np.zeros((n, 32), np.uint8),
        np.zeros(n, bool),
    )
    k = 2000
    poses = np.c_[rng.uniform(-50, 50, (k, 2)), rng.uniform(-3, 3, k)]
    traj = Trajectory(np.arange(k, dtype=np.int64) * 10**8, poses)
    edges = np.c_[np.arange(k - 1), np.arange(1, k)]
    pg = PoseGraph(poses, edges, np.zeros((k - 1, 3)), np.tile(np.eye(3), (k - 1, 1, 1)))
    return LabelledMap(
        layers, lms, traj, pg, "map", {"inputs": [{"robot": "bench", "run": "bench"}]}
    )


def best(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--dir", default=None, help="where to write (e.g. /dev/shm to leave the disk out)"
    )
    ap.add_argument("--only", default="", help="comma list of: bundle, merge, localize")
    args = ap.parse_args()
    only = set(filter(None, args.only.split(","))) or {"bundle", "merge", "localize"}
    tmp = Path(tempfile.mkdtemp(prefix="bench_bundle.", dir=args.dir))
    try:
        if "bundle" in only:
            bench_io(tmp, args.repeat)
        if "merge" in only:
            bench_merge(args.repeat)
        if "localize" in only:
            bench_localize(args.repeat)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_io(tmp: Path, repeat: int) -> None:
    if True:
        m = big_map()
        arrays = {
            "occupancy": m.layers.occupancy,
            "observed": m.layers.observed,
            "terrain": m.layers.terrain,
            "terrain_confidence": m.layers.terrain_confidence,
            "rule": m.layers.rule,
            **{f"nav_{p}": v for p, v in m.layers.navigable.items()},
            **{f"navc_{p}": v for p, v in m.layers.navigable_confidence.items()},
        }
        t_save = best(lambda: save_map(m, tmp / "map"), repeat)
        t_ref_save = best(lambda: np.savez(tmp / "ref.npz", **arrays), repeat)
        size = sum(p.stat().st_size for p in (tmp / "map").iterdir())
        print(
            json.dumps(
                {
                    "bench": "bundle_save",
                    "cells": 4_000_000,
                    "seconds": round(t_save, 3),
                    "reference_np_savez_s": round(t_ref_save, 3),
                    "ratio": round(t_save / t_ref_save, 2),
                    "bundle_mb": round(size / 1e6, 1),
                }
            )
        )
        t_load = best(lambda: load_map(tmp / "map"), repeat)

        def ref_load() -> None:
            with np.load(tmp / "ref.npz") as z:
                _ = {k: z[k] for k in z.files}

        t_ref_load = best(ref_load, repeat)
        print(
            json.dumps(
                {
                    "bench": "bundle_load",
                    "cells": 4_000_000,
                    "seconds": round(t_load, 3),
                    "reference_np_load_s": round(t_ref_load, 3),
                    "ratio": round(t_load / t_ref_load, 2),
                }
            )
        )


def best_cpu(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    """The least CPU time (``time.process_time``) of ``repeat`` calls: on a shared
    machine CPU time is what compares, wall time counts the other jobs too."""
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times)


def bench_merge(repeat: int) -> None:
    if True:
        for seed in (0, 1, 2):
            print(json.dumps({"bench": "load_average", "value": os.getloadavg()[0]}))
            _, a, b = map_pair(seed, overlap=0.2, trees=330, resolution=0.1)
            # the second map is an aerial (camera-only) one: merge_maps fits its scale too
            t_al = best_cpu(
                lambda a=a, b=b: align_maps(a.landmarks, b.landmarks, None, True), repeat
            )
            t_merge = best_cpu(lambda a=a, b=b: merge_maps([a, b]), repeat)
            merged = merge_maps([a, b])
            from semslam.core.se2 import Pose2

            est = Pose2.from_array(merged.provenance["inputs"][1]["merged_from_input"])
            d = truth_transform(a, b).inverse().compose(est)
            print(
                json.dumps(
                    {
                        "bench": "merge",
                        "seed": seed,
                        "landmarks": [len(a.landmarks), len(b.landmarks)],
                        "cells": [a.grid.rows * a.grid.cols, b.grid.rows * b.grid.cols],
                        "align_cpu_s": round(t_al, 3),
                        "merge_cpu_s": round(t_merge, 3),
                        "error_cm": round(100 * math.hypot(d.x, d.y), 2),
                        "error_deg": round(math.degrees(abs(d.theta)), 3),
                    }
                )
            )


def bench_localize(repeat: int) -> None:
    if True:
        sys.path.insert(0, str(ROOT / "tests"))
        from mapping.localize import localize
        from mapping.merge.synthetic import park_world
        from tests.mapping.test_localize import landmark_map, simulate

        rng = np.random.default_rng(0)
        world = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
        lm = landmark_map(world, rng)
        stamps, truth, odo, scans = simulate(world, rng)
        t_loc = best(lambda: localize(lm, stamps, odo, scans), repeat)
        res = localize(lm, stamps, odo, scans)
        k = res.converged_index
        err = np.hypot(*(res.trajectory.poses[k:, :2] - truth[k:, :2]).T)
        print(
            json.dumps(
                {
                    "bench": "localize",
                    "steps": len(stamps),
                    "seconds": round(t_loc, 3),
                    "ms_per_step": round(1000 * t_loc / len(stamps), 2),
                    "converged_index": k,
                    "max_error_cm": round(100 * float(err.max()), 2),
                    "rms_error_cm": round(100 * float(np.sqrt(np.mean(err**2))), 2),
                }
            )
        )


if __name__ == "__main__":
    main()
