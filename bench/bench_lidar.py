"""Benchmark of the lidar front-end: landmark extraction per scan and ICP per scan pair.

Run on one core: ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_lidar.py``.
Prints one JSON object per line (milliseconds; medians and 90th percentiles over the
scans), with each figure's ratio to a fixed numpy reference workload timed in the same
run, so figures from loaded machines can be compared. Never asserts timings.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.config import LidarConfig
from perception.lidar import extract_landmarks, match_scans
from perception.lidar._scan import prepare
from perception.lidar.cylinders import extract_cylinders
from perception.lidar.extract import scan_rng
from perception.lidar.spikes import detect_spikes
from perception.lidar.walls import extract_walls
from semslam.core.se2 import Pose2
from tests.perception.scenes import random_pose, random_scene, simulate_scan


def _time(fn: Callable[[], object], repeat: int) -> float:
    """Best-of-``repeat`` wall time of one call, in milliseconds."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        fn()
        best = min(best, (time.perf_counter_ns() - t0) / 1e6)
    return best


def _reference() -> float:
    """A fixed numpy workload (sort 20k floats, 64x64 matmul x 50) as the speed yardstick."""
    rng = np.random.default_rng(0)
    v = rng.random(20_000)
    a = rng.random((64, 64))

    def work() -> None:
        np.sort(v)
        for _ in range(50):
            a @ a

    return _time(work, 20)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--poses", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    cfg = LidarConfig()
    ref = _reference()
    stages: dict[str, list[float]] = {
        k: [] for k in ("total", "prepare", "walls", "cylinders", "spikes")
    }
    icp: list[float] = []
    counts = {"lines": 0, "points": 0, "scans": 0}
    for seed in range(args.scenes):
        rng = np.random.default_rng(seed)
        scene, _ = random_scene(rng)
        for k in range(args.poses):
            pose = random_pose(scene, rng, clearance=1.0)
            scan, _ = simulate_scan(scene, pose, rng, stamp=k)
            heading = rng.uniform(-0.6, 0.6)
            step = Pose2(0.3 * math.cos(heading), 0.3 * math.sin(heading), rng.uniform(-0.15, 0.15))
            scan_b, _ = simulate_scan(scene, pose @ step, rng, stamp=k + 1)
            obs = extract_landmarks(scan, cfg)
            counts["lines"] += len(obs.lines)
            counts["points"] += len(obs.points)
            counts["scans"] += 1
            stages["total"].append(_time(lambda s=scan: extract_landmarks(s, cfg), args.repeat))
            prep = prepare(scan)
            stages["prepare"].append(_time(lambda s=scan: prepare(s), args.repeat))
            stages["walls"].append(
                _time(
                    lambda p=prep, s=scan: extract_walls(
                        p, cfg.ransac, cfg.range_sigma, scan_rng(cfg, s.stamp)
                    ),
                    args.repeat,
                )
            )
            _, on_wall = extract_walls(prep, cfg.ransac, cfg.range_sigma, scan_rng(cfg, scan.stamp))
            rest = np.flatnonzero(~on_wall)
            stages["cylinders"].append(
                _time(
                    lambda p=prep, r=rest: extract_cylinders(
                        p.points[r], r, p.origin, p.angle_increment, cfg.mean_shift, cfg.range_sigma
                    ),
                    args.repeat,
                )
            )
            stages["spikes"].append(_time(lambda p=prep: detect_spikes(p, cfg.spikes), args.repeat))
            icp.append(_time(lambda a=scan, b=scan_b: match_scans(a, b, Pose2(), cfg), args.repeat))
    print(json.dumps({"bench": "reference_numpy", "ms": round(ref, 4)}))
    for name, values in stages.items():
        v = np.array(values)
        print(
            json.dumps(
                {
                    "bench": f"extract_{name}",
                    "beams": 360,
                    "scans": len(values),
                    "median_ms": round(float(np.median(v)), 4),
                    "p90_ms": round(float(np.percentile(v, 90)), 4),
                    "median_over_reference": round(float(np.median(v)) / ref, 3),
                }
            )
        )
    v = np.array(icp)
    print(
        json.dumps(
            {
                "bench": "icp_point_to_line",
                "pairs": len(icp),
                "step_m": 0.3,
                "median_ms": round(float(np.median(v)), 4),
                "p90_ms": round(float(np.percentile(v, 90)), 4),
                "median_over_reference": round(float(np.median(v)) / ref, 3),
            }
        )
    )
    print(json.dumps({"bench": "extract_counts", **counts}))


if __name__ == "__main__":
    main()
