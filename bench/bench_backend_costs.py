"""Where the graph back-end's CPU goes in one ``semslam run``; prints one JSON object per
line, asserts nothing, changes nothing (the calls are timed, not altered).

    .venv/bin/python bench/bench_backend_costs.py ../shared/data/victoria_park/victoria_park_ascii.zip \
        --config configs/victoria_park.toml --out /tmp/vp
    .venv/bin/python bench/bench_backend_costs.py RUN600 --sensors lidar,odometry -q \
        --reproducible --out /tmp/park600

Every argument is handed to ``semslam run`` in this process. Around it, each solver call
(``Isam2Solver``: the iSAM2 update, marginals, estimate reads, the final pass) and each
back-end entry point (``GraphBackend`` / ``Isam2Backend``) is wrapped in a CPU timer
(``time.process_time``). Records:

- ``{"bench": "backend-cost", "call": NAME, "calls": N, "cpu_s": S, "ms_per_call": M}``,
  largest first. The solver calls are leaves (GTSAM's C++ and the Python factors it
  calls back), the back-end entry points include the solver calls made inside them.
  Landmark marginals are split into those asked mid-run (``belief()``'s gates) and
  those of the final ``estimate()`` (written to the bundle); pose marginals into the
  newest solved keyframe's (``belief()``'s pose covariance) and older keyframes' (the
  inverse-model covariance of a landmark confirmed from buffered sightings).
- ``{"bench": "backend-tree", ...}``: the online iSAM2 Bayes tree just before
  ``finish()``: cliques, the root's dimension and the largest clique's (frontal +
  separator dimensions, from ``ISAM2.dot``). A landmark marginal costs about the sum of
  the cubes of the clique dimensions on its path to the root (GTSAM recomputes the
  separator marginals along it after every update), which is what makes long-range
  sightings (Victoria Park, 80 m) expensive.
- ``{"bench": "backend-updates", "part": "k/6", ...}``: how the iSAM2 updates and the
  estimate reads grow over the run, per sixth of its updates (from each update's
  ``ISAM2Result``): keyframes, updates, their CPU, the median CPU and re-eliminated
  variables of the updates without a loop closure and of those with one, how many
  relinearised, the cliques at the end; and the estimate reads in the same stretch
  (``calculateEstimate*``): their CPU, the first read after an update (it
  back-substitutes what the updates since the previous read changed; later reads only
  retract), the whole-``Values`` reads. A growing update time at a constant number of
  re-eliminated variables is GTSAM's fixed cost per update (see
  ``mapping.graph.isam2.keyframe_group``), not a larger re-solve.
- ``{"bench": "backend-total", "cpu_s": ..., "load_1min": ...}``: the whole command.

Each line carries the 1-minute load average: the machine is shared, so read timings with it.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import mapping.graph.common as common
import mapping.graph.gtsam_adapter as adapter
import mapping.graph.isam2 as isam2
from semslam.cli.main import main as semslam_main

#: per call site: [calls, CPU seconds]
_COSTS: dict[str, list[float]] = {}
#: set while the final estimate() runs (after finish()): its marginals are the bundle's
_FINAL = [False]
_TREE: dict[str, Any] = {}

_SOLVER_CALLS = (
    "add",
    "polish",
    "relinearise",
    "landmark_covariance",
    "pose_covariance",
    "pose_bias_covariance",
    "pose",
    "landmark",
    "poses",
    "landmark_states",
    "bias",
    "scale",
    "snapshot",
    "solution",
    "recover",
)
_BACKEND_CALLS = (
    "add_pose",
    "add_point_sightings",
    "add_line_sightings",
    "add_bearing_sightings",
    "add_relative",
    "add_yaw_rate",
    "belief",
    "estimate",
    "poses",
)
_DIMS = {"x": 3, "c": 3, "l": 2, "b": 2, "d": 1, "g": 1}
#: per iSAM2 update: CPU s, variables re-eliminated, relinearised, cliques after it,
#: keyframes handed over, whether the batch held a loop closure
_UPDATES: list[tuple[float, int, int, int, int, bool]] = []
#: per estimate read: CPU s, updates before it, whole Values (True) or one variable
_READS: list[tuple[float, int, bool]] = []
#: what the back-end's current flush hands over: keyframes, loop closure
_FLUSH = {"keyframes": 0, "loop": False, "seeding": False}
_PARTS = 6


def _add(name: str, seconds: float) -> None:
    cost = _COSTS.setdefault(name, [0, 0.0])
    cost[0] += 1
    cost[1] += seconds


def _timed(cls: type, method: str, label: str, split: Callable[..., str] | None = None) -> None:
    inner = getattr(cls, method)

    def call(*args: Any, **kwargs: Any) -> Any:
        name = label if split is None else split(*args, **kwargs)
        start = time.process_time()
        try:
            return inner(*args, **kwargs)
        finally:
            _add(name, time.process_time() - start)

    setattr(cls, method, call)


def _landmark_marginal_kind(solver: Any, landmark_id: int) -> str:
    return "Isam2Solver.landmark_covariance" + (" (final)" if _FINAL[0] else " (mid-run)")


def _pose_marginal_kind(solver: Any, index: int) -> str:
    newest = index >= getattr(solver, "_h_newest", -1)
    return "Isam2Solver.pose_covariance" + (" (newest)" if newest else " (older keyframe)")


def _clique_dim(names: str) -> int:
    return sum(_DIMS.get(n.strip()[:1], 3) for n in names.split(",") if n.strip())


def _tree_stats(solver: Any) -> dict[str, Any]:
    """Clique count and sizes of the solver's current Bayes tree (``ISAM2.dot``)."""
    dot = solver._isam.dot()
    dims: list[tuple[int, int]] = []
    root = (0, 0)
    children = set(re.findall(r"->(\d+)", dot))
    for node, label in re.findall(r'(\d+)\[label="(.*?)"\];', dot):
        front, _, sep = label.partition(" : ")
        entry = (_clique_dim(front), _clique_dim(sep))
        dims.append(entry)
        if node not in children:
            root = entry
    if not dims:
        return {"cliques": 0}
    largest = max(dims, key=lambda d: d[0] + d[1])
    return {
        "cliques": len(dims),
        "root_dim": root[0],
        "largest_clique_dim": largest[0] + largest[1],
        "largest_clique_frontal_separator": list(largest),
        "cliques_over_100_dims": sum(1 for f, s in dims if f + s > 100),
    }


