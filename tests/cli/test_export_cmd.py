"""``semslam export``: every format, the run-truth trajectory, and bad input (exit 1 / 2,
one line on stderr, no output written)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semslam.cli.main import main
from semslam.core import bundle as B
from semslam.core.grid import GridSpec
from semslam.core.records import Trajectory
from semslam.core.run import Run, save_run
from semslam.core.truth import GroundTruth, LandmarkTable
from tests.core.test_bundle import small_map


@pytest.fixture
def bundle_dir(tmp_path: Path) -> Path:
    return B.save_map(small_map(1), tmp_path / "map")


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_export_nav2_writes_map_and_keepout_masks(bundle_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "nav2"
    assert main(["export", str(bundle_dir), "--format", "nav2", "--out", str(out), "-q"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "keepout_aerial.pgm",
        "keepout_aerial.yaml",
        "keepout_ground.pgm",
        "keepout_ground.yaml",
        "map.pgm",
        "map.yaml",
    ]
    m = small_map(1)
    nav = B.read_nav2(out / "map.yaml")
    assert nav.grid == m.grid
    assert np.array_equal(nav.cells, B.trinary_from_layers(m.layers))
    assert (out / "map.pgm").read_bytes() == (bundle_dir / "map.pgm").read_bytes()


@pytest.mark.parametrize(
    ("fmt", "extra", "check"),
    [
        ("tum", [], lambda p, m: np.array_equal(B.read_tum(p)[0], m.trajectory.stamps)),
        ("g2o", [], lambda p, m: B.read_g2o(p).poses.shape == m.pose_graph.poses.shape),
        (
            "geojson",
            [],
            lambda p, m: np.array_equal(B.read_landmarks_geojson(p).ids, m.landmarks.ids),
        ),
        ("geojson", ["--regions"], lambda p, m: B.read_regions_geojson(p) == []),
    ],
)
def test_export_file_formats_read_back(
    bundle_dir: Path, tmp_path: Path, fmt: str, extra: list[str], check: object
) -> None:
    out = tmp_path / f"out.{fmt}"
    assert main(["export", str(bundle_dir), "--format", fmt, "--out", str(out), "-q", *extra]) == 0
    assert check(out, small_map(1))  # type: ignore[operator]


def test_export_ply_has_occupied_cells_and_landmarks(bundle_dir: Path, tmp_path: Path) -> None:
    from mapping.export import map_point_cloud, read_ply

    out = tmp_path / "map.ply"
    assert main(["export", str(bundle_dir), "--format", "ply", "--out", str(out), "-q"]) == 0
    pts, rgb = read_ply(out)
    m = small_map(1)
    expected, _ = map_point_cloud(m)
    occupied = int((m.layers.observed & (m.layers.occupancy > 0.65)).sum())
    assert pts.shape == expected.shape and pts.shape[0] > occupied
    assert np.allclose(pts, expected)
    assert rgb.shape == pts.shape


def _truth_run(root: Path) -> Trajectory:
    rng = np.random.default_rng(0)
    stamps = np.arange(5, dtype=np.int64) * 250_000_000 + 10**9
    traj = Trajectory(stamps, np.c_[rng.normal(size=(5, 2)), rng.uniform(-3, 3, 5)])
    grid = GridSpec(0.5, 0.0, 0.0, 4, 4)
    truth = GroundTruth(
        traj,
        LandmarkTable.empty(),
        grid,
        np.zeros((4, 4), np.uint8),
        {"ground": np.ones((4, 4), np.uint8)},
    )
    save_run(Run("ground", robot="r", seed=1, truth=truth), root)
    return traj


def test_export_run_truth_as_tum(tmp_path: Path) -> None:
    traj = _truth_run(tmp_path / "run")
    out = tmp_path / "truth.tum"
    assert (
        main(
            ["export", str(tmp_path / "run"), "--truth", "--format", "tum", "--out", str(out), "-q"]
        )
        == 0
    )
    stamps, poses = B.read_tum(out)
    assert np.array_equal(stamps, traj.stamps)
    assert np.allclose(poses, traj.poses, atol=1e-12)


def test_export_truth_of_a_run_without_truth_fails_with_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    save_run(Run("ground", robot="r"), tmp_path / "run")
    out = tmp_path / "t.tum"
    assert (
        main(["export", str(tmp_path / "run"), "--truth", "--format", "tum", "--out", str(out)])
        == 1
    )
    assert "no ground truth" in _one_error_line(capsys)
    assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--format", "tum", "--truth", "--regions"],
        ["--format", "nav2", "--truth"],
        ["--format", "tum", "--regions"],
        ["--format", "png"],
        [],
    ],
)
def test_export_usage_errors_exit_2(
    bundle_dir: Path, tmp_path: Path, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exc:
        code = main(["export", str(bundle_dir), "--out", str(out), *argv])
        raise SystemExit(code)
    assert exc.value.code == 2
    _one_error_line(capsys)
    assert not out.exists()


@pytest.mark.parametrize("fmt", ["nav2", "tum", "ply"])
def test_export_of_a_bad_bundle_fails_with_exit_1_and_writes_nothing(
    bundle_dir: Path, tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    (bundle_dir / "layers.npz").write_bytes(b"PK\x03\x04 not really")
    out = tmp_path / "o"
    assert main(["export", str(bundle_dir), "--format", fmt, "--out", str(out)]) == 1
    assert "layers.npz" in _one_error_line(capsys)
    assert not out.exists()


def test_export_missing_bundle_and_unwritable_output_fail_with_exit_1(
    bundle_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(["export", str(tmp_path / "none"), "--format", "tum", "--out", str(tmp_path / "x")])
        == 1
    )
    assert "no such map bundle" in _one_error_line(capsys)
    (tmp_path / "adir").mkdir()
    assert (
        main(["export", str(bundle_dir), "--format", "tum", "--out", str(tmp_path / "adir")]) == 1
    )
    _one_error_line(capsys)
    assert list((tmp_path / "adir").iterdir()) == []
    assert json.loads((bundle_dir / "manifest.json").read_text())["schema_version"] == 1


def test_export_tum_of_a_map_without_stamps_uses_pose_ids_as_time(tmp_path: Path) -> None:
    from semslam.core.labelled_map import LabelledMap

    m = small_map(2)
    untimed = LabelledMap(m.layers, m.landmarks, pose_graph=m.pose_graph)
    src = B.save_map(untimed, tmp_path / "m")
    out = tmp_path / "g.tum"
    assert main(["export", str(src), "--format", "tum", "--out", str(out), "-q"]) == 0
    stamps, poses = B.read_tum(out)
    assert np.array_equal(stamps, np.arange(m.pose_graph.poses.shape[0]) * 10**9)
    assert np.array_equal(poses[:, :2], m.pose_graph.poses[:, :2])
    first = next(ln for ln in out.read_text().splitlines() if not ln.startswith("#"))
    assert first.split()[0] == "0"
