"""Spike sightings are on a trunk's surface; point landmarks are trunk centres."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import BackendConfig, GraphConfig
from mapping.graph.batch import BatchBackend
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
    assert radii.centre_ranges([3], [SPIKE], [2.0], [0.0]).tolist() == [2.0]
    out = radii.centre_ranges(
        [3, 3, 3, 5, -1, 9, 9, 9],
        [CYL, CYL, CYL, SPIKE, SPIKE, CYL, CYL, CYL],
        [4.0, 4.1, 4.0, 3.0, 1.0, 2.0, 2.0, 2.0],
        [0.2, 0.4, 0.3, 0.0, 0.0, 1.5, 1.5, 1.5],
    )
    assert out.tolist() == [4.0, 4.1, 4.0, 3.0, 1.0, 2.0, 2.0, 2.0]  # as measured
    assert radii.radius(3) == pytest.approx(0.3)
    # a 1.5 m "trunk" is a mis-fit: its spikes are left alone
    assert radii.radius(9) == 0.0
    out = radii.centre_ranges([3, 5, 9], [SPIKE, SPIKE, SPIKE], [3.7, 3.0, 1.0], [0.0, 0.0, 0.0])
    assert out == pytest.approx([4.0, 3.0, 1.0])


def test_a_radius_needs_several_cylinder_sightings() -> None:
    radii = SurfaceRadii()
    radii.centre_ranges([1, 1], [CYL, CYL], [3.0, 3.0], [0.3, 0.3])
    assert radii.radius(1) == 0.0
    radii.centre_ranges([1], [CYL], [3.0], [0.3])
    assert radii.radius(1) == pytest.approx(0.3)


@pytest.mark.parametrize("cls", [Isam2Backend, BatchBackend])
def test_graph_back_ends_put_a_trunk_seen_by_spikes_at_its_centre(cls: type) -> None:
    # a 0.3 m trunk at (4, 2): three cylinder sightings (its centre, radius 0.3), then
    # spikes (its nearest surface, 0.3 m short); odometry is exact and tight
    tree, r = np.array([4.0, 2.0]), 0.3
    odo_cov = np.diag([1e-6, 1e-6, 1e-7])
    found = []
    for correct in (False, True):
        config = BackendConfig(graph=GraphConfig(spike_surface_correction=correct))
        backend = cls(config)
        for k in range(8):
            step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(0.5, 0, 0), odo_cov)
            backend.add_pose(k * 10**9, step)
            d = tree - np.array([0.5 * k, 0.0])
            spike = k >= 3
            obs = PointObservations(
                [SPIKE if spike else CYL],
                [np.hypot(*d) - (r if spike else 0.0)],
                [np.arctan2(d[1], d[0])],
                [0.0 if spike else r],
                [np.diag([0.01**2, 0.001**2])],
            )
            backend.add_point_sightings(k, [7], obs)
            backend.update()
        backend.finish()
        found.append(np.linalg.norm(backend.estimate().landmarks.state[0] - tree))
    off, on = found
    assert on < 0.01 < 0.1 < off
