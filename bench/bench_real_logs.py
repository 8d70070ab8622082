"""Real logs end to end: Victoria Park (trees, GPS), Freiburg 079 (perturbed odometry,
corrected poses as reference), the CCNY ROS bag (lidar only). Prints per log the wall
time, the real-time factor and, where the log has a reference, the ATE after alignment;
writes each map bundle and plot under --out.

    .venv/bin/python bench/bench_real_logs.py --out bench_out/real
    .venv/bin/python bench/bench_real_logs.py --only freiburg_079 --config configs/freiburg.toml
    .venv/bin/python bench/bench_real_logs.py --only victoria_park --until 300

``--config`` applies one TOML file to every log chosen; ``--until S`` keeps the first S
seconds of each log. The real-time factor is given against wall time and against this
process's CPU time (one core: the machine may be shared). Where the log has a reference,
the ATE of its dead reckoning (the odometry stream alone, aligned the same way) is printed
beside the map's.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from semslam.config import load_config
from semslam.core.run import Run
from semslam.evaluation import reference_report
from semslam.facade import map_from_run
from semslam.inputs import load_input_run
from semslam.logs.perturb import perturb_odometry
from semslam.logs.slice import first_seconds
from semslam.scoring import evaluate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

LOGS = {
    "victoria_park": ("victoria_park/victoria_park_ascii.zip", "victoria-park", False),
    "freiburg_079": ("carmen/freiburg-079-corrected.log.gz", "carmen", True),
    "ccny_rosbag": ("rosbag/laser_scan_matcher_demo.bag", "rosbag", False),
}


def dead_reckoning_ate(run: Run) -> float | None:
    """ATE of the run's odometry stream against its position reference (same alignment
    as the map's), ``None`` without either."""
    if run.odometry is None or run.reference is None or len(run.odometry) < 2:
        return None
    ref = run.reference
    return float(reference_report(run.odometry, ref.stamps, ref.xy)["ate_rmse_m"])


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench_out/real")
    ap.add_argument("--only", choices=sorted(LOGS), action="append")
    ap.add_argument("--config", default=None, help="TOML configuration (default: built-in)")
    ap.add_argument("--until", type=float, default=None, help="keep the first S seconds")
    args = ap.parse_args()
    out = Path(args.out)
    config = load_config(args.config)
    for name in args.only or list(LOGS):
        rel, fmt, perturb = LOGS[name]
        path = DATA / rel
        if not path.exists():
            print(json.dumps({"bench": "real-log", "log": name, "skipped": f"{path} not found"}))
            continue
        run = load_input_run(path, fmt)
        if args.until is not None:
            run = first_seconds(run, args.until)
        if perturb:
            run = perturb_odometry(run, 0.05, 1.0, seed=0)
        t0, c0 = time.perf_counter(), time.process_time()
        result = map_from_run(run, config, source=str(path))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        result.map.save(out / name)
        report = evaluate(result.map, run) if run.reference is not None else {}
        duration = run.duration_ns() / 1e9
        print(
            json.dumps(
                {
                    "bench": "real-log",
                    "log": name,
                    "duration_s": round(duration, 1),
                    "wall_s": round(wall, 1),
                    "real_time_factor": round(duration / wall, 1),
                    "cpu_s": round(cpu, 1),
                    "cpu_real_time_factor": round(duration / cpu, 1),
                    "config": args.config,
                    "poses": len(result.map.trajectory),
                    "landmarks": len(result.map.landmarks),
                    "ate_rmse_m": report.get("ate_rmse_m"),
                    "dead_reckoning_ate_m": dead_reckoning_ate(run),
                    "stage_seconds": {
                        k: round(v, 2)
                        for k, v in result.map.provenance.get("stage_seconds", {}).items()
                    },
                    "reference": run.info.get("reference"),
                }
            ),
            flush=True,
        )
        try:
            from semslam.plots import plot_map

            plot_map(result.map, out=out / f"{name}.png")
        except Exception as err:  # plotting is a convenience here
            print(json.dumps({"bench": "real-log", "log": name, "plot_error": str(err)}))


if __name__ == "__main__":
    main()
