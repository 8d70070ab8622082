"""CARMEN text logs: FLASER / ROBOTLASER1 scans with their pose fields, ODOM, PARAM.

Odometry comes from the odometry pose fields of the laser lines (ODOM lines only when the
laser lines have none), so a log whose odometry fields were perturbed is processed as a
raw log. The (possibly corrected) ``x y theta`` of the laser lines become the position
reference.
"""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np

from semslam.core.records import LidarScans, LidarSpec, PositionFixes, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.logs._common import LogFormatError, seconds_to_ns, strictly_increasing


def _open_text(p: Path) -> list[str]:
    try:
        raw = p.read_bytes()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
    except OSError as err:
        raise LogFormatError(f"{p}: cannot read ({err})") from err
    except EOFError as err:
        raise LogFormatError(f"{p}: truncated gzip file") from err
    return raw.decode("latin-1").splitlines()


def load_carmen(path: str | Path, max_range: float | None = None) -> Run:
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    params: dict[str, str] = {}
    scans: list[np.ndarray] = []
    stamps: list[float] = []
    poses: list[tuple[float, float, float]] = []
    odoms: list[tuple[float, float, float]] = []
    geometry: tuple[float, float] | None = None
    odom_lines: list[tuple[float, float, float, float]] = []
    for number, line in enumerate(_open_text(p), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        try:
            if tag == "PARAM" and len(parts) >= 3:
                params[parts[1]] = parts[2]
            elif tag == "FLASER":
                n = int(parts[1])
                vals = [float(v) for v in parts[2 : 2 + n + 7]]
                if len(vals) < n + 7:
                    raise LogFormatError(f"{p}:{number}: truncated FLASER line")
                ranges = np.array(vals[:n])
                geom = (
                    -math.pi / 2,
                    math.pi / n if n in (180, 360) else math.radians(180.0 / max(n - 1, 1)),
                )
                x, y, th, ox, oy, oth, t = vals[n : n + 7]
                _check_geometry(p, number, geometry, geom, len(scans))
                geometry = geom
                scans.append(ranges)
                poses.append((x, y, th))
                odoms.append((ox, oy, oth))
                stamps.append(t)
            elif tag == "ROBOTLASER1":
                start, fov, res = float(parts[2]), float(parts[3]), float(parts[4])
                n = int(parts[8])
                ranges = np.array([float(v) for v in parts[9 : 9 + n]])
                k = 9 + n
                n_rem = int(parts[k])
                k += 1 + n_rem
                lx, ly, lth, rx, ry, rth = (float(v) for v in parts[k : k + 6])
                t = float(parts[k + 11])
                del fov, lx, ly, lth
                geom = (start, res)
                _check_geometry(p, number, geometry, geom, len(scans))
                geometry = geom
                scans.append(ranges)
                poses.append((rx, ry, rth))
                odoms.append((rx, ry, rth))
                stamps.append(t)
            elif tag == "ODOM":
                odom_lines.append(tuple(float(v) for v in (parts[1], parts[2], parts[3], parts[7])))  # type: ignore[arg-type]
        except (ValueError, IndexError) as err:
            raise LogFormatError(f"{p}:{number}: malformed {tag} line ({err})") from err
    if not scans or geometry is None:
        raise LogFormatError(f"{p}: no FLASER or ROBOTLASER1 lines")
    beams = {s.shape[0] for s in scans}
    if len(beams) != 1:
        raise LogFormatError(f"{p}: scans have different beam counts {sorted(beams)}")
    t_ns = seconds_to_ns(np.array(stamps))
    keep = strictly_increasing(t_ns, f"{p} laser")
    ranges = np.stack(scans)[keep]
    rmax = max_range or float(params.get("robot_front_laser_max", 80.0))
    if not np.all(np.isfinite(ranges)):
        raise LogFormatError(f"{p}: NaN or inf in laser ranges")
    ranges = ranges.astype(np.float32)
    ranges[ranges >= min(rmax, 80.0)] = np.inf
    offset = float(params.get("robot_frontlaser_offset", 0.0))
    spec = LidarSpec(
        geometry[0],
        geometry[1],
        int(ranges.shape[1]),
        0.01,
        min(rmax, 80.0),
        _rate(t_ns[keep]),
        Pose2(offset, 0.0, 0.0),
    )
    odom = Trajectory(t_ns[keep], np.array(odoms)[keep])
    ref = np.array(poses)[keep]
    return Run(
        platform="ground",
        robot=str(params.get("robot_name", "carmen-robot")),
        odometry=odom,
        lidar=LidarScans(spec, t_ns[keep], ranges),
        reference=PositionFixes(t_ns[keep], ref[:, :2]),
        info={
            "source": str(p),
            "format": "carmen",
            "reference": "laser-line poses (x y theta)",
            "reference_headings": ref[:, 2].tolist() if ref.shape[0] < 20000 else [],
        },
    )


def _check_geometry(
    p: Path, number: int, old: tuple[float, float] | None, new: tuple[float, float], n: int
) -> None:
    if old is not None and (abs(old[0] - new[0]) > 1e-9 or abs(old[1] - new[1]) > 1e-9):
        raise LogFormatError(f"{p}:{number}: laser geometry changes within the log")


def _rate(stamps: np.ndarray) -> float:
    if stamps.size < 2:
        return 0.0
    return float((stamps.size - 1) / ((stamps[-1] - stamps[0]) / 1e9))
