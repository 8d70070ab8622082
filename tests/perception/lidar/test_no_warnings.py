"""The extractors give their observations without floating-point warnings.

Values that are dropped anyway (a silhouette side that bounds nothing, a fit that did not
converge) must not be computed into ``inf - inf`` and warn (seen once as "invalid value
encountered in add" from the cylinder extractor during a localize run).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from perception.lidar import extract_landmarks
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2
from tests.perception.scenes import Scene, random_pose, random_scene, simulate_scan


def _quiet_extract(scan):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        return extract_landmarks(scan)


def test_random_scenes_raise_no_runtime_warning() -> None:
    for seed in range(4):
        rng = np.random.default_rng(3000 + seed)
        scene, _ = random_scene(rng)
        for k in range(3):
            scan, _ = simulate_scan(scene, random_pose(scene, rng, clearance=1.0), rng, stamp=k)
            _quiet_extract(scan)


def test_cylinder_with_occluded_silhouette_sides_raises_no_runtime_warning() -> None:
    """A trunk whose both silhouette neighbours are closer poles (they say nothing about its
    radius) and one at the edge of the range (nothing beyond it says nothing either)."""
    poles = [(2.0 * math.cos(a), 2.0 * math.sin(a), 0.06) for a in (0.09, -0.09)]
    circles = np.array([(4.0, 0.0, 0.25), (5.5, 2.5, 0.3), *poles])
    scene = Scene(walls=np.zeros((0, 2, 2)), circles=circles)
    found = 0
    for k in range(6):
        rng = np.random.default_rng(k)
        scan, _ = simulate_scan(scene, Pose2(-0.1, 0.0, 0.0), rng, stamp=k)
        obs = _quiet_extract(scan)
        cyl = obs.points.kind == int(LandmarkKind.CYLINDER)
        assert np.all(np.isfinite(obs.points.covariance))
        found += int(cyl.sum())
    assert found >= 1
