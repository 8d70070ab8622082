"""Real logs end to end: Victoria Park (trees, GPS), Freiburg 079 (perturbed odometry,
corrected poses as reference), the CCNY ROS bag (lidar only). Prints per log the wall
time, the real-time factor and, where the log has a reference, the ATE after alignment;
writes each map bundle and plot under --out.

    .venv/bin/python bench/bench_real_logs.py --out bench_out/real
    .venv/bin/python bench/bench_real_logs.py --only freiburg_079 --config configs/freiburg.toml
    .venv/bin/python bench/bench_real_logs.py --only victoria_park --until 300
    .venv/bin/python bench/bench_real_logs.py --only freiburg_079 --perturb-seed 1

``--config`` applies one TOML file to every log chosen; ``--until S`` keeps the first S
seconds of each log; ``--no-plot`` skips the map picture (a long log's takes minutes);
``--perturb-seed N`` draws another perturbation of Freiburg 079's odometry (default 0);
``--profile FILE`` writes a cProfile of the mapping (``map_from_run``) timed in process CPU
seconds, not wall time (the machine is shared), to ``FILE`` (one file per log:
``FILE.<log>`` when several are chosen); read it with ``python -m pstats FILE``. The
profile's overhead inflates the Python-heavy stages about twofold, so take the figures
of a run without it for the real-time factor.
The real-time factor is given against wall time and against this process's CPU time
(one core: the machine may be shared), with the process's peak RSS. Where the log has a reference,
the ATE of its dead reckoning (the odometry stream alone, aligned the same way) is printed
beside the map's.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from perception.config import LidarConfig
from perception.lidar.icp import MatchReference, match_reference, match_to_reference
from semslam.config import load_config
from semslam.core.errors import UsageError
from semslam.core.labelled_map import MapLandmarks
from semslam.core.observations import LandmarkKind
from semslam.core.records import PositionFixes, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2, between_poses
from semslam.degradation import drop_isolated_returns
from semslam.evaluation import align_se2, reference_report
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


class StatusLines:
    """Progress for a long log: no bar, the pipeline's status line every
    ``semslam.pipeline.STATUS_EVERY`` keyframes on stderr, stamped with the wall clock."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, done: int, total: int) -> None:
        pass

    def status(self, line: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {self.name}: {line}", file=sys.stderr, flush=True)


def dead_reckoning_ate(run: Run) -> float | None:
    """ATE of the run's odometry stream against its position reference (same alignment
    as the map's), ``None`` without either."""
    if run.odometry is None or run.reference is None or len(run.odometry) < 2:
        return None
    ref = run.reference
    return float(reference_report(run.odometry, ref.stamps, ref.xy)["ate_rmse_m"])


def prefix_ate(
    trajectory: Trajectory, run: Run, every_s: float = 150.0
) -> dict[str, float | None] | None:
    """ATE against the run's position reference of each prefix of the trajectory ending
    every ``every_s`` seconds (and at its end), each prefix aligned on its own: where
    the estimate leaves the reference (Victoria Park's GPS has gaps of minutes, so one
    slice's figure rests on a few places). ``None`` where a prefix has under three
    fixes."""
    ref = run.reference
    if ref is None or len(trajectory) < 2:
        return None
    start = int(trajectory.stamps[0])
    span = (int(trajectory.stamps[-1]) - start) / 1e9
    ends = [*np.arange(every_s, span, every_s).tolist(), span]
    out: dict[str, float | None] = {}
    for t in ends:
        keep = np.asarray(ref.stamps) <= start + round(t * 1e9)
        try:
            rep = reference_report(trajectory, ref.stamps[keep], ref.xy[keep])
        except UsageError:
            out[f"{t:.0f}"] = None
            continue
        out[f"{t:.0f}"] = round(float(rep["ate_rmse_m"]), 2)
    return out


def segment_errors(
    trajectory: Trajectory, ref: PositionFixes, gap_s: float = 5.0, min_fixes: int = 3
) -> dict[str, list[float]] | None:
    """The error of the trajectory at each stretch of reference fixes, after the whole
    run's alignment (the ATE's): the fixes cut where they pause for more than ``gap_s``,
    keyed ``"start-end"`` (seconds from the trajectory's start) with ``[fixes, RMS m]``
    for stretches of at least ``min_fixes``. The ATE and its prefixes say how far the
    estimate is off, these say where: Victoria Park's variants part on a few stretches
    (the 1,311-1,327 s one holds 83 of the log's 919 fixes). ``None`` under three fixes."""
    stamps = np.asarray(ref.stamps, np.int64)
    inside = (stamps >= trajectory.stamps[0]) & (stamps <= trajectory.stamps[-1])
    if int(inside.sum()) < 3 or len(trajectory) < 2:
        return None
    stamps, xy = stamps[inside], np.asarray(ref.xy, np.float64)[inside]
    est = trajectory.interpolate(stamps)[:, :2]
    err = np.linalg.norm(align_se2(est, xy).transform_points(est) - xy, axis=1)
    cuts = np.flatnonzero(np.diff(stamps) > round(gap_s * 1e9)) + 1
    start = int(trajectory.stamps[0])
    out: dict[str, list[float]] = {}
    for seg in np.split(np.arange(stamps.size), cuts):
        if seg.size < min_fixes:
            continue
        a, b = ((stamps[seg[[0, -1]]] - start) / 1e9).tolist()
        out[f"{a:.0f}-{b:.0f}"] = [int(seg.size), round(float(np.sqrt(np.mean(err[seg] ** 2))), 2)]
    return out


def close_point_pairs(landmarks: MapLandmarks, within: float = 0.5) -> int:
    """Pairs of point landmarks closer than ``within`` (m): on Victoria Park, where no two
    trunks stand that close, nearly all of them are one tree mapped twice."""
    points = np.asarray(landmarks.kind) != int(LandmarkKind.LINE)
    xy = np.asarray(landmarks.xy)[points]
    return len(cKDTree(xy).query_pairs(within)) if xy.shape[0] > 1 else 0


def revisit_consistency(
    run: Run, trajectory: Trajectory, apart_s: float = 60.0, radius: float = 0.3
) -> dict[str, float] | None:
    """How well the scans agree where the trajectory comes back: every third pose's scan
    (returns within 15 m) placed with ``trajectory``; for 20,000 of those points (a fixed
    sample), the distance to the nearest point of a scan taken at least ``apart_s``
    seconds earlier or later, within ``radius``. No reference is needed, so the corrected
    poses of a CARMEN log can be scored the same way as the estimate."""
    lidar = run.lidar
    if lidar is None or len(trajectory) < 2:
        return None
    stamps = trajectory.stamps[::3]
    at = np.searchsorted(lidar.stamps, stamps)
    keep = (at < len(lidar)) & (lidar.stamps[np.minimum(at, len(lidar) - 1)] == stamps)
    pts, owner = [], []
    for i, pose in zip(at[keep].tolist(), trajectory.poses[::3][keep], strict=True):
        q = lidar.scan(i).points("robot")
        q = q[np.hypot(q[:, 0], q[:, 1]) < 15.0]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pts.append(np.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]], 1) + pose[:2])
        owner.append(np.full(q.shape[0], lidar.stamps[i]))
    if not pts:
        return None
    p, o = np.concatenate(pts), np.concatenate(owner)
    sample = np.random.default_rng(0).choice(p.shape[0], min(20000, p.shape[0]), replace=False)
    d, nb = cKDTree(p).query(p[sample], k=64, distance_upper_bound=radius)
    near = np.isfinite(d)
    other = near & (np.abs(o[np.where(near, nb, 0)] - o[sample][:, None]) > apart_s * 1e9)
    best = np.where(other, d, np.inf).min(axis=1)
    best = best[np.isfinite(best)]
    if best.size == 0:
        return None
    return {
        "points": int(best.size),
        "median_m": round(float(np.median(best)), 4),
        "mean_m": round(float(np.mean(best)), 4),
    }


