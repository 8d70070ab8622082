"""Real data: the cylinder extractor finds Victoria Park's tree trunks, scan after scan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.lidar import extract_landmarks, match_scans
from semslam.core.observations import LandmarkKind
from tests.conftest import shared_data
from tests.perception.victoria_park import VICTORIA_PARK_CONFIG, load_victoria_park, redetection

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def victoria_park():  # type: ignore[no-untyped-def]
    folder = shared_data("victoria_park")
    return load_victoria_park(folder, max_scans=1000)


def test_trees_are_found_in_most_scans_and_reappear_in_the_next(victoria_park) -> None:  # type: ignore[no-untyped-def]
    """Over 600 scans (~2 minutes of driving): several trunks per scan, most seen again."""
    stats = redetection(victoria_park, 200, 800, VICTORIA_PARK_CONFIG)
    assert stats.trees_per_scan >= 2.0
    # trunk-sized: the median radius is 5..50 cm
    assert 0.05 <= stats.median_radius <= 0.5
    # with dead reckoning, most trees of one scan are found within 1 m in the next
    assert stats.redetected_dead_reckoning >= 0.6
    assert stats.redetected_dead_reckoning > stats.redetected_nearest - 0.05


def test_every_scan_gives_valid_observations(victoria_park) -> None:  # type: ignore[no-untyped-def]
    for i in range(0, 1000, 7):
        obs = extract_landmarks(victoria_park.scan(i), VICTORIA_PARK_CONFIG)
        p = obs.points
        assert np.all(np.isfinite(p.range)) and np.all(p.range >= 1.0) and np.all(p.range < 81.0)
        cyl = p.kind == int(LandmarkKind.CYLINDER)
        assert np.all(p.radius[cyl] >= 0.05) and np.all(p.radius[cyl] <= 1.0)
        assert np.all(np.linalg.eigvalsh(p.covariance) > 0)
        # the laser looks forward: bearings within [-90, 90] degrees (a trunk's centre may
        # sit a little beyond the edge of the field of view, behind the arc that was seen)
        assert np.all(np.abs(p.bearing) <= math.pi / 2 + 0.1)


def test_icp_on_consecutive_scans_agrees_with_dead_reckoning(victoria_park) -> None:  # type: ignore[no-untyped-def]
    """Sparse tree scans: matches that converge stay within 0.5 m / 5 deg of dead reckoning.

    Most pairs give ICP no line-like neighbourhoods and it refuses them (7 of these 80
    converge with the robust matcher of 17 Dec, all of them agreeing)."""
    agree = converged = 0
    for i in range(300, 700, 5):
        guess = victoria_park.motion(i, i + 1)
        m = match_scans(
            victoria_park.scan(i), victoria_park.scan(i + 1), guess, VICTORIA_PARK_CONFIG
        )
        if not m.converged:
            continue
        converged += 1
        d = guess.inverse() @ m.a_from_b
        agree += math.hypot(d.x, d.y) < 0.5 and abs(d.theta) < math.radians(5)
    assert converged >= 5
    assert agree / converged >= 0.8
