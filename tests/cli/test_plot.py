"""``semslam plot``: in-process, on a synthetic park bundle and a run holding its truth."""

from __future__ import annotations

from pathlib import Path

import pytest

from semslam.cli.main import main
from semslam.core.png import read_png
from semslam.core.run import Run
from semslam.queries import synthetic_park


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("plot")
    park, truth = synthetic_park(resolution=0.5, seed=2)
    bundle = park.save(root / "park")
    run = Run(platform="ground", truth=truth).save(root / "run")
    bare = Run(platform="ground").save(root / "bare_run")
    return bundle, run, bare


def test_plot_map_with_truth_writes_a_png(
    inputs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bundle, run, _ = inputs
    out = tmp_path / "sub" / "map.png"
    assert main(["plot", str(bundle), "--truth", str(run), "--out", str(out), "--dpi", "50"]) == 0
    image = read_png(out)
    assert image.shape[1] > 2 * image.shape[0]  # terrain + two navigability panels
    assert capsys.readouterr().out.startswith(f"wrote {out}")


def test_plot_one_platform_makes_a_narrower_picture(
    inputs: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    bundle, _, _ = inputs
    both, one = tmp_path / "both.png", tmp_path / "one.png"
    assert main(["plot", str(bundle), "--out", str(both), "--dpi", "40", "-q"]) == 0
    assert (
        main(["plot", str(bundle), "--out", str(one), "--platform", "ground", "--dpi", "40", "-q"])
        == 0
    )
    assert read_png(one).shape[1] < read_png(both).shape[1]


def test_plot_errors_reports_the_rmse(
    inputs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bundle, run, _ = inputs
    out = tmp_path / "errors.png"
    argv = ["plot", str(bundle), "--truth", str(run), "--errors", "--out", str(out), "--dpi", "50"]
    assert main(argv) == 0
    assert read_png(out).shape[0] > 100
    assert "position RMSE" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--out", "map.jpg"], "--out"),
        (["--out", "e.png", "--errors"], "--errors"),
        (["--out", "m.png", "--dpi", "many"], "--dpi"),
        (["--out", "m.png", "--platform", "boat"], "--platform"),
    ],
)
def test_plot_bad_arguments_are_usage_errors_naming_the_argument(
    inputs: tuple[Path, Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    named: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["plot", str(inputs[0]), *argv]) == 2
    assert capsys.readouterr().err.startswith(f"semslam plot: error: {named}:")
    assert not list(tmp_path.iterdir())


def test_plot_with_a_run_without_truth_fails_with_one_line(
    inputs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bundle, _, bare = inputs
    out = tmp_path / "m.png"
    assert main(["plot", str(bundle), "--truth", str(bare), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "has no ground truth" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