def match_agreement(
    run: Run,
    trajectories: dict[str, Trajectory],
    config: LidarConfig,
    lags: tuple[int, ...] = (1, 5, 10),
) -> dict[str, dict[str, float]] | None:
    """How well each trajectory's relative poses agree with direct scan matches between
    its keyframes ``lag`` apart (every keyframe for lag 1, every other one beyond): the
    median translation (mm) and rotation (degrees) of the difference, per trajectory.
    The matches are seeded by the first trajectory and need no reference, so a corrected
    CARMEN log's poses and the estimate are judged by the same independent evidence (the
    estimate used the lag-1 matches, not the longer ones)."""
    lidar = run.lidar
    names = list(trajectories)
    if lidar is None or not names:
        return None
    stamps = trajectories[names[0]].stamps
    at = np.searchsorted(lidar.stamps, stamps)
    if np.any(at >= len(lidar)) or np.any(lidar.stamps[np.minimum(at, len(lidar) - 1)] != stamps):
        return None  # the keyframes are not scan stamps
    poses = {n: trajectories[n].interpolate(stamps) for n in names}
    refs: dict[int, MatchReference] = {}  # each keyframe's scan prepared once

    def reference(k: int) -> MatchReference:
        if k not in refs:
            refs[k] = match_reference(drop_isolated_returns(lidar.scan(int(at[k])))[0], config)
        return refs[k]

    out: dict[str, dict[str, float]] = {}
    for lag in lags:
        diffs: dict[str, list[tuple[float, float]]] = {n: [] for n in names}
        for k in range(0, stamps.shape[0] - lag, 1 if lag == 1 else 2):
            guess = Pose2(*between_poses(poses[names[0]][k], poses[names[0]][k + lag])[0])
            scan = drop_isolated_returns(lidar.scan(int(at[k + lag])))[0]
            m = match_to_reference(reference(k), scan, guess)
            if not m.converged:
                continue
            for n in names:
                rel = Pose2(*between_poses(poses[n][k], poses[n][k + lag])[0])
                e = rel.inverse() @ m.a_from_b
                diffs[n].append((float(np.hypot(e.x, e.y)), abs(float(e.theta))))
        for n in names:
            d = np.asarray(diffs[n]).reshape(-1, 2)
            if d.shape[0]:
                out.setdefault(n, {})[f"lag{lag}_matches"] = int(d.shape[0])
                out[n][f"lag{lag}_median_mm"] = round(float(np.median(d[:, 0])) * 1e3, 1)
                out[n][f"lag{lag}_median_deg"] = round(float(np.degrees(np.median(d[:, 1]))), 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench_out/real")
    ap.add_argument("--only", choices=sorted(LOGS), action="append")
    ap.add_argument("--config", default=None, help="TOML configuration (default: built-in)")
    ap.add_argument("--until", type=float, default=None, help="keep the first S seconds")
    ap.add_argument("--no-plot", action="store_true", help="skip the map picture")
    ap.add_argument(
        "--perturb-seed",
        type=int,
        default=0,
        help="seed of the odometry perturbation of a corrected CARMEN log (Freiburg 079)",
    )
    ap.add_argument(
        "--profile",
        default=None,
        metavar="FILE",
        help="write a cProfile of the mapping, in process CPU seconds, to FILE",
    )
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
        # the corrected poses of a CARMEN log (its odometry before the perturbation)
        reference_poses = run.odometry if perturb else None
        if perturb:
            run = perturb_odometry(run, 0.05, 1.0, seed=args.perturb_seed)
        profile = cProfile.Profile(time.process_time) if args.profile else None
        t0, c0 = time.perf_counter(), time.process_time()
        if profile is not None:
            profile.enable()
        result = map_from_run(run, config, progress=StatusLines(name), source=str(path))
        if profile is not None:
            profile.disable()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if profile is not None:
            several = len(args.only or LOGS) > 1
            profile.dump_stats(f"{args.profile}.{name}" if several else args.profile)
        result.map.save(out / name)
        report = evaluate(result.map, run) if run.reference is not None else {}
        duration = run.duration_ns() / 1e9
        reference_consistency = agreement = None
        if reference_poses is not None:
            stamps = result.map.trajectory.stamps
            at_keyframes = Trajectory(stamps, reference_poses.interpolate(stamps))
            reference_consistency = revisit_consistency(run, at_keyframes)
            agreement = match_agreement(
                run,
                {"reference": at_keyframes, "estimate": result.map.trajectory},
                config.lidar,
            )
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
                    # the process's peak so far (Linux: kB), loading the log included
                    "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                    "config": args.config,
                    "profiled": args.profile is not None,
                    "perturb_seed": args.perturb_seed if perturb else None,
                    "poses": len(result.map.trajectory),
                    "landmarks": len(result.map.landmarks),
                    "ate_rmse_m": report.get("ate_rmse_m"),
                    # how many fixes the ATE rests on: Victoria Park's GPS has gaps of
                    # minutes (its first 150 s: 89 fixes in 0-24 s, 1 in 24-147 s)
                    "reference_fixes": report.get("reference_fixes"),
                    "close_landmark_pairs": close_point_pairs(result.map.landmarks),
                    "dead_reckoning_ate_m": dead_reckoning_ate(run),
                    # the ATE of each prefix (every 150 s), the map's and the odometry's
                    "prefix_ate_m": prefix_ate(result.map.trajectory, run),
                    "dead_reckoning_prefix_ate_m": (
                        prefix_ate(run.odometry, run) if run.odometry is not None else None
                    ),
                    # where it is off: the error of each stretch of fixes
                    "segment_errors_m": (
                        segment_errors(result.map.trajectory, run.reference)
                        if run.reference is not None
                        else None
                    ),
                    "revisit_consistency": revisit_consistency(run, result.map.trajectory),
                    "reference_revisit_consistency": reference_consistency,
                    "scan_match_agreement": agreement,
                    "stage_seconds": {
                        k: round(v, 2)
                        for k, v in result.map.provenance.get("stage_seconds", {}).items()
                    },
                    "reference": run.info.get("reference"),
                    # loop closure's and the place check's counts
                    "loop_stats": {
                        k: (round(v, 2) if isinstance(v, float) else v)
                        for k, v in result.map.provenance.get("stats", {}).items()
                        if k.startswith(("loop", "place_check"))
                    },
                }
            ),
            flush=True,
        )
        if args.no_plot:
            continue
        try:
            from semslam.plots import plot_map

            plot_map(result.map, out=out / f"{name}.png")
        except Exception as err:  # plotting is a convenience here
            print(json.dumps({"bench": "real-log", "log": name, "plot_error": str(err)}))


if __name__ == "__main__":
    main()
