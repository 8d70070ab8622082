"""End-to-end cost of `semslam run`: real-time factor (robot time / wall time) and peak
memory, for ground runs of several durations (lidar only; lidar + camera), and how the
cost grows with duration. Each case runs in a fresh process (peak RSS is per process).

    .venv/bin/python bench/bench_pipeline.py            # 600 s and 3600 s (slow: simulates first);
                                                        # lidar + camera: 600 s only (--camera-long)
    .venv/bin/python bench/bench_pipeline.py --quick    # 120 s and 600 s
    .venv/bin/python bench/bench_pipeline.py --lidar-only --durations 600 3600
    .venv/bin/python bench/bench_pipeline.py --runs RUN600 RUN3600   # existing run folders
    .venv/bin/python bench/bench_pipeline.py --runs RUN600 RUN3600 --repeat 2 --compare-with OLD
        # OLD: another source tree (``git archive REV | tar -x -C OLD``), run case by case
        # next to this one, alternating which goes first (this host's speed moves 10-40 %
        # within the day: only figures of the same minutes compare)

Prints one JSON object per line: wall and CPU seconds (the machine is shared: the CPU
figures are the ones to compare), real-time factors on both, peak RSS of that process
(KiB as ``/usr/bin/time`` prints it, MiB, and SI MB: the target's unit),
the per-stage CPU and wall seconds from the bundle's manifest, and the 1-minute load
average at the end of the case. Targets (issue 10, one core): lidar
only >= 100x real time, lidar + camera >= 20x, peak memory <= 500 MB for a 1-hour run,
3600 s <= 6.5x the 600 s cost. With ``--repeat``, the scaling line takes each case's
median CPU; with ``--compare-with``, each case's line names the tree it ran (``code``) and
a ``pipeline-compare`` line gives this tree's median CPU and peak over the other's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
SEMSLAM = [sys.executable, "-m", "semslam"]


def timed(cmd: list[str], tree: Path = ROOT) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (user + system) and peak RSS (KiB: Linux's ``ru_maxrss``,
    what ``/usr/bin/time`` calls kbytes) of one child process run from source tree
    ``tree`` (``os.wait4`` gives that child's own resource usage, not the maximum so
    far)."""
    env = dict(os.environ)
    if tree != ROOT:
        env["PYTHONPATH"] = str(tree)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=tree, stdout=subprocess.DEVNULL, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed with exit status {proc.returncode}")
    return wall, usage.ru_utime + usage.ru_stime, float(usage.ru_maxrss)


def peak_figures(kib: float) -> dict[str, float]:
    """A peak RSS in KiB, and in MiB and SI megabytes: the target's 500 MB are read in
    SI units (488,281 KiB), the stricter of the two."""
    return {
        "peak_rss_kib": round(kib),
        "peak_rss_mib": round(kib / 1024.0, 1),
        "peak_rss_mb": round(kib * 1024.0 / 1e6, 1),
    }


#: issue 10's peak for a 1-hour run, in SI megabytes
PEAK_TARGET_MB = 500.0


