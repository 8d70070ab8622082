"""docs/queries.md stays true: its python blocks run (in order, one namespace, in an empty
folder) and each ``$ semslam ...`` line of its console blocks exits 0 and prints the
output lines shown under it."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from semslam.cli.main import main
from tests.conftest import ROOT

DOC = ROOT / "docs" / "queries.md"
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)


def _blocks(kind: str) -> list[str]:
    return [body for lang, body in _BLOCK.findall(DOC.read_text()) if lang == kind]


def _commands(block: str) -> list[tuple[str, list[str]]]:
    """``(command line, expected output lines)`` pairs of one console block."""
    out: list[tuple[str, list[str]]] = []
    for line in block.splitlines():
        if line.startswith("$ "):
            out.append((line[2:], []))
        elif out and line.strip():
            out[-1][1].append(line)
    return out


def test_the_doc_has_python_and_console_examples() -> None:
    assert len(_blocks("python")) >= 6
    assert sum(len(_commands(b)) for b in _blocks("console")) >= 6


def test_the_python_examples_and_commands_in_docs_queries_md_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "docs_queries"}
    for i, code in enumerate(_blocks("python")):
        exec(compile(code, f"{DOC}:python-block-{i}", "exec"), namespace)
    capsys.readouterr()
    # the console blocks use the bundle and the run the python blocks wrote
    for block in _blocks("console"):
        for command, expected in _commands(block):
            argv = shlex.split(command)
            assert argv[0] == "semslam"
            status = main(argv[1:])
            printed = capsys.readouterr().out.splitlines()
            assert status == 0, command
            for line in expected:
                assert line in printed, f"{command}: expected {line!r}, got {printed}"
