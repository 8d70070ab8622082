"""The main job end to end, in-process through the CLI: simulate -> run -> eval.

Short synthetic runs keep this fast; the quality bounds are loose versions of the
issue's targets (the full 600 s figures are in bench/ and the README).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from semslam.cli.main import main


@pytest.fixture(scope="module")
def park_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("e2e") / "park"
    assert (
        main(
            [
                "simulate",
                "office",
                "--duration",
                "40",
                "--seed",
                "3",
                "--no-camera",
                "-q",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


def _eval(capsys: pytest.CaptureFixture[str], m: Path, run: Path) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["eval", str(m), "--truth", str(run), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["isam2", "batch"])
def test_simulate_run_eval_gives_an_accurate_map(
    park_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], backend: str
) -> None:
    m = tmp_path / f"map-{backend}"
    assert main(["run", str(park_run), "--backend", backend, "-q", "--out", str(m)]) == 0
    for member in ("manifest.json", "map.yaml", "map.pgm", "layers.npz", "landmarks.geojson"):
        assert (m / member).is_file(), member
    r = _eval(capsys, m, park_run)
    for key in (
        "ate_rmse_m",
        "ate_max_m",
        "rpe_trans_pct",
        "rpe_rot_deg_per_m",
        "landmark_rmse_m",
        "association_precision",
        "association_recall",
        "nees_mean",
        "poses",
        "landmarks",
    ):
        assert key in r
    # the office's walls pin the trajectory down to centimetres
    assert r["ate_rmse_m"] < 0.05
    assert r["poses"] > 50 and r["landmarks"] >= 5
    assert 0.0 <= r["association_precision"] <= 1.0 and 0.0 <= r["association_recall"] <= 1.0


def test_run_on_a_missing_input_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "m")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file or folder" in err
    assert not (tmp_path / "m").exists()


def test_run_on_a_truncated_stream_writes_nothing(
    park_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(park_run, bad)
    data = (bad / "lidar.npz").read_bytes()
    (bad / "lidar.npz").write_bytes(data[: len(data) // 3])
    assert main(["run", str(bad), "--out", str(tmp_path / "m")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lidar.npz" in err
    assert not (tmp_path / "m").exists()


def test_unknown_sensor_is_a_usage_error(
    park_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(["run", str(park_run), "--sensors", "lidar,sonar", "--out", str(tmp_path / "m")]) == 2
    )
    assert "unknown sensor 'sonar'" in capsys.readouterr().err


def test_eval_without_truth_on_a_map_gives_pose_graph_figures(
    park_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    m = tmp_path / "m"
    assert main(["run", str(park_run), "-q", "--out", str(m)]) == 0
    capsys.readouterr()
    assert main(["eval", str(m), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ate_rmse_m"] is None and r["chi2"] is not None and r["chi2"] >= 0


def test_same_input_gives_a_byte_identical_bundle(park_run: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", str(park_run), "-q", "--reproducible", "--out", str(a)]) == 0
    assert main(["run", str(park_run), "-q", "--reproducible", "--out", str(b)]) == 0
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files
    differ = [str(f) for f in files if (a / f).read_bytes() != (b / f).read_bytes()]
    assert differ == []


def test_without_reproducible_only_the_manifest_timings_differ(
    park_run: Path, tmp_path: Path
) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", str(park_run), "-q", "--out", str(a)]) == 0
    assert main(["run", str(park_run), "-q", "--out", str(b)]) == 0
    ma = json.loads((a / "manifest.json").read_text())
    mb = json.loads((b / "manifest.json").read_text())
    assert ma["provenance"]["stage_seconds"].keys() == mb["provenance"]["stage_seconds"].keys()
    for m in (ma, mb):
        for key in ("wall_s", "stage_seconds"):
            m["provenance"].pop(key)
    assert ma == mb
    for f in a.rglob("*"):
        if f.is_file() and f.name != "manifest.json":
            assert f.read_bytes() == (b / f.relative_to(a)).read_bytes(), f


def test_manifest_records_wall_and_cpu_seconds_per_stage(park_run: Path, tmp_path: Path) -> None:
    import time

    m = tmp_path / "m"
    c0 = time.process_time()
    assert main(["run", str(park_run), "-q", "--out", str(m)]) == 0
    spent = time.process_time() - c0
    stages = json.loads((m / "manifest.json").read_text())["provenance"]["stage_seconds"]
    wall = {k: v for k, v in stages.items() if not k.endswith("_cpu")}
    cpu = {k[: -len("_cpu")]: v for k, v in stages.items() if k.endswith("_cpu")}
    assert {"odometry", "lidar", "association", "backend", "layers"} <= set(wall)
    assert set(cpu) == set(wall)
    assert all(v >= 0.0 for v in stages.values())
    # the stages' CPU time is part of what this process spent on the command
    assert sum(cpu.values()) <= spent + 0.05


def test_streamed_run_gives_the_same_bundle_as_a_run_loaded_whole(
    park_run: Path, tmp_path: Path
) -> None:
    from semslam.facade import build_map, without_timings
    from semslam.mapbuild import bundle_regions

    # the CLI streams the run (encoders left on disk, truth at the sensors' stamps)
    streamed = tmp_path / "streamed"
    assert main(["run", str(park_run), "-q", "--reproducible", "--out", str(streamed)]) == 0
    whole = tmp_path / "whole"
    m = without_timings(build_map(park_run).map)
    m.save(whole, bundle_regions(m.layers))
    files = sorted(p.relative_to(whole) for p in whole.rglob("*") if p.is_file())
    assert files
    differ = [str(f) for f in files if (whole / f).read_bytes() != (streamed / f).read_bytes()]
    assert differ == []


@pytest.mark.parametrize("backend", ["isam2", "ekf"])
def test_logged_yaw_rate_is_fused_by_the_back_ends(
    park_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, backend: str
) -> None:
    m = tmp_path / "m"
    assert main(["run", str(park_run), "--backend", backend, "-q", "--out", str(m)]) == 0
    stats = json.loads((m / "manifest.json").read_text())["provenance"]["stats"]
    # one turn per keyframe after the first, unless the wheel check fell back on the
    # velocities (their turn is then the increment's); the EKF fuses it through its
    # heading-bias state as the graph does
    assert stats["yaw_rate_factors"] > 0.9 * (stats["keyframes"] - 1)
    assert "ignores yaw-rate" not in caplog.text


def test_a_long_run_prints_a_status_line_per_thousand_keyframes(
    park_run: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import semslam.pipeline

    # 40 keyframes stand in for the thousand of a long run (a 40 s run has a few hundred)
    monkeypatch.setattr(semslam.pipeline, "STATUS_EVERY", 40)
    capsys.readouterr()
    m = tmp_path / "m"
    assert main(["run", str(park_run), "--out", str(m)]) == 0
    err = capsys.readouterr().err.splitlines()
    keyframes = json.loads((m / "manifest.json").read_text())["provenance"]["stats"]["keyframes"]
    status = [line for line in err if line.startswith("semslam run: keyframe ")]
    assert keyframes >= 80
    assert [line.split()[3].rstrip(",") for line in status] == [
        f"{40 * i}/{keyframes}" for i in range(1, keyframes // 40 + 1)
    ]
    # robot time, CPU seconds with the real-time factor, the map's size
    assert all(" s, CPU " in line and "x), " in line and " landmarks, " in line for line in status)
    # nothing else but the summary line (the bar is off: stderr is not a terminal)
    assert len(err) == len(status) + 1 and err[-1].startswith("semslam run: ")