def stage_seconds(bundle: Path) -> tuple[dict[str, float], dict[str, float]]:
    """Per-stage CPU and wall seconds the run recorded in its manifest (the CPU entries
    are ``<stage>_cpu``)."""
    try:
        prov = json.loads((bundle / "manifest.json").read_text()).get("provenance", {})
    except (OSError, json.JSONDecodeError):
        return {}, {}
    stages = prov.get("stage_seconds", {})
    cpu = {k[: -len("_cpu")]: round(float(v), 2) for k, v in stages.items() if k.endswith("_cpu")}
    wall = {k: round(float(v), 2) for k, v in stages.items() if not k.endswith("_cpu")}
    return cpu, wall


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
    ap.add_argument(
        "--camera-long",
        action="store_true",
        help="also the long lidar + camera case (simulating an hour of camera frames is slow)",
    )
    ap.add_argument("--world", default="park")
    ap.add_argument("--keep", metavar="DIR", help="keep runs and maps here")
    ap.add_argument("--repeat", type=int, default=1, help="run each case this many times")
    ap.add_argument(
        "--compare-with",
        metavar="TREE",
        help="another source tree (a git archive of an older commit) to run each case with "
        "too, alternating with this one",
    )
    ap.add_argument(
        "--runs",
        nargs=2,
        metavar=("SHORT", "LONG"),
        help="existing run folders (without camera) for the lidar-only cases instead of "
        "simulating; their durations come from their run.json; implies --lidar-only",
    )
    args = ap.parse_args()
    if args.repeat < 1:
        raise SystemExit("bench: --repeat must be at least 1")
    trees = [ROOT]
    if args.compare_with:
        other = Path(args.compare_with).resolve()
        if not (other / "semslam" / "__main__.py").is_file():
            raise SystemExit(f"bench: {other} is not a semslam source tree")
        trees.append(other)
    given: dict[int, Path] = {}
    world_of: dict[int, str] = {}
    if args.runs:
        for folder in args.runs:
            try:
                meta = json.loads((Path(folder) / "run.json").read_text())
                given[round(float(meta["duration_s"]))] = Path(folder).resolve()
                world_of[round(float(meta["duration_s"]))] = str(meta.get("world") or "?")
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise SystemExit(f"bench: {folder} is not a run folder ({err})") from None
        if len(given) != 2:
            raise SystemExit("bench: --runs needs two runs of different durations")
        args.lidar_only = True
    durations = (
        sorted(given)
        if given
        else list(args.durations)
        if args.durations
        else ([120, 600] if args.quick else [600, 3600])
    )
    work = (
        Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="semslam-bench-"))
    ).resolve()
    cpus: dict[tuple[Path, str, int], list[float]] = {}
    peaks: dict[tuple[Path, str, int], list[float]] = {}
    stages: dict[tuple[Path, str, int], dict[str, float]] = {}
    cases = [("lidar,odometry", False)] + (
        [] if args.lidar_only else [("lidar,odometry,camera", True)]
    )
    for sensors, camera in cases:
        todo = durations if (args.camera_long or not camera) else durations[:1]
        for d in todo:
            run = given.get(d, work / f"{args.world}-{d}{'-cam' if camera else ''}")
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
            for r in range(args.repeat):
                # alternate which tree goes first: neither always meets the same minute
                for t, tree in enumerate(trees if r % 2 == 0 else trees[::-1]):
                    out = work / f"map-{args.world}-{d}{'-cam' if camera else ''}-{r}-{t}"
                    wall, cpu, peak = timed(
                        [*SEMSLAM, "run", str(run), "--sensors", sensors, "-q", "--out", str(out)],
                        tree,
                    )
                    key = (tree, sensors, d)
                    cpus.setdefault(key, []).append(cpu)
                    peaks.setdefault(key, []).append(peak)
                    target = 20.0 if camera else 100.0
                    stage_cpu, stage_wall = stage_seconds(out)
                    stages[key] = stage_cpu
                    print(
                        json.dumps(
                            {
                                "bench": "pipeline",
                                "code": "." if tree == ROOT else str(tree),
                                "world": world_of.get(d, args.world),
                                "sensors": sensors,
                                "duration_s": d,
                                "wall_s": round(wall, 2),
                                "cpu_s": round(cpu, 2),
                                "real_time_factor": round(d / wall, 1),
                                "real_time_factor_cpu": round(d / cpu, 1),
                                "real_time_factor_target": target,
                                **peak_figures(peak),
                                "peak_rss_target_mb": PEAK_TARGET_MB if d >= 3600 else None,
                                "stage_cpu_s": stage_cpu,
                                "stage_wall_s": stage_wall,
                                "load_1min": round(os.getloadavg()[0], 2),
                            }
                        ),
                        flush=True,
                    )
            if len(trees) > 1:
                this, that = (trees[0], sensors, d), (trees[1], sensors, d)
                print(
                    json.dumps(
                        {
                            "bench": "pipeline-compare",
                            "sensors": sensors,
                            "duration_s": d,
                            "other": str(trees[1]),
                            "cpu_s": [round(median(cpus[this]), 2), round(median(cpus[that]), 2)],
                            "cpu_ratio": round(median(cpus[this]) / median(cpus[that]), 3),
                            "peak_rss_kib": [
                                round(median(peaks[this])),
                                round(median(peaks[that])),
                            ],
                        }
                    ),
                    flush=True,
                )
        if len(todo) < 2:
            continue
        short, long_ = durations
        for tree in trees:
            a_key, b_key = (tree, sensors, short), (tree, sensors, long_)
            # CPU seconds: the machine is shared, wall time carries the other processes' load
            ratio = median(cpus[b_key]) / median(cpus[a_key])
            # which stages grow faster than the duration
            a, b = stages[a_key], stages[b_key]
            stage_ratio = {k: round(b[k] / a[k], 2) for k in sorted(a) if k in b and a[k] > 0}
            print(
                json.dumps(
                    {
                        "bench": "pipeline-scaling",
                        "code": "." if tree == ROOT else str(tree),
                        "sensors": sensors,
                        "durations_s": [short, long_],
                        "cost_ratio_cpu": round(ratio, 2),
                        "duration_ratio": long_ / short,
                        # issue 10: a 6x longer run may cost at most 6.5x (linear, some slack)
                        "cost_ratio_target": round(6.5 * (long_ / short) / 6.0, 2),
                        "stage_cost_ratio_cpu": stage_ratio,
                    }
                ),
                flush=True,
            )


if __name__ == "__main__":
    main()
