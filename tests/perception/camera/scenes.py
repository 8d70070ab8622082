"""A tiny renderer of textured planes (walls, ground) for camera tests.

Each plane is ``origin + s * u + t * v`` with ``0 <= s < width_m``, ``0 <= t < height_m``,
its texture sampled at ``resolution`` metres per pixel (texture column = s, row = t).
Rendering composites the planes by depth; everything is exact projective geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from semslam.core.records import CameraModel
from semslam.core.se2 import Pose2
from tests.perception.camera.images import texture


@dataclass(frozen=True)
class Plane:
    origin: NDArray[np.float64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    image: NDArray[np.uint8]
    resolution: float


def world_from_robot_3d(pose: Pose2, altitude: float = 0.0) -> NDArray[np.float64]:
    m = np.eye(4)
    c, s = np.cos(pose.theta), np.sin(pose.theta)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [pose.x, pose.y, altitude]
    return m


def render(
    planes: list[Plane], camera: CameraModel, pose: Pose2, altitude: float = 0.0
) -> NDArray[np.uint8]:
    """The RGB image of ``planes`` seen by ``camera`` on a robot at ``pose`` (and altitude)."""
    w, h = camera.width, camera.height
    world_from_cam = world_from_robot_3d(pose, altitude) @ camera.robot_from_camera
    cam_from_world = np.linalg.inv(world_from_cam)
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    k = camera.K
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)
    out = np.zeros((h, w, 3), np.uint8)
    # sky: a smooth vertical gradient (no corners)
    out[:] = np.linspace(200, 150, h, dtype=np.float64)[:, None, None].astype(np.uint8)
    best = np.full((h, w), np.inf)
    for p in planes:
        o_c = r @ p.origin + t
        u_c, v_c = r @ p.u, r @ p.v
        n_c = np.cross(u_c, v_c)
        denom = rays @ n_c
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (n_c @ o_c) / denom
        scale = np.diag([p.resolution, p.resolution, 1.0])
        hom = k @ np.column_stack([u_c, v_c, o_c]) @ scale
        img = cv2.warpPerspective(p.image, hom, (w, h), flags=cv2.INTER_LINEAR)
        ones = np.full(p.image.shape[:2], 255, np.uint8)
        cover = cv2.warpPerspective(ones, hom, (w, h), flags=cv2.INTER_NEAREST) > 0
        sel = cover & np.isfinite(depth) & (depth > 0.05) & (depth < best)
        out[sel] = img[sel] if img.ndim == 3 else img[sel][:, None]
        best[sel] = depth[sel]
    return out


def wall(
    rng: np.random.Generator,
    a: tuple[float, float],
    b: tuple[float, float],
    height_m: float = 2.5,
    resolution: float = 0.01,
) -> Plane:
    """A vertical textured wall from ``a`` to ``b`` (world xy), from the floor up."""
    a3, b3 = np.array([*a, 0.0]), np.array([*b, 0.0])
    length = float(np.linalg.norm(b3 - a3))
    img = texture(rng, int(height_m / resolution), int(length / resolution), colour=True)
    return Plane(a3, (b3 - a3) / length, np.array([0.0, 0.0, 1.0]), img, resolution)


def ground(
    rng: np.random.Generator,
    xmin: float,
    ymin: float,
    size_x: float,
    size_y: float,
    resolution: float = 0.02,
    image: NDArray[np.uint8] | None = None,
) -> Plane:
    """A textured ground plane ``z = 0`` (texture column = x, row = y)."""
    img = (
        image
        if image is not None
        else texture(rng, int(size_y / resolution), int(size_x / resolution), colour=True)
    )
    return Plane(
        np.array([xmin, ymin, 0.0]),
        np.array([1.0, 0.0, 0.0]),
        np.array([0.0, 1.0, 0.0]),
        img,
        resolution,
    )


def room(
    rng: np.random.Generator, sx: float = 10.0, sy: float = 8.0, panels: int = 0
) -> list[Plane]:
    """Four textured walls around ``[0, sx] x [0, sy]`` and a textured floor.

    ``panels`` free-standing textured panels (1.2 m wide, 1.6 m tall: furniture) stand on
    an ellipse between the centre and the walls, giving views depth structure.
    """
    corners = [(0.0, 0.0), (sx, 0.0), (sx, sy), (0.0, sy)]
    walls = [wall(rng, corners[i], corners[(i + 1) % 4]) for i in range(4)]
    extra = []
    for a in np.linspace(0.0, 2 * np.pi, panels, endpoint=False) + 0.3:
        cx, cy = sx / 2 + 0.38 * sx * np.cos(a), sy / 2 + 0.38 * sy * np.sin(a)
        tx, ty = -np.sin(a + 0.5) * 0.6, np.cos(a + 0.5) * 0.6
        extra.append(wall(rng, (cx - tx, cy - ty), (cx + tx, cy + ty), height_m=1.6))
    # the floor stays last: callers index planes[-1] as the ground
    return [*walls, *extra, ground(rng, 0.0, 0.0, sx, sy, 0.02)]
