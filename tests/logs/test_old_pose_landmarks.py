"""A landmark created from a buffered sighting of an old keyframe (a tentative confirmed
after some scans: Victoria Park's case) is reported by ``belief()`` before the next
``update()`` with that keyframe's covariance, not the newest one's."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import BackendConfig, GraphConfig
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.models import point_from_range_bearing_jacobians
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

ODO_COV = np.diag([0.04, 0.04, 0.01])
R = np.diag([0.01, 0.001])


def sighting(rng: float, brg: float) -> PointObservations:
    return PointObservations(
        np.array([int(LandmarkKind.CYLINDER)]),
        np.array([rng]),
        np.array([brg]),
        np.zeros(1),
        R[None].copy(),
    )


@pytest.mark.parametrize("cls", [Isam2Backend, BatchBackend])
def test_a_landmark_first_seen_from_an_old_keyframe_has_that_keyframes_covariance(
    cls: type,
) -> None:
    b = cls(BackendConfig(graph=GraphConfig(batch_resolve_every=1, odometry_bias=False)))
    b.add_pose(0, None)
    b.update()
    for k in range(1, 12):
        b.add_pose(k, RelativePoseMeasurement(k - 1, k, Pose2(1.0, 0.0, 0.05), ODO_COV))
        b.update()
        b.belief()
    b.add_point_sightings(2, [7], sighting(5.0, 0.3))  # buffered: keyframe 2 of 11
    belief = b.belief()
    at = belief.landmarks.ids.tolist().index(7)
    got = belief.landmarks.covariance[at]
    b.update()
    if isinstance(b, BatchBackend):
        b.finish()
    after = b.belief().landmarks
    # seen once, the solved marginal is the inverse model through keyframe 2's marginal
    np.testing.assert_allclose(
        got, after.covariance[after.ids.tolist().index(7)], rtol=0.05, atol=1e-8
    )
    # ... far from what the newest keyframe's covariance would give
    g_pose, g_z = point_from_range_bearing_jacobians(b.poses()[2], (5.0, 0.3))
    newest = g_pose @ belief.pose_covariance @ g_pose.T + g_z @ R @ g_z.T
    assert np.trace(newest) > 2.0 * np.trace(got)
