"""Victoria Park's dead reckoning: ACFR's kinematic model moves the laser, 3.78 m ahead of
the rear axle, and with that the log's trees seen from nearby scans land together."""

from __future__ import annotations

import math
import zipfile

import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception.lidar import extract_landmarks
from semslam.logs.victoria_park import VP_A, VP_B, VP_L, _table, dead_reckoning, load_victoria_park
from tests.conftest import shared_data


def test_laser_circles_the_turn_centre_at_its_offset_from_the_rear_axle() -> None:
    """Constant steering: the rear axle's centre turns about a point L / tan(steer) to
    its left, so the laser at (a, b) in the axle's frame keeps the distance
    hypot(a, L / tan(steer) - b) from it."""
    steer, speed = 0.2, 3.0
    t = np.linspace(0.0, 20.0, 20001)
    poses = dead_reckoning(t, np.full(t.shape, speed), np.full(t.shape, steer))
    radius = VP_L / math.tan(steer)
    # the laser starts at the origin facing +x: the axle's centre is (-a, -b) from it
    centre = np.array([-VP_A, radius - VP_B])
    dist = np.hypot(*(poses[:, :2] - centre).T)
    assert dist == pytest.approx(math.hypot(VP_A, radius - VP_B), rel=1e-3)
    # and the laser ahead of the front axle, as ACFR has it
    assert VP_A > VP_L


def _tree_agreement(offsets: tuple[float, ...], scans: int) -> list[float]:
    """Per laser offset ``a``: the median distance from each tree sighting of the first
    ``scans`` scans, placed with the dead reckoning of that offset, to the nearest
    sighting from a scan 4-20 scans away (within 1.5 m)."""
    import semslam.logs.victoria_park as vp

    path = shared_data("victoria_park", "victoria_park_ascii.zip")
    run = load_victoria_park(path)
    assert run.lidar is not None
    with zipfile.ZipFile(path) as z:
        drs = _table(z, "DRS.txt", 3, path)
    sightings = [(s.stamp, extract_landmarks(s).points) for s in map(run.lidar.scan, range(scans))]
    drs = drs[drs[:, 0] <= sightings[-1][0] * 1e-9 + 1.0]
    stamps = (drs[:, 0] * 1e9).astype(np.int64)
    out = []
    saved = vp.VP_A
    for a in offsets:
        try:
            vp.VP_A = a
            poses = dead_reckoning(drs[:, 0], drs[:, 1], drs[:, 2])
        finally:
            vp.VP_A = saved
        heading = np.unwrap(poses[:, 2])
        world, scan_of = [], []
        for i, (stamp, p) in enumerate(sightings):
            x, y, h = (np.interp(stamp, stamps, c) for c in (poses[:, 0], poses[:, 1], heading))
            ang = h + np.asarray(p.bearing)
            rng = np.asarray(p.range)
            world.append(np.stack([x + rng * np.cos(ang), y + rng * np.sin(ang)], 1))
            scan_of.append(np.full(rng.shape[0], i))
        xy, which = np.concatenate(world), np.concatenate(scan_of)
        near = []
        for i, nb in enumerate(cKDTree(xy).query_ball_point(xy, 1.5)):
            others = [j for j in nb if 4 <= abs(int(which[j]) - int(which[i])) <= 20]
            if others:
                near.append(float(np.min(np.hypot(*(xy[others] - xy[i]).T))))
        out.append(float(np.median(near)))
    return out


@pytest.mark.realdata
def test_trees_seen_from_nearby_scans_land_together_with_the_acfr_laser_offset() -> None:
    """First 300 scans (about 65 s of the log; the test costs about 5 s of CPU): the laser
    3.78 m ahead of the rear axle puts a tree's sightings from scans 4-20 apart nearer
    together than 0.95 m does (the front-axle figure read as from the rear axle)."""
    shipped, front_axle_read_as_rear = _tree_agreement((VP_A, 0.95), 300)
    assert shipped < 0.8 * front_axle_read_as_rear
