"""Benchmarks of the layers: scan insertion and classification (JSON lines, one core).

    .venv/bin/python bench/bench_layers.py [--quick]

Figures: ms per inserted 360-beam scan (ray casting into tiled storage), with a per-beam
Python loop as the in-process reference; seconds to classify a 4 M-cell map with the
default rules, with one ``argmax`` over the class probabilities as the reference; the
ONNX classifier on the same map; composing submaps after a correction.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapping.config import LayersConfig  # noqa: E402
from mapping.layers import SubmapOccupancy, TiledLogOdds, cast_scan  # noqa: E402
from perception.regions import classify, classify_onnx, load_rules  # noqa: E402
from semslam.core.cues import CellCues  # noqa: E402
from semslam.core.grid import GridSpec  # noqa: E402
from semslam.core.records import LidarSpec  # noqa: E402


def emit(**kw: object) -> None:
    print(json.dumps(kw), flush=True)


def _naive_cast(
    st: TiledLogOdds,
    pose: tuple[float, float, float],
    angles: np.ndarray,
    ranges: np.ndarray,
    cfg: LayersConfig,
) -> None:
    """Reference: one beam at a time, one cell at a time (a textbook Python loop)."""
    px, py, th = pose
    res = st.resolution
    for a, r in zip(angles, ranges, strict=True):
        if not math.isfinite(r):
            continue
        c, s = math.cos(a + th), math.sin(a + th)
        n = int((r - 0.5 * res) / (res * cfg.ray_step))
        for k in range(n):
            t = k * res * cfg.ray_step
            cell_r, cell_c = math.floor((py + t * s) / res), math.floor((px + t * c) / res)
            delta = np.zeros((1, 1), np.float32)
            delta[0, 0] = cfg.log_odds_miss
            st.add_window(cell_r, cell_c, delta)
        delta = np.full((1, 1), cfg.log_odds_hit, np.float32)
        st.add_window(math.floor((py + r * s) / res), math.floor((px + r * c) / res), delta)


def bench_insert(repeats: int) -> None:
    spec = LidarSpec(-math.pi, 2 * math.pi / 360, 360, 0.05, 6.0, 5.0)
    cfg = LayersConfig()
    rng = np.random.default_rng(0)
    angles = spec.angles()
    for label, ranges in (
        ("indoor 0.5-6 m returns", rng.uniform(0.5, 6.0, 360)),
        ("all beams at 5.9 m", np.full(360, 5.9)),
        ("no returns (clear to 6 m)", np.full(360, np.inf)),
    ):
        st = TiledLogOdds(cfg.resolution, cfg.tile_size)
        times = []
        c0 = time.process_time()
        for i in range(repeats):
            pose = (0.01 * i, 0.005 * i, 0.01 * i)
            t0 = time.perf_counter()
            cast_scan(st, pose, angles, ranges, spec.range_min, spec.range_max, cfg)
            times.append(time.perf_counter() - t0)
        cpu_ms = (time.process_time() - c0) / repeats * 1e3
        ref = TiledLogOdds(cfg.resolution, cfg.tile_size)
        t0 = time.perf_counter()
        _naive_cast(ref, (0.0, 0.0, 0.0), angles, np.where(np.isfinite(ranges), ranges, 5.95), cfg)
        t_ref = time.perf_counter() - t0
        med = float(np.median(times))
        emit(
            bench="insert_scan",
            case=label,
            beams=360,
            ms_median=round(med * 1e3, 4),
            ms_p90=round(float(np.percentile(times, 90)) * 1e3, 4),
            cpu_ms_mean=round(cpu_ms, 4),
            reference_python_loop_ms=round(t_ref * 1e3, 2),
            speedup_vs_reference=round(t_ref / med, 1),
            target_ms=1.0,
        )


def _random_cues(rows: int, cols: int, rng: np.random.Generator) -> CellCues:
    grid = GridSpec(0.1, 0.0, 0.0, rows, cols)
    logits = rng.normal(0, 2, (12, rows, cols)).astype(np.float32)
    e = np.exp(logits - logits.max(axis=0))
    prob = (e / e.sum(axis=0)).astype(np.float32)
    obs = (rng.random((rows, cols)) < 0.9).astype(np.float32)
    return CellCues(
        grid,
        prob,
        {
            "p_occupied": rng.random((rows, cols), dtype=np.float32),
            "observed": obs,
            "distance_to_obstacle": rng.uniform(0, 3, (rows, cols)).astype(np.float32),
            "obstacle_height": np.where(
                rng.random((rows, cols)) < 0.1, np.nan, rng.uniform(0, 20, (rows, cols))
            ).astype(np.float32),
            "terrain_evidence": rng.uniform(0, 5, (rows, cols)).astype(np.float32),
        },
    )


def bench_classify(side: int, repeats: int, onnx: bool) -> None:
    rng = np.random.default_rng(1)
    cues = _random_cues(side, side, rng)
    rules = load_rules()
    classify(cues, rules)  # warm-up
    times = []
    cpu = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        classify(cues, rules)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t0 = time.perf_counter()
    cues.terrain_probability.argmax(axis=0)
    t_ref = time.perf_counter() - t0
    best = min(times)
    emit(
        bench="classify_rules",
        cells=side * side,
        rules=len(rules.rules),
        s_best=round(best, 4),
        s_median=round(float(np.median(times)), 4),
        cpu_s_best=round(min(cpu), 4),
        reference_argmax_s=round(t_ref, 4),
        ratio_vs_reference=round(best / t_ref, 2),
        target_s=1.0,
    )
    if onnx:
        t0 = time.perf_counter()
        classify_onnx(cues)
        emit(bench="classify_onnx", cells=side * side, s=round(time.perf_counter() - t0, 4))


def bench_compose(quick: bool) -> None:
    spec = LidarSpec(-math.pi, 2 * math.pi / 360, 360, 0.05, 6.0, 5.0)
    rng = np.random.default_rng(2)
    n = 200 if quick else 1000
    poses = np.column_stack(
        [np.linspace(0, 0.2 * n, n), np.sin(np.arange(n) * 0.05) * 3, np.zeros(n)]
    )
    occ = SubmapOccupancy(spec, LayersConfig())
    t0 = time.perf_counter()
    for i in range(n):
        occ.insert(i, poses[i], rng.uniform(0.5, 6, 360))
    t_ins = time.perf_counter() - t0
    occ.compose(poses)
    corrected = poses.copy()
    corrected[n // 2 :, 1] += 0.5  # a loop closure shifts the second half rigidly per submap
    casts = occ.casts
    t0 = time.perf_counter()
    grid = occ.compose(corrected)
    t_comp = time.perf_counter() - t0
    emit(
        bench="compose_after_correction",
        scans=n,
        submaps=len(occ.submaps),
        insert_total_s=round(t_ins, 3),
        compose_s=round(t_comp, 4),
        recast_scans=occ.casts - casts,
        cells=grid.grid.rows * grid.grid.cols,
        tiled_bytes=occ.memory_bytes,
    )


def figure(path: Path, world: str = "office", seed: int = 0) -> None:
    """docs/img/layers_*.png: terrain, ground and aerial navigability of a simulated run
    (true poses and landmarks, ground-camera cues), next to the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from datasets_synthetic.simulate import simulate
    from semslam.core.classes import TERRAIN_CLASSES
    from semslam.layers_stage import layers_from_true_poses

    run = simulate(world, "ground", duration_s=40.0, seed=seed)
    assert run.truth is not None and run.lidar is not None
    truth = run.truth
    poses = truth.trajectory.interpolate(run.lidar.stamps)
    layers, _ = layers_from_true_poses(run)
    tcmap = ListedColormap([np.array(c.colour) / 255 for c in TERRAIN_CLASSES])
    ncmap = ListedColormap(["#bbbbbb", "#c0392b", "#27ae60"])
    ext = truth.grid.extent
    fig, axes = plt.subplots(2, 3, figsize=(15, 7))
    obs = layers.observed
    panels = [
        (np.where(obs, layers.terrain, 0), tcmap, 0, 11, "terrain (map)"),
        (np.where(obs, layers.navigable["ground"], -1), ncmap, -1, 1, "ground navigable (map)"),
        (np.where(obs, layers.navigable["aerial"], -1), ncmap, -1, 1, "aerial navigable (map)"),
        (truth.terrain, tcmap, 0, 11, "terrain (truth)"),
        (truth.navigable["ground"].astype(np.int8), ncmap, -1, 1, "ground navigable (truth)"),
        (truth.navigable["aerial"].astype(np.int8), ncmap, -1, 1, "aerial navigable (truth)"),
    ]
    for ax, (img, cmap, lo, hi, title) in zip(axes.ravel(), panels, strict=True):
        ax.imshow(
            img,
            origin="lower",
            extent=ext,
            cmap=cmap,
            vmin=lo - 0.5,
            vmax=hi + 0.5,
            interpolation="nearest",
        )
        ax.set_title(title)
        ax.set_aspect("equal")
    axes[0, 1].plot(poses[:, 0], poses[:, 1], "k-", lw=0.6)
    fig.suptitle(f"{world}, seed {seed}: grey unknown/unobserved, red no, green yes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    emit(bench="figure", path=str(path))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller map and fewer repeats")
    ap.add_argument("--figure", type=Path, help="write the layers figure here and stop")
    args = ap.parse_args()
    if args.figure:
        figure(args.figure)
        return 0
    bench_insert(100 if args.quick else 1000)
    bench_classify(700 if args.quick else 2000, 2 if args.quick else 5, onnx=True)
    bench_compose(args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
