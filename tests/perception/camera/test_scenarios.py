"""Scenario tests on the simulator's camera runs (datasets_synthetic.simulate)."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from datasets_synthetic import simulate
from perception.camera import (
    AerialOdometry,
    GeometryError,
    ImageError,
    LoopDetector,
    VisualTracker,
    detect,
    triangulate_bearings,
)
from semslam.core.se2 import Pose2, wrap


def test_simulated_office_tracks_triangulate_on_the_true_poses() -> None:
    run = simulate("office", "ground", 12.0, seed=0)
    stream = run.cameras["front"]
    assert run.truth is not None
    traj = run.truth.trajectory
    tracker = VisualTracker(stream.model)
    offset = float(stream.model.robot_from_camera[0, 3])
    sightings: dict[int, list[tuple[np.ndarray, float]]] = collections.defaultdict(list)
    for i in range(len(stream)):
        frame = stream.frame(i)
        pose = traj.interpolate([frame.stamp])[0]
        obs = tracker.process(frame)
        for tid, bearing in zip(obs.track_id, obs.bearing, strict=True):
            sightings[int(tid)].append((pose, float(bearing)))
    rms = []
    for v in sightings.values():
        if len(v) < 4:
            continue
        poses = np.array([p for p, _ in v])
        # bearings start at the camera centre, ``offset`` ahead of the robot origin
        centres = poses.copy()
        centres[:, 0] += offset * np.cos(poses[:, 2])
        centres[:, 1] += offset * np.sin(poses[:, 2])
        bearings = np.array([b for _, b in v])
        try:
            xy, _ = triangulate_bearings(centres, bearings, 0.005)
        except GeometryError:
            continue
        d = xy[None, :] - centres[:, :2]
        res = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - centres[:, 2] - bearings)))
        rms.append(float(np.sqrt(np.mean(res**2))))
    assert len(rms) >= 100
    # a wrong association makes the bearings of a track inconsistent (> 0.6 deg RMS)
    assert np.mean(np.array(rms) < 0.01) > 0.98


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_simulated_office_closes_only_true_loops(seed: int) -> None:
    # these seeds' routes revisit corridors lined with the same tiled wall textures
    # (perceptual aliasing); with the current route planner seeds 0-5 give 3, 11, 0, 9, 3
    # and 0 true loops in 120 s, and no false one
    run = simulate("office", "ground", 120.0, seed=seed)
    stream = run.cameras["front"]
    assert run.truth is not None
    traj = run.truth.trajectory
    detector = LoopDetector(stream.model)
    true_loops, false_loops = 0, []
    for i in range(0, len(stream), 4):
        frame = stream.frame(i)
        try:
            features = detect(frame.image)
        except ImageError:
            continue
        for lp in detector.process(i, features):
            a = traj.interpolate([stream.stamps[lp.keyframe_id]])[0]
            b = traj.interpolate([frame.stamp])[0]
            dyaw = wrap(b[2] - a[2])
            if math.hypot(*(b[:2] - a[:2])) < 2.0 and abs(dyaw) < np.radians(45):
                true_loops += 1
                assert abs(wrap(lp.yaw - dyaw)) < np.radians(10.0)
            else:
                false_loops.append((lp.keyframe_id, i))
    assert false_loops == []
    assert true_loops >= 3


@pytest.mark.slow
def test_simulated_aerial_odometry_drifts_less_than_one_percent() -> None:
    run = simulate("park", "aerial", 16.0, seed=0)
    stream = run.cameras["down"]
    truth = run.truth
    assert truth is not None and truth.altitude is not None
    stamps = truth.trajectory.stamps

    def pose(s: int) -> Pose2:
        return Pose2.from_array(truth.trajectory.interpolate([s])[0])

    vo = AerialOdometry(stream.model)
    est: Pose2 | None = None
    distance = 0.0
    for i in range(len(stream)):
        frame = stream.frame(i)
        altitude = float(np.interp(frame.stamp, stamps, truth.altitude))
        meas = vo.process(frame, altitude)
        if i == 0:
            est = pose(frame.stamp)
            continue
        assert meas is not None, f"no odometry for frame {i}"
        assert est is not None
        est = est @ meas.a_from_b
        distance += pose(meas.stamp_a).distance_to(pose(meas.stamp_b))
    assert est is not None
    final = pose(int(stream.stamps[-1]))
    assert distance > 40.0
    assert est.distance_to(final) <= 0.01 * distance
