"""``semslam merge`` end to end on saved synthetic bundles."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from mapping.merge.synthetic import map_pair, truth_transform
from semslam.cli.main import main
from semslam.core.bundle import load_map, read_regions_geojson, save_map
from semslam.core.se2 import Pose2


def _stderr_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_merge_command_writes_a_bundle_with_provenance(tmp_path: Path) -> None:
    _, a, b = map_pair(2, resolution=0.2)
    pa, pb = save_map(a, tmp_path / "a"), save_map(b, tmp_path / "b")
    out = tmp_path / "m"
    assert main(["merge", str(pa), str(pb), "--out", str(out), "-q"]) == 0
    m = load_map(out)
    inputs = m.provenance["inputs"]
    assert [e["bundle"] for e in inputs] == [str(pa), str(pb)]
    assert [e["robot"] for e in inputs] == ["r1", "r2"]
    d = truth_transform(a, b).inverse().compose(Pose2.from_array(inputs[1]["merged_from_input"]))
    assert math.hypot(d.x, d.y) <= 0.05 and abs(math.degrees(d.theta)) <= 0.5
    assert len(read_regions_geojson(out / "regions.geojson")) > 0


def test_merge_command_refuses_unrelated_maps_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, a, _ = map_pair(1, resolution=0.25)
    _, _, b = map_pair(101, resolution=0.25)
    pa, pb = save_map(a, tmp_path / "a"), save_map(b, tmp_path / "b")
    out = tmp_path / "m"
    assert main(["merge", str(pa), str(pb), "--out", str(out), "--no-regions"]) == 1
    assert "cannot merge" in _stderr_line(capsys)
    assert not out.exists()


def test_merge_command_usage_and_data_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, a, _ = map_pair(0, resolution=0.25)
    pa = save_map(a, tmp_path / "a")
    assert main(["merge", str(pa), "--out", str(tmp_path / "m")]) == 2
    assert "at least two" in _stderr_line(capsys)
    assert main(["merge", str(pa), str(pa), "--out", str(pa)]) == 2
    _stderr_line(capsys)
    assert main(["merge", str(pa), str(tmp_path / "nope"), "--out", str(tmp_path / "m")]) == 1
    assert "no such map bundle" in _stderr_line(capsys)
    assert (
        main(["merge", str(pa), str(pa), "--out", str(tmp_path / "m"), "--resolution", "-1"]) == 2
    )
    _stderr_line(capsys)
    assert not (tmp_path / "m").exists()
