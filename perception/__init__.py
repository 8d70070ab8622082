"""perception: the front-ends. Scans and frames in, core observation records out.

- ``perception.lidar``: walls (RANSAC lines), cylinders (mean-shift + circle fit),
  spikes, scan matching.
- ``perception.camera``: ORB features, visual landmarks, loop-closure candidates.
"""

from perception.config import CameraConfig, LidarConfig, PerceptionConfig
from perception.errors import PerceptionError

__all__ = ["CameraConfig", "LidarConfig", "PerceptionConfig", "PerceptionError"]
