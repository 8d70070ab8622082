"""bench/bench_backend_costs.py times the back-end without changing what it computes, and
its per-update records account for every iSAM2 update of the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from semslam.cli.main import main as semslam_main

_ROOT = Path(__file__).resolve().parents[2]
_BENCH = _ROOT / "bench" / "bench_backend_costs.py"


@pytest.fixture(scope="module")
def park_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bench_costs") / "run"
    cfg = SimulationConfig(camera=False)
    simulate("park", platform="ground", duration_s=30.0, seed=3, config=cfg).save(path)
    return path


@pytest.mark.slow
def test_bench_backend_costs_leaves_the_bundle_unchanged_and_counts_every_update(
    park_run: Path, tmp_path: Path
) -> None:
    args = ["--sensors", "lidar,odometry", "-q", "--reproducible"]
    plain, timed = tmp_path / "plain", tmp_path / "timed"
    assert semslam_main(["run", str(park_run), *args, "--out", str(plain)]) == 0
    env = {**os.environ, "PYTHONPATH": str(_ROOT)}
    out = subprocess.run(
        [sys.executable, str(_BENCH), str(park_run), *args, "--out", str(timed)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    for name in ("trajectory.tum", "landmarks.geojson", "pose_graph.g2o"):
        assert (plain / name).read_bytes() == (timed / name).read_bytes(), name
    records = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    parts = [r for r in records if r["bench"] == "backend-updates"]
    assert [p["part"] for p in parts] == [f"{k}/6" for k in range(1, 7)]
    stats = json.loads((plain / "manifest.json").read_text())["provenance"]["stats"]
    # every online update once (the final pass's re-seed is not one of them)
    assert sum(p["updates"] for p in parts) == int(stats["isam2_updates"])
    costs = {r["call"]: r for r in records if r["bench"] == "backend-cost"}
    assert sum(p["cpu_s"] for p in parts) <= costs["Isam2Solver.add"]["cpu_s"] + 1e-3
    # the keyframes handed over grow part by part, up to every keyframe of the run
    tum = (plain / "trajectory.tum").read_text().splitlines()
    keyframes = sum(1 for line in tum if line and not line.startswith("#"))
    firsts = [p["keyframes"][0] for p in parts]
    assert firsts == sorted(firsts) and parts[-1]["keyframes"][1] == keyframes
    for p in parts:
        assert p["back_substituting_reads"] <= p["reads"]
        assert p["median_reeliminated"] is None or p["median_reeliminated"] >= 1
