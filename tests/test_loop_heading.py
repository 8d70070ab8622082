"""Heading-only loops: a place-recognition candidate whose scans no verifier matches adds
its relative yaw alone (``WideLoopConfig.camera_yaw_sigma``), within the pair's heading
window and position uncertainty."""

from __future__ import annotations

import math
from typing import cast

import pytest

from mapping.backend import Backend
from perception.config import WideLoopConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.se2 import Pose2, wrap
from semslam.loops import HEADING_LOOP_VAR_XY, LoopCloser
from tests.test_loop_wide import _out_and_back
from tests.test_loops import _Recorder

#: the way back estimated 3 m further along: its scans match no old keyframe's near the
#: guess (test_loop_wide: a revisit estimated at another place is refused)
ELSEWHERE = Pose2(-3.0, 0.0, 0.0)


def _close(
    loops: LoopCloser, j: int, k: int, yaw: float | None
) -> list[tuple[int, int, RelativePoseMeasurement]]:
    recorder = _Recorder()
    loops.try_close(cast(Backend, recorder), j, k, camera_yaw=yaw)
    return recorder.added


def test_a_camera_candidate_the_scans_cannot_verify_adds_its_yaw_alone() -> None:
    loops, poses = _out_and_back(ELSEWHERE, WideLoopConfig(enabled=True, camera_yaw_sigma=0.03))
    truth = Pose2.from_array(poses[10]).between(Pose2.from_array(poses[54]))
    yaw = truth.theta + 0.02
    added = _close(loops, 10, 54, yaw)
    assert len(added) == 1 and added[0][:2] == (10, 54)
    m = added[0][2]
    assert abs(wrap(m.a_from_b.theta - yaw)) < 1e-12
    assert m.covariance[2, 2] == pytest.approx(0.03**2)
    # no position information: the scans did not place it
    assert m.covariance[0, 0] == m.covariance[1, 1] == HEADING_LOOP_VAR_XY
    assert loops.closures == [] and len(loops.heading_closures) == 1
    assert loops.stats()["loops_heading_only"] == 1 and loops.rejected == 0


def test_without_camera_yaw_sigma_or_yaw_a_failed_match_adds_nothing() -> None:
    loops, poses = _out_and_back(ELSEWHERE, WideLoopConfig(enabled=True))  # off by default
    truth = Pose2.from_array(poses[10]).between(Pose2.from_array(poses[54]))
    assert _close(loops, 10, 54, truth.theta) == []
    loops, _ = _out_and_back(ELSEWHERE, WideLoopConfig(enabled=True, camera_yaw_sigma=0.03))
    assert _close(loops, 10, 54, None) == []
    assert loops.heading_closures == [] and loops.rejected == 1


def test_a_yaw_outside_the_heading_window_or_a_pair_too_far_apart_is_refused() -> None:
    loops, poses = _out_and_back(ELSEWHERE, WideLoopConfig(enabled=True, camera_yaw_sigma=0.03))
    truth = Pose2.from_array(poses[10]).between(Pose2.from_array(poses[54]))
    # without covariances the heading window is WideLoopConfig.window_theta (0.3 rad)
    assert _close(loops, 10, 54, truth.theta + 0.4) == []
    assert loops.wide_rejections["heading_window"] == 1
    # keyframe 79 is estimated 10.8 m from keyframe 39: beyond the 3 m search radius
    # (no covariances: no uncertainty to widen it)
    far = Pose2.from_array(loops.poses[39]).between(Pose2.from_array(loops.poses[79]))
    assert math.hypot(far.x, far.y) > 10.0
    assert _close(loops, 39, 79, far.theta) == []
    assert loops.wide_rejections["heading_reach"] == 1
    assert loops.heading_closures == []


def test_a_scan_match_is_preferred_to_the_camera_yaw() -> None:
    drift = Pose2(0.9, -0.6, 0.06)  # the wide search closes this one (test_loop_wide)
    loops, poses = _out_and_back(drift, WideLoopConfig(enabled=True, camera_yaw_sigma=0.03))
    truth = Pose2.from_array(poses[10]).between(Pose2.from_array(poses[69]))
    added = _close(loops, 10, 69, truth.theta + 0.1)
    assert len(added) == 1 and len(loops.closures) == 1 and loops.heading_closures == []
    err = truth.between(added[0][2].a_from_b)
    assert math.hypot(err.x, err.y) < 0.05 and abs(err.theta) < 0.01


def test_a_negative_camera_yaw_sigma_is_an_error() -> None:
    with pytest.raises(ValueError, match="camera_yaw_sigma"):
        WideLoopConfig(camera_yaw_sigma=-0.1)
