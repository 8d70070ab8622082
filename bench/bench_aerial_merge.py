"""Aerial run and ground + aerial merge on pipeline-built maps. One JSON object per line.

    .venv/bin/python bench/bench_aerial_merge.py [--world park] [--seeds 7] [--duration 120]
        [--cache DIR [--rebuild-aerial]] [--vo] [--altitude] [--crowns disc|volume]

For each seed: simulate a ground robot (lidar only) and its aerial companion (same seed
and duration: it surveys the area the ground robot drives), build both maps with the
pipelines, merge them (relative pose unknown) and compare the merge's transform with the
truth (:mod:`mapping.merge.evaluate`). ``--cache DIR`` keeps the runs and the maps in
``DIR/<world>-<seed>-<duration>/`` and reuses them (a merge change is then measured on
the same maps in seconds; delete the folder after a pipeline change, or add
``--rebuild-aerial`` after an aerial pipeline change: the same runs and ground map, the
aerial map built again and saved over the cached one). ``--crowns volume``
redraws the aerial run's camera with the trees as solids
(``datasets_synthetic.aerial.with_crowns``; its cache folders end in ``-volume``).

- ``aerial_vo``: the aerial visual odometry alone, before any loop closure or fusion with
  dead reckoning: the frame-to-frame motions (``AerialOdometry`` without loop closure)
  chained from the true first pose, with the altitude the pipeline gives it (the
  altimeter, ``altitude``) and with the true altitude (``true_altitude``); drift = position
  error over the distance flown, at the end and the worst after 20 m (a frame pair without
  an estimate is bridged by the dead-reckoned step, counted in ``bridged``); and
  ``altitude_checked``: with the altimeter, the steps the pipeline rejects (a length
  unlike dead reckoning's by more than 5 %: a roof's plane) bridged likewise, keeping
  their turn where it agrees with dead reckoning's within 1 degree (as the pipeline);
- ``altitude`` (``--altitude``): the altitude the aerial map is built on against the
  truth: the smoothed altimeter the pipeline uses, and the altimeter with the images'
  zooms (``semslam.aerial_pipeline.altitude_from_zooms``, not used by the pipeline): the
  distance-weighted mean of measured / true altitude minus 1 (the map's length error
  before the fusion with dead reckoning) and its spread over the frames;
- ``aerial_run``: the aerial pipeline's real-time factor on the saved run (robot time /
  CPU time of this process, and / wall time; only when the map is built, not cached),
  its ATE (after a similarity fit onto the truth), its canopy trees and their error
  (median and RMS distance to the nearest true tree);
- ``maps``: each input map's own error, apart from the merge's: ATE and the median
  distance of its trees to the true trees (each map aligned onto the truth by its
  trajectory), and each map's metric scale (truth metres per map metre, a similarity fit
  of its trajectory);
- ``merge``: merge CPU and wall time, trees matched, alignment error (m, deg) at the
  aerial map's origin and as the RMS displacement over the aerial trajectory, or the
  refusal message when the maps share too few trees; the same with the ground map's own
  scale error left out (``vs_reference_similarity``) and with each map tied to the world
  by its trees instead of its trajectory (``vs_tree_fits``): what the merge itself adds;
- ``navigability``: per platform, the accuracy and false-navigable rate of each input
  over the cells it observed, and of the merged map over the union and over each input's
  cells (like with like); ``input<i>_as_placed``: input ``i`` alone, placed where the
  merge put it, on the same cells and scored through the same truth fit as the merge
  (each input's own figure ties it to the truth by its own trajectory, the merge's by
  the reference's and the merge's transform: a few cm apart, which moves the labels).

CPU time (``time.process_time``) is the figure to compare on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scipy.spatial import cKDTree  # noqa: E402

from datasets_synthetic.aerial import with_crowns  # noqa: E402
from datasets_synthetic.config import SimulationConfig  # noqa: E402
from datasets_synthetic.simulate import simulate  # noqa: E402
from datasets_synthetic.worlds import load_world  # noqa: E402
from mapping.errors import MappingError  # noqa: E402
from mapping.layers.metrics import false_navigable_rate, navigable_accuracy  # noqa: E402
from mapping.merge import merge_maps  # noqa: E402
from mapping.merge.evaluate import (  # noqa: E402
    AlignmentError,
    alignment_errors,
    transform_errors,
    true_match_estimates,
    world_from_map,
    world_from_map_similarity,
)
from mapping.merge.merge import _fuse_layers  # noqa: E402
from perception.camera.aerial_vo import AerialOdometry  # noqa: E402
from semslam.aerial_pipeline import (  # noqa: E402
    agrees_with_odometry,
    altitude_from_zooms,
    image_zooms,
    roof_turn,
    smoothed_altitude,
)
from semslam.config import SemslamConfig  # noqa: E402
from semslam.core.bundle import load_map  # noqa: E402
from semslam.core.classes import object_code  # noqa: E402
from semslam.core.labelled_map import LabelledMap, SemanticLayers  # noqa: E402
from semslam.core.run import Run, load_run  # noqa: E402
from semslam.core.se2 import Pose2, between_poses  # noqa: E402
from semslam.facade import map_from_run  # noqa: E402


def vo_drift(run: Run, altitude: np.ndarray, checked: bool = False) -> dict[str, Any]:
    """Drift of the chained frame-to-frame aerial visual odometry (no loop closure).

    ``checked``: steps the aerial pipeline rejects (a length unlike dead reckoning's: a
    roof's plane, a look-alike) are bridged by dead reckoning, with their turn where the
    pipeline keeps it (:func:`semslam.aerial_pipeline.roof_turn`), as in the pipeline."""
    assert run.truth is not None
    stream = run.cameras.get("down") or next(iter(run.cameras.values()))
    stamps = stream.stamps
    truth = run.truth.trajectory.interpolate(stamps)
    odom = run.odometry.interpolate(stamps) if run.odometry is not None else None
    vo = AerialOdometry(stream.model, loop_closure=False)
    est = Pose2.from_array(truth[0])
    flown, worst, bridged = 0.0, 0.0, 0
    for k in range(len(stream)):
        meas = vo.process(stream.frame(k), float(altitude[k]))
        if k == 0:
            continue
        ok = meas is not None and meas.stamp_a == int(stamps[k - 1])
        turn = None
        if ok and checked and odom is not None:
            assert meas is not None
            ok = agrees_with_odometry(meas, odom, stamps)
            turn = None if ok else roof_turn(meas, odom, stamps)
        if ok:
            assert meas is not None
            step = meas.a_from_b
        elif turn is not None:
            step = turn.a_from_b  # the roof step's turn, dead reckoning's translation
            bridged += 1
        elif odom is not None:
            step = Pose2.from_array(between_poses(odom[k - 1], odom[k])[0])
            bridged += 1
        else:
            step = Pose2.identity()
            bridged += 1
        est = est @ step
        flown += float(np.hypot(*(truth[k, :2] - truth[k - 1, :2])))
        err = float(np.hypot(est.x - truth[k, 0], est.y - truth[k, 1]))
        if flown >= 20.0:
            worst = max(worst, err / flown)
    return {
        "flown_m": round(flown, 1),
        "final_drift_m": round(err, 3),
        "final_drift_pct": round(100 * err / max(flown, 1e-9), 3),
        "worst_drift_pct": round(100 * worst, 3),
        "bridged": bridged,
    }


def _timed_map(run: Run) -> tuple[LabelledMap, float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    m = map_from_run(run).map
    return m, time.process_time() - c0, time.perf_counter() - w0


def _world_from(m: LabelledMap, run: Run, scale: bool) -> tuple[Pose2, float]:
    assert run.truth is not None
    if scale:
        return world_from_map_similarity(m.trajectory, run.truth.trajectory)
    return world_from_map(m.trajectory, run.truth.trajectory), 1.0


def tree_errors(m: LabelledMap, run: Run, scale: bool = False) -> FloatArray:
    """Distance of each tree of the map to the nearest true tree, the map aligned onto the
    truth by its trajectory (a similarity for camera-only maps)."""
    assert run.truth is not None
    w, k = _world_from(m, run, scale)
    tree = m.landmarks.cls == object_code("tree")
    if not tree.any():
        return np.zeros(0)
    xy = w.transform_points(k * m.landmarks.xy[tree])
    lt = run.truth.landmarks
    truth = lt.xy[lt.cls == object_code("tree")]
    return np.asarray(cKDTree(truth).query(xy)[0], np.float64)


def true_trees(run: Run) -> np.ndarray:
    assert run.truth is not None
    lt = run.truth.landmarks
    return np.asarray(lt.xy[lt.cls == object_code("tree")])


def _err(e: AlignmentError) -> dict[str, float]:
    return {
        "m": round(e.translation_m, 4),
        "deg": round(e.rotation_deg, 4),
        "displacement_m": round(e.displacement_m, 4),
        "scale_error": round(e.scale_error, 5),
    }


def ate(m: LabelledMap, run: Run, scale: bool = False) -> float:
    assert run.truth is not None
    w, k = _world_from(m, run, scale)
    st = run.truth.trajectory.stamps.astype(np.float64)
    se = m.trajectory.stamps.astype(np.float64)
    inside = (se >= st[0]) & (se <= st[-1])
    tp = run.truth.trajectory.poses
    tru = np.stack([np.interp(se[inside], st, tp[:, j]) for j in (0, 1)], axis=1)
    est = w.transform_points(k * m.trajectory.poses[inside, :2])
    return float(np.sqrt(np.mean(np.sum((est - tru) ** 2, axis=1))))


def _truth_from(m: LabelledMap, run: Run) -> tuple[float, float, float]:
    from semslam.evaluation import ate as ate_fit

    assert run.truth is not None
    _, _, t_from_e = ate_fit(m.trajectory, run.truth.trajectory)
    return (t_from_e.x, t_from_e.y, t_from_e.theta)


def _restricted(layers: SemanticLayers, keep: np.ndarray) -> SemanticLayers:
    return SemanticLayers(
        layers.grid,
        layers.occupancy,
        layers.observed & keep,
        layers.terrain,
        layers.terrain_confidence,
        layers.navigable,
        layers.navigable_confidence,
        layers.rule,
        layers.rule_names,
    )


def _observed_in(merged: LabelledMap, m: LabelledMap, merged_from_m: Pose2, k: float) -> Any:
    """Cells of the merged grid whose centre falls on a cell ``m`` observed."""
    g = merged.grid
    xs = g.origin_x + (np.arange(g.cols) + 0.5) * g.resolution
    ys = g.origin_y + (np.arange(g.rows) + 0.5) * g.resolution
    X, Y = np.meshgrid(xs, ys)
    p = merged_from_m.inverse().transform_points(np.stack([X.ravel(), Y.ravel()], axis=1)) / k
    src = m.grid
    col = np.floor((p[:, 0] - src.origin_x) / src.resolution).astype(np.int64)
    row = np.floor((p[:, 1] - src.origin_y) / src.resolution).astype(np.int64)
    ok = (row >= 0) & (row < src.rows) & (col >= 0) & (col < src.cols)
    seen = np.zeros(row.size, bool)
    seen[ok] = m.layers.observed[row[ok], col[ok]]
    return seen.reshape(g.shape)


def navigability(merged: LabelledMap, inputs: list[LabelledMap], runs: list[Run]) -> dict[str, Any]:
    """Accuracy / false-navigable rate per platform: inputs over their own cells, the merge
    over the union and over each input's cells (the truth through input 0's alignment)."""
    out: dict[str, Any] = {}
    for i, (m, r) in enumerate(zip(inputs, runs, strict=True)):
        assert r.truth is not None
        tf = _truth_from(m, r)
        acc = navigable_accuracy(m.layers, r.truth.grid, r.truth.navigable, tf)
        fnr = false_navigable_rate(m.layers, r.truth.grid, r.truth.navigable, tf)
        out[f"input{i}"] = {p: [round(acc[p], 4), round(fnr[p], 4)] for p in acc}
    r0 = runs[0]
    assert r0.truth is not None
    tf0 = _truth_from(inputs[0], r0)
    est = {
        int(e["input_index"]): (Pose2.from_array(e["merged_from_input"]), float(e["scale"]))
        for e in merged.provenance["inputs"]
    }
    scopes = {"merged_union": merged.layers}
    for i, m in enumerate(inputs):
        T, k = est[i]
        cells = _observed_in(merged, m, T, k)
        scopes[f"merged_on_input{i}"] = _restricted(merged.layers, cells)
        # the input alone, placed where the merge put it and scored alike: the merge's
        # labels against the input's at the same places (the fusion, not the alignment)
        alone = _fuse_layers([m], [T], merged.grid, [k])
        scopes[f"input{i}_as_placed"] = _restricted(alone, cells)
    for name, lay in scopes.items():
        acc = navigable_accuracy(lay, r0.truth.grid, r0.truth.navigable, tf0)
        fnr = false_navigable_rate(lay, r0.truth.grid, r0.truth.navigable, tf0)
        out[name] = {p: [round(acc[p], 4), round(fnr[p], 4)] for p in acc}
    return out


FloatArray = np.ndarray


def _case(
    world: str,
    seed: int,
    duration: float,
    cache: Path | None,
    crowns: str = "disc",
    rebuild_aerial: bool = False,
) -> dict[str, Any]:
    """Runs and maps of one case, from the cache when it holds them; ``crowns``: how the
    aerial camera draws the trees (``datasets_synthetic.aerial.DownRenderer``);
    ``rebuild_aerial``: the cached runs and ground map, the aerial map built again (and
    saved over the cached one)."""
    name = f"{world}-{seed}-{int(duration)}" + ("" if crowns == "disc" else f"-{crowns}")
    folder = cache / name if cache is not None else None
    out: dict[str, Any] = {}
    if rebuild_aerial and folder is not None and (folder / "ground_map" / "manifest.json").exists():
        out["ground"] = load_run(folder / "ground")
        out["aerial"] = load_run(folder / "aerial")
        out["gmap"] = load_map(folder / "ground_map")
        amap, cpu, wall = _timed_map(out["aerial"])
        amap.save(folder / "aerial_map")
        out.update(amap=amap, cpu=cpu, wall=wall)
        return out
    if folder is not None and (folder / "aerial_map" / "manifest.json").exists():
        out["ground"] = load_run(folder / "ground")
        out["aerial"] = load_run(folder / "aerial")
        out["gmap"] = load_map(folder / "ground_map")
        out["amap"] = load_map(folder / "aerial_map")
        return out
    tmpdir = None
    if folder is None:
        tmpdir = tempfile.TemporaryDirectory()
        folder = Path(tmpdir.name)
    folder.mkdir(parents=True, exist_ok=True)
    simulate(world, "ground", duration, seed, SimulationConfig(camera=False)).save(
        folder / "ground"
    )
    # written and read back as `semslam run` does: the simulator's camera stream is lazy,
    # and timing the pipeline on it would time the renderer too
    aerial = simulate(world, "aerial", duration, seed)
    if crowns != "disc":
        aerial = with_crowns(aerial, load_world(world), crowns)
    aerial.save(folder / "aerial")
    out["ground"] = load_run(folder / "ground")
    out["aerial"] = load_run(folder / "aerial")
    amap, cpu, wall = _timed_map(out["aerial"])
    gmap, _, _ = _timed_map(out["ground"])
    if tmpdir is None:
        amap.save(folder / "aerial_map")
        gmap.save(folder / "ground_map")
    else:
        tmpdir.cleanup()
    out.update(gmap=gmap, amap=amap, cpu=cpu, wall=wall)
    return out


def _vo_entry(run: Run) -> dict[str, Any]:
    assert run.truth is not None and run.truth.altitude is not None and run.altimeter is not None
    stamps = next(iter(run.cameras.values())).stamps
    measured = smoothed_altitude(run.altimeter.stamps, run.altimeter.altitude, stamps)
    true = np.interp(stamps, run.truth.trajectory.stamps, run.truth.altitude)
    return {
        "altitude": vo_drift(run, measured),
        "true_altitude": vo_drift(run, true),
        "altitude_checked": vo_drift(run, measured, checked=True),
    }


def _altitude_entry(run: Run) -> dict[str, Any]:
    """The altitude the aerial map is built on against the truth: the smoothed altimeter
    (what the pipeline uses) and the altimeter with the images' zooms
    (:func:`semslam.aerial_pipeline.altitude_from_zooms`): the mean of measured / true
    altitude over the frames, weighted by the distance flown, minus 1 (the aerial map's
    length error, before the fusion with dead reckoning), and its spread over the frames."""
    assert run.truth is not None and run.truth.altitude is not None and run.altimeter is not None
    stream = run.cameras.get("down") or next(iter(run.cameras.values()))
    st = stream.stamps
    smooth = smoothed_altitude(run.altimeter.stamps, run.altimeter.altitude, st)
    odom = run.odometry.interpolate(st) if run.odometry is not None else None
    c0 = time.process_time()
    zooms = image_zooms(stream, smooth, odom, SemslamConfig())
    est = altitude_from_zooms(st, run.altimeter.stamps, run.altimeter.altitude, zooms, smooth)
    cpu = time.process_time() - c0
    true = np.interp(st, run.truth.trajectory.stamps, run.truth.altitude)
    xy = run.truth.trajectory.interpolate(st)[:, :2]
    step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]

    def err(a: np.ndarray) -> dict[str, float]:
        r = a / true
        return {
            "scale_error_pct": round(100 * (float(np.sum(r * step) / np.sum(step)) - 1), 3),
            "frame_sd_pct": round(100 * float(np.std(r)), 3),
        }

    return {
        "zooms": len(zooms),
        "altimeter": err(smooth),
        "with_zooms": err(est),
        "cpu_s": round(cpu, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="park")
    ap.add_argument("--seeds", default="7")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--cache", type=Path, default=None, help="keep and reuse runs and maps here")
    ap.add_argument("--vo", action="store_true", help="measure the aerial visual odometry's drift")
    ap.add_argument(
        "--crowns",
        choices=("disc", "volume"),
        default="disc",
        help="how the aerial camera draws the trees (default: the simulator's)",
    )
    ap.add_argument(
        "--altitude",
        action="store_true",
        help="measure the altitude the aerial map is built on (altimeter, with the zooms)",
    )
    ap.add_argument(
        "--rebuild-aerial",
        action="store_true",
        help="with --cache: reuse the cached runs and ground map, build the aerial map again",
    )
    args = ap.parse_args()
    for seed in [int(s) for s in args.seeds.split(",")]:
        case = _case(args.world, seed, args.duration, args.cache, args.crowns, args.rebuild_aerial)
        ground, aerial, gmap, amap = case["ground"], case["aerial"], case["gmap"], case["amap"]
        key: dict[str, Any] = {"world": args.world, "seed": seed, "duration_s": args.duration}
        if args.crowns != "disc":
            key["crowns"] = args.crowns
        if args.vo:
            print(json.dumps({"bench": "aerial_vo", **key, **_vo_entry(aerial)}), flush=True)
        if args.altitude:
            entry = {"bench": "altitude", **key, **_altitude_entry(aerial)}
            print(json.dumps(entry), flush=True)
        aerr = tree_errors(amap, aerial, scale=True)
        run_entry: dict[str, Any] = {
            "bench": "aerial_run",
            **key,
            "frames": len(next(iter(aerial.cameras.values()))),
            "ate_m": round(ate(amap, aerial, scale=True), 4),
            "trees": int(aerr.size),
            "tree_median_error_m": round(float(np.median(aerr)), 4) if aerr.size else None,
            "tree_rms_error_m": round(float(np.sqrt(np.mean(aerr**2))), 4) if aerr.size else None,
        }
        if "cpu" in case:
            run_entry.update(
                cpu_s=round(case["cpu"], 2),
                wall_s=round(case["wall"], 2),
                rtf_cpu=round(args.duration / case["cpu"], 2),
                rtf_wall=round(args.duration / case["wall"], 2),
            )
        print(json.dumps(run_entry), flush=True)
        load = os.getloadavg()[0]
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            merged = merge_maps([gmap, amap])
        except MappingError as e:
            print(json.dumps({"bench": "merge", **key, "refused": str(e)}), flush=True)
            continue
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        assert ground.truth is not None and aerial.truth is not None
        ae = alignment_errors(
            merged, [gmap, amap], [ground.truth.trajectory, aerial.truth.trajectory]
        )[0]
        truths = [ground.truth.trajectory, aerial.truth.trajectory]
        ae_sim = alignment_errors(merged, [gmap, amap], truths, reference_similarity=True)[0]
        trees = [true_trees(ground), true_trees(aerial)]
        try:
            ae_lm: AlignmentError | None = alignment_errors(
                merged, [gmap, amap], truths, True, trees
            )[0]
        except MappingError:  # a map with fewer than 3 trees cannot be tied by them
            ae_lm = None
        entry = next(e for e in merged.provenance["inputs"] if e.get("input_index") == 1)
        # the true tree correspondences fitted as the merge fits them (its scale or not)
        best = true_match_estimates(
            [gmap, amap], truths, trees, [False, float(entry.get("scale", 1.0)) != 1.0]
        )
        ae_true: AlignmentError | None = None
        if 1 in best:
            ae_true = transform_errors({1: best[1][:2]}, [gmap, amap], truths)[0]
        gerr = tree_errors(gmap, ground)
        print(
            json.dumps(
                {
                    "bench": "maps",
                    **key,
                    "ground_ate_m": round(ate(gmap, ground), 4),
                    "ground_trees": int(gerr.size),
                    "ground_tree_median_error_m": round(float(np.median(gerr)), 4)
                    if gerr.size
                    else None,
                    "ground_tree_rms_error_m": round(float(np.sqrt(np.mean(gerr**2))), 4)
                    if gerr.size
                    else None,
                    "aerial_ate_m": run_entry["ate_m"],
                    "aerial_tree_median_error_m": run_entry["tree_median_error_m"],
                    # each map's metric scale against the truth (similarity fit of its
                    # trajectory: truth metres per map metre)
                    "ground_scale": round(_world_from(gmap, ground, True)[1], 5),
                    "aerial_scale": round(_world_from(amap, aerial, True)[1], 5),
                }
            ),
            flush=True,
        )
        print(
            json.dumps(
                {
                    "bench": "merge",
                    **key,
                    "cpu_s": round(cpu, 3),
                    "wall_s": round(wall, 3),
                    "load_average": round(load, 1),
                    "matched_trees": entry.get("matched_landmarks"),
                    "rms_m": round(float(entry.get("rms", math.nan)), 4),
                    "scale": round(float(entry.get("scale", 1.0)), 5),
                    "scale_error": round(ae.scale_error, 5),
                    "alignment_error_m": round(ae.translation_m, 4),
                    "alignment_error_deg": round(ae.rotation_deg, 4),
                    "displacement_m": round(ae.displacement_m, 4),
                    # the ground map's own scale error left out (its frame as it is)
                    "vs_reference_similarity": _err(ae_sim),
                    # each map tied to the world by its own trees, not its trajectory
                    "vs_tree_fits": _err(ae_lm) if ae_lm is not None else None,
                    # a merge of the true tree correspondences (same model), scored alike:
                    # what an alignment of these maps' trees can at best reach
                    "true_matches": {**_err(ae_true), "trees": best[1][2]}
                    if ae_true is not None
                    else None,
                    "matched_structure_points": entry.get("matched_structure_points"),
                    "outline_offset_m": entry.get("outline_offset_m"),
                    "scale_note": entry.get("scale_note"),
                    "aligned_on_free_space": entry.get("aligned_on_free_space"),
                }
            ),
            flush=True,
        )
        print(
            json.dumps(
                {
                    "bench": "navigability",
                    **key,
                    **navigability(merged, [gmap, amap], [ground, aerial]),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
