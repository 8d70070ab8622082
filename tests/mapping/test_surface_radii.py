"""Spike sightings are on a trunk's surface; point landmarks are trunk centres."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.ekf import EkfSlam
from mapping.graph.isam2 import Isam2Backend
from mapping.models import SurfaceRadii
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

CYL, SPIKE = int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)


def test_spike_ranges_are_lengthened_by_the_mean_radius_of_the_landmarks_cylinder_sightings() -> (
    None
):
    radii = SurfaceRadii()
    # landmark 3 has no cylinder sighting yet: its spike keeps its range
    out = radii.centre_ranges([3], [SPIKE], [2.0], [0.0])
    assert out.tolist() == [2.0]
    out = radii.centre_ranges(
        [3, 3, 5, -1], [CYL, CYL, SPIKE, SPIKE], [4.0, 4.1, 3.0, 1.0], [0.2, 0.4, 0.0, 0.0]
    )
    assert out.tolist() == [4.0, 4.1, 3.0, 1.0]  # cylinders as measured, 5 and -1 unknown
    assert radii.radius(3) == pytest.approx(0.3)
    out = radii.centre_ranges([3, 5], [SPIKE, SPIKE], [3.7, 3.0], [0.0, 0.0])
    assert out == pytest.approx([4.0, 3.0])


@pytest.mark.parametrize("cls", [Isam2Backend, EkfSlam])
def test_a_trunk_seen_as_cylinders_and_spikes_is_mapped_at_its_centre(cls: type) -> None:
    backend = cls(BackendConfig())
    centre, radius = np.array([5.0, 2.0]), 0.4
    odo_cov = np.diag([1e-4, 1e-4, 1e-5])
    cov = np.diag([0.01**2, 0.002**2])
    for k in range(8):
        step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(0.3, 0.0, 0.0), odo_cov)
        backend.add_pose(k * 10**9, step)
        d = centre - np.array([0.3 * k, 0.0])
        dist, bearing = float(np.hypot(*d)), float(np.arctan2(d[1], d[0]))
        kind = CYL if k % 2 == 0 else SPIKE  # the spike: the trunk's nearest surface
        rng = dist if kind == CYL else dist - radius
        obs = PointObservations(
            np.array([kind]),
            np.array([rng]),
            np.array([bearing]),
            np.array([radius if kind == CYL else 0.0]),
            cov[None],
        )
        backend.add_point_sightings(k, [7], obs)
        backend.update()
    backend.finish()
    est = backend.estimate()
    assert np.linalg.norm(est.landmarks.state[0] - centre) < 0.02
