"""perception: the front-ends. Scans and frames in, core observation records out.

- ``perception.lidar``: walls (RANSAC lines), cylinders (mean-shift + circle fit),
  spikes, scan matching.
- ``perception.camera``: ORB features, visual landmarks, loop-closure candidates.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from perception.config import CameraConfig, LidarConfig, PerceptionConfig
from perception.errors import PerceptionError

if TYPE_CHECKING:
    from perception.lidar import extract_landmarks, match_scans

__all__ = [
    "CameraConfig",
    "LidarConfig",
    "PerceptionConfig",
    "PerceptionError",
    "extract_landmarks",
    "match_scans",
]

# exported lazily so that ``import perception`` stays light (no scipy until first use)
_LAZY = {"extract_landmarks": "perception.lidar", "match_scans": "perception.lidar"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'perception' has no attribute {name!r}")
