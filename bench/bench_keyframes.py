"""Keyframe spacing study (issue 10's speed against every quality bound of the issues):
each run folder mapped by `semslam run` once per keyframe setting
(``pipeline.keyframe_distance`` m, ``pipeline.keyframe_angle`` rad), each map evaluated by
`semslam eval --json` against the run's truth.

    .venv/bin/python bench/bench_keyframes.py --runs RUN [RUN ...] --settings 0.2,0.2 0.4,0.2
    .venv/bin/python bench/bench_keyframes.py --runs RUN ... --sensors lidar,odometry \\
        --settings 0.2,0.2 0.3,0.2 0.4,0.2 0.5,0.2 --out /tmp/kf --base extra.toml

Each map is built in a fresh process; its CPU (user + system, ``os.wait4`` of that child:
the machine is shared, so wall time is not compared) and peak RSS are recorded. ``--base``
names a TOML file whose other settings go with every setting (its own ``[pipeline]``
keyframe keys are overridden). Settings are run one after the other for each run folder
(the same minutes for the figures being compared).

Prints one JSON object per map: run, setting, keyframes (poses), CPU, the 1-minute load,
the per-stage CPU of the manifest, and what the issues bound: ATE RMSE, landmark RMSE,
association precision / recall, navigable accuracy and false-navigable rate per platform,
terrain mIoU. Benchmarks print figures and never assert.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SEMSLAM = [sys.executable, "-m", "semslam"]

#: the eval figures reported (``semslam eval --json`` keys)
EVAL_KEYS = (
    "poses",
    "ate_rmse_m",
    "landmark_rmse_m",
    "landmarks",
    "landmarks_matched",
    "association_precision",
    "association_recall",
    "navigable_accuracy",
    "false_navigable_rate_by_platform",
    "false_navigable_rate",
    "terrain_miou",
)


def parse_setting(text: str) -> tuple[float, float]:
    try:
        d, a = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a setting is DISTANCE,ANGLE, got {text!r}") from None
    if not (d >= 0 and a >= 0):
        raise argparse.ArgumentTypeError(f"distance and angle must be >= 0, got {text!r}")
    return d, a


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (int, float)):
        return repr(v)
    raise SystemExit(f"bench: cannot write TOML value {v!r}")


def _toml_tables(d: dict[str, Any], prefix: str = "") -> list[str]:
    lines: list[str] = []
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    if scalars and prefix:
        lines.append(f"[{prefix}]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += _toml_tables(v, f"{prefix}.{k}" if prefix else k)
    return lines


def write_config(path: Path, base: dict[str, Any], distance: float, angle: float) -> None:
    """``base`` with ``[pipeline] keyframe_distance / keyframe_angle`` set."""
    cfg = json.loads(json.dumps(base))
    cfg.setdefault("pipeline", {})
    cfg["pipeline"]["keyframe_distance"] = distance
    cfg["pipeline"]["keyframe_angle"] = angle
    path.write_text("\n".join(_toml_tables(cfg)) + "\n")


def timed(cmd: list[str]) -> tuple[float, float, float]:
    """CPU seconds (user + system), wall seconds and peak RSS (KiB) of one child process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed with exit status {status}")
    return usage.ru_utime + usage.ru_stime, wall, float(usage.ru_maxrss)


def stage_cpu(bundle: Path) -> dict[str, float]:
    prov = json.loads((bundle / "manifest.json").read_text()).get("provenance", {})
    timings = prov.get("stage_seconds", {})
    return {k: round(v, 3) for k, v in timings.items() if k.endswith("_cpu")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders")
    ap.add_argument(
        "--settings",
        nargs="+",
        type=parse_setting,
        default=[(0.2, 0.2)],
        help="DISTANCE,ANGLE pairs (m, rad)",
    )
    ap.add_argument("--sensors", default="", help="semslam run --sensors (default: every)")
    ap.add_argument("--base", type=Path, help="TOML with the other settings of every map")
    ap.add_argument("--out", type=Path, required=True, help="folder for the maps (kept)")
    ap.add_argument("--keep", action="store_true", help="keep the bundles (default: removed)")
    args = ap.parse_args(argv)
    try:
        base = tomllib.loads(args.base.read_text()) if args.base else {}
    except (OSError, tomllib.TOMLDecodeError) as err:
        print(f"bench: cannot read --base {args.base}: {err}", file=sys.stderr)
        return 2
    for r in args.runs:
        if not (r / "run.json").is_file():
            print(f"bench: {r} is not a run folder (no run.json)", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    tag = args.sensors.replace(",", "+") or "all"
    for run in args.runs:
        for d, a in args.settings:
            name = f"{run.name}.{tag}.d{d:g}.a{a:g}"
            conf = args.out / f"{name}.toml"
            write_config(conf, base, d, a)
            bundle = args.out / name
            cmd = [*SEMSLAM, "run", str(run), "--out", str(bundle), "--config", str(conf), "-q"]
            if args.sensors:
                cmd += ["--sensors", args.sensors]
            cpu, wall, peak = timed(cmd)
            load = os.getloadavg()[0]
            ev = subprocess.run(
                [*SEMSLAM, "eval", str(bundle), "--truth", str(run), "--json"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                check=False,
            )
            if ev.returncode != 0:
                raise SystemExit(f"bench: eval of {bundle} failed: {ev.stderr.strip()}")
            report = json.loads(ev.stdout)
            row: dict[str, Any] = {
                "run": str(run),
                "sensors": args.sensors or "all",
                "keyframe_distance": d,
                "keyframe_angle": a,
                "cpu_s": round(cpu, 2),
                "wall_s": round(wall, 2),
                "peak_rss_kib": round(peak),
                "load1": round(load, 2),
                **{k: report.get(k) for k in EVAL_KEYS},
                "stage_cpu": stage_cpu(bundle),
            }
            (args.out / f"{name}.eval.json").write_text(json.dumps(report))
            print(json.dumps(row), flush=True)
            if not args.keep:
                subprocess.run(["rm", "-rf", str(bundle)], check=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
