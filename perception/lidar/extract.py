"""``extract_landmarks``: walls, cylinders and spikes of one scan, in the robot frame."""

from __future__ import annotations

import math

import numpy as np

from perception.config import LidarConfig
from perception.lidar._scan import (
    PreparedScan,
    beam_cov_xy,
    prepare,
    xy_cov_to_range_bearing,
)
from perception.lidar.cylinders import CircleFits, extract_cylinders
from perception.lidar.spikes import (
    SURFACE_DEPTH,
    centre_offset_variance,
    detect_spikes,
    spike_radii,
    spike_widths,
)
from perception.lidar.walls import extract_walls
from semslam.core.observations import LandmarkKind, PointObservations, ScanObservations
from semslam.core.records import LidarScan
from semslam.core.types import BoolArray, IntArray


def scan_rng(config: LidarConfig, stamp: int) -> np.random.Generator:
    """The per-call generator: seeded from ``config.seed`` and the scan stamp (reproducible)."""
    return np.random.default_rng(
        np.random.SeedSequence([int(config.seed) % 2**63, int(stamp) % 2**63])
    )


def extract_landmarks(
    scan: LidarScan, config: LidarConfig | None = None, prepared: PreparedScan | None = None
) -> ScanObservations:
    """Walls (RANSAC lines), cylinders (mean-shift + circle fit) and spikes of ``scan``.

    Every observation is in the robot frame (``scan.robot_from_lidar`` applied): points are
    range/bearing about the robot origin with a ``(range, bearing)`` covariance, lines are
    Hesse ``(rho >= 0, alpha)`` with endpoints and a ``(rho, alpha)`` covariance. Pure:
    the same scan and config give identical output. Unusable readings (NaN, inf, zero,
    negative, out of limits) are ignored; an empty scan gives empty observations.
    ``prepared`` is ``prepare_scan(scan)`` when the caller has it already (the pipeline
    prepares each keyframe's scan once for the extractors and the scan matcher).
    """
    cfg = config if config is not None else LidarConfig()
    prep = prepared if prepared is not None else prepare(scan)
    sigma = float(cfg.range_sigma)
    lines, on_wall = extract_walls(prep, cfg.ransac, sigma, scan_rng(cfg, scan.stamp))
    rest = np.flatnonzero(~on_wall)
    circles = extract_cylinders(prep, rest, cfg.mean_shift, sigma)
    spikes = _spikes_outside(prep, cfg, on_wall, circles)
    points = _point_observations(prep, circles, spikes, sigma, cfg.spikes.width_radius)
    return ScanObservations(stamp=int(scan.stamp), points=points, lines=lines)


def _spikes_outside(
    prep: PreparedScan, cfg: LidarConfig, on_wall: BoolArray, circles: CircleFits
) -> list[IntArray]:
    spikes = detect_spikes(prep, cfg.spikes)
    if not spikes:
        return spikes
    taken = on_wall.copy()
    for members in circles.members:
        taken[members] = True
    taken_list: list[bool] = taken.tolist()
    return [s for s in spikes if not any(taken_list[i] for i in s.tolist())]


def _point_observations(
    prep: PreparedScan,
    circles: CircleFits,
    spikes: list[IntArray],
    sigma: float,
    width_radius: bool = False,
) -> PointObservations:
    n_c, n_s = len(circles), len(spikes)
    if n_c + n_s == 0:
        return PointObservations.empty()
    xy = np.empty((n_c + n_s, 2))
    cov = np.empty((n_c + n_s, 2, 2))
    xy[:n_c] = circles.centres
    cov[:n_c] = circles.covariance
    if n_s:
        inc = abs(prep.angle_increment)
        sizes = np.array([m.shape[0] for m in spikes])
        starts = np.zeros(n_s, dtype=np.int64)
        np.cumsum(sizes[:-1], out=starts[1:])
        flat = np.concatenate(spikes)
        rr = np.add.reduceat(prep.ranges[flat], starts) / sizes
        aa = np.add.reduceat(prep.angles[flat], starts) / sizes
        xy[n_c:] = np.add.reduceat(prep.points[flat], starts, axis=0) / sizes[:, None]
        # the pole is somewhere within the beams it returned: uniform over their width
        sigma_b = np.maximum(inc * sizes / math.sqrt(12.0), 1e-4)
        cov[n_c:] = beam_cov_xy(rr, aa, sigma, sigma_b, prep.lidar_theta)
    radius = np.zeros(n_c + n_s)
    radius[:n_c] = circles.radii
    if n_s and width_radius:
        # the trunk's radius from the spike's width, and the spike moved along its beam to
        # the trunk's centre, with the spread of that offset (perception.lidar.spikes)
        widths = spike_widths(prep, spikes)
        radius[n_c:] = spike_radii(rr, widths, inc)
        beam = np.stack([np.cos(aa + prep.lidar_theta), np.sin(aa + prep.lidar_theta)], axis=1)
        xy[n_c:] += (SURFACE_DEPTH * radius[n_c:])[:, None] * beam
        cov[n_c:] += centre_offset_variance(rr, radius[n_c:], widths, inc)[:, None, None] * (
            beam[:, :, None] * beam[:, None, :]
        )
    rng, bearing, cov_rb = xy_cov_to_range_bearing(xy, cov)
    kind = np.full(n_c + n_s, int(LandmarkKind.SPIKE), np.int8)
    kind[:n_c] = int(LandmarkKind.CYLINDER)
    return PointObservations.trusted(kind, rng, bearing, radius, cov_rb)
