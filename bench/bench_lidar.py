"""Benchmark of the lidar front-end: landmark extraction per scan and ICP per scan pair.

Run on one core: ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_lidar.py``.
Prints one JSON object per line: milliseconds of thread CPU time (best of ``--repeat``
calls per scan; medians and 90th percentiles over the scans), with each figure's ratio to
a fixed numpy reference workload timed in the same run, so figures from different or
loaded machines can be compared. Never asserts timings.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.config import LidarConfig
from perception.lidar import extract_landmarks, match_scans
from perception.lidar._scan import PreparedScan, prepare
from perception.lidar.cylinders import extract_cylinders
from perception.lidar.extract import scan_rng
from perception.lidar.spikes import detect_spikes
from perception.lidar.walls import extract_walls
from semslam.core.observations import ScanObservations
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from tests.perception.scenes import Scene, Truth, random_pose, random_scene, simulate_scan


def _time(fn: Callable[[], object], repeat: int) -> float:
    """Best-of-``repeat`` CPU time of one call on this thread, in milliseconds.

    CPU time rather than wall time: on a shared machine the wall clock also counts the
    time slices other processes take, which says nothing about this code.
    """
    best = math.inf
    for _ in range(repeat):
        t0 = time.thread_time_ns()
        fn()
        best = min(best, (time.thread_time_ns() - t0) / 1e6)
    return best


def _walls(prep: PreparedScan, stamp: int, cfg: LidarConfig) -> object:
    """The wall stage as ``extract_landmarks`` runs it (its sampler seeded per call)."""
    return extract_walls(prep, cfg.ransac, cfg.range_sigma, scan_rng(cfg, stamp))


def _reference() -> float:
    """A fixed numpy workload (sort 20k floats, 64x64 matmul x 50) as the speed yardstick."""
    rng = np.random.default_rng(0)
    v = rng.random(20_000)
    a = rng.random((64, 64))

    def work() -> None:
        np.sort(v)
        for _ in range(50):
            a @ a

    return _time(work, 20)


SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _load() -> dict[str, float]:
    """The machine's load average (1 and 5 minutes) and core count, printed next to the
    timings: on a shared machine even thread CPU time grows with the load (caches)."""
    one, five, _ = os.getloadavg()
    return {"loadavg_1m": round(one, 2), "loadavg_5m": round(five, 2), "cores": os.cpu_count() or 0}


def _quality_scans(
    first_seed: int, seeds: int, poses: int
) -> Iterator[tuple[Scene, int, Pose2, LidarScan, Truth, Pose2, LidarScan]]:
    """The scans of ``--quality``: per scene seed ``first_seed ..`` (``seeds`` of them),
    ``poses`` scans, each with the 0.3 m step and the second scan of its ICP pair."""
    for seed in range(seeds):
        rng = np.random.default_rng(first_seed + seed)
        scene, n_cyl = random_scene(rng)
        for k in range(poses):
            pose = random_pose(scene, rng, clearance=1.0)
            scan, truth = simulate_scan(scene, pose, rng, stamp=2 * k)
            heading = rng.uniform(-0.6, 0.6)
            step = Pose2(0.3 * math.cos(heading), 0.3 * math.sin(heading), rng.uniform(-0.15, 0.15))
            scan_b, _ = simulate_scan(scene, pose @ step, rng, stamp=2 * k + 1)
            yield scene, n_cyl, pose, scan, truth, step, scan_b


def quality(seeds: int, poses: int, first_seed: int = 1000) -> None:
    """Accuracy against the analytic scenes' ground truth (the figures the tests bound):
    scene seeds ``first_seed ..`` (``seeds`` of them), ``poses`` scans each."""
    from tests.perception.scoring import (
        eligible_poles,
        score_cylinders,
        score_walls,
        spike_is_real,
    )

    cfg = LidarConfig()
    w = {"eligible": 0, "found": 0, "detections": 0, "true": 0}
    c = dict(w)
    rho: list[float] = []
    alpha: list[float] = []
    z: list[float] = []
    centre: list[float] = []
    trans: list[float] = []
    rot: list[float] = []
    failed = 0
    every: list[tuple[float, float]] = []
    poles = poles_found = spikes = spikes_real = 0
    for scene, n_cyl, pose, scan, truth, step, scan_b in _quality_scans(first_seed, seeds, poses):
        obs = extract_landmarks(scan, cfg)
        sw = score_walls(scene, truth, scan, obs, pose, min_hits=15, min_length=1.0)
        every += _segment_errors(scene, truth, scan, obs, pose)
        sc = score_cylinders(scene, n_cyl, truth, obs, pose, min_hits=5)
        for d, s in ((w, sw), (c, sc)):
            d["eligible"] += s.eligible
            d["found"] += s.found
            d["detections"] += s.detections
            d["true"] += s.true_detections
        rho += sw.rho_errors
        alpha += sw.alpha_errors
        z += sw.rho_z + sw.alpha_z
        centre += sc.centre_errors
        spk = obs.points.kind == 1
        spike_xy = pose.transform_points(obs.points.xy()[spk])
        for p in eligible_poles(scene, n_cyl, truth):
            poles += 1
            d = np.hypot(*(spike_xy - scene.circles[p, :2]).T)
            poles_found += bool(d.size and d.min() < 0.1)
        spikes += int(spk.sum())
        spikes_real += sum(spike_is_real(scene, q) for q in spike_xy)
        m = match_scans(scan, scan_b, Pose2(), cfg)
        failed += not m.converged
        err = step.inverse() @ m.a_from_b
        trans.append(math.hypot(err.x, err.y))
        rot.append(abs(err.theta))
    print(
        json.dumps(
            {
                "quality": "walls",
                "scans": seeds * poses,
                "eligible": w["eligible"],
                "recall": round(w["found"] / max(w["eligible"], 1), 4),
                "precision": round(w["true"] / max(w["detections"], 1), 4),
                "rho_err_max_m": round(max(rho), 4),
                "rho_err_p95_m": round(float(np.percentile(rho, 95)), 4),
                "alpha_err_max_deg": round(math.degrees(max(alpha)), 3),
                "alpha_err_p95_deg": round(math.degrees(float(np.percentile(alpha, 95))), 3),
                "note": "errors of each wall's longest segment; z = any segment's error / its sigma",
                "segment_z_p95": round(float(np.percentile(z, 95)), 3),
                "segment_z_max": round(max(z), 3),
            }
        )
    )
    seg_rho = np.array([e[0] for e in every])
    seg_alpha = np.degrees([e[1] for e in every])
    print(
        json.dumps(
            {
                "quality": "walls_every_segment",
                "segments": len(every),
                "rho_err_max_m": round(float(seg_rho.max()), 4),
                "alpha_err_max_deg": round(float(seg_alpha.max()), 3),
                "within_3cm_and_1deg": round(
                    float(np.mean((seg_rho <= 0.03) & (seg_alpha <= 1.0))), 4
                ),
            }
        )
    )
    print(
        json.dumps(
            {
                "quality": "cylinders",
                "scans": seeds * poses,
                "seeds": f"{first_seed}..{first_seed + seeds - 1}",
                "eligible": c["eligible"],
                "detections": c["detections"],
                "recall": round(c["found"] / max(c["eligible"], 1), 4),
                "precision": round(c["true"] / max(c["detections"], 1), 4),
                "centre_err_median_m": round(float(np.median(centre)), 4),
                "centre_err_p90_m": round(float(np.percentile(centre, 90)), 4),
                "centre_err_p95_m": round(float(np.percentile(centre, 95)), 4),
                "centre_err_p99_m": round(float(np.percentile(centre, 99)), 4),
                "centre_err_max_m": round(max(centre), 4),
                "within_3cm": round(float(np.mean(np.array(centre) <= 0.03)), 4),
                "beyond_3cm": int(np.sum(np.array(centre) > 0.03)),
            }
        )
    )
    print(
        json.dumps(
            {
                "quality": "spikes",
                "eligible_poles": poles,
                "recall": round(poles_found / max(poles, 1), 4),
                "spikes": spikes,
                "on_a_pole_cylinder_or_wall_end": round(spikes_real / max(spikes, 1), 4),
            }
        )
    )
    print(
        json.dumps(
            {
                "quality": "icp_0.3m_steps_identity_guess",
                "pairs": len(trans),
                "failed": failed,
                "trans_err_max_m": round(max(trans), 4),
                "trans_err_median_m": round(float(np.median(trans)), 4),
                "rot_err_max_deg": round(math.degrees(max(rot)), 3),
            }
        )
    )


#: the analytic scenes draw cylinder radii uniformly from this interval (``random_scene``)
SCENE_RADII = (0.05, 0.4)


def _cylinder_posterior(
    angles: np.ndarray,
    ranges: np.ndarray,
    miss_angles: np.ndarray,
    sigma: float,
    samples: int,
    rounds: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The exact single-scan posterior of a cylinder ``(cx, cy, r)`` in the lidar frame:
    the extractor's silhouette posterior (``_kernels.circle_posterior``) for the readings
    at ``angles`` and the miss beams at ``miss_angles``, with the scenes' radius prior
    ``SCENE_RADII``, ``rounds`` passes of ``samples`` draws started at the
    incidence-weighted circle fit. Returns the samples ``(N, 3)``, their normalised
    weights, the posterior mean and the effective sample size."""
    from perception.lidar import _kernels
    from perception.lidar.cylinders import fit_circles, posterior_draws

    u = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    um = np.stack([np.cos(miss_angles), np.sin(miss_angles)], axis=1).reshape(-1, 2)
    c, r, rms, jtj = fit_circles([u * ranges[:, None]], origin=np.zeros(2))
    mean = np.array([c[0, 0], c[0, 1], r[0]])
    cov = np.linalg.pinv(jtj[0]) * sigma * sigma
    if not (np.isfinite(rms[0]) and np.all(np.isfinite(cov)) and 0.0 < r[0] < 1.0):
        # no usable fit: a wide start behind the arc's middle reading
        mid = u[len(u) // 2] * (float(np.median(ranges)) + 0.2)
        mean, cov = np.array([mid[0], mid[1], 0.2]), np.diag([0.1, 0.1, 0.1]) ** 2
    th, w, mean, _, ess = _kernels.circle_posterior(
        np.ascontiguousarray(u),
        np.ascontiguousarray(ranges, dtype=np.float64),
        0.0,
        0.0,
        np.ascontiguousarray(um),
        mean,
        np.ascontiguousarray(cov),
        sigma,
        posterior_draws(samples),
        rounds,
        SCENE_RADII[0],
        SCENE_RADII[1],
    )
    return th, w, mean, ess


def _silhouette_misses(scan: LidarScan, hits: np.ndarray, margin: float) -> np.ndarray:
    """The beams that bound a cylinder's silhouette from outside, as the scan shows them:
    beyond each outermost hit, the first beam that is not a dropout, when it saw something
    farther than the arc (by ``margin``) or nothing while the arc is within range."""
    r = np.asarray(scan.ranges)
    n = r.shape[0]
    far = float(r[hits % n].max()) + margin
    out = []
    for edge, side in ((int(hits.min()), -1), (int(hits.max()), 1)):
        b = (edge + side) % n
        for _ in range(3):
            if not np.isnan(r[b]):
                break
            b = (b + side) % n
        if (np.isinf(r[b]) and far < scan.range_max) or (np.isfinite(r[b]) and r[b] > far):
            out.append(b)
    return np.array(out, dtype=np.int64)


def information_limit(seeds: int, poses: int, first_seed: int, samples: int) -> None:
    """How close to "every centre within 3 cm" one scan can get, whatever the estimator.

    For every eligible cylinder of the ``--quality`` scans (r >= 5 cm, >= 5 returns), the
    exact posterior of its centre given the scan's readings of it (an oracle segmentation:
    the beams that truly hit it) and its silhouette beams, with the scenes' radius prior
    (:func:`_cylinder_posterior`, the extractor's posterior with the oracle's beams).
    Per cylinder ``p_min``: the posterior probability that
    the centre is beyond 3 cm of the best possible point estimate (minimised over
    candidates around the posterior mean). Their sum over the cylinders reported is the
    expected number of centres beyond 3 cm for the best estimator; the frontier reports,
    for a recall, the least expected number (reporting the cylinders of smallest
    ``p_min``) and the probability that none is beyond 3 cm. Also a calibration check:
    the posterior mean's errors beyond 3 cm, counted and predicted.
    """
    from tests.perception.scenes import CIRCLE

    cfg = LidarConfig()
    sigma = cfg.range_sigma
    grid = np.linspace(-0.02, 0.02, 9)
    offsets = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    p_min: list[float] = []
    p_mean: list[float] = []
    beyond_mean = 0
    low_ess = 0
    for scene, n_cyl, pose, scan, truth, _, _ in _quality_scans(first_seed, seeds, poses):
        world_from_lidar = pose @ scan.robot_from_lidar
        lidar_from_world = world_from_lidar.inverse()
        angles = scan.angles()
        ranges = np.asarray(scan.ranges)
        for c in range(n_cyl):
            hits = np.flatnonzero((truth.kind == CIRCLE) & (truth.ident == c))
            hits = hits[np.isfinite(ranges[hits])]
            if scene.circles[c, 2] < 0.05 or hits.size < 5:
                continue
            if hits.max() - hits.min() > hits.size + 20:
                # across the scan's end: unwrap
                hits = np.where(hits < len(ranges) // 2, hits + len(ranges), hits)
                hits = np.sort(hits)
            beams = hits % len(ranges)
            miss = _silhouette_misses(scan, hits, cfg.mean_shift.silhouette_margin)
            th, w, mean, ess = _cylinder_posterior(
                angles[beams], ranges[beams], angles[miss], sigma, samples
            )
            low_ess += ess < 200
            true_c = lidar_from_world.transform_points(scene.circles[c : c + 1, :2])[0]
            cand = mean[:2] + offsets
            inside = (
                np.hypot(th[None, :, 0] - cand[:, None, 0], th[None, :, 1] - cand[:, None, 1])
                <= 0.03
            )
            mass = inside.astype(np.float64) @ w
            p_min.append(float(1.0 - mass.max()))
            p_mean.append(float(1.0 - mass[len(offsets) // 2]))
            beyond_mean += bool(np.hypot(*(mean[:2] - true_c)) > 0.03)
    p = np.sort(np.array(p_min))
    print(
        json.dumps(
            {
                "information_limit": "cylinders",
                "scans": seeds * poses,
                "seeds": f"{first_seed}..{first_seed + seeds - 1}",
                "eligible": len(p),
                "samples": samples,
                "effective_samples_below_200": low_ess,
                "posterior_mean_beyond_3cm": beyond_mean,
                "posterior_mean_beyond_3cm_predicted": round(float(np.sum(p_mean)), 2),
                "best_estimator_beyond_3cm_expected": round(float(np.sum(p)), 2),
            }
        )
    )
    for recall in (1.0, 0.95, 0.9, 0.85, 0.8, 0.7, 0.6, 0.5):
        keep = p[: math.ceil(recall * len(p))]
        print(
            json.dumps(
                {
                    "information_limit": "frontier",
                    "recall": recall,
                    "expected_beyond_3cm": round(float(np.sum(keep)), 3),
                    "p_none_beyond_3cm": round(float(np.exp(np.sum(np.log1p(-keep)))), 4),
                    "largest_p_min_kept": round(float(keep[-1]), 5),
                }
            )
        )


def _segment_errors(
    scene: object, truth: object, scan: object, obs: object, pose: Pose2
) -> list[tuple[float, float]]:
    """(rho, alpha) errors of every detected segment of an eligible wall (>= 1 m, >= 15
    returns): a segment belongs to the wall whose segment its midpoint is within 10 cm of,
    in a direction within 5 degrees."""
    from semslam.core.se2 import wrap
    from tests.perception.scoring import (
        segment_point_distance,
        visible_walls,
        wall_hesse_in_robot,
    )

    vis = visible_walls(scene, truth, scan, pose, min_hits=15)  # type: ignore[arg-type]
    walls = [w for w, length in vis.items() if length >= 1.0]
    robot_from_world = pose.inverse()
    lines = obs.lines  # type: ignore[attr-defined]
    out: list[tuple[float, float]] = []
    for i in range(len(lines)):
        mid = lines.endpoints[i].mean(axis=0)
        for w in walls:
            ends = scene.walls[w]  # type: ignore[attr-defined]
            a, b = robot_from_world.transform_points(ends)
            rho, alpha = wall_hesse_in_robot(ends[0], ends[1], pose)
            dalpha = abs(wrap(float(lines.alpha[i]) - alpha))
            if segment_point_distance(mid, a, b) < 0.1 and dalpha < math.radians(5):
                out.append((abs(float(lines.rho[i]) - rho), dalpha))
                break
    return out


def _victoria_park(first: int, last: int, repeat: int, ref: float) -> None:
    from tests.perception.victoria_park import (
        VICTORIA_PARK_CONFIG,
        load_victoria_park,
        redetection,
    )

    folder = SHARED_DATA / "victoria_park"
    if not folder.exists():
        print(json.dumps({"bench": "victoria_park", "skipped": f"{folder} not found"}))
        return
    vp = load_victoria_park(folder, max_scans=last + 1)
    stats = redetection(vp, first, last, VICTORIA_PARK_CONFIG)
    times = [
        _time(partial(extract_landmarks, vp.scan(i), VICTORIA_PARK_CONFIG), repeat)
        for i in range(first, last, 10)
    ]
    print(
        json.dumps(
            {
                "bench": "victoria_park_trees",
                "scans": f"{first}..{last - 1}",
                "trees_per_scan": round(stats.trees_per_scan, 3),
                "redetected_next_scan_dead_reckoning_1m": round(stats.redetected_dead_reckoning, 3),
                "redetected_next_scan_nearest_1m": round(stats.redetected_nearest, 3),
                "median_radius_m": round(stats.median_radius, 3),
                "extract_median_ms": round(float(np.median(times)), 4),
                "extract_median_over_reference": round(float(np.median(times)) / ref, 3),
                **_load(),
            }
        )
    )


def plot_victoria_park(path: Path, index: int) -> None:
    """Scan ``index`` of Victoria Park with its detections, whole and zoomed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tests.perception.victoria_park import VICTORIA_PARK_CONFIG, load_victoria_park

    vp = load_victoria_park(SHARED_DATA / "victoria_park", max_scans=index + 1)
    scan = vp.scan(index)
    obs = extract_landmarks(scan, VICTORIA_PARK_CONFIG)
    pts = scan.points()
    xy = obs.points.xy()
    cyl = obs.points.kind == 0
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.5), gridspec_kw={"width_ratios": [1.3, 1]})
    if cyl.any():
        near = xy[cyl][int(np.argmin(obs.points.range[cyl]))]
    else:
        near = np.array([5.0, 0.0])
    views = (
        (-2.0, 45.0, -33.0, 33.0),
        (near[0] - 2.0, near[0] + 2.0, near[1] - 2.0, near[1] + 2.0),
    )
    for ax, (x0, x1, y0, y1) in zip(axes, views, strict=True):
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=3, color="0.35", label="laser returns")
        for (x, y), r in zip(xy[cyl], obs.points.radius[cyl], strict=True):
            ax.add_patch(plt.Circle((x, y), r, fill=False, color="tab:green", lw=1.5))
        ax.plot(
            xy[cyl, 0], xy[cyl, 1], "+", color="tab:green", ms=9, label="cylinders (fitted circle)"
        )
        ax.plot(xy[~cyl, 0], xy[~cyl, 1], "x", color="tab:red", ms=7, label="spikes")
        for e in obs.lines.endpoints:
            ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", lw=2)
        ax.plot([0], [0], "k^", ms=9, label="laser")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x forward (m)")
        ax.set_ylabel("y left (m)")
    axes[0].set_title(f"Victoria Park scan {index} (t = {vp.times[index]:.1f} s)")
    axes[1].set_title("zoom on the nearest trunk: the arc the laser sees, the fitted circle")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    print(
        json.dumps(
            {
                "plot": str(path),
                "scan": index,
                "cylinders": int(cyl.sum()),
                "spikes": int((~cyl).sum()),
                "lines": len(obs.lines),
            }
        )
    )


def plot_synthetic(path: Path, seed: int) -> None:
    """One analytic test scene with its ground truth and the detections."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    scene, _ = random_scene(rng)
    pose = random_pose(scene, rng, clearance=1.0)
    scan, _ = simulate_scan(scene, pose, rng)
    obs = extract_landmarks(scan)
    fig, ax = plt.subplots(figsize=(8, 6))
    for a, b in scene.walls:
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="0.8", lw=6, label="_")
    for cx, cy, r in scene.circles:
        ax.add_patch(plt.Circle((cx, cy), r, color="0.8"))
    pts = pose.transform_points(scan.points())
    ax.plot(pts[:, 0], pts[:, 1], ".", ms=3, color="0.3", label="returns (1 cm noise, 2% dropouts)")
    for e in obs.lines.endpoints:
        w = pose.transform_points(e)
        ax.plot(w[:, 0], w[:, 1], "-", color="tab:blue", lw=2)
    xy = pose.transform_points(obs.points.xy())
    cyl = obs.points.kind == 0
    for (x, y), r in zip(xy[cyl], obs.points.radius[cyl], strict=True):
        ax.add_patch(plt.Circle((x, y), r, fill=False, color="tab:green", lw=1.5))
    ax.plot(xy[cyl, 0], xy[cyl, 1], "+", color="tab:green", ms=9, label="cylinders")
    ax.plot(xy[~cyl, 0], xy[~cyl, 1], "x", color="tab:red", ms=8, label="spikes")
    ax.plot([pose.x], [pose.y], "k^", ms=9, label="robot")
    ax.plot([], [], "-", color="tab:blue", label="walls (RANSAC segments)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"analytic scene, seed {seed}: truth (grey) and detections")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    print(json.dumps({"plot": str(path), "seed": seed}))


def simulated_run(world: str, duration: float, repeat: int, ref: float) -> None:
    """The pipeline's view: one cold call per keyframe-like scan of a simulated run.

    Prints, for the run's scans (every 5th scan, about one per 0.5 m like the keyframes)
    and for the analytic scenes, the mean wall-clock time of a single call (what the
    pipeline's stage timer adds up), the mean thread CPU time of a single call, and the
    best-of-``repeat`` thread CPU time (this benchmark's headline figure).
    """
    from datasets_synthetic import SimulationConfig, simulate

    run = simulate(world, "ground", duration, 0, SimulationConfig())
    assert run.lidar is not None
    sim_scans = [run.lidar.scan(i) for i in range(0, len(run.lidar), 5)]
    cfg = LidarConfig()
    synthetic = []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        scene, _ = random_scene(rng)
        for k in range(5):
            scan, _ = simulate_scan(scene, random_pose(scene, rng, clearance=1.0), rng, stamp=k)
            synthetic.append(scan)
    for name, scans in ((f"{world}_run", sim_scans), ("analytic_scenes", synthetic)):
        wall, cpu = [], []
        for scan in scans:
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            extract_landmarks(scan, cfg)
            cpu.append((time.thread_time_ns() - c0) / 1e6)
            wall.append((time.perf_counter_ns() - t0) / 1e6)
        best = [_time(partial(extract_landmarks, s, cfg), repeat) for s in scans]
        valid = [float(np.mean(np.isfinite(np.asarray(s.ranges)))) for s in scans]
        found = [extract_landmarks(s, cfg) for s in scans]
        print(
            json.dumps(
                {
                    "bench": f"extract_single_calls_{name}",
                    "scans": len(scans),
                    "returns_fraction": round(float(np.mean(valid)), 3),
                    "lines_per_scan": round(float(np.mean([len(o.lines) for o in found])), 2),
                    "points_per_scan": round(float(np.mean([len(o.points) for o in found])), 2),
                    "mean_wall_ms": round(float(np.mean(wall)), 4),
                    "mean_cpu_ms": round(float(np.mean(cpu)), 4),
                    "median_best_of_repeat_cpu_ms": round(float(np.median(best)), 4),
                    "median_best_over_reference": round(float(np.median(best)) / ref, 3),
                }
            )
        )


def _extractor_under(root: Path) -> Callable[[object], object]:
    """``extract_landmarks`` of the perception package under ``root``, imported beside this
    tree's (each function keeps its own module globals)."""
    if not (root / "perception" / "lidar").is_dir():
        raise SystemExit(f"bench_lidar: no perception/lidar package under {root}")
    saved = {
        k: v for k, v in sys.modules.items() if k == "perception" or k.startswith("perception.")
    }
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(root))
    try:
        import perception.config as other_config
        import perception.lidar as other_lidar
    finally:
        sys.path.remove(str(root))
        for k in [k for k in sys.modules if k == "perception" or k.startswith("perception.")]:
            del sys.modules[k]
        sys.modules.update(saved)
    other_cfg = other_config.LidarConfig()
    return partial(other_lidar.extract_landmarks, config=other_cfg)


def _bench_scans(scenes: int, poses: int) -> list[LidarScan]:
    """The A/B scans: ``poses`` scans in each of the analytic scenes of seeds ``0 ..``."""
    scans = []
    for seed in range(scenes):
        rng = np.random.default_rng(seed)
        scene, _ = random_scene(rng)
        for k in range(poses):
            scan, _ = simulate_scan(scene, random_pose(scene, rng, clearance=1.0), rng, stamp=k)
            scans.append(scan)
    return scans


def _observation_arrays(obs: ScanObservations) -> list[np.ndarray]:
    p, ln = obs.points, obs.lines
    return [
        p.kind.astype(np.float64),
        p.range,
        p.bearing,
        p.radius,
        p.covariance,
        ln.rho,
        ln.alpha,
        ln.endpoints,
        ln.covariance,
    ]


def equal_with(root: Path, scenes: int, poses: int, tolerance: float) -> None:
    """This tree's ``extract_landmarks`` against the one under ``root`` on the same scans:
    the largest absolute difference of any output number (metres, radians, their
    covariances) and the scans whose observations differ in number or beyond
    ``tolerance``. Exits with status 1 when any scan differs."""
    other = _extractor_under(root)
    cfg = LidarConfig()
    worst = 0.0
    differ = []
    scans = _bench_scans(scenes, poses)
    for i, scan in enumerate(scans):
        mine = _observation_arrays(extract_landmarks(scan, cfg))
        theirs = _observation_arrays(other(scan))  # type: ignore[arg-type]
        if any(a.shape != b.shape for a, b in zip(mine, theirs, strict=True)):
            differ.append(i)
            continue
        d = max(
            (float(np.max(np.abs(a - b))) for a, b in zip(mine, theirs, strict=True) if a.size),
            default=0.0,
        )
        worst = max(worst, d)
        if d > tolerance:
            differ.append(i)
    print(
        json.dumps(
            {
                "bench": "extract_equal",
                "scans": len(scans),
                "max_abs_diff": worst,
                "tolerance": tolerance,
                "scans_differing": len(differ),
                "first_differing": differ[:10],
                "other": str(root),
            }
        )
    )
    if differ:
        raise SystemExit(1)


def compare_with(root: Path, scenes: int, poses: int, repeat: int, rounds: int) -> None:
    """A/B: this tree's ``extract_landmarks`` and the one under ``root`` on the same scans,
    interleaved call by call (best of ``repeat`` thread-CPU calls each per scan), so that
    the machine's load affects both alike. ``rounds`` passes over the scans."""
    other = _extractor_under(root)
    cfg = LidarConfig()
    scans = _bench_scans(scenes, poses)
    for r in range(max(rounds, 1)):
        this_ms, other_ms = [], []
        for scan in scans:
            a = b = math.inf
            for _ in range(repeat):
                t0 = time.thread_time_ns()
                extract_landmarks(scan, cfg)
                a = min(a, (time.thread_time_ns() - t0) / 1e6)
                t0 = time.thread_time_ns()
                other(scan)
                b = min(b, (time.thread_time_ns() - t0) / 1e6)
            this_ms.append(a)
            other_ms.append(b)
        mine, theirs = float(np.median(this_ms)), float(np.median(other_ms))
        print(
            json.dumps(
                {
                    "bench": "extract_ab",
                    "round": r,
                    "scans": len(scans),
                    "this_median_ms": round(mine, 4),
                    "other_median_ms": round(theirs, 4),
                    "this_over_other": round(mine / theirs, 3),
                    "other": str(root),
                    **_load(),
                }
            )
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--poses", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--rounds", type=int, default=3, help="passes of --compare-with")
    parser.add_argument("--victoria-park", action="store_true", help="also run on real scans")
    parser.add_argument("--plot-victoria-park", type=Path, help="write the real-scan figure here")
    parser.add_argument("--plot-synthetic", type=Path, help="write a synthetic-scene figure here")
    parser.add_argument("--scan", type=int, default=600, help="Victoria Park scan to plot")
    parser.add_argument("--quality", action="store_true", help="also print accuracy figures")
    parser.add_argument(
        "--quality-seeds",
        nargs=2,
        type=int,
        metavar=("FIRST", "COUNT"),
        default=(1000, 20),
        help="scene seeds of --quality (default 1000 20)",
    )
    parser.add_argument("--quality-poses", type=int, default=5, help="scans per scene of --quality")
    parser.add_argument(
        "--information-limit",
        action="store_true",
        help="instead: the exact single-scan posterior of every eligible cylinder of the "
        "--quality-seeds scans: how many centres beyond 3 cm the best estimator must expect",
    )
    parser.add_argument(
        "--limit-samples", type=int, default=4096, help="importance samples per posterior"
    )
    parser.add_argument(
        "--compare-with",
        type=Path,
        metavar="DIR",
        help="instead: A/B timing of extract_landmarks against the perception package under "
        "DIR (e.g. `git archive <commit> perception | tar -x -C DIR`), alternating per scan",
    )
    parser.add_argument(
        "--equal-with",
        type=Path,
        metavar="DIR",
        help="instead: check that extract_landmarks gives the same observations (within "
        "--tolerance) as the perception package under DIR on the --scenes x --poses scans",
    )
    parser.add_argument("--tolerance", type=float, default=1e-9, help="of --equal-with")
    parser.add_argument(
        "--simulated-run",
        metavar="WORLD",
        help="instead: single-call timings on a simulated run's scans (the pipeline's view)",
    )
    parser.add_argument("--duration", type=float, default=120.0, help="of --simulated-run (s)")
    args = parser.parse_args()
    if args.plot_victoria_park or args.plot_synthetic:
        if args.plot_victoria_park:
            plot_victoria_park(args.plot_victoria_park, args.scan)
        if args.plot_synthetic:
            plot_synthetic(args.plot_synthetic, 3)
        return
    if args.information_limit:
        information_limit(
            args.quality_seeds[1], args.quality_poses, args.quality_seeds[0], args.limit_samples
        )
        return
    if args.equal_with:
        equal_with(args.equal_with, args.scenes, args.poses, args.tolerance)
        return
    if args.compare_with:
        compare_with(args.compare_with, args.scenes, args.poses, args.repeat, args.rounds)
        return
    cfg = LidarConfig()
    ref = _reference()
    if args.simulated_run:
        print(json.dumps({"bench": "reference_numpy", "ms": round(ref, 4), **_load()}))
        simulated_run(args.simulated_run, args.duration, args.repeat, ref)
        return
    stages: dict[str, list[float]] = {
        k: [] for k in ("total", "prepare", "walls", "cylinders", "spikes")
    }
    icp: list[float] = []
    counts = {"lines": 0, "points": 0, "scans": 0}
    for seed in range(args.scenes):
        rng = np.random.default_rng(seed)
        scene, _ = random_scene(rng)
        for k in range(args.poses):
            pose = random_pose(scene, rng, clearance=1.0)
            scan, _ = simulate_scan(scene, pose, rng, stamp=k)
            heading = rng.uniform(-0.6, 0.6)
            step = Pose2(0.3 * math.cos(heading), 0.3 * math.sin(heading), rng.uniform(-0.15, 0.15))
            scan_b, _ = simulate_scan(scene, pose @ step, rng, stamp=k + 1)
            obs = extract_landmarks(scan, cfg)
            counts["lines"] += len(obs.lines)
            counts["points"] += len(obs.points)
            counts["scans"] += 1
            stages["total"].append(_time(partial(extract_landmarks, scan, cfg), args.repeat))
            prep = prepare(scan)
            stages["prepare"].append(_time(partial(prepare, scan), args.repeat))
            stages["walls"].append(_time(partial(_walls, prep, scan.stamp, cfg), args.repeat))
            _, on_wall = extract_walls(prep, cfg.ransac, cfg.range_sigma, scan_rng(cfg, scan.stamp))
            rest = np.flatnonzero(~on_wall)
            stages["cylinders"].append(
                _time(
                    partial(extract_cylinders, prep, rest, cfg.mean_shift, cfg.range_sigma),
                    args.repeat,
                )
            )
            stages["spikes"].append(_time(partial(detect_spikes, prep, cfg.spikes), args.repeat))
            icp.append(_time(partial(match_scans, scan, scan_b, Pose2(), cfg), args.repeat))
    # the yardstick again after the timings: the smaller of the two (a load spike during
    # one measurement would otherwise skew every ratio)
    ref = min(ref, _reference())
    print(json.dumps({"bench": "reference_numpy", "ms": round(ref, 4), **_load()}))
    for name, values in stages.items():
        v = np.array(values)
        print(
            json.dumps(
                {
                    "bench": f"extract_{name}",
                    "beams": 360,
                    "scans": len(values),
                    "median_ms": round(float(np.median(v)), 4),
                    "p90_ms": round(float(np.percentile(v, 90)), 4),
                    "median_over_reference": round(float(np.median(v)) / ref, 3),
                }
            )
        )
    v = np.array(icp)
    print(
        json.dumps(
            {
                "bench": "icp_point_to_line",
                "pairs": len(icp),
                "step_m": 0.3,
                "median_ms": round(float(np.median(v)), 4),
                "p90_ms": round(float(np.percentile(v, 90)), 4),
                "median_over_reference": round(float(np.median(v)) / ref, 3),
            }
        )
    )
    print(json.dumps({"bench": "extract_counts", **counts}))
    if args.victoria_park:
        _victoria_park(200, 1200, args.repeat, ref)
    if args.quality:
        quality(args.quality_seeds[1], args.quality_poses, args.quality_seeds[0])


if __name__ == "__main__":
    main()
