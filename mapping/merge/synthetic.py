"""Synthetic labelled maps with known ground truth, for merge / localization tests and benches.

A park world: trees (cylinders), buildings (rectangles whose edges are wall landmarks),
a terrain raster (grass, pavement paths, a pond, buildings) and per-platform navigability.
:func:`robot_map` cuts one robot's view of it - a window of the world expressed in the
robot's own map frame ``map_from_world`` - with landmark noise, label noise and confidences.
Ground robots see trunks (radius 0.15-0.4 m) and walls; aerial robots see canopy discs
(radius 1.5-3 m) and building outlines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semslam.core.classes import class_code, object_code
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import (
    NAV_UNKNOWN,
    LabelledMap,
    MapLandmarks,
    PoseGraph,
    SemanticLayers,
)
from semslam.core.observations import LandmarkKind
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, between_poses
from semslam.core.types import FloatArray

PLATFORMS = ("aerial", "ground")


@dataclass(frozen=True, slots=True)
class ParkWorld:
    """Ground truth of a synthetic park in the ``world`` frame."""

    tree_xy: FloatArray
    trunk_radius: FloatArray
    canopy_radius: FloatArray
    #: ``(B, 4)`` building boxes ``xmin, ymin, xmax, ymax``
    buildings: FloatArray
    grid: GridSpec
    terrain: np.ndarray
    navigable: dict[str, np.ndarray]
    occupied: np.ndarray

    def walls(self) -> tuple[FloatArray, FloatArray]:
        """Building edges as segments ``(W, 2)`` start, ``(W, 2)`` end."""
        a, b = [], []
        for x0, y0, x1, y1 in self.buildings:
            corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
            for k in range(4):
                a.append(corners[k])
                b.append(corners[(k + 1) % 4])
        return np.array(a, float).reshape(-1, 2), np.array(b, float).reshape(-1, 2)


def park_world(
    rng: np.random.Generator,
    width: float = 72.0,
    height: float = 40.0,
    trees: int = 150,
    buildings: int = 4,
    resolution: float = 0.1,
) -> ParkWorld:
    grid = GridSpec(resolution, 0.0, 0.0, round(height / resolution), round(width / resolution))
    X, Y = grid.cell_centres()
    boxes: list[tuple[float, float, float, float]] = []
    for _ in range(200):
        if len(boxes) == buildings:
            break
        w, h = rng.uniform(4, 9), rng.uniform(4, 9)
        x0, y0 = rng.uniform(2, width - w - 2), rng.uniform(2, height - h - 2)
        box = (x0, y0, x0 + w, y0 + h)
        if all(
            box[2] + 3 < b[0] or b[2] + 3 < box[0] or box[3] + 3 < b[1] or b[3] + 3 < box[1]
            for b in boxes
        ):
            boxes.append(box)
    bx = np.array(boxes, float).reshape(-1, 4)
    terrain = np.full(grid.shape, class_code("grass"), np.uint8)
    # paths: two pavement strips; a pond
    terrain[np.abs(Y - 0.5 * height - 3 * np.sin(X / 9)) < 1.2] = class_code("pavement")
    terrain[np.abs(X - 0.3 * width) < 1.0] = class_code("pavement")
    pond = (X - 0.62 * width) ** 2 / 25 + (Y - 0.25 * height) ** 2 / 9 < 1
    terrain[pond] = class_code("water")
    inside = np.zeros(grid.shape, bool)
    for x0, y0, x1, y1 in bx:
        inside |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    terrain[inside] = class_code("building")
    pts: list[tuple[float, float]] = []
    for _ in range(trees * 30):
        if len(pts) == trees:
            break
        p = (rng.uniform(1, width - 1), rng.uniform(1, height - 1))
        cell = grid.world_to_cell(np.array([p]))[0]
        if terrain[cell[0], cell[1]] != class_code("grass"):
            continue
        if not pts or np.min(np.sum((np.array(pts) - p) ** 2, axis=1)) > 4.0:
            pts.append(p)
    txy = np.array(pts, float).reshape(-1, 2)
    trunk = rng.uniform(0.15, 0.4, txy.shape[0])
    canopy = rng.uniform(1.5, 3.0, txy.shape[0])
    occupied = inside.copy()
    k = math.ceil(0.5 / resolution) + 1
    for (x, y), r in zip(txy, trunk, strict=True):
        rc = grid.world_to_cell(np.array([[x, y]]))[0]
        r0, r1 = max(rc[0] - k, 0), min(rc[0] + k + 1, grid.rows)
        c0, c1 = max(rc[1] - k, 0), min(rc[1] + k + 1, grid.cols)
        sub = (X[r0:r1, c0:c1] - x) ** 2 + (Y[r0:r1, c0:c1] - y) ** 2 <= r * r
        occupied[r0:r1, c0:c1] |= sub
    ground = (~occupied & (terrain != class_code("water"))).astype(np.uint8)
    aerial = np.ones(grid.shape, np.uint8)
    return ParkWorld(
        txy, trunk, canopy, bx, grid, terrain, {"ground": ground, "aerial": aerial}, occupied
    )


def robot_map(
    world: ParkWorld,
    rng: np.random.Generator,
    window: tuple[float, float, float, float],
    map_from_world: Pose2,
    platform: str = "ground",
    robot: str = "robot",
    landmark_sigma: float = 0.01,
    label_error: float = 0.1,
    resolution: float | None = None,
) -> LabelledMap:
    """One robot's map of ``window`` (``xmin, ymin, xmax, ymax`` in the world) in its own frame."""
    x0, y0, x1, y1 = window
    T = map_from_world
    res = resolution or world.grid.resolution
    # landmarks
    tx = world.tree_xy
    keep = (tx[:, 0] >= x0) & (tx[:, 0] <= x1) & (tx[:, 1] >= y0) & (tx[:, 1] <= y1)
    t_xy = T.transform_points(tx[keep]) + rng.normal(0, landmark_sigma, (int(keep.sum()), 2))
    t_rad = (world.trunk_radius if platform == "ground" else world.canopy_radius)[keep]
    a, b = world.walls()
    # clip wall segments to the window
    wa, wb = [], []
    for p, q in zip(a, b, strict=True):
        seg = _clip_segment(p, q, window)
        if seg is not None and np.linalg.norm(seg[1] - seg[0]) > 1.0:
            wa.append(seg[0])
            wb.append(seg[1])
    n_w = len(wa)
    w_xy = T.transform_points(np.array(wa).reshape(-1, 2)) + rng.normal(0, landmark_sigma, (n_w, 2))
    w_xy2 = T.transform_points(np.array(wb).reshape(-1, 2)) + rng.normal(
        0, landmark_sigma, (n_w, 2)
    )
    n_t = t_xy.shape[0]
    n = n_t + n_w
    wall_cls = object_code("wall" if platform == "ground" else "building")
    kind = np.r_[np.full(n_t, LandmarkKind.CYLINDER), np.full(n_w, LandmarkKind.LINE)]
    cls = np.r_[np.full(n_t, object_code("tree")), np.full(n_w, wall_cls)]
    cov = np.tile(np.eye(2) * landmark_sigma**2, (n, 1, 1))
    ids = rng.permutation(n).astype(np.int64) + 1000 * (sum(robot.encode()) % 97)
    lms = MapLandmarks(
        ids,
        kind,
        cls,
        np.r_[t_xy, w_xy],
        np.r_[t_xy, w_xy2],
        np.r_[t_rad, np.zeros(n_w)],
        cov,
        np.zeros((n, 32), np.uint8),
        np.zeros(n, bool),
    )
    # rasters: the window's corners in the map frame give the grid's extent
    corners = T.transform_points(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    grid = GridSpec.covering(lo[0], lo[1], hi[0], hi[1], res, margin=res)
    X, Y = grid.cell_centres()
    wpts = T.inverse().transform_points(np.stack([X.ravel(), Y.ravel()], axis=1))
    cells = world.grid.world_to_cell(wpts)
    seen = (
        world.grid.contains(cells)
        & (wpts[:, 0] >= x0)
        & (wpts[:, 0] <= x1)
        & (wpts[:, 1] >= y0)
        & (wpts[:, 1] <= y1)
    )
    r = np.clip(cells[:, 0], 0, world.grid.rows - 1)
    c = np.clip(cells[:, 1], 0, world.grid.cols - 1)
    shape = grid.shape
    observed = seen.reshape(shape)
    occ_true = world.occupied[r, c].reshape(shape)
    occupancy = np.where(observed, np.where(occ_true, 0.9, 0.1), 0.5).astype(np.float32)
    terrain = np.where(observed, world.terrain[r, c].reshape(shape), 0).astype(np.uint8)
    wrong = rng.random(shape) < label_error
    conf_ok = rng.uniform(0.5, 1.0, shape)
    conf_bad = rng.uniform(0.3, 0.8, shape)
    tconf = np.where(observed, np.where(wrong, conf_bad, conf_ok), 0.0).astype(np.float32)
    terrain = np.where(wrong & observed, rng.integers(1, 11, shape), terrain).astype(np.uint8)
    nav, navc = {}, {}
    for p in PLATFORMS:
        truth = world.navigable[p][r, c].reshape(shape).astype(np.int8)
        flip = rng.random(shape) < label_error
        v = np.where(flip, 1 - truth, truth)
        nav[p] = np.where(observed, v, NAV_UNKNOWN).astype(np.int8)
        navc[p] = np.where(
            observed, np.where(flip, rng.uniform(0.3, 0.8, shape), rng.uniform(0.5, 1.0, shape)), 0
        ).astype(np.float32)
    rule = np.where(observed, np.where(terrain == class_code("water"), 1, 0), -1).astype(np.int16)
    layers = SemanticLayers(
        grid, occupancy, observed, terrain, tconf, nav, navc, rule, ("terrain-default", "water")
    )
    # a lawnmower trajectory over the window, in the map frame
    lanes = np.arange(y0 + 2, y1 - 1, 4.0)
    pts_w = []
    for k, yy in enumerate(lanes):
        xs = np.linspace(x0 + 2, x1 - 2, 20)
        pts_w += [(x, yy) for x in (xs if k % 2 == 0 else xs[::-1])]
    pw = np.array(pts_w, float)
    heading = np.arctan2(np.gradient(pw[:, 1]), np.gradient(pw[:, 0]))
    pm = T.transform_points(pw)
    poses = np.c_[pm, heading + T.theta]
    stamps = (np.arange(poses.shape[0]) * 500_000_000).astype(np.int64)
    traj = Trajectory(stamps, poses)
    m = poses.shape[0]
    edges = np.c_[np.arange(m - 1), np.arange(1, m)].astype(np.int64)
    meas = between_poses(traj.poses[:-1], traj.poses[1:]) if m > 1 else np.zeros((0, 3))
    info = np.tile(np.diag([400.0, 400.0, 2500.0]), (m - 1, 1, 1))
    pg = PoseGraph(traj.poses, edges, meas, info)
    prov = {
        "inputs": [{"robot": robot, "run": f"synthetic-{robot}", "platform": platform}],
        "truth_map_from_world": [T.x, T.y, T.theta],
    }
    return LabelledMap(layers, lms, traj, pg, "map", prov)


def _clip_segment(
    p: FloatArray, q: FloatArray, box: tuple[float, float, float, float]
) -> tuple[FloatArray, FloatArray] | None:
    """Liang-Barsky clip of segment p-q to the box."""
    x0, y0, x1, y1 = box
    d = q - p
    t0, t1 = 0.0, 1.0
    for pp, qq in ((-d[0], p[0] - x0), (d[0], x1 - p[0]), (-d[1], p[1] - y0), (d[1], y1 - p[1])):
        if abs(pp) < 1e-12:
            if qq < 0:
                return None
            continue
        t = qq / pp
        if pp < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return None
    return p + t0 * d, p + t1 * d


def random_pose(rng: np.random.Generator, max_translation: float = 20.0) -> Pose2:
    """Any rotation, translation up to ``max_translation``."""
    return Pose2(
        rng.uniform(-max_translation, max_translation),
        rng.uniform(-max_translation, max_translation),
        rng.uniform(-math.pi, math.pi),
    )


def map_pair(
    seed: int,
    overlap: float = 0.2,
    platforms: tuple[str, str] = ("ground", "aerial"),
    trees: int = 150,
    resolution: float = 0.1,
) -> tuple[ParkWorld, LabelledMap, LabelledMap]:
    """Two robots' maps of a park with ``overlap`` (fraction of each window's area) in common."""
    rng = np.random.default_rng(seed)
    width_each = 40.0
    shift = width_each * (1.0 - overlap)
    world = park_world(rng, width=width_each + shift, trees=trees, resolution=resolution)
    a = robot_map(world, rng, (0.0, 0.0, width_each, 40.0), random_pose(rng), platforms[0], "r1")
    b = robot_map(
        world, rng, (shift, 0.0, shift + width_each, 40.0), random_pose(rng), platforms[1], "r2"
    )
    return world, a, b


def truth_transform(a: LabelledMap, b: LabelledMap) -> Pose2:
    """The true ``a_from_b`` between two synthetic maps (from their provenance)."""
    ta = Pose2.from_array(a.provenance["truth_map_from_world"])
    tb = Pose2.from_array(b.provenance["truth_map_from_world"])
    return ta.compose(tb.inverse())


__all__ = ["ParkWorld", "map_pair", "park_world", "random_pose", "robot_map", "truth_transform"]