class _Recorded:
    """An ``ISAM2`` whose updates and estimate reads are timed and recorded (every other
    attribute is the wrapped object's: results are unchanged)."""

    def __init__(self, isam: Any) -> None:
        self._isam = isam

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._isam, name)
        if name.startswith("calculateEstimate"):
            whole = name == "calculateEstimate"

            def read(*args: Any) -> Any:
                start = time.process_time()
                try:
                    return attr(*args)
                finally:
                    _READS.append((time.process_time() - start, len(_UPDATES), whole))

            return read
        return attr

    def update(self, *args: Any) -> Any:
        start = time.process_time()
        result = self._isam.update(*args)
        if _FLUSH["seeding"]:  # a fresh iSAM2 given the whole graph (final pass, recovery)
            return result
        _UPDATES.append(
            (
                time.process_time() - start,
                int(result.getVariablesReeliminated()),
                int(result.getVariablesRelinearized()),
                int(result.getCliques()),
                int(_FLUSH["keyframes"]),
                bool(_FLUSH["loop"]),
            )
        )
        return result


def _median_ms(seconds: list[float]) -> float | None:
    return round(1e3 * statistics.median(seconds), 3) if seconds else None


def _first_read(k: int) -> bool:
    """Whether read ``k`` of :data:`_READS` is the first after an update."""
    return k == 0 or _READS[k - 1][1] != _READS[k][1]


