"""The pipeline runs through every sensor fault and reports the degradation it saw."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np
import pytest

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.faults import FAULT_NAMES, apply_faults
from semslam.config import SemslamConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.degradation import (
    disagreement,
    drop_isolated_returns,
    fuse_slipping,
    missing_frames,
    stamp_anomalies,
)
from semslam.facade import map_from_run
from semslam.scoring import evaluate

COUNTERS = (
    "scans_few_beams",
    "scan_match_failures",
    "odometry_disagreements",
    "stamp_anomalies",
    "camera_frames_missing",
    "camera_keyframes_featureless",
)


def stats_and_ate(
    faults: str, seed: int, duration: float, camera: bool
) -> tuple[dict[str, Any], float]:
    run = simulate(
        "office", "ground", duration, seed, SimulationConfig(camera=camera, faults=faults)
    )
    cfg = SemslamConfig()
    sensors = "lidar,odometry,camera" if camera else "lidar,odometry"
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, sensors=sensors))
    built = map_from_run(run, cfg)
    return dict(built.map.provenance["stats"]), float(evaluate(built.map, run)["ate_rmse_m"])


@cache
def clean_stats(seed: int, duration: float, camera: bool) -> dict[str, Any]:
    return stats_and_ate("", seed, duration, camera)[0]


def test_every_fault_at_once_is_survived_and_counted() -> None:
    clean, ate0 = stats_and_ate("", 1, 20.0, camera=True)
    stats, ate = stats_and_ate(",".join(FAULT_NAMES), 1, 20.0, camera=True)
    assert math.isfinite(ate) and math.isfinite(ate0)
    for key in COUNTERS:
        assert key in stats and key in clean
    assert clean["stamp_anomalies"] == 0 and clean["camera_frames_missing"] == 0
    assert stats["stamp_anomalies"] > 0
    assert stats["camera_frames_missing"] > 0
    assert stats["odometry_disagreements"] > clean["odometry_disagreements"]
    assert stats["camera_keyframes_featureless"] > clean["camera_keyframes_featureless"]


#: the counter each fault must raise above the clean run's (None: no counter to check)
SIGNS = {
    "lidar_dropout": "scans_few_beams",
    "lidar_spurious": None,
    "wheel_slip": "odometry_disagreements",
    "encoder_glitch": "odometry_disagreements",
    "camera_blur": None,
    "camera_overexposure": "camera_keyframes_featureless",
    "camera_missing": "camera_frames_missing",
    "stamp_jitter": "stamp_anomalies",
}


@pytest.mark.slow
@pytest.mark.parametrize("fault", FAULT_NAMES)
def test_the_pipeline_survives_each_fault_over_seeds(fault: str) -> None:
    camera = fault.startswith("camera")
    for seed in (0, 2):
        clean = clean_stats(seed, 15.0, camera)
        stats, ate = stats_and_ate(fault, seed, 15.0, camera)
        assert math.isfinite(ate)
        key = SIGNS[fault]
        if key is not None:
            assert stats[key] >= clean[key]


def test_stamp_counters_see_jitter_and_gaps_and_not_a_regular_stream() -> None:
    regular = np.arange(50, dtype=np.int64) * 200_000_000
    assert stamp_anomalies(regular) == 0 and missing_frames(regular) == 0
    gappy = np.delete(regular, [10, 20, 21])
    assert missing_frames(gappy) == 3
    jittered = regular.copy()
    jittered[5] += 50_000_000
    assert stamp_anomalies(jittered) == 2


def test_disagreement_is_large_only_beyond_the_covariances() -> None:
    cov = np.diag([0.01**2, 0.01**2, 0.01**2])
    a = RelativePoseMeasurement(0, 1, Pose2(0.2, 0.0, 0.0), cov)
    near = RelativePoseMeasurement(0, 1, Pose2(0.205, 0.0, 0.005), cov)
    far = RelativePoseMeasurement(0, 1, Pose2(0.2, 0.0, 0.3), cov)
    assert disagreement(a, near) < 1.0
    assert disagreement(a, far) > 100.0


def test_a_slipping_increment_follows_the_match_where_it_is_determined() -> None:
    odom = RelativePoseMeasurement(0, 1, Pose2(0.2, 0.0, 0.3), np.diag([1e-4, 1e-4, 1e-4]))
    # a corridor match: x along the corridor is undetermined, y and theta are sharp
    match = RelativePoseMeasurement(0, 1, Pose2(0.1, 0.01, 0.0), np.diag([1e2, 1e-6, 1e-6]))
    fused = fuse_slipping(odom, match).a_from_b
    assert abs(fused.theta) < 0.01 and abs(fused.y - 0.01) < 0.01
    assert abs(fused.x - 0.2) < 0.02


def test_isolated_short_returns_are_dropped_and_solid_objects_kept() -> None:
    r = np.full(90, 4.0)
    r[10] = 0.6  # a lone short echo
    r[40:43] = 1.0  # a 3-beam post
    r[60] = np.inf  # open sky beside a lone echo: dropped too
    r[61] = 2.0
    r[70:72] = 2.0  # a 2-beam pole
    r[80] = 3.7  # a step too small to be an echo
    scan = LidarScan(0, 0.0, np.radians(1.0), r, 0.15, 6.0)
    out, n = drop_isolated_returns(scan)
    assert n == 2 and np.isinf(out.ranges[10]) and np.isinf(out.ranges[61])
    keep = np.ones(90, bool)
    keep[[10, 61]] = False
    assert np.array_equal(out.ranges[keep], r[keep])


@pytest.mark.slow
def test_wheel_slip_costs_little_accuracy_once_the_lidar_overrules_the_wheels() -> None:
    run = simulate("office", "ground", 30.0, 4, SimulationConfig(camera=False))
    cfg = SemslamConfig()
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, sensors="lidar,odometry"))
    ate0 = evaluate(map_from_run(run, cfg).map, run)["ate_rmse_m"]
    slip = apply_faults(run, "wheel_slip", 4, severity=3.0)
    built = map_from_run(slip, cfg)
    assert built.map.provenance["stats"]["odometry_disagreements"] > 0
    assert evaluate(built.map, slip)["ate_rmse_m"] <= 2.0 * ate0 + 0.01


def test_a_wall_seen_through_a_dropout_burst_gives_no_spikes() -> None:
    from perception import extract_landmarks
    from semslam.core.observations import LandmarkKind

    angles = np.radians(-60.0) + np.arange(241) * np.radians(0.5)
    ranges = 2.0 / np.cos(angles)  # a straight wall 2 m ahead
    lost = np.random.default_rng(3).random(angles.shape[0]) < 0.8  # 80 % of beams missing
    ranges[lost] = np.inf
    scan = LidarScan(0, float(angles[0]), float(np.radians(0.5)), ranges, 0.15, 6.0)
    kinds = np.asarray(extract_landmarks(scan).points.kind)
    assert int(np.sum(kinds == int(LandmarkKind.SPIKE))) == 0
