"""Loop closure's proximity candidates: near in position, and seeing the same place."""

from __future__ import annotations

import math

import numpy as np

from perception.config import LidarConfig
from semslam.config import LoopClosureConfig
from semslam.core.records import LidarScan
from semslam.loops import LoopCloser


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
