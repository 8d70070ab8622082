"""Benchmark of the GTSAM back-ends; prints one JSON object per line, asserts nothing.

    .venv/bin/python bench/bench_backend.py [--data ../shared/data] [--repeat 1] [--skip-batch]
        [--only-auto]

- ``victoria_park_isam2``: ``Isam2Backend`` on GTSAM's Victoria Park file with known
  association: per-keyframe back-end time (``add_pose`` + ``add_point_sightings`` +
  ``update``; the input records are built before timing), and ``finish()``;
- ``victoria_park_plain_gtsam``: the same factors and initial-guess policy written directly
  against GTSAM (``mapping.graph.gtsam_adapter.plain_isam2_planar``), in the same process;
- ``victoria_park_ratio``: semslam / plain (total and median per step);
- ``victoria_park_belief_<backend>``: ``belief()`` before every keyframe with sightings
  (as data association calls it), CPU time per call;
- ``victoria_park_batch``: ``BatchBackend`` total time and final graph error;
- ``victoria_park_auto``: the file with its identities removed (``semslam run FILE
  --association auto``: ``semslam.graph_inputs.run_planar_auto``: association passes
  against an EKF belief with the odometry widened to the drift measured, then the map
  solved by the back-end named): agreement with the file's identities (association
  precision and recall over its 3,640 sightings), the odometry scale and passes used,
  landmarks mapped against the file's 151, iSAM2 recoveries, graph error, CPU seconds;
  for iSAM2 and for the EKF;
- ``g2o_<name>``: ``solve_pose_graph`` (chordal + LM, isotropic and g2o noise) with the
  SE-Sync objective against the published optimum.

Each line carries the 1-minute load average: the machine is shared, so read timings with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from mapping.config import BackendConfig
from mapping.graph import solve_pose_graph
from mapping.graph.batch import BatchBackend
from mapping.graph.common import GraphBackend
from mapping.graph.gtsam_adapter import plain_isam2_planar
from mapping.graph.isam2 import Isam2Backend
from mapping.graph.planar import run_planar
from mapping.io import PlanarSlamProblem, load_g2o, load_gtsam_planar
from semslam.config import SemslamConfig
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.progress import no_progress
from semslam.core.se2 import Pose2
from semslam.graph_inputs import run_planar_auto

PUBLISHED = {"CSAIL": 31.70, "manhattan": 6432.0}


def emit(record: dict[str, Any]) -> None:
    record["load_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(record), flush=True)


def step_stats(steps: np.ndarray, cpu: np.ndarray) -> dict[str, float]:
    ms, cms = steps * 1e3, cpu * 1e3
    return {
        "steps": int(ms.shape[0]),
        "step_median_ms": round(float(np.median(ms)), 4),
        "step_p90_ms": round(float(np.percentile(ms, 90)), 4),
        "step_max_ms": round(float(ms.max()), 3),
        "total_s": round(float(ms.sum() / 1e3), 3),
        "cpu_step_median_ms": round(float(np.median(cms)), 4),
        "cpu_total_s": round(float(cms.sum() / 1e3), 3),
    }


def inputs(
    p: PlanarSlamProblem,
) -> tuple[list[RelativePoseMeasurement], list[tuple[np.ndarray, PointObservations] | None]]:
    n = p.n_poses
    starts = np.searchsorted(p.sighting_pose, np.arange(n + 1), side="left")
    odo = [
        RelativePoseMeasurement(
            int(p.pose_ids[k]),
            int(p.pose_ids[k + 1]),
            Pose2.from_array(p.odometry[k]),
            p.odometry_covariance[k],
        )
        for k in range(n - 1)
    ]
    sights: list[tuple[np.ndarray, PointObservations] | None] = []
    for k in range(n):
        a, b = int(starts[k]), int(starts[k + 1])
        if b == a:
            sights.append(None)
            continue
        rb = p.sighting_range_bearing[a:b]
        obs = PointObservations(
            np.full(b - a, int(LandmarkKind.CYLINDER)),
            rb[:, 0],
            rb[:, 1],
            np.zeros(b - a),
            p.sighting_covariance[a:b],
        )
        sights.append((p.sighting_landmark[a:b], obs))
    return odo, sights


def bench_isam2(p: PlanarSlamProblem) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    odo, sights = inputs(p)
    backend = Isam2Backend(BackendConfig())
    steps = np.empty(p.n_poses)
    cpu = np.empty(p.n_poses)
    clock, cpu_clock = time.perf_counter, time.process_time
    for k in range(p.n_poses):
        t0 = clock()
        c0 = cpu_clock()
        backend.add_pose(int(p.pose_ids[k]), None if k == 0 else odo[k - 1])
        s = sights[k]
        if s is not None:
            backend.add_point_sightings(k, s[0], s[1])
        backend.update()
        cpu[k] = cpu_clock() - c0
        steps[k] = clock() - t0
    err_before = backend._isam.error()
    t0 = clock()
    backend.finish()
    t_finish = clock() - t0
    t0 = clock()
    est = backend.estimate()
    t_est = clock() - t0
    t0 = clock()
    backend.belief()
    t_belief = clock() - t0
    rec = {
        "bench": "victoria_park_isam2",
        **step_stats(steps, cpu),
        "graph_error_before_finish": round(err_before, 4),
        "graph_error_after_finish": round(est.stats["graph_error"], 4),
        "finish_s": round(t_finish, 3),
        "estimate_s": round(t_est, 3),
        "belief_s": round(t_belief, 4),
    }
    return rec, steps, cpu


def bench_belief(p: PlanarSlamProblem, cls: type[GraphBackend]) -> dict[str, Any]:
    """As data association drives it: ``belief()`` before each keyframe's sightings."""
    odo, sights = inputs(p)
    backend = cls(BackendConfig())
    calls: list[float] = []
    c_all = time.process_time()
    for k in range(p.n_poses):
        backend.add_pose(int(p.pose_ids[k]), None if k == 0 else odo[k - 1])
        s = sights[k]
        if s is not None:
            c0 = time.process_time()
            backend.belief()
            calls.append(time.process_time() - c0)
            backend.add_point_sightings(k, s[0], s[1])
        backend.update()
    backend.finish()
    ms = np.array(calls) * 1e3
    return {
        "bench": f"victoria_park_belief_{backend.name}",
        "belief_calls": int(ms.shape[0]),
        "cpu_belief_median_ms": round(float(np.median(ms)), 4),
        "cpu_belief_p90_ms": round(float(np.percentile(ms, 90)), 4),
        "cpu_belief_total_s": round(float(ms.sum() / 1e3), 3),
        "cpu_run_total_s": round(time.process_time() - c_all, 3),
        "graph_error": round(backend.estimate().stats["graph_error"], 4),
    }


