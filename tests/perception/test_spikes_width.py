"""A spike's trunk radius from its width in beams (``SpikeConfig.width_radius``)."""

from __future__ import annotations

import math

import numpy as np

from perception.config import LidarConfig, SpikeConfig
from perception.lidar import extract_landmarks
from perception.lidar.spikes import SURFACE_DEPTH, spike_radii
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2
from tests.perception.scenes import Lidar, Scene, simulate_scan

#: a SICK as on Victoria Park's vehicle: 361 beams of 0.5 degrees over the front, 80 m
SICK = Lidar(
    beams=361,
    angle_min=-math.pi / 2,
    angle_increment=math.radians(0.5),
    range_max=80.0,
    noise=0.01,
    dropout=0.0,
)
BACKGROUND = np.array([[[70.0, -60.0], [70.0, 60.0]]])
WIDTH = LidarConfig(spikes=SpikeConfig(width_radius=True))


def _spikes_of_trunk(
    radius: float, distances: np.ndarray, rng: np.random.Generator, config: LidarConfig
) -> tuple[list[float], list[float], list[float], list[float]]:
    """Spikes of one trunk of ``radius`` seen from ``distances`` (m, under 65) at random
    bearings and beam phases, a wall 70 m ahead behind it: their radii, ranges, range
    variances and the centre's distances."""
    radii, ranges, variances, centres = [], [], [], []
    for d in distances.tolist():
        bearing = rng.uniform(-0.3, 0.3)
        c = np.array([d * math.cos(bearing), d * math.sin(bearing)])
        # a far wall behind, seen on both sides of the trunk
        scene = Scene(walls=BACKGROUND, circles=np.array([[c[0], c[1], radius]]))
        scan, _ = simulate_scan(scene, Pose2(), rng, SICK, robot_from_lidar=Pose2())
        pts = extract_landmarks(scan, config).points
        for k in np.flatnonzero(pts.kind == int(LandmarkKind.SPIKE)).tolist():
            radii.append(float(pts.radius[k]))
            ranges.append(float(pts.range[k]))
            variances.append(float(pts.covariance[k, 0, 0]))
            centres.append(d)
    return radii, ranges, variances, centres


def test_a_spikes_width_measures_its_trunks_radius_and_places_it_at_the_centre() -> None:
    rng = np.random.default_rng(5)
    for radius in (0.12, 0.25, 0.4):
        # far enough that the trunk spans at most 4 beams (a spike, not a cylinder fit),
        # near enough that it spans 1.5 (a trunk narrower than a beam is seen by one beam
        # or none, and its width says only that it is under two beams wide)
        near = radius / math.sin(2.0 * math.radians(0.5)) * 1.1
        far = min(2.0 * radius / (1.5 * math.radians(0.5)), 60.0)
        radii, ranges, variances, centres = _spikes_of_trunk(
            radius, rng.uniform(near, far, 150), rng, WIDTH
        )
        assert len(radii) >= 120
        # one spike's estimate is coarse, their mean is the radius (beam phase uniform)
        assert abs(float(np.mean(radii)) - radius) < 0.1 * radius, (radius, np.mean(radii))
        # each spike's range reaches the centre without bias, within the spread its
        # covariance reports
        resid = np.asarray(centres) - np.asarray(ranges)
        assert abs(float(np.mean(resid))) < 0.06 * radius + 0.005, (radius, np.mean(resid))
        spread = float(np.var(resid)) / float(np.mean(variances))
        assert 0.5 < spread < 1.7, (radius, spread)
        # as the plain extractor reports them, the same spikes are short of the centre by
        # most of the radius (the pole prior, 0.05 m, lengthens them by little)
        plain, plain_ranges, _, plain_centres = _spikes_of_trunk(
            radius, rng.uniform(near, far, 40), rng, LidarConfig()
        )
        short = np.asarray(plain_centres) - np.asarray(plain_ranges)
        assert float(np.mean(short)) - 0.05 > 0.3 * radius and not any(plain)


def test_the_radius_inverts_the_chord_the_spike_spans() -> None:
    inc = math.radians(0.5)
    rng, width = np.array([10.0, 20.0, 20.0]), np.array([2, 2, 4])
    r = spike_radii(rng, width, inc)
    assert r[0] < r[1] < r[2]
    # a trunk of radius R whose centre is SURFACE_DEPTH R beyond the spike's range
    # subtends the spike's width: R = d sin(w inc / 2)
    assert np.allclose(r, (rng + SURFACE_DEPTH * r) * np.sin(width * inc / 2))
