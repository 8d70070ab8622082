"""Scan preparation shared by the extractors: valid beams, points, covariance helpers.

Internal module. Everything here is pure numpy over one scan; no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semslam.core.records import LidarScan
from semslam.core.types import BoolArray, FloatArray, IntArray

#: ranges at or beyond this are treated as no return whatever the scan's limits say (metres)
MAX_USABLE_RANGE = 1.0e5


@dataclass(frozen=True, slots=True)
class PreparedScan:
    """The usable part of one scan.

    ``index`` are the beam numbers of the valid returns (increasing); ``points`` are those
    returns in the robot frame; ``origin`` is the sensor centre in the robot frame.
    """

    beams: int
    angle_min: float
    angle_increment: float
    circular: bool
    valid: BoolArray
    index: IntArray
    ranges: FloatArray
    angles: FloatArray
    points: FloatArray
    origin: FloatArray
    lidar_theta: float
    #: the scan's maximum range (returns at or beyond it mean nothing was hit)
    range_max: float
    #: per beam: a positive reading at or beyond the maximum range, i.e. "nothing there"
    #: (unlike NaN, a dropout, which says nothing)
    no_return: BoolArray

    @property
    def size(self) -> int:
        return int(self.index.shape[0])


def prepare(scan: LidarScan) -> PreparedScan:
    """Valid beams of ``scan`` (finite, inside the limits, positive) and their robot-frame points."""
    r = np.asarray(scan.ranges, dtype=np.float64).reshape(-1)
    n = int(r.shape[0])
    inc = float(scan.angle_increment)
    amin = float(scan.angle_min)
    ok_geometry = math.isfinite(inc) and math.isfinite(amin)
    with np.errstate(invalid="ignore"):
        valid = (
            np.isfinite(r)
            & (r > 0.0)
            & (r >= scan.range_min)
            & (r < scan.range_max)
            & (r < MAX_USABLE_RANGE)
        )
        no_return = (r > 0.0) & ((r >= scan.range_max) | (r >= MAX_USABLE_RANGE))
    if not ok_geometry:
        valid = np.zeros(n, dtype=bool)
    index = valid.nonzero()[0]
    ranges = r[index]
    angles = amin + inc * index.astype(np.float64) if ok_geometry else np.zeros(0)
    pose = scan.robot_from_lidar
    ca, sa = math.cos(pose.theta), math.sin(pose.theta)
    lx = ranges * np.cos(angles)
    ly = ranges * np.sin(angles)
    points = np.stack([pose.x + ca * lx - sa * ly, pose.y + sa * lx + ca * ly], axis=1)
    circular = ok_geometry and n > 2 and abs(abs(inc) * n - 2.0 * math.pi) < 0.5 * abs(inc)
    return PreparedScan(
        beams=n,
        angle_min=amin if ok_geometry else 0.0,
        angle_increment=inc if ok_geometry else 0.0,
        circular=bool(circular),
        valid=valid,
        index=index,
        ranges=ranges,
        angles=angles,
        points=points.reshape(-1, 2),
        origin=np.array([pose.x, pose.y]),
        lidar_theta=float(pose.theta),
        range_max=float(min(scan.range_max, MAX_USABLE_RANGE))
        if scan.range_max == scan.range_max
        else 0.0,
        no_return=no_return,
    )


def xy_cov_to_range_bearing(
    xy: FloatArray, cov_xy: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Range, bearing of ``(N, 2)`` points about the robot origin and their ``(N, 2, 2)`` covariance."""
    x, y = xy[:, 0], xy[:, 1]
    rng = np.hypot(x, y)
    safe = np.maximum(rng, 1e-9)
    # J = [[c, s], [-s / r, c / r]] with (c, s) the unit direction: J C J^T entry by entry
    c, s = x / safe, y / safe
    a, b, d = cov_xy[:, 0, 0], 0.5 * (cov_xy[:, 0, 1] + cov_xy[:, 1, 0]), cov_xy[:, 1, 1]
    cc, ss, cs = c * c, s * s, c * s
    out = np.empty((xy.shape[0], 2, 2))
    out[:, 0, 0] = cc * a + 2.0 * cs * b + ss * d
    out[:, 1, 1] = (ss * a - 2.0 * cs * b + cc * d) / (safe * safe)
    out[:, 0, 1] = out[:, 1, 0] = (cs * (d - a) + (cc - ss) * b) / safe
    return rng, np.arctan2(y, x), out


def beam_cov_xy(
    ranges: FloatArray,
    angles: FloatArray,
    sigma_r: float,
    sigma_b: FloatArray | float,
    lidar_theta: float,
) -> FloatArray:
    """``(N, 2, 2)`` robot-frame xy covariance of returns (range sigma, bearing sigma(s))."""
    a = angles + lidar_theta
    c, s = np.cos(a), np.sin(a)
    vr = sigma_r * sigma_r
    vb = np.asarray(sigma_b, dtype=np.float64) ** 2 * ranges * ranges
    out = np.empty((ranges.shape[0], 2, 2))
    out[:, 0, 0] = vr * c * c + vb * s * s
    out[:, 1, 1] = vr * s * s + vb * c * c
    out[:, 0, 1] = out[:, 1, 0] = (vr - vb) * c * s
    return out