def bench_plain(p: PlanarSlamProblem) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    steps, cpu, err = plain_isam2_planar(
        p.odometry,
        p.odometry_covariance,
        p.sighting_pose,
        p.sighting_landmark,
        p.sighting_range_bearing,
        p.sighting_covariance,
        np.diag([1e-6, 1e-6, 1e-8]),
    )
    rec = {
        "bench": "victoria_park_plain_gtsam",
        **step_stats(steps, cpu),
        "graph_error": round(err, 4),
    }
    return rec, steps, cpu


def bench_auto(p: PlanarSlamProblem, backend: str) -> dict[str, Any]:
    config = SemslamConfig()
    config = dataclasses.replace(config, backend=dataclasses.replace(config.backend, name=backend))
    t0 = time.process_time()
    est, scores = run_planar_auto(p, config, no_progress)
    return {
        "bench": "victoria_park_auto",
        "backend": backend,
        "association_precision": scores["association_precision"],
        "association_recall": scores["association_recall"],
        "association_odometry_scale": scores["association_odometry_scale"],
        "association_passes": scores["association_passes"],
        "landmarks": len(est.landmarks),
        "file_landmarks": int(p.landmark_ids.shape[0]),
        "isam2_recoveries": est.stats.get("isam2_recoveries"),
        "graph_error": est.stats.get("graph_error"),
        "cpu_s": round(time.process_time() - t0, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data")
    )
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--only-auto", action="store_true", help="only victoria_park_auto")
    args = ap.parse_args()
    data = Path(args.data)
    vp = data / "victoria_park" / "victoria_park.txt"
    if vp.exists():
        p = load_gtsam_planar(vp)
        for backend in ("isam2", "ekf"):
            emit(bench_auto(p, backend))
        if args.only_auto:
            return
        for rep in range(args.repeat):
            # alternate the order so that a load change does not favour one side
            if rep % 2 == 0:
                plain, s_plain, c_plain = bench_plain(p)
                ours, s_ours, c_ours = bench_isam2(p)
            else:
                ours, s_ours, c_ours = bench_isam2(p)
                plain, s_plain, c_plain = bench_plain(p)
            plain["repeat"] = ours["repeat"] = rep
            emit(plain)
            emit(ours)
            emit(
                {
                    "bench": "victoria_park_ratio",
                    "repeat": rep,
                    "total_ratio": round(float(s_ours.sum() / s_plain.sum()), 3),
                    "median_step_ratio": round(float(np.median(s_ours) / np.median(s_plain)), 3),
                    "cpu_total_ratio": round(float(c_ours.sum() / c_plain.sum()), 3),
                    "cpu_median_step_ratio": round(
                        float(np.median(c_ours) / np.median(c_plain)), 3
                    ),
                    "graph_error_semslam_before_finish": ours["graph_error_before_finish"],
                    "graph_error_plain": plain["graph_error"],
                }
            )
        emit(bench_belief(p, Isam2Backend))
        if not args.skip_batch:
            emit(bench_belief(p, BatchBackend))
            t0 = time.perf_counter()
            est = run_planar(p, BatchBackend(BackendConfig()))
            emit(
                {
                    "bench": "victoria_park_batch",
                    "total_s": round(time.perf_counter() - t0, 3),
                    "graph_error": round(est.stats["graph_error"], 4),
                    "lm_solves": est.stats["lm_solves"],
                }
            )
    else:
        emit({"bench": "victoria_park", "skipped": f"{vp} not found"})
    for name, optimum in PUBLISHED.items():
        path = data / "g2o" / f"{name}.g2o"
        if not path.exists():
            emit({"bench": f"g2o_{name}", "skipped": f"{path} not found"})
            continue
        t0 = time.perf_counter()
        problem = load_g2o(path)
        t_load = time.perf_counter() - t0
        for noise in ("isotropic", "g2o"):
            est = solve_pose_graph(problem, noise=noise)  # type: ignore[arg-type]
            f = est.stats["sesync_objective"]
            emit(
                {
                    "bench": f"g2o_{name}",
                    "noise": noise,
                    "load_s": round(t_load, 3),
                    "solve_s": round(est.stats["solve_seconds"], 3),
                    "sesync_objective": round(f, 4),
                    "published_optimum": optimum,
                    "relative_gap": round((f - optimum) / optimum, 6),
                    "initial_sesync_objective_chordal": round(
                        est.stats["initial_sesync_objective"], 4
                    ),
                    "chi2": round(est.stats["chi2"], 3),
                    "lm_iterations": est.stats["lm_iterations"],
                }
            )


if __name__ == "__main__":
    main()
