"""Issue 6 loop-closure figures: ATE RMSE of the same run with loop closure off and on,
the loops accepted, how many of them are false against the truth, and the cost of the
loop-closure stage, on the synthetic `office` and `park` worlds (ground robot, lidar and
wheel odometry, no camera).

    .venv/bin/python bench/bench_loops.py                       # office + park, seeds 0-4, 600 s
    .venv/bin/python bench/bench_loops.py --worlds park --seeds 4 --cache /tmp/runs
    .venv/bin/python bench/bench_loops.py --runs RUN [RUN ...]  # existing run folders
    .venv/bin/python bench/bench_loops.py --config my.toml --jobs 2
    .venv/bin/python bench/bench_loops.py --reuse-off previous.jsonl   # loops-off ATEs from there
    .venv/bin/python bench/bench_loops.py --worlds park --seeds 4 --oracle attempts

The configuration is `configs/pose_graph.toml` unless `--config` names another (the pose
graph without landmark factors and with the wide loop verifier, where the issue's target
is measured). Runs are simulated once (`--no-camera`) into `--cache` by
`bench_scenarios.simulate`. Each run is mapped twice in a worker process, in memory
(`semslam.pipeline.Pipeline`, no layers): with `pipeline.loops.enabled` false and true.

A loop is **false** when its measured relative pose is more than 0.5 m or 0.2 rad from
the truth's (the true poses at the measurement's two stamps). The bench keeps every
accepted closure by handing the pipeline a `LoopCloser` that registers itself
(`semslam.loops.LoopCloser.closures` holds the measurements).

Prints one JSON object per run: ate_off_m, ate_on_m, change_pct, loops_accepted,
loops_wide, loop_attempts, false_loops, the largest loop error (m, rad), the CPU of the
`loop_closure` stage and of the whole pipeline (process CPU: the machine is shared) and
the 1-minute load average; then a summary line (`"summary": true`) against the target:
change <= -50 % and no false loop on every run. Benchmarks print figures and never assert.

With a camera (runs simulated with it, ``--runs RUN ... --sensors lidar,odometry,camera``),
place recognition adds candidates; those no scan verifier matches may give heading-only
loops (``camera_yaw_sigma``), reported as loops_heading_only and counted false when their
yaw is more than 0.2 rad off the truth's or their keyframes were truly more than 10 m
apart. The loops-off map does not use the camera (no visual landmarks), so
``--reuse-off`` may take the lidar-only run's ATE.

``--oracle`` measures what loop closure could give at best (a bound, not the loop
closer): ``attempts`` verifies every attempt the closer makes (its own candidates) with
the truth's relative pose of the two keyframes; ``revisits`` also takes the candidates
from the true poses (the nearest keyframe truly within ``loops.search_radius``, with the
same separation, cooldown and view tests), so even revisits the estimate has drifted
away from are closed. Each oracle loop has the covariance ``--oracle-sigma`` (m, rad).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_scenarios import simulate  # noqa: E402

import semslam.pipeline as pipeline_module  # noqa: E402
from semslam.config import SemslamConfig, load_config  # noqa: E402
from semslam.core.observations import RelativePoseMeasurement  # noqa: E402
from semslam.core.run import load_run  # noqa: E402
from semslam.core.se2 import Pose2, wrap  # noqa: E402
from semslam.evaluation import ate  # noqa: E402
from semslam.loops import LoopCloser  # noqa: E402

#: a loop farther than this from the truth's relative pose is false (m, rad)
FALSE_XY = 0.5
FALSE_THETA = 0.2
#: a heading-only loop (place recognition's yaw, no position) is false when its yaw is
#: more than FALSE_THETA off the truth's or its keyframes were truly further apart than
#: this (m): not views of one place
FALSE_HEADING_XY = 10.0
#: the issue's target: loop closure lowers the ATE RMSE by at least this fraction
TARGET_CHANGE = -0.5
DEFAULT_CONFIG = ROOT / "configs" / "pose_graph.toml"

#: the loop closers the pipeline made in this process
_CLOSERS: list[LoopCloser] = []
#: the oracle mode ("", "attempts", "revisits"), its loops' standard deviations (m, rad)
#: and the run's true trajectory, for the loop closers of this process
_ORACLE: dict[str, Any] = {"mode": "", "sigma": (0.02, 0.005), "truth": None}


class _KeptLoopCloser(LoopCloser):
    """A :class:`LoopCloser` the bench can read back after the run (and, with an oracle
    mode, whose loops are the truth's)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._true: list[np.ndarray] = []
        _CLOSERS.append(self)

    def _true_pose(self, k: int) -> np.ndarray:
        while len(self._true) <= k:
            stamp = self.scan(len(self._true)).stamp
            self._true.append(_ORACLE["truth"].interpolate(np.array([stamp], np.int64))[0])
        return self._true[k]

    def proximity_candidate(self, k: int, backend: Any = None) -> int | None:
        if _ORACLE["mode"] != "revisits":
            return super().proximity_candidate(k, backend)
        cfg = self.config
        if k - self._last_attempt < cfg.cooldown or k < cfg.min_separation:
            return None
        upto = k - cfg.min_separation
        here = self._true_pose(k)
        old = np.array([self._true_pose(i) for i in range(upto + 1)])
        d = np.hypot(old[:, 0] - here[0], old[:, 1] - here[1])
        fov = self.field_of_view()
        if fov < 2.0 * np.pi:
            turn = np.abs(np.array([wrap(t - here[2]) for t in old[:, 2]]))
            d = np.where(turn <= 0.5 * fov, d, np.inf)
        i = int(np.argmin(d))
        return i if d[i] <= cfg.search_radius else None

    def try_close(self, backend: Any, j: int, k: int, camera_yaw: float | None = None) -> bool:
        if not _ORACLE["mode"]:
            return super().try_close(backend, j, k, camera_yaw)
        self._last_attempt = k
        self.attempts += 1
        a, b = Pose2.from_array(self._true_pose(j)), Pose2.from_array(self._true_pose(k))
        sxy, sth = _ORACLE["sigma"]
        loop = RelativePoseMeasurement(
            int(self.scan(j).stamp),
            int(self.scan(k).stamp),
            a.between(b),
            np.diag([sxy * sxy, sxy * sxy, sth * sth]),
        )
        backend.add_relative(j, k, loop, robust=True)
        self.closures.append((j, k, loop))
        self._stale = True
        return True


def _with_loops(config: SemslamConfig, enabled: bool, sensors: str) -> SemslamConfig:
    pl = config.pipeline
    loops = dataclasses.replace(pl.loops, enabled=enabled)
    return dataclasses.replace(
        config, pipeline=dataclasses.replace(pl, loops=loops, sensors=sensors)
    )


def measure(
    run_dir: str,
    config_path: str | None,
    sensors: str,
    ate_off: float | None = None,
    oracle: str = "",
    oracle_sigma: tuple[float, float] = (0.02, 0.005),
) -> dict[str, Any]:
    """Map ``run_dir`` with loops off (unless ``ate_off`` gives its ATE) and on; the
    figures of one JSON line."""
    pipeline_module.LoopCloser = _KeptLoopCloser  # type: ignore[misc]
    config = load_config(config_path)
    run = load_run(run_dir, stream=True)
    if run.truth is None:
        raise SystemExit(f"bench: {run_dir} has no ground truth")
    truth = run.truth.trajectory
    _ORACLE.update(mode=oracle, sigma=oracle_sigma, truth=truth)
    out: dict[str, Any] = {"run": Path(run_dir).name}
    if oracle:
        out.update(oracle=oracle, oracle_sigma=list(oracle_sigma))
    if ate_off is not None:
        out["ate_off_m"] = ate_off
        out["ate_off_reused"] = True
    for enabled in (False, True) if ate_off is None else (True,):
        _CLOSERS.clear()
        c0 = time.process_time()
        result = pipeline_module.Pipeline(_with_loops(config, enabled, sensors)).run(run)
        cpu = time.process_time() - c0
        rmse = ate(result.trajectory, truth)[0]
        if not enabled:
            out["ate_off_m"] = round(rmse, 4)
            out["pipeline_cpu_off_s"] = round(cpu, 2)
            continue
        out["ate_on_m"] = round(rmse, 4)
        out["change_pct"] = round(100.0 * (rmse / out["ate_off_m"] - 1.0), 1)
        errors = []
        closer = _CLOSERS[-1]
        for _j, _k, m in closer.closures:
            ta, tb = truth.interpolate(np.array([m.stamp_a, m.stamp_b], np.int64))
            e = Pose2.from_array(ta).between(Pose2.from_array(tb)).between(m.a_from_b)
            errors.append((math.hypot(e.x, e.y), abs(wrap(e.theta))))
        heading_errors = []
        for _j, _k, m in closer.heading_closures:
            ta, tb = truth.interpolate(np.array([m.stamp_a, m.stamp_b], np.int64))
            t = Pose2.from_array(ta).between(Pose2.from_array(tb))
            heading_errors.append((abs(wrap(t.theta - m.a_from_b.theta)), math.hypot(t.x, t.y)))
        stats = closer.stats()
        out.update(
            loops_accepted=stats["loops_accepted"],
            loops_wide=stats["loops_from_wide_search"],
            loop_attempts=stats["loop_attempts"],
            false_loops=sum(xy > FALSE_XY or th > FALSE_THETA for xy, th in errors)
            + sum(th > FALSE_THETA or d > FALSE_HEADING_XY for th, d in heading_errors),
            loops_heading_only=len(heading_errors),
            max_heading_loop_error_rad=round(max((th for th, _ in heading_errors), default=0.0), 4),
            max_heading_loop_distance_m=round(max((d for _, d in heading_errors), default=0.0), 2),
            max_loop_error_m=round(max((xy for xy, _ in errors), default=0.0), 4),
            max_loop_error_rad=round(max((th for _, th in errors), default=0.0), 4),
            loop_closure_cpu_s=round(result.timings.get("loop_closure_cpu", 0.0), 2),
            pipeline_cpu_s=round(cpu, 2),
            keyframes=result.stats["keyframes"],
        )
        if "place_checks" in result.stats:  # [pipeline.loops.place_check] enabled
            out.update(
                place_checks=result.stats["place_checks"],
                place_checks_refused=result.stats["place_checks_refused"],
            )
    out["load_1min"] = round(os.getloadavg()[0], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", nargs="+", default=["office", "park"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--duration", type=int, default=600)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/semslam_bench_loops"))
    ap.add_argument("--runs", nargs="+", help="existing run folders instead of simulated ones")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="TOML configuration")
    ap.add_argument("--sensors", default="lidar,odometry")
    ap.add_argument("--jobs", type=int, default=1, help="runs mapped at once")
    ap.add_argument(
        "--reuse-off",
        type=Path,
        help="a previous output: its loops-off ATE of the same run folder is reused (the "
        "loops-off map does not depend on the loop-closure code, only on the rest)",
    )
    ap.add_argument(
        "--oracle",
        choices=["attempts", "revisits"],
        help="loops at the truth's relative pose (a bound): on the closer's attempts, or "
        "on candidates from the true poses too",
    )
    ap.add_argument(
        "--oracle-sigma",
        nargs=2,
        type=float,
        default=[0.02, 0.005],
        metavar=("XY", "THETA"),
        help="standard deviations of an oracle loop (m, rad)",
    )
    a = ap.parse_args()
    off: dict[str, float] = {}
    if a.reuse_off:
        for line in a.reuse_off.read_text().splitlines():
            row = json.loads(line)
            if "ate_off_m" in row:
                off[row["run"]] = float(row["ate_off_m"])
    if a.runs:
        runs = a.runs
    else:
        a.cache.mkdir(parents=True, exist_ok=True)
        runs = [
            str(simulate(a.cache, world, seed, a.duration))
            for world in a.worlds
            for seed in a.seeds
        ]
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = [
            pool.submit(
                measure,
                run,
                a.config,
                a.sensors,
                off.get(Path(run).name),
                a.oracle or "",
                (a.oracle_sigma[0], a.oracle_sigma[1]),
            )
            for run in runs
        ]
        for future in futures:
            row = future.result()
            rows.append(row)
            print(json.dumps(row), flush=True)
    met = [r for r in rows if r["change_pct"] <= 100.0 * TARGET_CHANGE and r["false_loops"] == 0]
    print(
        json.dumps(
            {
                "summary": True,
                "config": a.config,
                "runs": len(rows),
                "target_met": len(met),
                "worst_change_pct": max((r["change_pct"] for r in rows), default=None),
                "false_loops": sum(r["false_loops"] for r in rows),
                "loop_closure_cpu_s": round(sum(r["loop_closure_cpu_s"] for r in rows), 2),
                "pipeline_cpu_s": round(sum(r["pipeline_cpu_s"] for r in rows), 2),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
