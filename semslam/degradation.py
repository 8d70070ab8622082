"""What the pipeline saw go wrong in a run's sensors: counters for the map's ``stats``.

None of these stop the pipeline; they say how degraded the input was (few-beam scans,
failed scan matches, scan matches that contradict the wheels, irregular stamps, camera
frames missing or without features).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from semslam.core.mapped import release_pages
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.records import LidarScan, LidarScans
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray, IntArray

#: a scan is "few-beam" below this fraction of the run's median number of valid beams
FEW_BEAMS_FRACTION = 0.5
#: a stamp interval is anomalous when it differs from the median interval by this fraction
STAMP_TOLERANCE = 0.1
#: chi-square gate (3 dof, 99.9 %) on the difference between wheel odometry and scan match
DISAGREEMENT_GATE = 16.27
#: a camera keyframe with fewer features than this is counted as unusable
MIN_CAMERA_FEATURES = 20


#: scans per block in :func:`few_beam_scans`
FEW_BEAMS_BLOCK = 1024


def few_beam_scans(lidar: LidarScans) -> int:
    """Scans with fewer than ``FEW_BEAMS_FRACTION`` of the run's median valid beams."""
    if len(lidar) == 0:
        return 0
    r = lidar.ranges
    spec = lidar.spec
    # in blocks of scans: the whole run's masks at once (park's hour: 18,000 x 360, 6.5 MB
    # each, several alive together) came at the end of the pipeline, at its resident peak
    valid = np.empty(r.shape[0], np.int64)
    for i in range(0, r.shape[0], FEW_BEAMS_BLOCK):
        b = r[i : i + FEW_BEAMS_BLOCK]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(b) & (b >= spec.range_min) & (b < spec.range_max) & (b > 0)
        valid[i : i + FEW_BEAMS_BLOCK] = ok.sum(axis=1)
        # a mapped run's ranges (``load_run(path, stream=True)``): the block's pages go back
        release_pages(r)
    return int(np.sum(valid < FEW_BEAMS_FRACTION * np.median(valid)))


def stamp_anomalies(stamps: IntArray) -> int:
    """Intervals between consecutive stamps that are off the median interval by more than
    ``STAMP_TOLERANCE`` (jitter, dropped or duplicated samples)."""
    if stamps.shape[0] < 3:
        return 0
    dt = np.diff(stamps.astype(np.int64)).astype(np.float64)
    med = float(np.median(dt))
    return int(np.sum(np.abs(dt - med) > STAMP_TOLERANCE * med))


def missing_frames(stamps: IntArray) -> int:
    """Frames missing from a stream that should be regular: gaps of k median intervals
    count k - 1."""
    if stamps.shape[0] < 3:
        return 0
    dt = np.diff(stamps.astype(np.int64)).astype(np.float64)
    med = float(np.median(dt))
    return int(np.sum(np.maximum(np.rint(dt / med) - 1, 0)))


def _difference(odom: RelativePoseMeasurement, match: RelativePoseMeasurement) -> FloatArray:
    """``match - odom`` in the ``(x, y, theta)`` parameters both covariances are of (the
    angle wrapped)."""
    d = match.a_from_b.as_array() - odom.a_from_b.as_array()
    d[2] = (d[2] + np.pi) % (2 * np.pi) - np.pi
    return d


def disagreement(odom: RelativePoseMeasurement, match: RelativePoseMeasurement) -> float:
    """Squared Mahalanobis distance between two measurements of the same relative pose,
    under the sum of their covariances."""
    d = _difference(odom, match)
    cov = np.asarray(odom.covariance) + np.asarray(match.covariance)
    try:
        return float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return float("inf")


@dataclass
class Degradation:
    """Counters filled while the pipeline runs (the stream-level ones are computed once)."""

    scan_match_failures: int = 0
    odometry_disagreements: int = 0
    camera_keyframes_featureless: int = 0
    isolated_returns_dropped: int = 0

    def report(self, lidar: LidarScans, camera_stamps: list[IntArray]) -> dict[str, Any]:
        return {
            "scans_few_beams": few_beam_scans(lidar),
            "scan_match_failures": self.scan_match_failures,
            "odometry_disagreements": self.odometry_disagreements,
            "stamp_anomalies": stamp_anomalies(lidar.stamps)
            + sum(stamp_anomalies(s) for s in camera_stamps),
            "camera_frames_missing": sum(missing_frames(s) for s in camera_stamps),
            "camera_keyframes_featureless": self.camera_keyframes_featureless,
            "isolated_returns_dropped": self.isolated_returns_dropped,
        }


#: how much less the wheels are trusted (variance factor) once the lidar contradicts them
SLIP_INFLATION = 100.0


def fuse_slipping(
    odom: RelativePoseMeasurement, match: RelativePoseMeasurement
) -> RelativePoseMeasurement:
    """The increment when a scan match contradicts the wheels: the product of the match's
    Gaussian and the wheels' with their covariance inflated by ``SLIP_INFLATION`` (slip or
    a glitch makes them the outlier). Along a direction the match leaves undetermined (a
    corridor) the wheels still decide."""
    c_o = np.asarray(odom.covariance) * SLIP_INFLATION
    c_m = np.asarray(match.covariance)
    i_m = np.linalg.inv(c_m)
    cov = np.linalg.inv(np.linalg.inv(c_o) + i_m)
    fused = odom.a_from_b.as_array() + cov @ i_m @ _difference(odom, match)
    return RelativePoseMeasurement(
        odom.stamp_a, odom.stamp_b, Pose2.from_array(fused), 0.5 * (cov + cov.T), match.score
    )


#: a return this much (m) shorter than both its neighbours is an isolated return
ISOLATED_GAP = 0.5


def drop_isolated_returns(scan: LidarScan) -> tuple[LidarScan, int]:
    """The scan without single-beam returns much shorter than both neighbours (dust,
    rain, a spurious echo: nothing solid is one beam wide and floats in front of both
    neighbours), and how many it dropped."""
    r = np.asarray(scan.ranges, np.float64)
    ok = scan.valid()
    if r.shape[0] < 3:
        return scan, 0
    far = np.where(ok, r, np.inf)
    mid = far[1:-1]
    with np.errstate(invalid="ignore"):
        iso = ok[1:-1] & (far[:-2] - mid > ISOLATED_GAP) & (far[2:] - mid > ISOLATED_GAP)
    n = int(iso.sum())
    if n == 0:
        return scan, 0
    out = r.copy()
    out[1:-1][iso] = np.inf
    return replace(scan, ranges=out), n
