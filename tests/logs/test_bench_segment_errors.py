"""bench/bench_real_logs.py's per-stretch reference errors (where an estimate is off)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from semslam.core.records import PositionFixes, Trajectory

_BENCH = Path(__file__).resolve().parents[2] / "bench" / "bench_real_logs.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_real_logs", _BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fixes(t_s, xy, pose=(5.0, -3.0, 0.4)):
    """Fixes at ``t_s`` of positions ``xy`` seen in another frame (the alignment's job)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = xy @ np.array([[c, -s], [s, c]]).T + pose[:2]
    return PositionFixes(np.round(np.asarray(t_s) * 1e9).astype(np.int64), world)


def test_the_stretch_where_the_estimate_is_off_is_the_one_reported_off(bench):
    t = np.arange(0.0, 100.0, 0.5)
    truth = np.c_[2.0 * t, 0.1 * t]
    traj = Trajectory(np.round(t * 1e9).astype(np.int64), np.c_[truth, np.zeros(t.size)])
    # fixes in three stretches (0-20 s, 40-45 s, 70-90 s); in the middle one the true
    # path was 3 m to the side of the estimate
    ft = np.r_[np.arange(0, 20, 0.5), np.arange(40, 45, 0.5), np.arange(70, 90, 0.5)]
    pos = np.c_[2.0 * ft, 0.1 * ft]
    pos[(ft >= 40) & (ft < 45), 1] += 3.0
    out = bench.segment_errors(traj, _fixes(ft, pos))
    assert list(out) == ["0-20", "40-44", "70-90"]
    assert [v[0] for v in out.values()] == [40, 10, 40]
    err = {k: v[1] for k, v in out.items()}
    assert err["40-44"] > 2.0 and err["40-44"] > 3.0 * max(err["0-20"], err["70-90"])
    # the same path without the offset: every stretch within rounding of zero
    clean = bench.segment_errors(traj, _fixes(ft, np.c_[2.0 * ft, 0.1 * ft]))
    assert all(v[1] <= 0.01 for v in clean.values())


def test_short_stretches_are_left_out_and_too_few_fixes_give_none(bench):
    t = np.arange(0.0, 50.0, 1.0)
    traj = Trajectory(np.round(t * 1e9).astype(np.int64), np.c_[t, np.zeros((t.size, 2))])
    ft = np.r_[[5.0, 5.5], np.arange(20.0, 25.0, 0.5)]
    out = bench.segment_errors(traj, _fixes(ft, np.c_[ft, np.zeros(ft.size)]))
    assert list(out) == ["20-24"]
    assert bench.segment_errors(traj, _fixes([5.0, 5.5], np.zeros((2, 2)))) is None
