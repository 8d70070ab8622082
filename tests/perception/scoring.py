"""Scoring of extracted landmarks against the analytic scenes' ground truth (tests only)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semslam.core.observations import LandmarkKind, ScanObservations
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2, wrap
from tests.perception.scenes import CIRCLE, WALL, Scene, Truth


def segment_point_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    e = b - a
    u = float(np.clip(np.dot(p - a, e) / max(float(np.dot(e, e)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * e)))


def wall_hesse_in_robot(
    a: np.ndarray, b: np.ndarray, world_from_robot: Pose2
) -> tuple[float, float]:
    """Hesse form of the world segment a-b in the robot frame."""
    robot_from_world = world_from_robot.inverse()
    pa, pb = robot_from_world.transform_points(np.stack([a, b]))
    d = pb - pa
    n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    rho = float(n @ pa)
    if rho < 0:
        rho, n = -rho, -n
    return rho, math.atan2(n[1], n[0])


@dataclass
class WallScore:
    eligible: int
    found: int
    detections: int
    true_detections: int
    #: per eligible wall found: errors of its longest detected segment
    rho_errors: list[float]
    alpha_errors: list[float]
    #: per detected segment of any eligible wall: errors over the reported sigma
    rho_z: list[float]
    alpha_z: list[float]


def visible_walls(
    scene: Scene, truth: Truth, scan: LidarScan, world_from_robot: Pose2, min_hits: int
) -> dict[int, float]:
    """Walls with at least ``min_hits`` returns, and the visible length of each (m)."""
    out: dict[int, float] = {}
    world_from_lidar = world_from_robot @ scan.robot_from_lidar
    ang = scan.angles() + world_from_lidar.theta
    for w in np.unique(truth.ident[truth.kind == WALL]):
        beams = np.flatnonzero((truth.kind == WALL) & (truth.ident == w))
        if beams.size < min_hits:
            continue
        r = truth.exact[beams]
        pts = np.stack(
            [
                world_from_lidar.x + r * np.cos(ang[beams]),
                world_from_lidar.y + r * np.sin(ang[beams]),
            ],
            axis=1,
        )
        a, b = scene.walls[w]
        d = (b - a) / np.linalg.norm(b - a)
        t = pts @ d
        out[int(w)] = float(t.max() - t.min())
    return out


def score_walls(
    scene: Scene,
    truth: Truth,
    scan: LidarScan,
    obs: ScanObservations,
    world_from_robot: Pose2,
    min_hits: int,
    min_length: float = 1.0,
) -> WallScore:
    vis = visible_walls(scene, truth, scan, world_from_robot, min_hits)
    eligible = {w for w, length in vis.items() if length >= min_length}
    robot_from_world = world_from_robot.inverse()
    true_det = 0
    best: dict[int, tuple[float, float, float]] = {}
    rho_z: list[float] = []
    alpha_z: list[float] = []
    lines = obs.lines
    lengths = lines.lengths()
    for i in range(len(lines)):
        mid_r = lines.endpoints[i].mean(axis=0)
        match, match_d = -1, np.inf
        for w in range(scene.walls.shape[0]):
            a, b = robot_from_world.transform_points(scene.walls[w])
            d = segment_point_distance(mid_r, a, b)
            _, alpha = wall_hesse_in_robot(scene.walls[w][0], scene.walls[w][1], world_from_robot)
            if d < 0.1 and abs(wrap(lines.alpha[i] - alpha)) < math.radians(5) and d < match_d:
                match, match_d = w, d
        if match < 0:
            continue
        true_det += 1
        if match not in eligible:
            continue
        rho, alpha = wall_hesse_in_robot(
            scene.walls[match][0], scene.walls[match][1], world_from_robot
        )
        drho = abs(float(lines.rho[i]) - rho)
        dalpha = abs(wrap(float(lines.alpha[i]) - alpha))
        rho_z.append(drho / math.sqrt(lines.covariance[i, 0, 0]))
        alpha_z.append(dalpha / math.sqrt(lines.covariance[i, 1, 1]))
        if match not in best or lengths[i] > best[match][0]:
            best[match] = (float(lengths[i]), drho, dalpha)
    return WallScore(
        len(eligible),
        len(best),
        len(lines),
        true_det,
        [b[1] for b in best.values()],
        [b[2] for b in best.values()],
        rho_z,
        alpha_z,
    )


@dataclass
class CylinderScore:
    eligible: int
    found: int
    detections: int
    true_detections: int
    centre_errors: list[float]
    radius_errors: list[float]


def score_cylinders(
    scene: Scene,
    n_cylinders: int,
    truth: Truth,
    obs: ScanObservations,
    world_from_robot: Pose2,
    min_hits: int,
    min_radius: float = 0.05,
) -> CylinderScore:
    pts = obs.points
    is_cyl = pts.kind == int(LandmarkKind.CYLINDER)
    xy_world = world_from_robot.transform_points(pts.xy()[is_cyl])
    radii = pts.radius[is_cyl]
    centres = scene.circles[:, :2]
    eligible = [
        c
        for c in range(n_cylinders)
        if scene.circles[c, 2] >= min_radius
        and int(np.sum((truth.kind == CIRCLE) & (truth.ident == c))) >= min_hits
    ]
    true_det = 0
    found: set[int] = set()
    cerr: list[float] = []
    rerr: list[float] = []
    for k in range(xy_world.shape[0]):
        d = np.hypot(*(centres - xy_world[k]).T)
        c = int(np.argmin(d)) if d.size else -1
        if c < 0 or d[c] > max(0.1, 0.5 * scene.circles[c, 2]):
            continue
        true_det += 1
        if c in eligible:
            found.add(c)
            cerr.append(float(d[c]))
            rerr.append(abs(float(radii[k]) - float(scene.circles[c, 2])))
    return CylinderScore(len(eligible), len(found), int(is_cyl.sum()), true_det, cerr, rerr)


def eligible_poles(scene: Scene, n_cylinders: int, truth: Truth) -> list[int]:
    """Poles hit by a beam whose neighbours beyond the pole are >= 0.5 m farther (or open)."""
    out = []
    n = truth.exact.shape[0]
    for p in range(n_cylinders, scene.circles.shape[0]):
        beams = np.flatnonzero((truth.kind == CIRCLE) & (truth.ident == p))
        if beams.size == 0:
            continue
        level = float(np.median(truth.exact[beams]))
        left, right = (beams.min() - 1) % n, (beams.max() + 1) % n
        if all(truth.exact[b] > level + 0.5 for b in (left, right)):
            out.append(p)
    return out


def spike_is_real(scene: Scene, q: np.ndarray) -> bool:
    """A spike (world xy) on a circle, or at a wall end against open space (a door jamb)."""
    near_circle = bool(np.min(np.hypot(*(scene.circles[:, :2] - q).T) - scene.circles[:, 2]) < 0.1)
    near_wall_end = bool(np.min(np.hypot(*(scene.walls.reshape(-1, 2) - q).T)) < 0.3)
    return near_circle or near_wall_end
