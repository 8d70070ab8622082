"""Lidar odometry for runs without odometry: scans matched against the latest keyframe,
keyframes spaced by the matched motion, and failures kept visible; beside wheel odometry,
keyframes matched against the last few keyframes' scans."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from perception.config import LidarConfig
from semslam.config import PipelineConfig, SemslamConfig
from semslam.core.records import LidarScans, LidarSpec
from semslam.core.se2 import Pose2
from semslam.facade import map_from_run
from semslam.pipeline import LOST_COVARIANCE, lidar_odometry
from semslam.scoring import evaluate
from tests.perception.scenes import Lidar, Scene, random_pose, random_scene, simulate_scan

SENSOR = Lidar()
MOUNT = Pose2(0.1, 0.0, 0.0)


def _scans(scene: Scene, path: list[Pose2], rng: np.random.Generator) -> LidarScans:
    rows = [
        simulate_scan(scene, p, rng, SENSOR, MOUNT, stamp=k)[0].ranges for k, p in enumerate(path)
    ]
    spec = LidarSpec(
        SENSOR.angle_min,
        SENSOR.angle_increment,
        SENSOR.beams,
        SENSOR.range_min,
        SENSOR.range_max,
        10.0,
        MOUNT,
    )
    stamps = np.arange(len(path), dtype=np.int64) * 100_000_000
    return LidarScans(spec, stamps, np.asarray(rows, np.float32))


def _path(scene: Scene, rng: np.random.Generator, steps: int) -> list[Pose2]:
    """A smooth drive: 4 cm and up to 1.2 degrees per scan."""
    start = random_pose(scene, rng, clearance=1.5)
    path = [start]
    turn = rng.uniform(-0.02, 0.02)
    for _ in range(steps - 1):
        path.append(path[-1] @ Pose2(0.04, 0.0, turn))
    return path


def test_keyframes_are_spaced_by_the_matched_motion_and_their_poses_are_accurate() -> None:
    errors: list[float] = []
    for seed in range(3):
        rng = np.random.default_rng(70 + seed)
        scene, _ = random_scene(rng)
        path = _path(scene, rng, 30)
        scans = _scans(scene, path, rng)
        lo = lidar_odometry(scans, LidarConfig(), 0.2, 0.2, 0.6)
        kfs, incs = lo.keyframes, lo.increments
        assert lo.skipped == 0
        # 1.16 m of travel: a keyframe about every 0.2 m, not one per scan
        assert 5 <= kfs.scan_index.shape[0] <= 8, kfs.scan_index
        assert kfs.scan_index[0] == 0 and np.all(np.diff(kfs.scan_index) > 0)
        assert len(incs) == kfs.scan_index.shape[0] - 1
        assert all(m.converged for m in incs)
        steps = [math.hypot(m.a_from_b.x, m.a_from_b.y) for m in incs]
        assert min(steps) >= 0.2 and max(steps) < 0.25
        start_inv = path[0].inverse()
        for k, i in enumerate(kfs.scan_index.tolist()):
            truth = start_inv @ path[i]
            errors.append(math.hypot(kfs.odom[k, 0] - truth.x, kfs.odom[k, 1] - truth.y))
            assert kfs.stamps[k] == scans.stamps[i]
        assert [m.stamp_b for m in incs] == kfs.stamps[1:].tolist()
        assert [m.stamp_a for m in incs] == kfs.stamps[:-1].tolist()
    # scan-to-keyframe matching: the errors of the steps in between do not add up
    assert max(errors) < 0.02, max(errors)


def _with_foreign_scans(scans: LidarScans, rows: list[int], seed: int) -> LidarScans:
    """``scans`` with the scans at ``rows`` replaced by scans of another room."""
    rng = np.random.default_rng(seed)
    elsewhere, _ = random_scene(rng)
    ranges = scans.ranges.copy()
    for r in rows:
        ranges[r] = simulate_scan(elsewhere, random_pose(elsewhere, rng), rng, SENSOR, MOUNT)[
            0
        ].ranges
    return LidarScans(scans.spec, scans.stamps, ranges)


def test_one_scan_that_matches_nothing_is_left_out_and_tracking_goes_on() -> None:
    rng = np.random.default_rng(90)
    scene, _ = random_scene(rng)
    path = _path(scene, rng, 24)
    scans = _scans(scene, path, rng)
    lo = lidar_odometry(_with_foreign_scans(scans, [12], 91), LidarConfig(), 0.2, 0.2, 0.6)
    index = lo.keyframes.scan_index.tolist()
    assert lo.skipped == 1 and 12 not in index
    # the scan before the glitch became the keyframe the glitch was tried against
    assert 11 in index
    assert all(m.converged for m in lo.increments)
    start_inv = path[0].inverse()
    for k, i in enumerate(index):
        truth = start_inv @ path[i]
        assert math.hypot(*(lo.keyframes.odom[k, :2] - [truth.x, truth.y])) < 0.02


def test_scans_that_keep_matching_nothing_become_lost_keyframes_at_the_predicted_motion() -> None:
    rng = np.random.default_rng(92)
    scene, _ = random_scene(rng)
    path = _path(scene, rng, 24)
    scans = _scans(scene, path, rng)
    lo = lidar_odometry(_with_foreign_scans(scans, [12, 13], 93), LidarConfig(), 0.2, 0.2, 0.6)
    lost = [m for m in lo.increments if not m.converged]
    assert lost and lost[0].stamp_b == scans.stamps[13]
    assert lo.keyframes.scan_index.tolist().count(13) == 1 and lo.skipped >= 1
    assert np.array_equal(lost[0].covariance, LOST_COVARIANCE)
    # the motion of a lost scan is the last step's (4 cm per scan), not zero
    assert 0.05 < math.hypot(lost[0].a_from_b.x, lost[0].a_from_b.y) < 0.1
    # tracking resumes on the room's scans: the last increments converge
    assert lo.increments[-1].converged and lo.increments[-1].stamp_a > scans.stamps[13]


def test_an_empty_stream_has_no_keyframes() -> None:
    spec = LidarSpec(-math.pi, math.radians(1.0), 360, 0.05, 6.0, 10.0)
    empty = LidarScans(spec, np.zeros(0, np.int64), np.zeros((0, 360), np.float32))
    lo = lidar_odometry(empty, LidarConfig(), 0.2, 0.2, 0.6)
    assert lo.keyframes.scan_index.shape == (0,) and lo.increments == []


def test_matching_against_the_last_keyframes_bridges_a_blank_scan() -> None:
    """Every sixth scan of a drive returns nothing. Against the previous keyframe's scan
    alone, the keyframe after a blank one has nothing to match; against the scans of the
    last three keyframes (``scan_match_window``) it matches the ones before the blank, so
    only the blank keyframes' own matches fail, and the map is no worse."""
    run = simulate("office", "ground", 12.0, 2, SimulationConfig(camera=False))
    assert run.lidar is not None
    ranges = np.array(run.lidar.ranges)
    ranges[3::6] = np.inf
    blank = replace(run, lidar=replace(run.lidar, ranges=ranges.astype(np.float32)))
    stats, ate = {}, {}
    for window in (1, 3):
        cfg = SemslamConfig()
        pipeline = replace(cfg.pipeline, sensors="lidar,odometry", scan_match_window=window)
        built = map_from_run(blank, replace(cfg, pipeline=pipeline))
        stats[window] = built.map.provenance["stats"]
        ate[window] = evaluate(built.map, blank)["ate_rmse_m"]
    assert stats[3]["scan_match_failures"] < stats[1]["scan_match_failures"]
    assert stats[3]["scan_matches"] > stats[1]["scan_matches"]
    assert ate[3] <= 1.2 * ate[1] + 1e-3, ate


def test_a_scan_match_window_below_one_is_rejected() -> None:
    with pytest.raises(ValueError, match="scan_match_window"):
        PipelineConfig(scan_match_window=0)
