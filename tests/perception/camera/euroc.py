"""EuRoC V1_01_easy helpers: camera models from sensor.yaml, frames by index."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from semslam.core.records import CameraModel


def camera_model(folder: Path) -> CameraModel:
    """The pinhole model of ``cam0`` / ``cam1``: ``robot_from_camera`` is T_BS (body frame)."""
    text = (folder / "sensor.yaml").read_text()
    data = yaml.safe_load(text.replace("%YAML:1.0", ""))
    fu, fv, cu, cv = data["intrinsics"]
    k1, k2, p1, p2 = data["distortion_coefficients"]
    w, h = data["resolution"]
    t_bs = np.array(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    return CameraModel(w, h, fu, fv, cu, cv, np.array([k1, k2, p1, p2, 0.0]), t_bs, data["rate_hz"])


def frame_paths(root: Path, cam: str) -> list[Path]:
    return sorted((root / cam / "data").glob("*.png"))


def read_grey(path: Path) -> NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, f"cannot read {path}"
    return np.asarray(img, np.uint8)
