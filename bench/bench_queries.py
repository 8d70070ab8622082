"""Benchmark of semslam.queries on a 1000 x 1000-cell synthetic park (100 m at 0.1 m), one core.

Prints one JSON object per line: point queries over 1 M points, single radius queries,
nearest-landmark queries, regions, and paths across the map, each with a reference
measured in the same process (a naive implementation of the same answer) and the ratio.
Never asserts timings. Run:  .venv/bin/python bench/bench_queries.py [--quick]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from semslam.queries import MapQuery, synthetic_park  # noqa: E402


def _pin_one_core() -> int | None:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return cpus[-1]
    except (AttributeError, OSError):
        return None


def _best(fn: Callable[[], Any], repeat: int) -> float:
    """Best CPU time of ``repeat`` calls (process time: robust to other processes on a
    shared machine; single-threaded code, so CPU time ~ wall time on an idle core)."""
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times)


def _timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """``(result, wall_s, cpu_s)`` of one call."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def emit(**row: Any) -> None:
    print(json.dumps(row, sort_keys=True), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    repeat = 3 if args.quick else 7
    cpu = _pin_one_core()
    emit(
        bench="setup",
        cpu=cpu,
        python=platform.python_version(),
        numpy=np.__version__,
        machine=platform.machine(),
    )

    t = time.perf_counter()
    park, _ = synthetic_park(width=100.0, height=100.0, resolution=0.1, seed=0)
    build_s = time.perf_counter() - t
    t = time.perf_counter()
    q = MapQuery(park)
    index_s = time.perf_counter() - t
    g = park.grid
    emit(
        bench="map",
        cells=g.rows * g.cols,
        shape=[g.rows, g.cols],
        landmarks=len(park.landmarks),
        synthetic_park_s=round(build_s, 4),
        mapquery_init_s=round(index_s, 4),
    )

    # --- 1 M point queries -------------------------------------------------------------------
    rng = np.random.default_rng(1)
    xy = rng.uniform(-5.0, 105.0, size=(1_000_000, 2))  # ~17% outside the map

    def naive_nav() -> np.ndarray:
        cells = g.world_to_cell(xy)
        inside = g.contains(cells)
        out = np.full(xy.shape[0], -1, np.int8)
        out[inside] = park.layers.navigable["ground"][cells[inside, 0], cells[inside, 1]]
        return out

    assert np.array_equal(naive_nav(), q.is_navigable(xy).state)
    ref = _best(naive_nav, repeat)
    for name, fn in (
        ("label_at", lambda: q.label_at(xy)),
        ("is_navigable", lambda: q.is_navigable(xy, "ground")),
        ("rule_at", lambda: q.rule_at(xy)),
    ):
        s = _best(fn, repeat)
        emit(
            bench=f"points.{name}",
            points=xy.shape[0],
            cpu_ms=round(1e3 * s, 2),
            target_ms=50,
            reference="GridSpec.world_to_cell + contains + fancy index",
            reference_cpu_ms=round(1e3 * ref, 2),
            ratio_vs_reference=round(s / ref, 3),
        )

    # --- single radius queries ---------------------------------------------------------------
    centres = rng.uniform(0.0, 100.0, size=(2000 if args.quick else 10_000, 2))
    lm = park.landmarks
    tree_code = 2
    per: list[float] = []
    counts = []
    clock = time.process_time
    for c in centres:
        t = clock()
        found = q.landmarks(cls="tree", near=c, radius=5.0)
        per.append(clock() - t)
        counts.append(len(found))
    brute: list[float] = []
    for c in centres[:2000]:
        t = clock()
        d = np.hypot(lm.xy[:, 0] - c[0], lm.xy[:, 1] - c[1])
        sel = np.flatnonzero((lm.cls == tree_code) & (d <= 5.0))
        sel[np.argsort(d[sel])]
        brute.append(clock() - t)
    # and the same queries in one timed loop (the clock's own resolution matters per call)
    t = clock()
    for c in centres:
        q.landmarks(cls="tree", near=c, radius=5.0)
    loop_us = 1e6 * (clock() - t) / len(centres)
    per_sorted = sorted(per)
    emit(
        bench="landmarks.radius",
        queries=len(per),
        radius_m=5.0,
        mean_hits=round(float(np.mean(counts)), 2),
        cpu_mean_us_in_a_loop=round(loop_us, 2),
        cpu_median_us=round(1e6 * statistics.median(per), 2),
        cpu_p99_us=round(1e6 * per_sorted[int(0.99 * len(per)) - 1], 2),
        target_us=100,
        reference="numpy brute force over all landmarks",
        reference_cpu_median_us=round(1e6 * statistics.median(brute), 2),
        ratio_vs_reference=round(statistics.median(per) / statistics.median(brute), 3),
    )
    pts = xy[:100_000]
    s = _best(lambda: q.nearest_landmark(pts, cls="tree"), repeat)
    emit(bench="landmarks.nearest", points=pts.shape[0], cpu_ms=round(1e3 * s, 2))

    # --- regions -----------------------------------------------------------------------------
    regions, wall, cpu = _timed(q.regions)
    emit(
        bench="regions.first_call", regions=len(regions), wall_s=round(wall, 4), cpu_s=round(cpu, 4)
    )
    s = _best(q.regions, repeat)
    emit(bench="regions.cached", cpu_ms=round(1e3 * s, 3))

    # --- paths across the map ----------------------------------------------------------------
    _, wall, cpu = _timed(lambda: q._planner("ground"))
    emit(
        bench="path.index_build",
        what="distance transform, components, step weights (once per platform)",
        wall_s=round(wall, 4),
        cpu_s=round(cpu, 4),
    )
    _, wall, cpu = _timed(lambda: q._planner("ground").build_graph())
    emit(
        bench="path.graph_build",
        what="sparse graph for the Dijkstra fallback (once per platform, on first fallback)",
        wall_s=round(wall, 4),
        cpu_s=round(cpu, 4),
    )
    pairs = [
        ((1.0, 1.0), (99.0, 80.0)),
        ((1.0, 50.0), (99.0, 50.0)),
        ((50.0, 1.0), (50.0, 99.0)),
        ((1.0, 99.0), (99.0, 1.0)),
        ((1.0, 1.0), (80.0, 99.0)),
        ((4.0, 5.0), (95.0, 5.0)),
        ((10.0, 10.0), (30.0, 40.0)),
    ]
    for start, goal in pairs:
        r, wall, cpu = _timed(lambda start=start, goal=goal: q.path(start, goal))
        emit(
            bench="path",
            start=start,
            goal=goal,
            found=r.found,
            method=r.method,
            expanded=r.expanded,
            length_m=round(r.length, 2),
            wall_s=round(wall, 4),
            cpu_s=round(cpu, 4),
            target_s=1.0,
        )
    from scipy.sparse import csgraph

    graph = q._planner("ground").build_graph()
    _, wall, cpu = _timed(
        lambda: csgraph.dijkstra(graph, indices=1002 * 3 + 3, return_predecessors=True)
    )
    emit(
        bench="path.reference",
        reference="scipy csgraph.dijkstra, one full single-source search over the same graph",
        wall_s=round(wall, 4),
        cpu_s=round(cpu, 4),
    )


if __name__ == "__main__":
    main()
