"""perception.lidar: landmarks and scan matching from 2D laser scans.

- :func:`extract_landmarks`: walls by RANSAC lines (seed 001's N, S, D, X, C algorithm with
  a total-least-squares refit), cylinders by mean-shift clustering and arc-aware circle
  fits, spikes by a noise-robust derivative detector. Robot-frame observations out.
- :func:`match_scans`: point-to-line ICP with a covariance estimate and failure detection.
- :func:`prepare_scan`: a scan's usable readings as both of them take them (a caller
  that runs both on one scan prepares it once and passes it as ``prepared``).

Functions take core records and return core observation records; they keep no state.
"""

from perception.lidar._scan import PreparedScan
from perception.lidar._scan import prepare as prepare_scan
from perception.lidar.extract import extract_landmarks
from perception.lidar.icp import match_scans

__all__ = ["PreparedScan", "extract_landmarks", "match_scans", "prepare_scan"]
