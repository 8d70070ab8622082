"""Benchmark: simulate 600 s of the ground robot with lidar and camera on ``park``.

Prints JSON lines (never asserts timings): wall time (and, for the total, CPU time: the machine may be shared) of ``simulate()`` (motion, encoders,
velocities, lidar, truth), of rendering every camera frame, of ``Run.save`` (which
renders the frames again and encodes PNGs), and the peak resident memory.
Target (issue 3): <= 60 s and <= 2 GB on one core.

    .venv/bin/python bench/bench_simulate.py [--duration 600] [--world park]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

from datasets_synthetic import SimulationConfig, load_world, simulate


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def emit(**fields: object) -> None:
    print(json.dumps(fields, sort_keys=True), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--world", default="park")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-save", action="store_true", help="skip the Run.save measurement")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    world = load_world(args.world)
    t_world = time.perf_counter() - t0
    emit(
        bench="world", world=args.world, seconds=round(t_world, 3), peak_rss_mb=round(_peak_mb(), 1)
    )
    t0 = time.perf_counter()
    run = simulate(world, "ground", args.duration, args.seed, SimulationConfig())
    t_sim = time.perf_counter() - t0
    emit(
        bench="simulate",
        world=args.world,
        duration_s=args.duration,
        seconds=round(t_sim, 3),
        scans=len(run.lidar) if run.lidar else 0,
        encoder_samples=len(run.encoders) if run.encoders else 0,
        peak_rss_mb=round(_peak_mb(), 1),
    )
    cam = run.cameras["front"]
    cam.frame(0)  # orthophoto and texture pyramids are built on first use
    t0 = time.perf_counter()
    for i in range(len(cam)):
        cam.frame(i)
    t_render = time.perf_counter() - t0
    emit(
        bench="render",
        frames=len(cam),
        seconds=round(t_render, 3),
        ms_per_frame=round(1000 * t_render / max(len(cam), 1), 2),
        peak_rss_mb=round(_peak_mb(), 1),
    )
    t_save = 0.0
    if not args.no_save:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            path = run.save(Path(tmp) / "run")
            t_save = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        emit(
            bench="save",
            seconds=round(t_save, 3),
            run_mb=round(size / 1e6, 1),
            peak_rss_mb=round(_peak_mb(), 1),
        )
    emit(
        bench="total",
        cpu_s=round(_cpu_s(), 3),
        world=args.world,
        duration_s=args.duration,
        simulate_plus_render_s=round(t_world + t_sim + t_render, 3),
        simulate_plus_save_s=round(t_world + t_sim + t_save, 3),
        ratio_to_real_time=round((t_world + t_sim + t_render) / args.duration, 4),
        peak_rss_mb=round(_peak_mb(), 1),
        target_s=60.0,
        target_mb=2048.0,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
