"""What the aerial visual odometry gives the back-end over roofs and look-alike places
(semslam.aerial_pipeline: LoopFilter, loop_agrees, roof_turn)."""

from __future__ import annotations

import math

import numpy as np

from semslam.aerial_pipeline import LoopFilter, agrees_with_odometry, loop_agrees, roof_turn
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.se2 import Pose2

STEP_NS = 500_000_000


def _line(n: int, step: float = 2.0) -> np.ndarray:
    """A survey line there and back: n poses out along x, n back 1 m to the side."""
    out = [(i * step, 0.0, 0.0) for i in range(n)]
    back = [((n - 1 - i) * step, 1.0, math.pi) for i in range(n)]
    return np.array(out + back, np.float64)


def _loop(
    poses: np.ndarray, a: int, b: int, off: tuple[float, float, float]
) -> RelativePoseMeasurement:
    true = Pose2.from_array(poses[a]).between(Pose2.from_array(poses[b]))
    meas = Pose2(true.x + off[0], true.y + off[1], true.theta + off[2])
    return RelativePoseMeasurement(a * STEP_NS, b * STEP_NS, meas, np.eye(3) * 1e-4, 0.9)


def test_a_loop_the_estimate_agrees_with_is_kept_and_a_look_alike_place_is_not() -> None:
    poses = _line(20)
    f = LoopFilter()
    # frame 38 flies back over frame 1 (74 m flown between them): 0.3 m off is drift
    assert f.accept(_loop(poses, 1, 38, (0.3, -0.2, 0.01)), poses, 1, 38)
    # a look-alike roof 5 m away is not a closure, nor one turned by 10 degrees
    assert not f.accept(_loop(poses, 1, 38, (5.0, 0.0, 0.0)), poses, 1, 38)
    assert not f.accept(_loop(poses, 1, 38, (0.0, 0.0, math.radians(10.0))), poses, 1, 38)
    assert (f.kept, f.contradicted, f.over_roofs) == (1, 2, 0)


def test_the_allowance_grows_with_the_distance_flown_between_the_frames() -> None:
    poses = _line(40)
    near, far = (2, 4), (2, 77)
    pa, pb = poses[near[0]], poses[near[1]]
    loop = _loop(poses, *near, (0.9, 0.0, 0.0))
    assert not loop_agrees(loop, pa, pb, flown_m=4.0)  # 0.9 m after 4 m: not drift
    loop = _loop(poses, *far, (0.9, 0.0, 0.0))
    assert loop_agrees(loop, poses[far[0]], poses[far[1]], flown_m=150.0)


def test_loops_from_or_to_a_view_of_a_roof_are_skipped() -> None:
    poses = _line(20)
    f = LoopFilter()
    # the visual-odometry step 2 -> 3 fitted a roof's plane (rejected against dead reckoning)
    roof_step = RelativePoseMeasurement(
        2 * STEP_NS, 3 * STEP_NS, Pose2(3.1, 0.0, 0.0), np.eye(3) * 1e-4, 0.9
    )
    f.step_rejected(roof_step)
    # exact loops, but from a roof view (either end): skipped
    assert not f.accept(_loop(poses, 3, 36, (0.0, 0.0, 0.0)), poses, 3, 36)
    assert not f.accept(_loop(poses, 2, 37, (0.0, 0.0, 0.0)), poses, 2, 37)
    # the next frame's loop is kept
    assert f.accept(_loop(poses, 4, 35, (0.0, 0.0, 0.0)), poses, 4, 35)
    assert (f.kept, f.over_roofs) == (1, 2)


def test_a_roof_step_keeps_its_turn_and_leaves_the_translation_to_dead_reckoning() -> None:
    stamps = np.arange(3, dtype=np.int64) * STEP_NS
    odom = np.array([[0.0, 0.0, 0.0], [2.0, 0.1, 0.05], [4.0, 0.3, 0.10]])
    # over a roof 10 m below a 30 m flight the step is 1.5x too long; its turn is right
    roof = RelativePoseMeasurement(
        STEP_NS, 2 * STEP_NS, Pose2(3.0, 0.3, 0.052), np.diag([1e-4, 1e-4, 1e-6]), 0.9
    )
    assert not agrees_with_odometry(roof, odom, stamps)
    turn = roof_turn(roof, odom, stamps)
    assert turn is not None
    inc = Pose2.from_array(odom[1]).between(Pose2.from_array(odom[2]))
    assert turn.a_from_b.theta == roof.a_from_b.theta
    assert math.hypot(turn.a_from_b.x - inc.x, turn.a_from_b.y - inc.y) < 1e-9
    sigma = np.sqrt(np.diag(turn.covariance))
    assert sigma[0] >= 5.0 and sigma[1] >= 5.0 and abs(sigma[2] - 1e-3) < 1e-12
    # a turn unlike dead reckoning's (3 degrees off): a look-alike roof, nothing kept
    wrong = RelativePoseMeasurement(
        STEP_NS, 2 * STEP_NS, Pose2(3.0, 0.3, 0.05 + math.radians(3.0)), np.eye(3) * 1e-6, 0.9
    )
    assert roof_turn(wrong, odom, stamps) is None
