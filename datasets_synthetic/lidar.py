"""2D lidar: exact vectorised ray casting against walls, cylinders and poles, then noise.

Only surfaces taller than the lidar's mounting height are seen. Water and open ground
give no return. ``cast_rays`` returns exact ranges and the index of the surface hit;
:class:`LidarSimulator` adds range noise, quantisation, dropouts (more at grazing
incidence) and stores no-return beams as ``inf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.world import World
from semslam.core.records import LidarSpec
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray, IntArray


def cast_rays(
    origin: FloatArray,
    angles: FloatArray,
    walls: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    max_range: float,
) -> tuple[FloatArray, IntArray, FloatArray]:
    """Exact first hits of rays from ``origin`` along world ``angles``.

    Returns ``(ranges, index, cos_incidence)``: ``index`` counts walls first
    (``0..W-1``), then circles (``W..W+C-1``); ``-1`` and ``inf`` where nothing is hit
    within ``max_range``.
    """
    px, py = float(origin[0]), float(origin[1])
    dx, dy = np.cos(angles), np.sin(angles)
    B = angles.shape[0]
    best = np.full(B, np.inf)
    idx = np.full(B, -1, dtype=np.int64)
    cosi = np.ones(B)
    W = walls.shape[0]
    if W:
        ax, ay = walls[:, 0] - px, walls[:, 1] - py
        ex, ey = walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]
        den = dx[:, None] * ey[None, :] - dy[:, None] * ex[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ax[None, :] * ey[None, :] - ay[None, :] * ex[None, :]) / den
            s = (ax[None, :] * dy[:, None] - ay[None, :] * dx[:, None]) / den
        ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(B), j]
        hit = tj < best
        best = np.where(hit, tj, best)
        idx = np.where(hit, j, idx)
        elen = np.hypot(ex, ey)
        cw = np.abs(den[np.arange(B), j]) / np.maximum(elen[j], 1e-12)
        cosi = np.where(hit, cw, cosi)
    C = centres.shape[0]
    if C:
        cx, cy = centres[:, 0] - px, centres[:, 1] - py
        proj = dx[:, None] * cx[None, :] + dy[:, None] * cy[None, :]
        perp2 = (cx * cx + cy * cy)[None, :] - proj * proj
        disc = (radii * radii)[None, :] - perp2
        with np.errstate(invalid="ignore"):
            t = proj - np.sqrt(disc)
        ok = (disc >= 0.0) & (t > 1e-9)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(B), j]
        hit = tj < best
        best = np.where(hit, tj, best)
        idx = np.where(hit, W + j, idx)
        # incidence: angle between the ray and the circle's normal at the hit point
        with np.errstate(invalid="ignore"):
            hx = dx * tj - cx[j]
            hy = dy * tj - cy[j]
            cc = np.abs(hx * dx + hy * dy) / np.maximum(radii[j], 1e-12)
        cosi = np.where(hit, np.clip(cc, 0.0, 1.0), cosi)
    far = best > max_range
    best[far] = np.inf
    idx[far] = -1
    return best, idx, cosi


@dataclass(frozen=True, slots=True)
class LidarNoise:
    range_sigma: float = 0.01
    #: extra sigma per metre of range
    range_sigma_per_m: float = 0.002
    quantum: float = 0.001
    dropout: float = 0.01
    #: extra dropout probability at grazing incidence (scaled by (1 - cos)^4)
    grazing_dropout: float = 0.5


class LidarSimulator:
    """Scans of one world with one lidar; ids in ``hits`` are landmark-table ids."""

    def __init__(
        self, world: World, spec: LidarSpec, noise: LidarNoise, mount_height: float = 0.2
    ) -> None:
        self.spec = spec
        self.noise = noise
        self.beam_angles = spec.angles()
        wall_ok = world.wall_height > mount_height
        cyl_ok = world.cyl_height > mount_height
        self.walls = np.ascontiguousarray(world.walls[wall_ok])
        self.wall_ids = np.flatnonzero(wall_ok)
        self.centres = np.ascontiguousarray(world.cyl_xy[cyl_ok])
        self.radii = np.ascontiguousarray(world.cyl_radius[cyl_ok])
        self.cyl_ids = world.n_walls + np.flatnonzero(cyl_ok)
        self.ids = np.concatenate([self.wall_ids, self.cyl_ids]).astype(np.int32)
        # bounding boxes for the per-scan pre-filter
        self._wmin = np.minimum(self.walls[:, :2], self.walls[:, 2:])
        self._wmax = np.maximum(self.walls[:, :2], self.walls[:, 2:])

    def exact(self, world_from_robot: FloatArray) -> tuple[FloatArray, NDArray[np.int32]]:
        """Noise-free ranges and landmark ids (-1: nothing) for one robot pose."""
        lp = Pose2.from_array(world_from_robot).compose(self.spec.robot_from_lidar)
        ranges, idx, _ = self._cast(lp)
        return ranges, np.where(idx >= 0, self.ids[np.maximum(idx, 0)], -1).astype(np.int32)

    def _cast(self, lp: Pose2) -> tuple[FloatArray, IntArray, FloatArray]:
        reach = self.spec.range_max + 0.01
        o = np.array([lp.x, lp.y])
        wsel = np.flatnonzero(
            np.all(self._wmin <= o + reach, axis=1) & np.all(self._wmax >= o - reach, axis=1)
        )
        d2 = np.sum((self.centres - o) ** 2, axis=1)
        csel = np.flatnonzero(d2 <= (reach + self.radii) ** 2)
        ranges, idx, cosi = cast_rays(
            o,
            self.beam_angles + lp.theta,
            self.walls[wsel],
            self.centres[csel],
            self.radii[csel],
            self.spec.range_max,
        )
        local = np.concatenate([wsel, self.walls.shape[0] + csel])
        full = np.where(idx >= 0, local[np.maximum(idx, 0)] if local.size else -1, -1)
        return ranges, full.astype(np.int64), cosi

    def scans(
        self, world_from_robot: FloatArray, rng: np.random.Generator
    ) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """``(N, beams)`` noisy float32 ranges and landmark ids for ``(N, 3)`` robot poses."""
        n = world_from_robot.shape[0]
        B = self.spec.beams
        out = np.empty((n, B), dtype=np.float32)
        hits = np.empty((n, B), dtype=np.int32)
        nz = self.noise
        for i in range(n):
            lp = Pose2.from_array(world_from_robot[i]).compose(self.spec.robot_from_lidar)
            r, idx, cosi = self._cast(lp)
            finite = np.isfinite(r)
            sigma = nz.range_sigma + nz.range_sigma_per_m * np.where(finite, r, 0.0)
            noisy = r + sigma * rng.standard_normal(B)
            if nz.quantum > 0:
                noisy = np.round(noisy / nz.quantum) * nz.quantum
            p_drop = nz.dropout + nz.grazing_dropout * (1.0 - cosi) ** 4
            drop = rng.random(B) < p_drop
            bad = ~finite | drop | (noisy < self.spec.range_min) | (noisy >= self.spec.range_max)
            noisy[bad] = np.inf
            out[i] = noisy
            hits[i] = np.where(bad | (idx < 0), -1, self.ids[np.maximum(idx, 0)])
        return out, hits


def piccolo_spec(
    beams: int = 360,
    fov_deg: float = 360.0,
    range_max: float = 6.0,
    rate_hz: float = 5.0,
    range_min: float = 0.15,
    robot_from_lidar: Pose2 | None = None,
) -> LidarSpec:
    """A lidar spec; the defaults are the seed's Piccolo (360 beams, 1 degree, 6 m, 5 Hz).

    For a full circle the beams are ``fov / beams`` apart; for a partial sweep the two
    ends are both measured (361 beams over 180 degrees are 0.5 degrees apart).
    """
    fov = math.radians(fov_deg)
    full = abs(fov_deg - 360.0) < 1e-9
    inc = fov / beams if full else fov / max(beams - 1, 1)
    start = -math.pi if full else -fov / 2
    return LidarSpec(
        start, inc, beams, range_min, range_max, rate_hz, robot_from_lidar or Pose2.identity()
    )
