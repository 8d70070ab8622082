"""Loop closure's proximity candidates: near in position, and seeing the same place."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest

from mapping.backend import Backend
from perception.config import LidarConfig, WideLoopConfig
from semslam.config import LoopClosureConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.loops import LoopCloser
from tests.perception.scenes import Lidar, corridor_with_door, simulate_scan


def _candidate(beams: int) -> int | None:
    """The candidate for keyframe 50 at the origin facing +x, among keyframe 0 at the same
    place facing the other way, keyframe 5 one metre off facing +x, and keyframes far
    away, all with scans of ``beams`` one-degree beams."""
    loops = LoopCloser(LoopClosureConfig(), LidarConfig())
    scan = LidarScan(
        0, -math.radians(beams // 2), math.radians(1.0), np.full(beams, 3.0), 0.1, 30.0
    )
    for k in range(51):
        pose = np.array([20.0 + k, 0.0, 0.0])
        if k == 0:
            pose = np.array([0.0, 0.0, math.pi])
        elif k == 5:
            pose = np.array([1.0, 0.0, 0.0])
        elif k == 50:
            pose = np.zeros(3)
        loops.add_keyframe(pose, scan)
    return loops.proximity_candidate(50)


def test_a_180_degree_lidar_looks_for_loops_among_keyframes_that_faced_the_same_way() -> None:
    # a 180-degree scanner passing the other way sees the other half of the room: nothing
    # to match (on Freiburg 079 such candidates failed ICP with a median score of 0.19)
    assert _candidate(181) == 5


def test_a_lidar_that_sees_all_around_takes_the_nearest_keyframe_whatever_its_heading() -> None:
    assert _candidate(360) == 0


class _Recorder:
    """Stands in for a back-end: keeps the relative constraints it is given."""

    def __init__(self) -> None:
        self.added: list[tuple[int, int, RelativePoseMeasurement]] = []

    def add_relative(
        self, pose_a: int, pose_b: int, measurement: RelativePoseMeasurement, robust: bool = True
    ) -> None:
        self.added.append((pose_a, pose_b, measurement))


def _room_ranges(pose: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Ranges from ``pose`` to the walls of the room x in [-2, 6], y in [-3, 3]."""
    a = pose[2] + angles
    dx, dy = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (6.0 - pose[0]) / dx, (-2.0 - pose[0]) / dx)
        ty = np.where(dy > 0, (3.0 - pose[1]) / dy, (-3.0 - pose[1]) / dy)
    return np.minimum(np.abs(tx), np.abs(ty))


def _sparse_out_and_back(submap_keyframes: int) -> tuple[bool, _Recorder, np.ndarray]:
    """Keyframes 0.1 m apart along x (heading +x), then back (heading -x); each scan keeps
    12 random returns of its 360 beams (too few to match alone, like a park scan of two
    trunks). Loop attempt: keyframe 54 against 5, the same place the other way round,
    from a guess 10 cm / 0.02 rad off."""
    rng = np.random.default_rng(3)
    angles = math.radians(1.0) * np.arange(360) - math.pi
    out = [np.array([0.1 * k, 0.2, 0.0]) for k in range(30)]
    back = [np.array([2.9 - 0.1 * k, 0.2, math.pi]) for k in range(30)]
    poses = np.array(out + back)
    # the submap fallback alone (the wide verifier, tests/test_loop_wide.py, would close it too)
    loops = LoopCloser(
        LoopClosureConfig(),
        LidarConfig(),
        submap_keyframes=submap_keyframes,
        wide=WideLoopConfig(enabled=False),
    )
    for k, pose in enumerate(poses):
        ranges = np.full(360, np.inf)
        keep = rng.choice(360, 12, replace=False)
        ranges[keep] = _room_ranges(pose, angles[keep]) + rng.normal(0.0, 0.005, 12)
        loops.add_keyframe(pose, LidarScan(10 * k, -math.pi, math.radians(1.0), ranges, 0.1, 10.0))
    truth = Pose2.from_array(poses[5]).between(Pose2.from_array(poses[54]))
    # the estimate of the way back has drifted by a rigid 10 cm / 0.02 rad (locally exact)
    drift = Pose2(0.1, 0.0, 0.02)
    back_estimate = [drift.compose(Pose2.from_array(p)).as_array() for p in poses[30:]]
    loops.refresh(np.vstack([poses[:30], np.array(back_estimate)]))
    recorder = _Recorder()
    ok = loops.try_close(cast(Backend, recorder), 5, 54)
    return ok, recorder, truth.as_array()


def test_sparse_scans_that_do_not_match_alone_close_the_loop_as_submaps() -> None:
    ok, recorder, _ = _sparse_out_and_back(0)
    assert not ok and recorder.added == []
    ok, recorder, truth = _sparse_out_and_back(20)
    assert ok and len(recorder.added) == 1
    j, k, meas = recorder.added[0]
    assert (j, k) == (5, 54)
    err = Pose2.from_array(truth).between(meas.a_from_b)
    assert math.hypot(err.x, err.y) < 0.02 and abs(err.theta) < 0.005


