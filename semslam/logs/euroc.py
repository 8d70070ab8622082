"""EuRoC MAV camera folders: ``cam0``/``cam1`` images with their ``sensor.yaml``.

Images become camera streams (timestamps from the file names, in ns); intrinsics,
radial-tangential distortion and ``T_BS`` (body from sensor) come from ``sensor.yaml``.
The per-frame ground truth (``frames_groundtruth.csv``, when present) becomes the
position reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from semslam.core.records import CameraModel, CameraStream, PositionFixes
from semslam.core.run import Run
from semslam.core.types import UInt8Array
from semslam.logs._common import LogFormatError, strictly_increasing


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    import yaml

    try:
        # OpenCV-style files start with a "%YAML:1.0" directive that PyYAML rejects
        text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("%YAML"))
        data = yaml.safe_load(text)
    except OSError as err:
        raise LogFormatError(f"{path}: cannot read ({err.strerror})") from err
    except UnicodeDecodeError as err:
        raise LogFormatError(f"{path}: not a text file ({err.reason})") from err
    except yaml.YAMLError as err:
        raise LogFormatError(f"{path}: invalid YAML ({err})") from err
    if not isinstance(data, dict):
        raise LogFormatError(f"{path}: expected a mapping")
    return data


def camera_model(path: Path) -> CameraModel:
    s = read_sensor_yaml(path)
    try:
        fu, fv, cu, cv = (float(v) for v in s["intrinsics"])
        w, h = (int(v) for v in s["resolution"])
        dist = [float(v) for v in s.get("distortion_coefficients", [0, 0, 0, 0])]
        t_bs = np.asarray(s["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        rate = float(s.get("rate_hz", 0.0))
    except (KeyError, TypeError, ValueError) as err:
        raise LogFormatError(f"{path}: missing or invalid field ({err})") from err
    if s.get("distortion_model", "radial-tangential") != "radial-tangential":
        raise LogFormatError(f"{path}: unsupported distortion_model {s.get('distortion_model')!r}")
    k = [*(dist + [0.0] * 5)[:4], 0.0]
    return CameraModel(w, h, fu, fv, cu, cv, np.asarray(k), t_bs, rate)


def _reader(path: Path) -> UInt8Array:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LogFormatError(f"{path}: not a readable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.asarray(img, dtype=np.uint8)


def load_euroc(path: str | Path) -> Run:
    root = Path(path)
    if not root.is_dir():
        raise LogFormatError(f"{root}: not a EuRoC folder")
    cams: dict[str, CameraStream] = {}
    for cam_dir in sorted(root.glob("cam*")):
        yaml_path = cam_dir / "sensor.yaml"
        if not yaml_path.is_file():
            raise LogFormatError(f"{yaml_path}: missing")
        files = sorted((cam_dir / "data").glob("*.png"))
        if not files:
            raise LogFormatError(f"{cam_dir / 'data'}: no images")
        try:
            stamps = np.array([int(f.stem) for f in files], dtype=np.int64)
        except ValueError as err:
            raise LogFormatError(
                f"{cam_dir / 'data'}: image names must be nanosecond stamps ({err})"
            ) from err
        keep = strictly_increasing(stamps, str(cam_dir))
        cams[cam_dir.name] = CameraStream(
            cam_dir.name,
            camera_model(yaml_path),
            stamps[keep],
            tuple(files[i] for i in keep.tolist()),
            _reader,
        )
    if not cams:
        raise LogFormatError(f"{root}: no cam* folders")
    reference = None
    gt = root / "frames_groundtruth.csv"
    if gt.is_file():
        reference = _frames_truth(gt)
    return Run(
        platform="aerial",
        robot="euroc-mav",
        cameras=cams,
        reference=reference,
        info={"source": str(root), "format": "euroc"},
    )


def _frames_truth(path: Path) -> PositionFixes | None:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise LogFormatError(f"{path}: cannot read as text ({err})") from err
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    header = lines[0].split(",") if lines and not lines[0][0].isdigit() else None
    rows = [ln.split(",") for ln in (lines[1:] if header else lines)]
    cx, cy = (
        (header.index("body_tx"), header.index("body_ty"))
        if header and "body_tx" in header
        else (1, 2)
    )
    try:
        t = np.array([int(r[0]) for r in rows], dtype=np.int64)
        xy = np.array([[float(r[cx]), float(r[cy])] for r in rows])
    except (ValueError, IndexError) as err:
        raise LogFormatError(f"{path}: malformed row ({err})") from err
    keep = strictly_increasing(t, str(path))
    return PositionFixes(t[keep], xy[keep])
