"""The ACFR Victoria Park raw ASCII release (Guivant & Nebot): laser, dead reckoning, GPS.

- ``LASER.txt``: time + 361 ranges (0.5 degree steps from the vehicle's right, 80 m SICK);
  81.91 m means no return.
- ``DRS.txt``: time, rear-left wheel speed (m/s), steering angle (rad) at 40 Hz, integrated
  with ACFR's kinematic model of the laser position (constants below; data README).
- ``GPS.txt``: time, local north (m), local east (m): the position reference, with gaps.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np

from semslam.core.records import LidarScans, LidarSpec, PositionFixes, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray
from semslam.logs._common import LogFormatError, seconds_to_ns, strictly_increasing

#: wheel base L (m) and the encoder's lateral offset H from the centre line (m)
VP_L, VP_H = 2.83, 0.76
#: the laser, in the rear axle's frame (m): ahead (a) and left (b) of the axle's centre.
#: ACFR gives the laser 0.95 m ahead of the *front* axle, so a = L + 0.95 = 3.78 m in the
#: kinematic model, which moves the laser about the rear axle (a = 0.95 m, read as from
#: the rear axle, put the laser 2.83 m too far back: in every turn it swung sideways by
#: the wrong amount). Checked on the log's first 600 scans, every tree sighting placed
#: with the dead reckoning: the nearest sighting of it from a scan 4-20 scans away is a
#: median 0.057 m off with a = 3.78 m, 0.100 m with 0.95 m (2.83 m: 0.078 over 1,500
#: scans, 4.5 m: 0.090, 3.78 m: 0.071; b = 0.5 m beats 0 and -0.5 m the same way)
VP_A, VP_B = 3.78, 0.5
NO_RETURN_M = 81.0
BEAMS = 361


def _table(z: zipfile.ZipFile, name: str, cols: int, path: Path) -> FloatArray:
    try:
        text = z.read(name)
    except KeyError:
        raise LogFormatError(f"{path}: member {name} is missing") from None
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError as err:
        raise LogFormatError(f"{path}:{name}: not numeric ({err})") from err
    if values.size % cols:
        raise LogFormatError(
            f"{path}:{name}: truncated ({values.size} numbers is not a multiple of {cols})"
        )
    table = values.reshape(-1, cols)
    if table.shape[0] == 0:
        raise LogFormatError(f"{path}:{name}: empty")
    if not np.all(np.isfinite(table)):
        row = int(np.flatnonzero(~np.all(np.isfinite(table), axis=1))[0])
        raise LogFormatError(f"{path}:{name}: NaN or inf in row {row + 1}")
    return table


def dead_reckoning(t: FloatArray, speed: FloatArray, steer: FloatArray) -> FloatArray:
    """ACFR's kinematic model of the laser position, Euler-integrated between samples."""
    n = t.shape[0]
    poses = np.zeros((n, 3))
    dt = np.diff(t)
    x = y = phi = 0.0
    for i in range(n - 1):
        tan_s = math.tan(steer[i])
        v = speed[i] / (1.0 - tan_s * VP_H / VP_L)
        c, s = math.cos(phi), math.sin(phi)
        x += dt[i] * (v * c - v / VP_L * tan_s * (VP_A * s + VP_B * c))
        y += dt[i] * (v * s + v / VP_L * tan_s * (VP_A * c - VP_B * s))
        phi += dt[i] * v / VP_L * tan_s
        poses[i + 1] = (x, y, phi)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses


def load_victoria_park(path: str | Path) -> Run:
    """Load ``victoria_park_ascii.zip`` (or a folder holding its text files)."""
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    try:
        z = zipfile.ZipFile(p) if p.is_file() else None
    except zipfile.BadZipFile as err:
        raise LogFormatError(f"{p}: not a zip file ({err})") from err
    if z is None:
        raise LogFormatError(f"{p}: expected the victoria_park_ascii.zip release")
    with z:
        laser = _table(z, "LASER.txt", BEAMS + 1, p)
        drs = _table(z, "DRS.txt", 3, p)
        gps = _table(z, "GPS.txt", 3, p)
    l_stamps = seconds_to_ns(laser[:, 0])
    keep = strictly_increasing(l_stamps, f"{p}:LASER.txt")
    ranges = laser[keep, 1:].astype(np.float32)
    ranges[ranges >= NO_RETURN_M] = np.inf
    spec = LidarSpec(-math.pi / 2, math.radians(0.5), BEAMS, 0.5, NO_RETURN_M, 4.7)
    d_keep = strictly_increasing(seconds_to_ns(drs[:, 0]), f"{p}:DRS.txt")
    drs = drs[d_keep]
    odom = Trajectory(seconds_to_ns(drs[:, 0]), dead_reckoning(drs[:, 0], drs[:, 1], drs[:, 2]))
    g_keep = strictly_increasing(seconds_to_ns(gps[:, 0]), f"{p}:GPS.txt")
    gps = gps[g_keep]
    # columns: time, north (y), east (x); plot x = east, y = north
    reference = PositionFixes(seconds_to_ns(gps[:, 0]), np.stack([gps[:, 2], gps[:, 1]], axis=1))
    return Run(
        platform="ground",
        robot="acfr-utility-vehicle",
        world="victoria_park",
        odometry=odom,
        lidar=LidarScans(spec, l_stamps[keep], ranges),
        reference=reference,
        info={"source": str(p), "format": "victoria-park", "reference": "GPS (local metres)"},
    )
