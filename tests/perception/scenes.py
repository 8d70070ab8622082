"""An exact analytic 2D lidar for tests: walls as segments, cylinders and poles as circles.

Ray casting is closed-form (ray/segment and ray/circle intersections); each beam reports
which feature it hit, so tests score extractors against ground truth. Defaults are the
seed's Piccolo sensor: 360 beams, 1 degree, 6 m range; 1 cm range noise; dropouts.
Independent of ``datasets_synthetic`` and of the code under test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray, IntArray

NONE, WALL, CIRCLE = 0, 1, 2


@dataclass(frozen=True)
class Scene:
    """World geometry: ``walls`` ``(W, 2, 2)`` segments, ``circles`` ``(C, 3)`` rows ``cx, cy, r``."""

    walls: FloatArray
    circles: FloatArray


@dataclass(frozen=True)
class Truth:
    """Per beam: what it hit (``NONE``/``WALL``/``CIRCLE``), which one, and the exact range."""

    kind: IntArray
    ident: IntArray
    exact: FloatArray


@dataclass(frozen=True)
class Lidar:
    beams: int = 360
    angle_min: float = -math.pi
    angle_increment: float = math.radians(1.0)
    range_min: float = 0.05
    range_max: float = 6.0
    noise: float = 0.01
    dropout: float = 0.02


def cast(
    scene: Scene, world_from_lidar: Pose2, angles: FloatArray, max_range: float
) -> tuple[FloatArray, IntArray, IntArray]:
    """Exact first hits of the rays from ``world_from_lidar`` at ``angles`` (lidar frame)."""
    o = np.array([world_from_lidar.x, world_from_lidar.y])
    a = angles + world_from_lidar.theta
    d = np.stack([np.cos(a), np.sin(a)], axis=1)
    n = angles.shape[0]
    best = np.full(n, np.inf)
    kind = np.zeros(n, dtype=np.int64)
    ident = np.full(n, -1, dtype=np.int64)
    if scene.walls.shape[0]:
        p0 = scene.walls[:, 0]
        e = scene.walls[:, 1] - p0
        # o + t d = p0 + u e  ->  t d - u e = p0 - o
        w = p0 - o
        den = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[None, :, 0] * (-e[None, :, 1]) - w[None, :, 1] * (-e[None, :, 0])) / den
            u = (d[:, None, 0] * w[None, :, 1] - d[:, None, 1] * w[None, :, 0]) / den
        ok = np.isfinite(t) & (t > 1e-9) & (u >= 0) & (u <= 1)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(n), j]
        hit = tj < best
        best[hit], kind[hit], ident[hit] = tj[hit], WALL, j[hit]
    if scene.circles.shape[0]:
        c = scene.circles[:, :2] - o
        r = scene.circles[:, 2]
        b = d @ c.T
        disc = b * b - ((c * c).sum(axis=1) - r * r)[None, :]
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)
        t = np.where((disc >= 0) & (t > 1e-9), t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(n), j]
        hit = tj < best
        best[hit], kind[hit], ident[hit] = tj[hit], CIRCLE, j[hit]
    far = best >= max_range
    kind[far], ident[far] = NONE, -1
    return best, kind, ident


def simulate_scan(
    scene: Scene,
    world_from_robot: Pose2,
    rng: np.random.Generator,
    lidar: Lidar | None = None,
    robot_from_lidar: Pose2 | None = None,
    stamp: int = 0,
) -> tuple[LidarScan, Truth]:
    """A noisy scan (``inf`` = no return, NaN = dropout) and its per-beam ground truth."""
    spec = lidar if lidar is not None else Lidar()
    mount = robot_from_lidar if robot_from_lidar is not None else Pose2(0.1, 0.0, 0.0)
    angles = spec.angle_min + spec.angle_increment * np.arange(spec.beams)
    exact, kind, ident = cast(scene, world_from_robot @ mount, angles, spec.range_max)
    ranges = exact + spec.noise * rng.standard_normal(spec.beams)
    ranges[kind == NONE] = np.inf
    drop = rng.random(spec.beams) < spec.dropout
    ranges[drop] = np.nan
    kind = kind.copy()
    kind[drop], ident[drop] = NONE, -1
    scan = LidarScan(
        stamp, spec.angle_min, spec.angle_increment, ranges, spec.range_min, spec.range_max, mount
    )
    return scan, Truth(kind, ident, exact)


def _clear(p: FloatArray, circles: list[tuple[float, float, float]], gap: float) -> bool:
    return all(math.hypot(p[0] - cx, p[1] - cy) > r + gap for cx, cy, r in circles)


def corridor_with_door() -> Scene:
    """A 2 m wide corridor 100 m long, with a door across it at x = -3 (its frame either
    side of a 0.5 m opening): a 180-degree scanner facing down the corridor sees two
    parallel walls only (nothing holds a match along it), facing the door it does."""
    walls = np.array(
        [
            [[-50.0, 1.0], [50.0, 1.0]],
            [[-50.0, -1.0], [50.0, -1.0]],
            [[-3.0, -1.0], [-3.0, 0.0]],
            [[-3.0, 0.5], [-3.0, 1.0]],
        ]
    )
    return Scene(walls=walls, circles=np.zeros((0, 3)))


def random_scene(rng: np.random.Generator) -> tuple[Scene, int]:
    """A room with doorways, an inner wall, 4-6 cylinders (r 5-40 cm) and 2-3 thin poles.

    Returns the scene and the number of cylinders (the first rows of ``circles``; the rest
    are poles with radius <= 1.5 cm).
    """
    w, h = rng.uniform(8.0, 11.0), rng.uniform(6.0, 8.0)
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    walls: list[FloatArray] = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        if rng.random() < 0.5:
            # a 0.9 m doorway somewhere in the middle of this side
            length = float(np.linalg.norm(b - a))
            u0 = rng.uniform(0.3, 0.6)
            u1 = u0 + 0.9 / length
            walls.append(np.stack([a, a + u0 * (b - a)]))
            walls.append(np.stack([a + u1 * (b - a), b]))
        else:
            walls.append(np.stack([a, b]))
    # an inner wall, away from the outer walls
    start = np.array([rng.uniform(2.0, w - 2.0), rng.uniform(2.0, h - 2.0)])
    ang = rng.uniform(-math.pi, math.pi)
    inner = np.stack(
        [start, start + rng.uniform(1.5, 2.5) * np.array([math.cos(ang), math.sin(ang)])]
    )
    inner[:, 0] = np.clip(inner[:, 0], 1.0, w - 1.0)
    inner[:, 1] = np.clip(inner[:, 1], 1.0, h - 1.0)
    walls.append(inner)
    wall_arr = np.stack(walls)
    circles: list[tuple[float, float, float]] = []
    n_cyl = int(rng.integers(4, 7))
    n_pole = int(rng.integers(2, 4))
    tries = 0
    while len(circles) < n_cyl + n_pole and tries < 2000:
        tries += 1
        r = rng.uniform(0.05, 0.4) if len(circles) < n_cyl else rng.uniform(0.008, 0.015)
        p = np.array([rng.uniform(0.8 + r, w - 0.8 - r), rng.uniform(0.8 + r, h - 0.8 - r)])
        if _segment_distance(p, wall_arr).min() < r + 0.6:
            continue
        if not _clear(p, circles, r + 1.0):
            continue
        circles.append((float(p[0]), float(p[1]), float(r)))
    return Scene(wall_arr, np.array(circles, dtype=np.float64).reshape(-1, 3)), n_cyl


def _segment_distance(p: FloatArray, segs: FloatArray) -> FloatArray:
    a, b = segs[:, 0], segs[:, 1]
    e = b - a
    u = np.clip(((p - a) * e).sum(axis=1) / np.maximum((e * e).sum(axis=1), 1e-12), 0.0, 1.0)
    q = a + u[:, None] * e
    return np.hypot(*(p - q).T)


def random_pose(scene: Scene, rng: np.random.Generator, clearance: float = 0.8) -> Pose2:
    """A robot pose inside the room, at least ``clearance`` from every wall and circle."""
    lo = scene.walls.reshape(-1, 2).min(axis=0)
    hi = scene.walls.reshape(-1, 2).max(axis=0)
    for _ in range(5000):
        p = rng.uniform(lo + clearance, hi - clearance)
        if _segment_distance(p, scene.walls).min() < clearance:
            continue
        if (
            scene.circles.shape[0]
            and np.min(np.hypot(*(scene.circles[:, :2] - p).T) - scene.circles[:, 2]) < clearance
        ):
            continue
        return Pose2(float(p[0]), float(p[1]), float(rng.uniform(-math.pi, math.pi)))
    raise RuntimeError("no free pose in the scene")
