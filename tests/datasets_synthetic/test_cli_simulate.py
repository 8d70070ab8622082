"""``semslam simulate``: in-process, exit statuses and the files it writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datasets_synthetic import load_world, world_names
from semslam.cli.main import main
from semslam.core.run import load_run


def test_list_prints_the_named_worlds(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--list"]) == 0
    assert capsys.readouterr().out.split() == world_names()


def test_simulate_writes_a_loadable_ground_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert (
        main(["simulate", "office", "--duration", "2", "--seed", "4", "--out", str(out), "-q"]) == 0
    )
    run = load_run(out)
    assert run.platform == "ground" and run.seed == 4 and run.world == "office"
    assert run.sensors() == ["encoders", "velocities", "lidar", "camera:front"]
    assert len(run.cameras["front"]) == 10
    assert run.cameras["front"].frame(3).image.shape == (240, 320, 3)
    assert run.truth is not None and run.truth.beam_hits is not None
    meta = json.loads((out / "run.json").read_text())
    assert meta["sensors"]["encoders"]["rate_hz"] == pytest.approx(1000.0)
    assert meta["sensors"]["velocities"]["rate_hz"] == pytest.approx(200.0)


def test_simulate_accepts_a_world_file_and_the_aerial_platform(tmp_path: Path) -> None:
    path = load_world("procedural-9-40-0.5").save(tmp_path / "mine.npz")
    out = tmp_path / "air"
    argv = [
        "simulate",
        str(path),
        "--platform",
        "aerial",
        "--duration",
        "3",
        "--out",
        str(out),
        "-q",
    ]
    assert main(argv) == 0
    run = load_run(out)
    assert run.platform == "aerial" and run.world == "procedural-9-40-0.5"
    assert run.odometry is not None and run.altimeter is not None
    assert run.truth is not None and run.truth.altitude is not None
    assert np.all(run.truth.altitude >= 10.0)


def test_simulate_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "atlantis", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown world 'atlantis'" in err[0]
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not really")
    assert main(["simulate", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "y")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.npz" in err[0]
    assert main(["simulate", "office"]) == 2  # no --out
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
@pytest.mark.parametrize("platform", ["ground", "aerial"])
@pytest.mark.parametrize("world", ["office", "park", "campus", "plaza"])
def test_simulate_writes_runs_for_every_named_world(
    tmp_path: Path, world: str, platform: str
) -> None:
    out = tmp_path / f"{world}_{platform}"
    argv = ["simulate", world, "--platform", platform, "--duration", "2", "--out", str(out), "-q"]
    assert main(argv) == 0
    run = load_run(out)
    assert run.platform == platform and run.truth is not None
    assert set(run.truth.navigable) == {"ground", "aerial"}
    assert len(run.cameras) == 1