def test_a_submap_scan_sees_its_neighbours_returns_from_the_centre_keyframe() -> None:
    loops = LoopCloser(LoopClosureConfig(), LidarConfig())
    one_beam = np.full(360, np.inf)
    one_beam[180] = 2.0  # straight ahead (angle 0), 2 m
    for x in (0.0, 1.0):
        scan = LidarScan(int(x * 10), -math.pi, math.radians(1.0), one_beam, 0.1, 10.0)
        loops.add_keyframe(np.array([x, 0.0, math.pi / 2]), scan)
    virtual = loops.submap_scan(0, 0, 1)
    pts = virtual.points("robot")
    # keyframe 1 stands 1 m to keyframe 0's right (both face +y in the world)
    assert pts.shape == (2, 2)
    assert np.allclose(pts[np.argsort(pts[:, 1])], [[2.0, -1.0], [2.0, 0.0]], atol=0.01)


@pytest.mark.slow
def test_loop_closure_removes_most_of_a_pose_graphs_drift() -> None:
    """Office, 180 s, seed 1, a pose graph without landmark factors
    (``pipeline.lidar_landmarks = false``): measured 17 Dec, ATE 0.053 m with loops off,
    0.010 m with them (-81 %; 600 s runs, seeds 0-4: -77 to -91 %, docs/camera.md).
    About 20 s CPU."""
    import dataclasses

    from datasets_synthetic import simulate
    from semslam.config import SemslamConfig
    from semslam.facade import map_from_run
    from semslam.scoring import evaluate

    base = SemslamConfig()
    sim = dataclasses.replace(base.simulation, camera=False)
    run = simulate("office", "ground", duration_s=180.0, seed=1, config=sim)
    graph = dataclasses.replace(base.pipeline, lidar_landmarks=False)
    no_loops = dataclasses.replace(graph, loops=dataclasses.replace(graph.loops, enabled=False))
    ate: dict[str, float] = {}
    for name, pipe in (("loops", graph), ("no loops", no_loops)):
        m = map_from_run(run, dataclasses.replace(base, pipeline=pipe)).map
        assert len(m.landmarks) == 0
        ate[name] = evaluate(m, run)["ate_rmse_m"]
    assert ate["loops"] <= 0.5 * ate["no loops"], ate


def test_the_proximity_candidate_is_the_nearest_old_keyframe_after_refreshes_too() -> None:
    # a random walk that keeps coming back (the grid index must give what a full scan does)
    rng = np.random.default_rng(5)
    cfg = LoopClosureConfig()
    loops = LoopCloser(cfg, LidarConfig())
    scan = LidarScan(0, -math.pi, math.radians(1.0), np.full(360, 3.0), 0.1, 6.0)
    xy = np.cumsum(rng.normal(0.0, 0.6, (600, 2)), axis=0) % 25.0
    poses = np.column_stack([xy, rng.uniform(-math.pi, math.pi, 600)])
    found = 0
    for k, pose in enumerate(poses):
        loops.add_keyframe(pose, scan)
        if k == 300:  # a loop correction moves every pose so far
            poses[: k + 1, :2] += rng.normal(0.0, 0.5, (k + 1, 2))
            loops.refresh(poses[: k + 1])
        if k % cfg.cooldown or k < cfg.min_separation:
            continue
        old = poses[: k - cfg.min_separation + 1]
        d = np.hypot(old[:, 0] - poses[k, 0], old[:, 1] - poses[k, 1])
        expected = int(np.argmin(d)) if d.min() <= cfg.search_radius else None
        assert loops.proximity_candidate(k) == expected
        found += expected is not None
    assert found > 50


def _turned_round(reference_keyframes: int) -> tuple[bool, _Recorder, Pose2]:
    """A 180-degree scanner in a corridor with a door frame 3 m behind the start:
    keyframe 4 faced the door, keyframe 5 turned round to face down the corridor (its scan:
    two parallel walls), and keyframe 50 comes back facing the door. Loop attempt 50
    against 5, from a guess 4 cm / 0.01 rad off."""
    scene = corridor_with_door()
    half = Lidar(beams=181, angle_min=-math.pi / 2)
    rng = np.random.default_rng(11)
    poses = [Pose2(10.0 + 0.2 * k, 0.0, 0.0) for k in range(51)]
    poses[4], poses[5] = Pose2(0.0, 0.0, math.pi), Pose2(0.2, 0.05, 0.0)
    poses[50] = Pose2(0.1, -0.05, math.pi - 0.1)
    loops = LoopCloser(LoopClosureConfig(reference_keyframes=reference_keyframes), LidarConfig())
    for k, pose in enumerate(poses):
        loops.add_keyframe(pose.as_array(), simulate_scan(scene, pose, rng, half, stamp=k)[0])
    estimate = [p.as_array() for p in poses]
    estimate[50] = (poses[50] @ Pose2(0.04, -0.03, 0.01)).as_array()
    loops.refresh(np.array(estimate))
    recorder = _Recorder()
    ok = loops.try_close(cast(Backend, recorder), 5, 50)
    return ok, recorder, poses[5].between(poses[50])


def test_a_loop_is_matched_against_the_old_keyframes_neighbours_too() -> None:
    ok, recorder, _ = _turned_round(0)
    assert not ok and recorder.added == []
    ok, recorder, truth = _turned_round(1)
    assert ok and [(j, k) for j, k, _ in recorder.added] == [(5, 50)]
    err = truth.between(recorder.added[0][2].a_from_b)
    assert math.hypot(err.x, err.y) < 0.02 and abs(err.theta) < math.radians(0.5)


def test_a_negative_loop_reference_window_is_rejected() -> None:
    with pytest.raises(ValueError, match="reference_keyframes"):
        LoopClosureConfig(reference_keyframes=-1)
