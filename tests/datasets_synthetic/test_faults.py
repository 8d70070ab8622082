"""Sensor faults: each changes the stream it should, in the way it should, and nothing else."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from datasets_synthetic import faults as F
from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError
from semslam.cli.main import main
from semslam.core.records import NS_PER_S
from semslam.core.run import Run, load_run

SEED = 3


@pytest.fixture(scope="module")
def clean() -> Run:
    return simulate("office", "ground", 12.0, SEED, SimulationConfig(camera_rate_hz=2.0))


def faulty(run: Run, name: str, severity: float = 4.0) -> Run:
    return F.apply_faults(run, name, SEED, severity)


def streams(run: Run) -> dict[str, np.ndarray]:
    """Every array of the run a fault could touch (camera frames are compared apart)."""
    assert run.encoders is not None and run.velocities is not None and run.lidar is not None
    assert run.truth is not None
    cam = run.cameras["front"]
    return {
        "encoders": np.stack([run.encoders.stamps, run.encoders.left, run.encoders.right]),
        "velocities": np.stack(
            [run.velocities.stamps, run.velocities.linear, run.velocities.angular]
        ),
        "lidar_stamps": run.lidar.stamps,
        "lidar_ranges": run.lidar.ranges,
        "camera_stamps": cam.stamps,
        "truth": run.truth.trajectory.poses,
    }


#: which of ``streams()`` each fault may change (camera image faults change none of them)
CHANGES = {
    "lidar_dropout": {"lidar_ranges"},
    "lidar_spurious": {"lidar_ranges"},
    "wheel_slip": {"encoders"},
    "encoder_glitch": {"encoders"},
    "camera_blur": set(),
    "camera_overexposure": set(),
    "camera_missing": {"camera_stamps"},
    "stamp_jitter": {"lidar_stamps", "camera_stamps"},
}


@pytest.mark.parametrize("name", F.FAULT_NAMES)
def test_each_fault_changes_its_own_streams_and_nothing_else(clean: Run, name: str) -> None:
    before, after = streams(clean), streams(faulty(clean, name))
    changed = {
        k
        for k in before
        if before[k].shape != after[k].shape or not np.array_equal(before[k], after[k])
    }
    assert changed == CHANGES[name]


def test_no_fault_leaves_the_run_and_its_recorded_config_as_before(clean: Run) -> None:
    assert F.apply_faults(clean, "", SEED) is clean
    assert "faults" not in clean.info
    assert "faults" not in clean.info["config"] and "fault_severity" not in clean.info["config"]


def test_simulate_with_faults_is_the_clean_run_with_the_faults_applied(clean: Run) -> None:
    cfg = SimulationConfig(camera_rate_hz=2.0, faults="wheel_slip,lidar_dropout")
    run = simulate("office", "ground", 12.0, SEED, cfg)
    post = F.apply_faults(clean, "lidar_dropout,wheel_slip", SEED, 1.0)
    for k, v in streams(post).items():
        assert np.array_equal(v, streams(run)[k]), k
    assert run.info["faults"] == post.info["faults"]
    assert run.info["config"]["faults"] == "wheel_slip,lidar_dropout"


def test_faults_draw_from_their_own_streams(clean: Run) -> None:
    one = faulty(clean, "wheel_slip")
    both = faulty(clean, "wheel_slip,encoder_glitch,lidar_dropout")
    glitch_only = faulty(clean, "encoder_glitch")
    assert one.info["faults"]["wheel_slip"] == both.info["faults"]["wheel_slip"]
    assert glitch_only.info["faults"]["encoder_glitch"] == both.info["faults"]["encoder_glitch"]
    again = faulty(clean, "wheel_slip")
    assert one.encoders is not None and again.encoders is not None
    assert np.array_equal(one.encoders.left, again.encoders.left)


def test_lidar_dropout_removes_most_beams_of_the_burst_scans_only(clean: Run) -> None:
    run = faulty(clean, "lidar_dropout")
    assert clean.lidar is not None and run.lidar is not None
    hit = run.info["faults"]["lidar_dropout"]["scans"]
    assert len(hit) >= 2
    a, b = clean.lidar.ranges, run.lidar.ranges
    rows = np.flatnonzero(np.any(a != b, axis=1))
    assert set(rows.tolist()) <= set(hit)
    assert np.all(np.isinf(b[a != b]))
    for i in hit:
        lost = np.isinf(b[i]) & ~np.isinf(a[i])
        finite_before = np.sum(~np.isinf(a[i]))
        assert lost.sum() >= 0.4 * finite_before


def test_lidar_spurious_returns_are_short(clean: Run) -> None:
    run = faulty(clean, "lidar_spurious", severity=1.0)
    assert clean.lidar is not None and run.lidar is not None
    diff = clean.lidar.ranges != run.lidar.ranges
    frac = diff.mean()
    assert 0.01 < frac < 0.03
    new = run.lidar.ranges[diff]
    assert np.all(new >= clean.lidar.spec.range_min) and np.all(new < F.LIDAR_SPURIOUS_MAX_RANGE)


def test_wheel_slip_overcounts_one_wheel_inside_its_bursts(clean: Run) -> None:
    run = faulty(clean, "wheel_slip")
    assert clean.encoders is not None and run.encoders is not None
    bursts = run.info["faults"]["wheel_slip"]["bursts"]
    assert bursts
    st = clean.encoders.stamps[1:]
    inside = {"left": np.zeros(st.shape, bool), "right": np.zeros(st.shape, bool)}
    for b in bursts:
        inside[b["wheel"]] |= (st >= b["start_ns"]) & (st < b["end_ns"])
    for wheel in ("left", "right"):
        d0 = np.diff(getattr(clean.encoders, wheel)).astype(float)
        d1 = np.diff(getattr(run.encoders, wheel)).astype(float)
        # outside the bursts the increments differ by rounding only
        assert np.abs(d1 - d0)[~inside[wheel]].max(initial=0) <= 1
        if inside[wheel].any():
            moved = inside[wheel] & (np.abs(d0) > 0)
            assert np.abs(d1[moved]).sum() >= 1.25 * np.abs(d0[moved]).sum()


def test_encoder_glitches_jump_the_count_at_their_samples(clean: Run) -> None:
    run = faulty(clean, "encoder_glitch")
    assert clean.encoders is not None and run.encoders is not None
    events = run.info["faults"]["encoder_glitch"]["glitches"]
    assert events
    for wheel in ("left", "right"):
        jump = np.diff(getattr(run.encoders, wheel) - getattr(clean.encoders, wheel))
        expect = np.zeros_like(jump)
        for e in events:
            if e["wheel"] == wheel:
                expect[e["sample"] - 1] += e["ticks"]
        assert np.array_equal(jump, expect)
    assert all(200 <= abs(e["ticks"]) < 1000 for e in events)


def test_camera_blur_and_overexposure_spoil_the_chosen_frames_only(clean: Run) -> None:
    cam0 = clean.cameras["front"]
    for name in ("camera_blur", "camera_overexposure"):
        run = faulty(clean, name, severity=2.0)
        cam = run.cameras["front"]
        bad = set(run.info["faults"][name]["frames"]["front"])
        assert bad and len(bad) < len(cam0)
        for i in range(len(cam0)):
            a = cam0.frame(i).image.astype(float)
            b = cam.frame(i).image.astype(float)
            if i not in bad:
                assert np.array_equal(a, b)
            elif name == "camera_blur":
                assert np.abs(np.diff(b, axis=1)).mean() < 0.8 * np.abs(np.diff(a, axis=1)).mean()
            else:
                assert b.mean() > 1.5 * a.mean() and (b == 255).mean() > 0.2


def test_missing_camera_frames_are_gone_and_the_rest_unchanged(clean: Run) -> None:
    run = faulty(clean, "camera_missing")
    cam0, cam = clean.cameras["front"], run.cameras["front"]
    lost = run.info["faults"]["camera_missing"]["frames"]["front"]
    assert lost and len(cam) == len(cam0) - len(lost)
    keep = [i for i in range(len(cam0)) if i not in set(lost)]
    assert np.array_equal(cam.stamps, cam0.stamps[keep])
    for j in (0, len(cam) - 1):
        assert np.array_equal(cam.frame(j).image, cam0.frame(keep[j]).image)


def test_stamp_jitter_keeps_stamps_strictly_increasing_and_near_the_truth(clean: Run) -> None:
    run = faulty(clean, "stamp_jitter", severity=1.0)
    assert clean.lidar is not None and run.lidar is not None
    d = run.lidar.stamps - clean.lidar.stamps
    assert np.all(np.diff(run.lidar.stamps) > 0)
    assert np.abs(d).max() <= 3 * F.STAMP_JITTER_SIGMA_S * NS_PER_S
    assert np.std(d) > 0.5 * F.STAMP_JITTER_SIGMA_S * NS_PER_S


def test_jitter_larger_than_the_interval_still_gives_strictly_increasing_stamps() -> None:
    stamps = np.arange(0, 100, dtype=np.int64) * 1000
    out = F.jitter_stamps(stamps, np.random.default_rng(0), sigma_s=1e-5)
    assert np.all(np.diff(out) >= 1) and np.all(out >= 0)


def test_unknown_fault_names_are_rejected() -> None:
    with pytest.raises(SimulationError, match="unknown sensor fault 'rain'"):
        F.parse_faults("wheel_slip,rain")
    assert F.parse_faults(" stamp_jitter , lidar_dropout,") == ("lidar_dropout", "stamp_jitter")


def test_cli_simulate_writes_a_faulty_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = ["simulate", "office", "--duration", "3", "--seed", "2", "--no-camera", "-q"]
    assert main([*argv, "--faults", "lidar_spurious", "--out", str(out)]) == 0
    meta = json.loads((out / "run.json").read_text())
    assert meta["info"]["faults"]["lidar_spurious"]["beams"] > 0
    run = load_run(out)
    ref = simulate("office", "ground", 3.0, 2, replace(SimulationConfig(), camera=False))
    assert run.lidar is not None and ref.lidar is not None
    assert not np.array_equal(run.lidar.ranges, ref.lidar.ranges)
    assert main([*argv, "--faults", "rain", "--out", str(tmp_path / "x")]) != 0
