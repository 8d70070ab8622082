"""``semslam query``: in-process, on a synthetic park written as a map bundle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semslam.cli.main import main
from semslam.core.classes import OBJECT_CLASSES
from semslam.queries import synthetic_park


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    park, _ = synthetic_park(resolution=0.25, seed=5)
    return park.save(tmp_path_factory.mktemp("query") / "park")


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(["query", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_query_at_reports_label_rule_and_navigability(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--at", "39,24")
    assert out["label"] == "water" and out["rule"] == "water" and out["inside"] is True
    assert out["navigable"]["ground"]["navigable"] == "no"
    assert out["navigable"]["aerial"]["navigable"] == "yes"
    assert 0 < out["navigable"]["ground"]["confidence"] <= 1


def test_query_at_with_a_platform_reports_only_that_platform(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--at", "10,5", "--platform", "ground")
    assert out["label"] == "pavement"
    assert out["navigable"] == {"ground": {"navigable": "yes", "confidence": 0.85}}


@pytest.mark.parametrize("argv", [["--at", "-3,4"], ["--at=-3,4"], ["--at", "nan,2"]])
def test_query_outside_the_map_or_nan_answers_unknown(
    bundle: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    out = run_json(capsys, str(bundle), *argv)
    assert out["inside"] is False and out["label"] == "unknown"
    assert {v["navigable"] for v in out["navigable"].values()} == {"unknown"}


def test_query_at_prints_a_readable_line_without_json(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["query", str(bundle), "--at", "39,24"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("(39, 24): water") and "ground: navigable no" in text


def test_query_landmarks_near_returns_trees_within_the_radius(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(
        capsys, str(bundle), "--landmarks", "--near", "20,20", "--radius", "8", "--class", "tree"
    )
    park, _ = synthetic_park(resolution=0.25, seed=5)
    lm = park.landmarks
    d = np.hypot(lm.xy[:, 0] - 20, lm.xy[:, 1] - 20)
    want = {int(i) for i in lm.ids[(lm.cls == OBJECT_CLASSES.index("tree")) & (d <= 8)]}
    assert out["count"] == len(want) > 0
    assert {r["id"] for r in out["landmarks"]} == want
    assert all(r["class"] == "tree" and r["distance"] <= 8 for r in out["landmarks"])
    dists = [r["distance"] for r in out["landmarks"]]
    assert dists == sorted(dists)


def test_query_landmarks_by_kind_lists_walls_with_both_ends(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--landmarks", "--kind", "line")
    assert out["count"] == 4
    assert all({"x2", "y2"} <= set(r) for r in out["landmarks"])


def test_query_path_finds_a_route_and_reports_its_length(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--path", "4,5", "50,34")
    assert out["found"] is True and out["platform"] == "ground"
    pts = np.array(out["points"])
    assert pts[0].tolist() == [4, 5] and pts[-1].tolist() == [50, 34]
    assert out["length_m"] == pytest.approx(float(np.sum(np.hypot(*np.diff(pts, axis=0).T))))


def test_query_path_with_negative_coordinates_parses_them_as_values(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--path", "-1,5", "50,34")
    assert out["found"] is False and "outside the map" in out["reason"]
    assert out["length_m"] is None and out["points"] == []


def test_query_path_into_the_pond_says_why_there_is_none(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_json(capsys, str(bundle), "--path", "4,5", "39,24", "--platform", "ground")
    assert out["found"] is False and "not navigable for ground (water" in out["reason"]
    aerial = run_json(capsys, str(bundle), "--path", "4,5", "39,24", "--platform", "aerial")
    assert aerial["found"] is True


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--at", "abc"], "--at"),
        (["--at", "1;2"], "--at"),
        (["--at", "1,2,3"], "--at"),
        (["--path", "1,2", "x,4"], "--path (goal)"),
        (["--path", "1,2", "3,4", "--platform", "boat"], "--platform"),
        (["--landmarks", "--near", "1,2", "--radius", "far"], "--radius"),
        (["--landmarks", "--near", "1,2", "--radius", "-2"], "--radius"),
        (["--landmarks", "--near", "1", "--radius", "2"], "--near"),
        (["--landmarks", "--radius", "2"], "--radius"),
        (["--landmarks", "--class", "oak"], "--class"),
        (["--landmarks", "--kind", "blob"], "--kind"),
        (["--at", "1,2", "--radius", "2"], "--radius"),
    ],
)
def test_query_malformed_arguments_are_usage_errors_naming_the_argument(
    bundle: Path, capsys: pytest.CaptureFixture[str], argv: list[str], named: str
) -> None:
    assert main(["query", str(bundle), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"semslam query: error: {named}:"), err
    assert len(err.strip().splitlines()) == 1


def test_query_needs_exactly_one_question(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["query", str(bundle)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["query", str(bundle), "--at", "1,2", "--landmarks"])
    assert exc.value.code == 2


def test_query_on_a_missing_bundle_fails_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["query", str(tmp_path / "nope"), "--at", "1,2"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("semslam query: error:") and len(err.strip().splitlines()) == 1


def test_query_path_on_a_map_with_one_platform_plans_for_that_platform(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dataclasses import replace

    park, _ = synthetic_park(width=20.0, height=12.0, resolution=0.5)
    layers = replace(
        park.layers,
        navigable={"aerial": park.layers.navigable["aerial"]},
        navigable_confidence={"aerial": park.layers.navigable_confidence["aerial"]},
    )
    bundle = replace(park, layers=layers).save(tmp_path / "air")
    out = run_json(capsys, str(bundle), "--path", "2,2", "15,9")
    assert out["platform"] == "aerial" and out["found"] is True
    assert main(["query", str(bundle), "--path", "2,2", "15,9", "--platform", "ground"]) == 2
    assert "--platform: 'ground' is not in this map (it has: aerial)" in capsys.readouterr().err
