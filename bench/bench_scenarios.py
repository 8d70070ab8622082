"""Issue 5 scenario figures: ATE and association quality of each back-end on the synthetic
`park` and `office` worlds (ground robot, lidar landmarks and wheel odometry only).

    .venv/bin/python bench/bench_scenarios.py              # seeds 0-4, isam2 + ekf + fastslam
    .venv/bin/python bench/bench_scenarios.py --backends fastslam --seeds 0 1
    .venv/bin/python bench/bench_scenarios.py --worlds park --duration 120 --cache /tmp/sc

Runs are simulated once (`--no-camera`) and cached in `--cache`; maps are rebuilt every
time. Each case runs `semslam run` and `semslam eval --json` in child processes and
prints one JSON object per line: world, seed, backend, ate_rmse_m, association_precision,
association_recall, landmarks, wall_s and cpu_s (the `semslam run` wall and CPU time; the
CPU time is what to compare on a shared machine). A summary line per
world and back-end (`"summary": true`) gives the worst and mean figures against the
targets (issue 5): iSAM2 ATE <= 0.10 m, EKF <= 0.25 m, FastSLAM <= 0.30 m; precision >=
0.99 and recall >= 0.95 for every back-end. Benchmarks print figures and never assert.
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
ATE_TARGET = {"isam2": 0.10, "batch": 0.10, "ekf": 0.25, "fastslam": 0.30}
PRECISION_TARGET = 0.99
RECALL_TARGET = 0.95


def simulate(cache: Path, world: str, seed: int, duration: int) -> Path:
    """The cached run folder, simulated on first use."""
    run = cache / f"{world}-{duration}s-seed{seed}"
    if not (run / "run.json").exists():
        subprocess.run(
            [
                *SEMSLAM,
                "simulate",
                world,
                "--duration",
                str(duration),
                "--seed",
                str(seed),
                "--no-camera",
                "-q",
                "--out",
                str(run),
            ],
            check=True,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
    return run


def run_case(run: Path, out: Path, backend: str, config: str | None) -> dict[str, object]:
    """Build the map with one back-end and evaluate it against the run's truth."""
    cmd = [
        *SEMSLAM,
        "run",
        str(run),
        "--backend",
        backend,
        "--sensors",
        "lidar,odometry",
        "-q",
        "--out",
        str(out),
    ]
    if config:
        cmd[len(SEMSLAM) + 1 : len(SEMSLAM) + 1] = ["--config", config]  # after `run`
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    ev = subprocess.run(
        [*SEMSLAM, "eval", str(out), "--truth", str(run), "--json"],
        check=True,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    report = json.loads(ev.stdout)
    stats = json.loads((out / "manifest.json").read_text()).get("provenance", {}).get("stats", {})
    return {
        "ate_rmse_m": report.get("ate_rmse_m"),
        "association_precision": report.get("association_precision"),
        "association_recall": report.get("association_recall"),
        "landmarks": report.get("landmarks"),
        # whole-graph re-solves of the iSAM2 divergence guard (null for other back-ends)
        "isam2_recoveries": stats.get("isam2_recoveries"),
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
    }


def summary(world: str, backend: str, rows: list[dict[str, object]]) -> dict[str, object]:
    """Worst and mean figures of one world and back-end over the seeds that ran."""

    def figures(key: str) -> list[float]:
        return [float(v) for r in rows if isinstance(v := r.get(key), int | float)]

    ate, prec, rec = (
        figures("ate_rmse_m"),
        figures("association_precision"),
        figures("association_recall"),
    )
    out: dict[str, object] = {"summary": True, "world": world, "backend": backend}
    out["seeds"] = [r["seed"] for r in rows]
    out["failed"] = sum(1 for r in rows if "error" in r)
    out["ate_target"] = ATE_TARGET.get(backend)
    if ate:
        out["ate_max"] = round(max(ate), 4)
        out["ate_mean"] = round(sum(ate) / len(ate), 4)
        out["ate_ok"] = max(ate) <= ATE_TARGET.get(backend, float("inf"))
    if prec:
        out["precision_min"] = round(min(prec), 4)
        out["precision_ok"] = min(prec) >= PRECISION_TARGET
    if rec:
        out["recall_min"] = round(min(rec), 4)
        out["recall_mean"] = round(sum(rec) / len(rec), 4)
        out["recall_ok"] = min(rec) >= RECALL_TARGET
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--worlds", nargs="+", default=["park", "office"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--backends", nargs="+", default=["isam2", "ekf", "fastslam"])
    ap.add_argument("--duration", type=int, default=600, help="seconds of robot time")
    ap.add_argument("--cache", default="/tmp/semslam-scenarios", help="run cache folder")
    ap.add_argument("--config", help="a TOML config passed to `semslam run`")
    ap.add_argument("--simulate-only", action="store_true", help="only fill the run cache")
    ap.add_argument(
        "--maps",
        help="folder for the map bundles (default: a new maps-* folder in the cache, so "
        "that benchmarks sharing a cache do not overwrite each other's maps)",
    )
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    maps = Path(args.maps) if args.maps else Path(tempfile.mkdtemp(prefix="maps-", dir=cache))
    print(f"bench_scenarios: maps in {maps}", file=sys.stderr)
    for world in args.worlds:
        by_backend: dict[str, list[dict[str, object]]] = {b: [] for b in args.backends}
        for seed in args.seeds:
            run = simulate(cache, world, seed, args.duration)
            if args.simulate_only:
                continue
            for backend in args.backends:
                row: dict[str, object] = {"world": world, "seed": seed, "backend": backend}
                try:
                    row.update(run_case(run, maps / f"{run.name}-{backend}", backend, args.config))
                except subprocess.CalledProcessError as err:
                    row["error"] = f"exit {err.returncode}: {' '.join(map(str, err.cmd[2:4]))}"
                print(json.dumps(row), flush=True)
                by_backend[backend].append(row)
        if not args.simulate_only:
            for backend, rows in by_backend.items():
                print(json.dumps(summary(world, backend, rows)), flush=True)


if __name__ == "__main__":
    main()
