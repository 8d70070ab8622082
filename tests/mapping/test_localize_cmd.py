"""``semslam localize MAP RUN --out RESULT`` end to end: a ray-cast lidar run through a
synthetic park, the perception front-end, global localization on the saved map."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mapping.merge.synthetic import ParkWorld, park_world
from semslam.cli.main import main
from semslam.core.bundle import read_tum, save_map
from semslam.core.records import LidarScans, LidarSpec, Trajectory
from semslam.core.run import Run, save_run
from semslam.core.se2 import Pose2, integrate_increments, wrap_angle
from tests.mapping.test_localize import landmark_map, simulate


def ray_cast(
    world: ParkWorld, poses: np.ndarray, spec: LidarSpec, rng: np.random.Generator
) -> np.ndarray:
    angles = spec.angles()
    out = np.full((poses.shape[0], spec.beams), np.inf)
    c, r = world.tree_xy, world.trunk_radius
    for k, (x, y, th) in enumerate(poses):
        d = np.stack([np.cos(th + angles), np.sin(th + angles)], 1)  # (B, 2)
        rel = c - np.array([x, y])  # (T, 2)
        along = d @ rel.T  # (B, T)
        perp2 = np.sum(rel**2, axis=1)[None] - along**2
        hit = (perp2 < r[None] ** 2) & (along > 0)
        t = along - np.sqrt(np.maximum(r[None] ** 2 - perp2, 0.0))
        t = np.where(hit, t, np.inf).min(axis=1)
        out[k] = np.where(t < spec.range_max, t + rng.normal(0, 0.01, t.shape), np.inf)
    return out


def _scenario(tmp_path: Path, seed: int) -> tuple[Path, Path, np.ndarray]:
    rng = np.random.default_rng(seed)
    world = park_world(rng, width=50.0, height=40.0, trees=80, buildings=0, resolution=0.25)
    bundle = save_map(landmark_map(world, rng, sigma=0.01), tmp_path / "map")
    stamps, truth, odo, _ = simulate(world, rng, steps=60)
    dead = integrate_increments(Pose2(0.0, 0.0, 0.0), odo[1:])  # odom frame: starts at 0
    spec = LidarSpec(-math.pi, math.radians(0.5), 720, 0.1, 15.0, 2.0, Pose2.identity())
    ranges = ray_cast(world, truth, spec, rng)
    run = Run(
        "ground",
        robot="visitor",
        lidar=LidarScans(spec, stamps, ranges.astype(np.float32)),
        odometry=Trajectory(stamps, dead),
    )
    return bundle, save_run(run, tmp_path / "run"), truth


def test_localize_command_localizes_globally_and_writes_tum_and_summary(tmp_path: Path) -> None:
    bundle, run, truth = _scenario(tmp_path, 3)
    out = tmp_path / "result.tum"
    assert (
        main(
            ["localize", str(bundle), str(run), "--out", str(out), "--keyframe-distance", "0", "-q"]
        )
        == 0
    )
    stamps, poses = read_tum(out)
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["global"] is True and summary["steps"] == truth.shape[0]
    k = summary["converged_index"]
    assert 0 <= k <= 5
    err = np.hypot(*(poses[k:, :2] - truth[k:, :2]).T)
    assert err.max() <= 0.10, err.max()
    assert np.degrees(np.abs(wrap_angle(poses[k:, 2] - truth[k:, 2]))).max() <= 2.0
    assert stamps[0] == 0
    # the ambiguity is reported: one mode left at the end, at least one when it converged
    assert summary["modes_at_end"] == 1 and summary["modes_at_convergence"] >= 1
    assert summary["max_modes"] >= summary["modes_at_convergence"]


def test_localize_command_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bundle, run, _ = _scenario(tmp_path, 4)
    out = tmp_path / "r.tum"

    def one_line() -> str:
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in err, err
        return lines[0]

    assert main(["localize", str(bundle), str(run), "--out", str(out), "--initial", "1,2"]) == 2
    assert "--initial" in one_line()
    assert main(["localize", str(tmp_path / "nope"), str(run), "--out", str(out)]) == 1
    assert "no such map bundle" in one_line()
    save_run(Run("ground", robot="x"), tmp_path / "empty")
    assert main(["localize", str(bundle), str(tmp_path / "empty"), "--out", str(out)]) == 1
    assert "no lidar" in one_line()
    assert not out.exists()


@pytest.mark.slow
def test_a_nav2_export_is_a_prior_map_for_localize(tmp_path: Path) -> None:
    """``semslam export MAP --format nav2`` then ``semslam localize map.yaml RUN``: the
    office map of a 30 s run (seed 0) as occupancy only, a 20 s run of seed 4 (88 % of
    it on the mapped route) localized globally on the beams alone (about 12 s CPU)."""
    from mapping.merge.evaluate import world_from_map
    from semslam.core.bundle import load_map
    from semslam.core.run import load_run

    r0, r4, m0, nav2 = (tmp_path / n for n in ("r0", "r4", "m0", "nav2"))
    for seed, dur, path in ((0, "30", r0), (4, "20", r4)):
        argv = ["simulate", "office", "--duration", dur, "--seed", str(seed), "--no-camera"]
        assert main([*argv, "--out", str(path), "-q"]) == 0
    assert main(["run", str(r0), "--out", str(m0), "-q"]) == 0
    assert main(["export", str(m0), "--format", "nav2", "--out", str(nav2), "-q"]) == 0
    out = tmp_path / "r4.tum"
    assert main(["localize", str(nav2 / "map.yaml"), str(r4), "--out", str(out), "-q"]) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["model"] == "beams" and summary["converged"]
    assert summary["converged_after_s"] <= 10.0
    stamps, poses = read_tum(out)
    truth = load_run(r4).truth
    map_truth = load_run(r0).truth
    assert truth is not None and map_truth is not None
    world_from = world_from_map(load_map(m0).trajectory, map_truth.trajectory)
    k = summary["converged_index"]
    err = np.hypot(
        *(
            world_from.transform_points(poses[k:, :2])
            - truth.trajectory.interpolate(stamps[k:])[:, :2]
        ).T
    )
    assert err.max() <= 0.10, err.max()


def test_localize_bad_nav2_map_gives_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = save_run(Run("ground", robot="x"), tmp_path / "run")
    out = tmp_path / "r.tum"
    yaml = tmp_path / "nav2" / "map.yaml"
    yaml.parent.mkdir()
    cases = {
        "image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.25\n": (
            "missing field 'occupied_thresh'"
        ),
        "image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 0.65\n"
        "free_thresh: 0.25\n": "missing image",
        "image: map.pgm\nresolution: -1\norigin: [0, 0, 0]\noccupied_thresh: 0.65\n"
        "free_thresh: 0.25\n": "resolution must be a positive number",
    }
    for text, message in cases.items():
        yaml.write_text(text)
        for arg in (yaml, yaml.parent):  # the yaml, or a folder holding it
            assert main(["localize", str(arg), str(run), "--out", str(out)]) == 1
            err = capsys.readouterr().err
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert len(lines) == 1 and "Traceback" not in err, err
            assert message in lines[0], lines[0]
    assert not out.exists()