def _update_parts() -> list[dict[str, Any]]:
    """The ``backend-updates`` records: :data:`_UPDATES` and :data:`_READS` per sixth."""
    n = len(_UPDATES)
    records = []
    for part in range(_PARTS if n >= _PARTS else 0):
        lo, hi = part * n // _PARTS, (part + 1) * n // _PARTS
        rows = _UPDATES[lo:hi]
        plain = [r for r in rows if not r[5]]
        loops = [r for r in rows if r[5]]
        reads = [r for r in _READS if lo < r[1] <= hi]
        # the first read after an update back-substitutes what the updates changed
        first = [r for k, r in enumerate(_READS) if lo < r[1] <= hi and _first_read(k)]
        records.append(
            {
                "bench": "backend-updates",
                "part": f"{part + 1}/{_PARTS}",
                "keyframes": [rows[0][4], rows[-1][4]],
                "updates": len(rows),
                "cpu_s": round(sum(r[0] for r in rows), 3),
                "median_ms": _median_ms([r[0] for r in plain]),
                "median_reeliminated": statistics.median([r[1] for r in plain]) if plain else None,
                "loop_updates": len(loops),
                "loop_median_ms": _median_ms([r[0] for r in loops]),
                "loop_median_reeliminated": (
                    statistics.median([r[1] for r in loops]) if loops else None
                ),
                "relinearising_updates": sum(1 for r in rows if r[2] > 0),
                "cliques": rows[-1][3],
                "reads": len(reads),
                "reads_cpu_s": round(sum(r[0] for r in reads), 3),
                "back_substituting_reads": len(first),
                "back_substituting_read_median_ms": _median_ms([r[0] for r in first]),
                "whole_estimate_reads": sum(1 for r in reads if r[2]),
                "whole_estimate_read_median_ms": _median_ms([r[0] for r in reads if r[2]]),
            }
        )
    return records


def _install() -> None:
    reset = adapter.Isam2Solver._reset

    def reset_recorded(self: Any) -> None:
        reset(self)
        self._isam = _Recorded(self._isam)

    adapter.Isam2Solver._reset = reset_recorded  # type: ignore[method-assign]

    seed = adapter.Isam2Solver._seed

    def seed_marked(self: Any, graph: Any, values: Any) -> None:
        _FLUSH["seeding"] = True
        try:
            seed(self, graph, values)
        finally:
            _FLUSH["seeding"] = False

    adapter.Isam2Solver._seed = seed_marked  # type: ignore[method-assign]

    for method in _SOLVER_CALLS:
        split: Callable[..., str] | None = None
        if method == "landmark_covariance":
            split = _landmark_marginal_kind
        elif method == "pose_covariance":
            split = _pose_marginal_kind
        _timed(adapter.Isam2Solver, method, f"Isam2Solver.{method}", split)
    for method in _BACKEND_CALLS:
        _timed(common.GraphBackend, method, f"GraphBackend.{method}")
    _timed(isam2.Isam2Backend, "update", "Isam2Backend.update")

    finish = isam2.Isam2Backend.finish

    def finish_and_mark(self: Any) -> None:
        if not _TREE and self._isam.updates:
            _TREE.update(_tree_stats(self._isam))
        start = time.process_time()
        try:
            finish(self)
        finally:
            _add("Isam2Backend.finish", time.process_time() - start)
            _FINAL[0] = True

    isam2.Isam2Backend.finish = finish_and_mark  # type: ignore[method-assign]

    # which keyframe is the newest solved one when a pose marginal is asked
    latest = common.GraphBackend._latest_pose_covariance

    def latest_marked(self: Any) -> Any:
        self._solver._h_newest = self._n_solved - 1
        return latest(self)

    common.GraphBackend._latest_pose_covariance = latest_marked  # type: ignore[method-assign]

    flush = common.GraphBackend._flush

    def flush_marked(self: Any) -> None:
        _FLUSH["keyframes"], _FLUSH["loop"] = self.n_poses, bool(self._loop_pending)
        flush(self)
        self._solver._h_newest = self._n_solved - 1
        _FINAL[0] = _FINAL[0] and self._finished

    common.GraphBackend._flush = flush_marked  # type: ignore[method-assign]


def main() -> int:
    _install()
    load = os.getloadavg()[0]
    start = time.process_time()
    status = semslam_main(["run", *sys.argv[1:]])
    total = time.process_time() - start
    for name, (calls, seconds) in sorted(_COSTS.items(), key=lambda kv: -kv[1][1]):
        record = {
            "bench": "backend-cost",
            "call": name,
            "calls": int(calls),
            "cpu_s": round(seconds, 3),
            "ms_per_call": round(1e3 * seconds / max(calls, 1), 3),
        }
        print(json.dumps(record), flush=True)
    if _TREE:
        print(json.dumps({"bench": "backend-tree", **_TREE}), flush=True)
    for record in _update_parts():
        print(json.dumps(record), flush=True)
    print(
        json.dumps(
            {
                "bench": "backend-total",
                "status": status,
                "cpu_s": round(total, 2),
                "load_1min": round(max(load, os.getloadavg()[0]), 2),
            }
        ),
        flush=True,
    )
    return status


if __name__ == "__main__":
    raise SystemExit(main())
