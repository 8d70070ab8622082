"""Camera models used by the camera tests."""

from __future__ import annotations

import numpy as np

from semslam.core.records import CameraModel

#: rotation taking OpenCV camera axes (x right, y down, z forward) to robot axes (x fwd, y left, z up)
ROBOT_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def forward_camera(
    width: int = 320, height: int = 240, hfov_deg: float = 70.0, height_m: float = 0.3
) -> CameraModel:
    """A forward-looking camera ``height_m`` above the robot origin (on the ground)."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    m = np.eye(4)
    m[:3, :3] = ROBOT_FROM_OPTICAL
    m[:3, 3] = [0.1, 0.0, height_m]
    return CameraModel(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, np.zeros(5), m, 10.0)


def downward_camera(width: int = 640, height: int = 480, hfov_deg: float = 60.0) -> CameraModel:
    """A nadir camera: optical axis along robot -z, image top towards robot +x."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    m = np.eye(4)
    # camera x (right) = robot -y, camera y (down) = robot -x, camera z = robot -z
    m[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return CameraModel(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, np.zeros(5), m, 10.0)
