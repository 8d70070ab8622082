"""Spike sightings are on a trunk's surface; point landmarks are trunk centres."""

from __future__ import annotations

import pytest

from mapping.models import SurfaceRadii
from semslam.core.observations import LandmarkKind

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
