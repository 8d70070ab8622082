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
