"""EKF-SLAM update cost: prints JSON lines, never asserts timings.

    .venv/bin/python bench/bench_ekf.py [--repeats 200] [--accuracy]

For n landmarks in the state and m range-bearing sightings per keyframe, times one
prediction (``add_pose`` with odometry) and one batch correction (``update``; also
without the non-linearity test, ``EkfConfig.relinearise_sigma = 0``), and, as the
reference measured in the same run, the textbook dense EKF correction
``K = P H^T S^-1, P = (I - K H) P`` on the same state (O(n^3)). Also one association of a
scan against the 300-landmark belief and one FastSLAM keyframe (100 particles).
``--accuracy`` adds the scenario figures (ATE, NEES, association precision/recall) on the
test worlds of ``tests/mapping/worlds.py`` over seeds 0..4.

Times are CPU seconds of this process (``time.process_time``): on a shared machine
wall-clock medians mostly measure the other processes.

BLAS runs single-threaded unless ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` are set:
the updates are small, and on a shared machine BLAS threads mostly wait for each other.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapping.association import Associator  # noqa: E402
from mapping.config import AssociationConfig, BackendConfig, EkfConfig, NoiseConfig  # noqa: E402
from mapping.ekf import EkfSlam  # noqa: E402
from mapping.fastslam import FastSlam  # noqa: E402
from semslam.core.observations import (  # noqa: E402
    PointObservations,
    RelativePoseMeasurement,
    ScanObservations,
)
from semslam.core.se2 import Pose2, wrap_angle  # noqa: E402

R_COV = np.diag([0.05**2, 0.01**2])


def _obs(pose: np.ndarray, pts: np.ndarray, rng: np.random.Generator) -> PointObservations:
    d = pts - pose[:2]
    r = np.hypot(d[:, 0], d[:, 1]) + 0.05 * rng.standard_normal(len(pts))
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2] + 0.01 * rng.standard_normal(len(pts)))
    n = len(pts)
    return PointObservations(
        np.zeros(n, np.int8), r, b, np.zeros(n), np.broadcast_to(R_COV, (n, 2, 2)).copy()
    )


def _filled_ekf(
    n: int, rng: np.random.Generator, config: BackendConfig | None = None
) -> tuple[EkfSlam, np.ndarray]:
    ekf = EkfSlam(config or BackendConfig(name="ekf"))
    ekf.add_pose(0, None)
    # landmarks on a ring of radius 5..40 m, all sighted from the start
    ang = rng.uniform(-math.pi, math.pi, n)
    rad = rng.uniform(5.0, 40.0, n)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    ekf.add_point_sightings(0, np.arange(n), _obs(np.zeros(3), pts, rng))
    ekf.update()
    return ekf, pts


def _dense_update(p: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    s = h @ p @ h.T + r
    k = p @ h.T @ np.linalg.inv(s)
    return (np.eye(p.shape[0]) - k @ h) @ p


def bench_ekf(n: int, m: int, repeats: int, rng: np.random.Generator) -> dict[str, float]:
    state = rng.bit_generator.state
    ekf, pts = _filled_ekf(n, rng)
    # the same filter without the non-linearity test (EkfConfig.relinearise_sigma = 0),
    # updated alternately with the same rows: what that test costs, under the same load
    rng.bit_generator.state = state
    plain_cfg = BackendConfig(name="ekf", ekf=EkfConfig(relinearise_sigma=0.0))
    plain, _ = _filled_ekf(n, rng, plain_cfg)
    odo = RelativePoseMeasurement(0, 1, Pose2(0.05, 0.0, 0.001), np.diag([1e-5, 1e-5, 1e-6]))
    t_pred, t_upd, t_plain = [], [], []
    for k in range(repeats):
        t0 = time.process_time()
        ekf.add_pose(k + 1, odo)
        t1 = time.process_time()
        seen = rng.choice(n, m, replace=False)
        obs = _obs(ekf.belief().pose, pts[seen], rng)
        ekf.add_point_sightings(k + 1, seen, obs)
        t2 = time.process_time()
        ekf.update()
        t3 = time.process_time()
        plain.add_pose(k + 1, odo)
        plain.add_point_sightings(k + 1, seen, obs)
        t4 = time.process_time()
        plain.update()
        t_plain.append(time.process_time() - t4)
        t_pred.append(t1 - t0)
        t_upd.append(t3 - t2)
    # reference: the dense textbook update on the same covariance
    p = ekf.covariance
    size = p.shape[0]
    h = rng.standard_normal((2 * m, size)) * (rng.random((2 * m, size)) < 5 / size)
    r = np.kron(np.eye(m), R_COV)
    t_ref = []
    for _ in range(max(3, repeats // 20)):
        t0 = time.process_time()
        _dense_update(p, h, r)
        t_ref.append(time.process_time() - t0)
    upd = float(np.median(t_upd))
    ref = float(np.median(t_ref))
    return {
        "bench": "ekf_update",
        "landmarks": n,
        "sightings_per_update": m,
        "state_size": size,
        "predict_ms": 1e3 * float(np.median(t_pred)),
        "update_ms": 1e3 * upd,
        "update_ms_p90": 1e3 * float(np.percentile(t_upd, 90)),
        "update_ms_without_nonlinearity_test": 1e3 * float(np.median(t_plain)),
        "dense_reference_update_ms": 1e3 * ref,
        "speedup_vs_dense": ref / upd,
    }


def bench_association(n: int, repeats: int, rng: np.random.Generator) -> dict[str, float]:
    ekf, pts = _filled_ekf(n, rng)
    b = ekf.belief()
    assoc = Associator(AssociationConfig(), NoiseConfig())
    near = np.flatnonzero(np.hypot(pts[:, 0], pts[:, 1]) < 12.0)[:10]
    times = []
    for k in range(repeats):
        scan = ScanObservations(k, _obs(b.pose, pts[near], rng))
        t0 = time.process_time()
        assoc.associate(b, 0, scan)
        times.append(time.process_time() - t0)
    return {
        "bench": "associate_scan",
        "landmarks": n,
        "observations": int(near.size),
        "associate_ms": 1e3 * float(np.median(times)),
    }


def bench_fastslam(particles: int, repeats: int, rng: np.random.Generator) -> dict[str, float]:
    fs = FastSlam(BackendConfig(name="fastslam", particles=particles), seed=0)
    fs.add_pose(0, None)
    ang = rng.uniform(-math.pi, math.pi, 50)
    pts = np.stack([8 * np.cos(ang), 8 * np.sin(ang)], axis=1)
    odo = RelativePoseMeasurement(0, 1, Pose2(0.0, 0.0, 0.0), np.diag([1e-6, 1e-6, 1e-7]))
    known, unknown = [], []
    for k in range(repeats):
        fs.add_pose(k + 1, odo)
        seen = rng.choice(50, 8, replace=False)
        obs = _obs(np.zeros(3), pts[seen], rng)
        t0 = time.process_time()
        fs.add_point_sightings(k + 1, seen if k % 2 == 0 else np.full(8, -1), obs)
        fs.update()
        (known if k % 2 == 0 else unknown).append(time.process_time() - t0)
    return {
        "bench": "fastslam_keyframe",
        "particles": particles,
        "sightings": 8,
        "known_ids_ms": 1e3 * float(np.median(known)),
        "unknown_ids_ms": 1e3 * float(np.median(unknown)),
    }


def accuracy(seeds: range) -> None:
    """Scenario figures on the test worlds (one JSON line per back-end and seed)."""
    from datasets_synthetic.gridworld import make_data
    from mapping.omega_xi import get_poses_landmarks, slam
    from tests.mapping.worlds import association_scores, ate_rmse, make_world, pose_nees, run_filter

    for seed in seeds:
        world = make_world(seed)
        odo = ate_rmse(world.odometry_poses, world.true_poses)
        t0 = time.process_time()
        run = run_filter(world, EkfSlam(BackendConfig(name="ekf")))
        t1 = time.process_time()
        assoc = Associator(AssociationConfig(), NoiseConfig())
        run_a = run_filter(world, EkfSlam(BackendConfig(name="ekf")), assoc)
        t2 = time.process_time()
        p, r, dup = association_scores(run_a)
        print(json.dumps({
            "bench": "ekf_loop", "seed": seed, "keyframes": world.n_poses,
            "odometry_ate_m": odo,
            "ekf_known_ate_m": ate_rmse(run.poses, world.true_poses),
            "ekf_known_mean_nees": float(pose_nees(run, world).mean()),
            "ekf_auto_ate_m": ate_rmse(run_a.poses, world.true_poses),
            "ekf_auto_mean_nees": float(pose_nees(run_a, world).mean()),
            "association_precision": p, "association_recall": r, "duplicates": dup,
            "ekf_known_s": t1 - t0, "ekf_auto_s": t2 - t1,
        }), flush=True)  # fmt: skip
        fs = FastSlam(BackendConfig(name="fastslam", particles=100), seed=seed)
        t0 = time.process_time()
        run_filter(world, fs)
        t1 = time.process_time()
        fu = FastSlam(BackendConfig(name="fastslam", particles=100), seed=seed)
        run_filter(world, fu, identities=False)
        t2 = time.process_time()
        eu = fu.estimate()
        print(json.dumps({
            "bench": "fastslam_loop", "seed": seed, "particles": 100,
            "known_ate_m": ate_rmse(fs.estimate().poses, world.true_poses),
            "internal_association_ate_m": ate_rmse(eu.poses, world.true_poses),
            "internal_landmarks": len(eu.landmarks), "true_landmarks": len(world.points) + len(world.walls),
            "ess_min": eu.stats["ess_min"], "resamples": eu.stats["resamples"],
            "known_s": t1 - t0, "internal_s": t2 - t1,
        }), flush=True)  # fmt: skip
        d = make_data(20, 5, 100.0, 50.0, 2.0, 2.0, 20.0, seed=seed)
        poses, lms = get_poses_landmarks(slam(d.data, 20, 5, 100.0, 2.0, 2.0), 20)
        print(json.dumps({
            "bench": "omega_xi", "seed": seed,
            "pose_rmse": float(np.sqrt(np.mean(np.sum((np.asarray(poses) - d.poses) ** 2, 1)))),
            "landmark_rmse": float(np.sqrt(np.mean(np.sum((np.asarray(lms) - d.landmarks) ** 2, 1)))),
        }), flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--accuracy", action="store_true", help="also the scenario figures")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(json.dumps({"bench": "config", "blas_threads": os.environ["OPENBLAS_NUM_THREADS"]}))
    for n in (50, 100, 300, 600):
        for m in (1, 10):
            print(json.dumps(bench_ekf(n, m, args.repeats, rng)), flush=True)
    print(json.dumps(bench_association(300, args.repeats, rng)), flush=True)
    print(json.dumps(bench_fastslam(100, args.repeats, rng)), flush=True)
    if args.accuracy:
        accuracy(range(5))


if __name__ == "__main__":
    main()
