"""Real logs through the whole pipeline: a slice of each, so the suite stays fast.

The full logs are measured by ``bench/bench_real_logs.py`` (figures in docs/real_logs.md);
these tests keep the loaders, the lidar odometry and the scan-matching constraints
working on real sensor data. They skip when ../shared/data is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semslam.config import load_config
from semslam.core.records import PositionFixes
from semslam.evaluation import ate
from semslam.facade import map_from_run
from semslam.inputs import load_input_run
from semslam.logs.perturb import perturb_odometry
from semslam.logs.slice import first_seconds
from semslam.scoring import evaluate
from tests.conftest import ROOT, shared_data


@pytest.mark.slow
def test_freiburg_079_slice_with_perturbed_odometry_tracks_the_corrected_poses() -> None:
    path = shared_data("carmen", "freiburg-079-corrected.log.gz")
    run = first_seconds(load_input_run(path, "carmen"), 120.0)
    noisy = perturb_odometry(run, 0.05, 1.0, seed=0)
    assert isinstance(noisy.reference, PositionFixes)
    cfg = load_config(ROOT / "configs" / "freiburg.toml")
    result = map_from_run(noisy, cfg)
    ate_map = evaluate(result.map, noisy)["ate_rmse_m"]
    assert result.map.trajectory.poses.shape[0] > 50
    assert run.odometry is not None and noisy.odometry is not None
    # the log's odometry is its corrected poses: the perturbed chain is dead reckoning
    ate_dead_reckoning = ate(noisy.odometry, run.odometry)[0]
    assert ate_map < 0.10, f"ATE {ate_map:.3f} m"
    assert ate_map < ate_dead_reckoning, (ate_map, ate_dead_reckoning)


@pytest.mark.slow
def test_ccny_bag_slice_lidar_only_odometry_keeps_the_room_square() -> None:
    path = shared_data("rosbag", "laser_scan_matcher_demo.bag")
    run = first_seconds(load_input_run(path, "rosbag"), 10.0)
    assert run.odometry is None and run.encoders is None
    cfg = load_config(ROOT / "configs" / "ccny_bag.toml")
    result = map_from_run(run, cfg)
    assert result.pipeline is not None
    assert result.pipeline.stats["odometry_source"] == "scan-matching"
    traj = result.map.trajectory.poses
    scans = len(run.lidar or [])
    # every scan is matched, but only one per 0.2 m or 0.2 rad of that motion is a keyframe
    assert 5 < traj.shape[0] < scans / 3, (traj.shape[0], scans)
    assert result.pipeline.stats["scan_match_failures"] == 0
    # the sensor is carried around a small office: it moves, but stays within metres
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    assert 0.1 < steps.sum() < 20.0
    assert np.abs(traj[:, :2]).max() < 5.0
    assert (result.map.layers.occupancy > 0.6).sum() > 100


def test_real_log_configs_load_with_known_keys_only() -> None:
    for name in ("freiburg.toml", "ccny_bag.toml"):
        load_config(Path(ROOT / "configs" / name))
