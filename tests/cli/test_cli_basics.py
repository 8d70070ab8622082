"""The CLI skeleton: version, help, config dump, and one-line errors with exit status."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mapping.errors import MappingError
from semslam import __version__
from semslam.cli.main import COMMANDS, build_parser, main
from tests.conftest import ROOT


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"semslam {__version__}"


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    names = [a for a in parser._subparsers._group_actions[0].choices]  # type: ignore[union-attr]
    assert len(names) == len(COMMANDS)
    for name in names:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "--config" in capsys.readouterr().out


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_unknown_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["frobnicate"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice" in err


def test_config_dump_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "--dump"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "c.toml").write_text(text)
    assert main(["config", "--dump", "--config", str(tmp_path / "c.toml")]) == 0
    assert capsys.readouterr().out == text


def test_bad_config_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "c.toml").write_text("[backend]\nnmae = 'ekf'\n")
    assert main(["config", "--config", str(tmp_path / "c.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "unknown key 'nmae' in section [backend]" in err


def test_python_dash_m_entry_point_works() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "semslam", "--version"], capture_output=True, text=True, cwd=ROOT
    )
    assert proc.returncode == 0 and __version__ in proc.stdout


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_wrapped_into_another_error_still_reads_as_the_signal(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    sig: signal.Signals,
    status: int,
) -> None:
    # A signal that lands while a C extension initialises (GTSAM's import) reaches us as
    # an ImportError, which the back-end registry turns into "back-end not available".
    def run(args: object) -> int:
        try:
            os.kill(os.getpid(), sig)
            time.sleep(5)  # the handler raises before this returns
        except KeyboardInterrupt as err:
            raise MappingError("back-end 'batch' is not available: initialization failed") from err
        return 0

    from semslam.cli.commands import config_cmd

    monkeypatch.setattr(config_cmd, "run", run)
    before = signal.getsignal(sig)
    assert main(["config", "--dump"]) == status
    err = capsys.readouterr().err
    assert "not available" not in err and ("terminated" in err or "interrupted" in err)
    assert signal.getsignal(sig) is before  # the CLI's handlers are gone afterwards


#: one bad input per reader the CLI reaches (the nav2 importer is library-only; every
#: reader is fuzzed in tests/test_reader_fuzzing.py)
BAD_INPUTS = {
    # name: (file name, content, command template); {p} is the bad file
    "g2o": ("x.g2o", "VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 7 1 0 0 1 0 0 1 0 1\n", ["run", "{p}"]),
    "gtsam": ("x.txt", "ODOMETRY 0 1 nan 0 0 1 0 0 1 0 1\n", ["run", "{p}"]),
    "carmen": ("x.log", "FLASER 3 1.0 x 2.0 0 0 0 0 0 0 1.0 host 1.0\n", ["run", "{p}"]),
    "bag": ("x.bag", "#ROSBAG V2.0\n\x00\x01garbage", ["run", "{p}"]),
    "bundle": ("map", None, ["eval", "{p}"]),
    "run folder": ("r", None, ["run", "{p}"]),
    "rules": ("r.toml", '[[rule]]\nname = "a"\nwhen = ["nosuchcue > 1"]\n', ["run", "{run}"]),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_of_every_reader_is_one_line_and_a_nonzero_exit(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fname, content, cmd = BAD_INPUTS[name]
    p = tmp_path / fname
    if content is None:  # a bundle or run folder whose JSON is cut short
        p.mkdir()
        member = "manifest.json" if name == "bundle" else "run.json"
        (p / member).write_text('{"schema_version": 1, "frames"')
    else:
        p.write_text(content)
    run = tmp_path / "run"
    args = [a.format(p=p, run=run) for a in cmd] + ["--out", str(tmp_path / "out")] * (
        cmd[0] == "run"
    )
    if name == "rules":  # a good run, a rules file with an unknown cue
        from tests.core.runs import small_run

        small_run(tmp_path / "src", 0).save(run)
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'[layers]\nrules_file = "{p}"\n')
        args += ["--config", str(cfg)]
    code = main([*args, "-q"])
    err = capsys.readouterr().err
    assert code != 0
    assert "Traceback" not in err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()
