"""Benchmark: simulate 600 s of the ground robot with lidar and camera on ``park``.

Prints JSON lines (never asserts timings): wall and CPU time (the machine may be
shared: CPU time is the figure to compare) of ``simulate()`` (motion, encoders,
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
    ap.add_argument(
        "--orb",
        action="store_true",
        help="instead: ORB feature statistics of the forward camera on every named world",
    )
    args = ap.parse_args(argv)
    if args.orb:
        return orb_stats()
    t0 = time.perf_counter()
    world = load_world(args.world)
    t_world = time.perf_counter() - t0
    emit(
        bench="world", world=args.world, seconds=round(t_world, 3), peak_rss_mb=round(_peak_mb(), 1)
    )
    t0, c0 = time.perf_counter(), _cpu_s()
    run = simulate(world, "ground", args.duration, args.seed, SimulationConfig())
    t_sim = time.perf_counter() - t0
    emit(
        bench="simulate",
        world=args.world,
        duration_s=args.duration,
        seconds=round(t_sim, 3),
        cpu_s=round(_cpu_s() - c0, 3),
        scans=len(run.lidar) if run.lidar else 0,
        encoder_samples=len(run.encoders) if run.encoders else 0,
        peak_rss_mb=round(_peak_mb(), 1),
    )
    cam = run.cameras["front"]
    cam.frame(0)  # orthophoto and texture pyramids are built on first use
    t0, c0 = time.perf_counter(), _cpu_s()
    for i in range(len(cam)):
        cam.frame(i)
    t_render = time.perf_counter() - t0
    c_render = _cpu_s() - c0
    emit(
        bench="render",
        frames=len(cam),
        seconds=round(t_render, 3),
        cpu_s=round(c_render, 3),
        ms_per_frame=round(1000 * t_render / max(len(cam), 1), 2),
        cpu_ms_per_frame=round(1000 * c_render / max(len(cam), 1), 2),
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


def orb_stats(duration_s: float = 120.0, seeds: tuple[int, ...] = (0, 1)) -> int:
    """Median ORB keypoints, next-frame match fraction (0.75 ratio test) and the share of
    matches consistent with the true motion (Sampson error < 2 px), per world and seed,
    over every 10th frame pair of a ``duration_s`` run (issue 3: >= 150 and >= 0.5)."""
    import cv2
    import numpy as np

    from datasets_synthetic import world_names

    orb = cv2.ORB_create(500)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def world_from_cam(p: np.ndarray, T: np.ndarray) -> np.ndarray:
        c, s = np.cos(p[2]), np.sin(p[2])
        W = np.eye(4)
        W[:2, :2] = [[c, -s], [s, c]]
        W[:2, 3] = p[:2]
        return W @ T

    for name in world_names():
        for seed in seeds:
            run = simulate(name, "ground", duration_s, seed, SimulationConfig())
            cam = run.cameras["front"]
            traj = run.truth.trajectory  # type: ignore[union-attr]
            K = cam.model.K
            Ki = np.linalg.inv(K)
            kps, fracs, agree, moved = [], [], [], []
            for i in range(5, len(cam) - 1, 10):
                g1 = cv2.cvtColor(np.ascontiguousarray(cam.frame(i).image), cv2.COLOR_RGB2GRAY)
                g2 = cv2.cvtColor(np.ascontiguousarray(cam.frame(i + 1).image), cv2.COLOR_RGB2GRAY)
                k1, d1 = orb.detectAndCompute(g1, None)
                k2, d2 = orb.detectAndCompute(g2, None)
                pi, pj = traj.interpolate(cam.stamps[[i, i + 1]])
                moved.append(float(np.hypot(*(pi[:2] - pj[:2]))))
                kps.append(len(k1))
                if d1 is None or d2 is None:
                    fracs.append(0.0)
                    continue
                ms = [
                    m[0]
                    for m in bf.knnMatch(d1, d2, k=2)
                    if len(m) == 2 and m[0].distance < 0.75 * m[1].distance
                ]
                fracs.append(len(ms) / max(len(k1), 1))
                if len(ms) < 8:
                    continue
                T = cam.model.robot_from_camera
                T21 = np.linalg.inv(world_from_cam(pj, T)) @ world_from_cam(pi, T)
                R, t = T21[:3, :3], T21[:3, 3]
                tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
                F = Ki.T @ tx @ R @ Ki
                x1 = np.c_[np.array([k1[m.queryIdx].pt for m in ms]), np.ones(len(ms))]
                x2 = np.c_[np.array([k2[m.trainIdx].pt for m in ms]), np.ones(len(ms))]
                Fx1, Ftx2 = x1 @ F.T, x2 @ F
                num = np.sum(x2 * Fx1, 1) ** 2
                den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
                agree.append(float(np.mean(np.sqrt(num / den) < 2.0)))
            emit(
                bench="orb",
                world=name,
                seed=seed,
                pairs=len(kps),
                keypoints_median=float(np.median(kps)),
                keypoints_min=int(np.min(kps)),
                match_fraction_median=round(float(np.median(fracs)), 3),
                epipolar_ok_median=round(float(np.median(agree)), 3),
                moved_max_m=round(max(moved), 3),
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
