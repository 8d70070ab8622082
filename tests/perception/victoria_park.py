"""Victoria Park (ACFR) raw laser and dead-reckoning readers for lidar tests and benchmarks.

``LASER.txt``: 361 beams at 0.5 degrees, beam k at ``k * 0.5 deg - 90 deg`` in the vehicle
frame, 81.91 m = no return. ``DRS.txt``: ``time speed steering`` at 40 Hz; the kinematic
model of the data README tracks the laser's position, so the robot frame here *is* the
laser frame (identity mount).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.config import LidarConfig, MeanShiftConfig, RansacConfig, SpikeConfig
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray
from semslam.logs.victoria_park import VP_A, VP_B, VP_H, VP_L

ZIP_NAME = "victoria_park_ascii.zip"
BEAMS = 361
#: vehicle geometry: laser offsets a, b (from the rear axle), encoder offset H, wheel
#: base L (m), as the loader's kinematic model has them
A, B, H, L = VP_A, VP_B, VP_H, VP_L

#: extractor options for a 80 m outdoor lidar among tree trunks (few walls, cm noise)
VICTORIA_PARK_CONFIG = LidarConfig(
    range_sigma=0.03,
    ransac=RansacConfig(distance=0.1, max_gap=1.0, min_length=2.0),
    mean_shift=MeanShiftConfig(
        bandwidth=1.0,
        max_residual=0.05,
        min_points=3,
        min_radius=0.05,
        max_radius=1.0,
        min_arc_fraction=0.3,
    ),
    spikes=SpikeConfig(min_jump=1.0),
)


@dataclass(frozen=True)
class VictoriaPark:
    times: FloatArray  # (N,) seconds
    ranges: FloatArray  # (N, 361) metres
    drs: FloatArray  # (M, 3) time, speed, steering

    def scan(self, i: int) -> LidarScan:
        return LidarScan(
            round(float(self.times[i]) * 1e9),
            -math.pi / 2,
            math.radians(0.5),
            self.ranges[i],
            1.0,  # closer returns are the vehicle itself
            81.0,  # 81.91 m means no return
        )

    def motion(self, i: int, j: int) -> Pose2:
        """Dead-reckoned ``pose_i_from_pose_j`` of the laser between scans ``i`` and ``j``."""
        t0, t1 = float(self.times[i]), float(self.times[j])
        d = self.drs
        k0 = max(int(np.searchsorted(d[:, 0], t0)) - 1, 0)
        x = y = phi = 0.0
        t = t0
        k = k0
        while t < t1 and k < d.shape[0]:
            t_next = min(float(d[k + 1, 0]) if k + 1 < d.shape[0] else t1, t1)
            dt = t_next - t
            if dt > 0:
                ve, steer = float(d[k, 1]), float(d[k, 2])
                v = ve / (1.0 - math.tan(steer) * H / L)
                w = v / L * math.tan(steer)
                x += dt * (v * math.cos(phi) - w * (A * math.sin(phi) + B * math.cos(phi)))
                y += dt * (v * math.sin(phi) + w * (A * math.cos(phi) - B * math.sin(phi)))
                phi += dt * w
            t = t_next
            k += 1
        return Pose2(x, y, phi)


def load_victoria_park(folder: Path, max_scans: int | None = None) -> VictoriaPark:
    """Read the first ``max_scans`` laser scans (all when None) and the dead reckoning."""
    with zipfile.ZipFile(folder / ZIP_NAME) as z:
        with z.open("LASER.txt") as f:
            raw = f.read(-1 if max_scans is None else max_scans * 362 * 8 + 4096).decode()
        tokens = raw.split()
        n = len(tokens) // (BEAMS + 1)
        if max_scans is not None:
            n = min(n, max_scans)
        if max_scans is not None and len(tokens) > n * (BEAMS + 1):
            tokens = tokens[: n * (BEAMS + 1)]
        laser = np.array(tokens[: n * (BEAMS + 1)], dtype=np.float64).reshape(n, BEAMS + 1)
        drs = np.array(z.read("DRS.txt").decode().split(), dtype=np.float64).reshape(-1, 3)
    return VictoriaPark(laser[:, 0], laser[:, 1:], drs)


@dataclass(frozen=True)
class RedetectionStats:
    scans: int
    trees_per_scan: float
    #: fraction of the trees of scan i found within 1 m of their dead-reckoned position in i + 1
    redetected_dead_reckoning: float
    #: the same with no motion model (nearest neighbour within 1 m)
    redetected_nearest: float
    median_radius: float


def redetection(vp: VictoriaPark, first: int, last: int, config: LidarConfig) -> RedetectionStats:
    """Cylinders per scan over ``[first, last)`` and how many reappear in the next scan."""
    from perception.lidar import extract_landmarks  # the code under test, imported late

    trees: list[FloatArray] = []
    radii: list[float] = []
    for i in range(first, last):
        p = extract_landmarks(vp.scan(i), config).points
        cyl = p.kind == 0
        trees.append(p.xy()[cyl])
        radii += p.radius[cyl].tolist()
    dr: list[bool] = []
    nn: list[bool] = []
    for k in range(len(trees) - 1):
        a, b = trees[k], trees[k + 1]
        if a.shape[0] == 0:
            continue
        predicted = vp.motion(first + k, first + k + 1).inverse().transform_points(a)
        for pts, out in ((predicted, dr), (a, nn)):
            if b.shape[0] == 0:
                out += [False] * a.shape[0]
                continue
            d = np.linalg.norm(pts[:, None, :] - b[None, :, :], axis=2)
            out += (d.min(axis=1) < 1.0).tolist()
    return RedetectionStats(
        scans=last - first,
        trees_per_scan=float(np.mean([t.shape[0] for t in trees])),
        redetected_dead_reckoning=float(np.mean(dr)) if dr else 0.0,
        redetected_nearest=float(np.mean(nn)) if nn else 0.0,
        median_radius=float(np.median(radii)) if radii else 0.0,
    )
