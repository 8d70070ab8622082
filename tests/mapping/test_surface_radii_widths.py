"""Spikes that measure their trunk's radius from their width (``SpikeConfig.width_radius``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.config import BackendConfig
from mapping.graph.isam2 import Isam2Backend
from mapping.models import SurfaceRadii
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

CYL, SPIKE = int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)
DEPTH = math.pi / 4  # perception.lidar.spikes.SURFACE_DEPTH


def test_spikes_centred_by_the_extractor_are_not_lengthened_again() -> None:
    radii = SurfaceRadii(0.05)
    # spikes without a width radius (the default extractor): the prior, then the mean
    # radius of three cylinder sightings
    assert radii.centre_ranges([4], [SPIKE], [10.0], [0.0]) == pytest.approx([10.05])
    radii.record([4, 4, 4], [CYL, CYL, CYL], [0.3, 0.3, 0.3])
    assert radii.radius(4) == pytest.approx(0.3)
    # a spike with its own radius is at its trunk's centre: nothing is lengthened from
    # then on, for any landmark (the association predicts by the same radii)
    out = radii.centre_ranges([1, 4, -1], [SPIKE, SPIKE, SPIKE], [10.2, 9.0, 3.0], [0.2, 0.0, 0.3])
    assert out == pytest.approx([10.2, 9.0, 3.0])
    assert radii.radius(4) == 0.0 and radii.radius(1) == 0.0
    assert radii.radii([1, 4]).tolist() == [0.0, 0.0]


@pytest.mark.parametrize("widths", [False, True])
def test_a_trunk_seen_only_as_spikes_is_mapped_at_its_centre(widths: bool) -> None:
    # a 0.3 m trunk at (15, 8) seen by spikes as the robot drives past: one beam's hit on
    # its chord is short of the centre by up to the radius. With widths, the extractor
    # reports each spike with a coarse radius from its width, moved by pi/4 of it (the mean
    # depth over the chord) towards the centre; without, the pole prior (0.05 m) leaves the
    # landmark short along the rays
    rng = np.random.default_rng(3)
    tree, radius = np.array([15.0, 8.0]), 0.3
    odo_cov = np.diag([1e-6, 1e-6, 1e-7])
    backend = Isam2Backend(BackendConfig())
    for k in range(12):
        step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(1.0, 0, 0), odo_cov)
        backend.add_pose(k * 10**9, step)
        d = tree - np.array([1.0 * k, 0.0])
        u = rng.uniform(-1.0, 1.0)
        short = radius * math.sqrt(1.0 - u * u)  # one beam's depth below the centre
        est = radius * rng.uniform(0.6, 1.4) if widths else 0.0
        obs = PointObservations(
            np.array([SPIKE]),
            np.array([np.hypot(*d) - short + DEPTH * est]),
            np.array([math.atan2(d[1], d[0])]),
            np.array([est]),
            np.diag([0.07**2, 0.01**2])[None],
        )
        backend.add_point_sightings(k, [7], obs)
        backend.update()
    backend.finish()
    off = float(np.linalg.norm(backend.estimate().landmarks.state[0] - tree))
    # 0.02 m with the widths, 0.20 m without
    if widths:
        assert off < 0.06
    else:
        assert off > 0.15
