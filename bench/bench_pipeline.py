"""End-to-end cost of `semslam run`: real-time factor (robot time / wall time) and peak
memory, for ground runs of several durations (lidar only; lidar + camera), and how the
cost grows with duration. Each case runs in a fresh process (peak RSS is per process).

    .venv/bin/python bench/bench_pipeline.py            # 600 s and 3600 s (slow: simulates first)
    .venv/bin/python bench/bench_pipeline.py --quick    # 120 s and 600 s
    .venv/bin/python bench/bench_pipeline.py --lidar-only --durations 600 3600

Prints one JSON object per line. Targets (issue 10): lidar only >= 100x real time,
lidar + camera >= 20x, peak memory <= 500 MB for a 1-hour run, 3600 s <= 6.5x the 600 s cost.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SEMSLAM = [sys.executable, "-m", "semslam"]


def timed(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    # ru_maxrss of children is the largest child so far: run the biggest case last
    return wall, max(peak, before) / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--quick", action="store_true", help="120 s and 600 s instead of 600 s and 3600 s"
    )
    ap.add_argument(
        "--durations", type=int, nargs=2, metavar=("SHORT", "LONG"), help="the two durations (s)"
    )
    ap.add_argument("--lidar-only", action="store_true", help="skip the lidar + camera cases")
    ap.add_argument("--world", default="park")
    ap.add_argument("--keep", metavar="DIR", help="keep runs and maps here")
    args = ap.parse_args()
    durations = (
        list(args.durations) if args.durations else ([120, 600] if args.quick else [600, 3600])
    )
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="semslam-bench-"))
    results = {}
    cases = [("lidar,odometry", False)] + (
        [] if args.lidar_only else [("lidar,odometry,camera", True)]
    )
    for sensors, camera in cases:
        for d in durations:
            run = work / f"{args.world}-{d}{'-cam' if camera else ''}"
            if not (run / "run.json").exists():
                cmd = [
                    *SEMSLAM,
                    "simulate",
                    args.world,
                    "--duration",
                    str(d),
                    "--seed",
                    "1",
                    "-q",
                    "--out",
                    str(run),
                ]
                subprocess.run([*cmd, *([] if camera else ["--no-camera"])], check=True, cwd=ROOT)
            wall, peak = timed(
                [
                    *SEMSLAM,
                    "run",
                    str(run),
                    "--sensors",
                    sensors,
                    "-q",
                    "--out",
                    str(work / f"map-{run.name}"),
                ]
            )
            results[(sensors, d)] = wall
            print(
                json.dumps(
                    {
                        "bench": "pipeline",
                        "world": args.world,
                        "sensors": sensors,
                        "duration_s": d,
                        "wall_s": round(wall, 2),
                        "real_time_factor": round(d / wall, 1),
                        "peak_rss_mb": round(peak, 1),
                    }
                ),
                flush=True,
            )
        short, long_ = durations
        ratio = results[(sensors, long_)] / results[(sensors, short)]
        print(
            json.dumps(
                {
                    "bench": "pipeline-scaling",
                    "sensors": sensors,
                    "durations_s": [short, long_],
                    "cost_ratio": round(ratio, 2),
                    "duration_ratio": long_ / short,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
