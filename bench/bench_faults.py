"""ATE of the clean run vs the same run (same seed) with one sensor fault, per world and seed.

    .venv/bin/python bench/bench_faults.py                      # office + park, 120 s, 5 seeds
    .venv/bin/python bench/bench_faults.py --worlds office --seeds 0 1 --duration 60

Lidar and odometry faults run with ``--sensors lidar,odometry`` (no camera simulated);
camera faults with ``--sensors lidar,odometry,camera``. Prints one JSON object per line
(one per world, seed and fault, with the clean ATE beside it and the pipeline's degradation
counters), then one summary line per fault. Target (issue 11): ATE under each fault
<= 2x the clean run's, and no crash.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from dataclasses import replace
from typing import Any

import numpy as np

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.faults import FAULT_NAMES, apply_faults
from semslam.config import SemslamConfig
from semslam.core.run import Run
from semslam.facade import map_from_run
from semslam.scoring import evaluate

CAMERA_FAULTS = ("camera_blur", "camera_overexposure", "camera_missing")
DEGRADATION = (
    "scans_few_beams",
    "scan_match_failures",
    "odometry_disagreements",
    "stamp_anomalies",
    "camera_frames_missing",
    "camera_keyframes_featureless",
    "isolated_returns_dropped",
)


def one(clean: Run, seed: int, fault: str, camera: bool) -> dict[str, Any]:
    # the same as simulating with SimulationConfig(faults=fault) (tests/datasets_synthetic/
    # test_faults.py checks it), without simulating the clean streams again
    run = apply_faults(clean, fault, seed)
    cfg = SemslamConfig()
    sensors = "lidar,odometry,camera" if camera else "lidar,odometry"
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, sensors=sensors))
    t0 = time.perf_counter()
    try:
        built = map_from_run(run, cfg)
    except Exception as err:  # the figure to report is the crash itself
        return {"crash": f"{type(err).__name__}: {err}", "trace": traceback.format_exc(limit=3)}
    stats = built.map.provenance.get("stats", {})
    out: dict[str, Any] = {
        "ate_rmse_m": evaluate(built.map, run)["ate_rmse_m"],
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    out.update({k: stats.get(k) for k in DEGRADATION if k in stats})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--worlds", nargs="+", default=["office", "park"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--faults", nargs="+", default=list(FAULT_NAMES))
    args = ap.parse_args()
    ratios: dict[str, list[float]] = {f: [] for f in args.faults}
    crashes: dict[str, int] = {f: 0 for f in args.faults}
    for world in args.worlds:
        for seed in args.seeds:
            clean: dict[bool, dict[str, Any]] = {}
            runs: dict[bool, Run] = {}
            for fault in args.faults:
                camera = fault in CAMERA_FAULTS
                if camera not in clean:
                    sim = SimulationConfig(camera=camera)
                    runs[camera] = simulate(world, "ground", args.duration, seed, sim)
                    clean[camera] = one(runs[camera], seed, "", camera)
                    print(
                        json.dumps(
                            {"world": world, "seed": seed, "fault": "none", "camera": camera}
                            | clean[camera]
                        ),
                        flush=True,
                    )
                res = one(runs[camera], seed, fault, camera)
                row = {"world": world, "seed": seed, "fault": fault, "camera": camera} | res
                base = clean[camera].get("ate_rmse_m")
                if "crash" in res:
                    crashes[fault] += 1
                elif base:
                    row["ratio"] = round(res["ate_rmse_m"] / base, 3)
                    ratios[fault].append(row["ratio"])
                print(json.dumps(row), flush=True)
    for fault in args.faults:
        r = ratios[fault]
        print(
            json.dumps(
                {
                    "summary": fault,
                    "runs": len(r) + crashes[fault],
                    "crashes": crashes[fault],
                    "ratio_median": float(np.median(r)) if r else None,
                    "ratio_max": max(r) if r else None,
                    "within_2x": sum(x <= 2.0 for x in r),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
