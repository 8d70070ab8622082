"""Truth identities used to score association: free wall ends (door jambs) are points."""

from __future__ import annotations

import numpy as np

from semslam.core.observations import LandmarkKind, PointObservations
from semslam.core.se2 import Pose2
from semslam.core.truth import LandmarkTable
from semslam.truth_ids import WALL_END_ID_BASE, point_truth_ids, wall_end_points

LINE, SPIKE = int(LandmarkKind.LINE), int(LandmarkKind.SPIKE)


def _table() -> LandmarkTable:
    # an L-shaped corner (rows 0, 1) and a door of 1 m cut into the second wall (rows 1, 2),
    # and a corner spike listed in the table (row 3)
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 5.0], [0.0, 0.0]])
    xy2 = np.array([[6.0, 0.0], [0.0, 4.0], [0.0, 8.0], [0.0, 0.0]])
    return LandmarkTable(
        np.array([10, 11, 12, 13]),
        np.array([LINE, LINE, LINE, SPIKE]),
        np.zeros(4),
        xy,
        xy2,
        np.zeros(4),
        np.zeros(4),
    )


def _spikes(points) -> PointObservations:
    p = np.asarray(points, float)
    n = len(p)
    return PointObservations(
        np.full(n, SPIKE, np.int8),
        np.hypot(p[:, 0], p[:, 1]),
        np.arctan2(p[:, 1], p[:, 0]),
        np.zeros(n),
        np.broadcast_to(np.eye(2) * 1e-4, (n, 2, 2)).copy(),
    )


def test_only_free_wall_ends_become_point_identities():
    ids, xy = wall_end_points(_table())
    got = {int(i): tuple(np.round(p, 3)) for i, p in zip(ids, xy, strict=True)}
    # the door jambs (0, 4) and (0, 5), the open ends (6, 0) and (0, 8); the corner at the
    # origin is a joint of two walls (and a listed spike)
    assert got == {
        WALL_END_ID_BASE + 2 * 0 + 1: (6.0, 0.0),
        WALL_END_ID_BASE + 2 * 1 + 1: (0.0, 4.0),
        WALL_END_ID_BASE + 2 * 2 + 0: (0.0, 5.0),
        WALL_END_ID_BASE + 2 * 2 + 1: (0.0, 8.0),
    }


def test_a_spike_at_a_door_jamb_is_scored_as_that_jamb_from_any_pose():
    table = _table()
    jamb = np.array([0.0, 4.0])
    out = []
    for pose in (Pose2(3.0, 2.0, 0.3), Pose2(2.0, 6.0, -2.0)):
        rel = pose.inverse().transform_points(np.array([jamb, [0.02, 0.01], [3.0, 3.0]]))
        out.append(point_truth_ids(pose, _spikes(rel), table).tolist())
    jamb_id = WALL_END_ID_BASE + 2 * 1 + 1
    # the jamb, the listed corner spike, and a spurious point in free space
    assert out == [[jamb_id, 13, -1], [jamb_id, 13, -1]]
