"""An interrupted `semslam run` (SIGINT or SIGTERM) leaves the previous bundle or none,
never a partial one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from semslam.cli.main import main
from semslam.core.bundle import load_map
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("crash") / "office"
    assert (
        main(
            [
                "simulate",
                "office",
                "--duration",
                "30",
                "--seed",
                "2",
                "--no-camera",
                "-q",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("delay", [0.5, 2.5])
def test_interrupted_run_leaves_the_previous_bundle_or_a_complete_new_one(
    run_dir: Path, tmp_path: Path, sig: signal.Signals, delay: float
) -> None:
    target = tmp_path / "map"
    assert main(["run", str(run_dir), "-q", "--out", str(target)]) == 0
    before = (target / "manifest.json").read_bytes()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "semslam",
            "run",
            str(run_dir),
            "-q",
            "--backend",
            "batch",
            "--out",
            str(target),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    time.sleep(delay)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if proc.returncode != 0:
        assert proc.returncode in (130, 143, -sig), err
        assert b"Traceback" not in err
    # whatever happened, the folder is a complete bundle: the old one or the new one
    m = load_map(target)
    assert len(m.trajectory) > 0
    after = (target / "manifest.json").read_bytes()
    if proc.returncode != 0 and after != before:
        # the signal came after the new bundle was swapped in (the run is now fast
        # enough to finish within the delay): then it is the interrupted run's, whole
        assert json.loads(after)["provenance"]["config"]["backend"]["name"] == "batch"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("map",)]
    assert leftovers == [], leftovers


def test_interrupted_first_run_leaves_nothing(run_dir: Path, tmp_path: Path) -> None:
    target = tmp_path / "fresh"
    proc = subprocess.Popen(
        [sys.executable, "-m", "semslam", "run", str(run_dir), "-q", "--out", str(target)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ},
    )
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    if proc.returncode == 0:
        assert len(load_map(target).trajectory) > 0
    else:
        assert not target.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name != "fresh"] == []
