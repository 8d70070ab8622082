"""The aerial robot: flies a survey loop at 10-40 m with a downward pinhole camera.

The aerial robot is the ground robot's companion: it surveys the area that the ground
robot of the same seed and duration drives (the ground route is planned exactly as the
ground simulation plans it), in a back-and-forth pattern of parallel lines along the
area's long axis, spaced so that neighbouring lines' images overlap even at the minimum
altitude, flown there and back. So the two robots' maps share the trees along the ground
route, seen by the aerial camera from many places. The flight avoids the
obstacles by flying over them: the altitude follows a smooth random profile between the
limits but climbs to stay ``CLEARANCE_M`` above every obstacle top (tree canopy, roof)
it passes over. Sensors:

* ``odometry``: dead reckoning from body velocities and yaw rate with bias and noise,
  integrated at ``aerial_odometry_rate_hz``; it starts at the identity (the ``odom``
  frame is the take-off pose);
* ``altimeter``: height above ground with noise and a slowly drifting bias;
* camera ``down``: a gimbal-stabilised pinhole looking straight down (image up is the
  robot's forward direction). Ground pixels sample the orthophoto through the ground
  homography; obstacle tops lower than the camera (tree canopies as discs, roofs,
  pillar and post tops) are drawn at their height, so they appear larger and shifted
  (:class:`DownRenderer`; ``crowns="volume"`` draws cylinders and tree crowns as solids
  instead, :func:`with_crowns` redraws a run so).
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from datasets_synthetic.camera import TRUNK_HEIGHT, lazy_stream, pinhole
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError
from datasets_synthetic.geometry import points_in_polygon
from datasets_synthetic.planner import plan_loop
from datasets_synthetic.textures import (
    MATERIALS,
    TILE_METRES,
    cylinder_materials,
    ground_plan,
    sample_ground_plan,
    sample_material,
    texture_bank,
)
from datasets_synthetic.world import World
from semslam.core.classes import object_code
from semslam.core.progress import ProgressFn
from semslam.core.records import CameraModel, Trajectory
from semslam.core.run import AltimeterSamples, Run
from semslam.core.truth import GroundTruth
from semslam.core.types import FloatArray, IntArray

#: the truth motion is simulated on a 10 ms grid
STEP_NS = 10_000_000


def down_camera_model(cfg: SimulationConfig) -> CameraModel:
    fx, fy, cx, cy = pinhole(
        cfg.aerial_camera_width, cfg.aerial_camera_height, cfg.aerial_camera_hfov_deg
    )
    T = np.eye(4)
    # OpenCV axes in the robot frame: x right = -y (robot), y down = -x, z optical = -z
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return CameraModel(
        cfg.aerial_camera_width,
        cfg.aerial_camera_height,
        fx,
        fy,
        cx,
        cy,
        robot_from_camera=T,
        rate_hz=cfg.aerial_camera_rate_hz,
    )


#: how the downward camera draws the cylinders (see :class:`DownRenderer`)
CROWN_MODES: tuple[str, ...] = ("disc", "volume")


class DownRenderer:
    """Renders the downward view for a pose ``(x, y, yaw)`` and camera height above ground.

    Every pixel shows the first surface its ray meets (a depth buffer): the ground
    (orthophoto), a roof (a building's footprint at its height) or a cylinder. With
    ``crowns="disc"`` (the default: the runs as they have always been) a cylinder is its
    top, a flat disc at its height (a tree's: its canopy, in leaves), so an oblique ray
    passes beneath a canopy and sees the ground under it. With ``crowns="volume"`` the
    cylinders are solids, the forward camera's: each cylinder from the ground up (a
    tree's trunk up to ``TRUNK_HEIGHT``) and each tree's crown from ``TRUNK_HEIGHT`` to
    the tree's top with the canopy radius; a ray meets the top or enters the side, so a
    crown hides the ground under it and shows its side in images whose footprint at the
    tree's height misses it. The crown's top is flat: its rim seen from above lies at the
    tree's height (what the aerial truth and the canopy triangulation mean by a canopy's
    height). Buildings too are solids in that mode: a ray that misses a roof meets the
    wall below it (concrete, the footprint's edges from the ground up to the roof) instead
    of the ground inside the footprint.
    """

    def __init__(self, world: World, model: CameraModel, crowns: str = "disc") -> None:
        if crowns not in CROWN_MODES:
            raise SimulationError(
                f"aerial camera: crowns must be one of {CROWN_MODES}, got {crowns!r}"
            )
        self.world = world
        self.model = model
        self.crowns = crowns
        self.bank = texture_bank(world)
        u = (np.arange(model.width) - model.cx) / model.fx
        v = (np.arange(model.height) - model.cy) / model.fy
        a, b = np.meshgrid(u, v)
        # robot-frame horizontal offset per metre of height: forward = -b, left = -a
        self.fwd = (-b).ravel()
        self.left = (-a).ravel()
        #: the same per column (a) and per row (b)
        self.col_a, self.row_b = u, v
        tree = world.cyl_cls == object_code("tree")
        leaves, concrete = MATERIALS.index("leaves"), MATERIALS.index("concrete")
        top_mat = np.where(tree, leaves, concrete).astype(np.int64)
        #: the solids: centre, radius, (base, top) heights, the material of the side and
        #: of the top
        if crowns == "disc":
            # a tree's top is its canopy (or its trunk, if wider); no sides
            self.v_xy = world.cyl_xy
            self.v_r = np.where(
                tree, np.maximum(world.cyl_canopy, world.cyl_radius), world.cyl_radius
            )
            self.v_z = np.stack([world.cyl_height, world.cyl_height], axis=1)
            self.v_side = self.v_top = top_mat
        else:
            # every cylinder (a crowned tree's trunk ends where its crown begins), then
            # the crowns; a crownless tree wider than its trunk is a bush of leaves
            crown = tree & (world.cyl_canopy > world.cyl_radius) & (world.cyl_height > TRUNK_HEIGHT)
            bush = tree & ~crown & (world.cyl_canopy > world.cyl_radius)
            nc, nk = world.n_cylinders, int(crown.sum())
            self.v_xy = np.concatenate([world.cyl_xy, world.cyl_xy[crown]])
            self.v_r = np.concatenate(
                [np.where(bush, world.cyl_canopy, world.cyl_radius), world.cyl_canopy[crown]]
            )
            trunk_top = np.where(crown, TRUNK_HEIGHT, world.cyl_height)
            self.v_z = np.concatenate(
                [
                    np.stack([np.zeros(nc), trunk_top], axis=1),
                    np.stack([np.full(nk, TRUNK_HEIGHT), world.cyl_height[crown]], axis=1),
                ]
            )
            side = np.where(bush, leaves, cylinder_materials(world))
            self.v_side = np.concatenate([side, np.full(nk, leaves)]).astype(np.int64)
            self.v_top = np.concatenate([top_mat, np.full(nk, leaves)]).astype(np.int64)
        # each side shows its own part of its material's tile
        self.v_offset = (np.arange(self.v_r.size) * 0.61803398875 * TILE_METRES) % TILE_METRES

    def render(self, pose_alt: FloatArray) -> NDArray[np.uint8]:
        return self.render_with_depth(pose_alt)[0]

    def render_with_depth(self, pose_alt: FloatArray) -> tuple[NDArray[np.uint8], FloatArray]:
        """The image and each pixel's depth below the camera ``(H, W)`` (m) of the surface
        it shows: the truth for the aerial pipeline's motion stereo."""
        x, y, th, alt = (float(q) for q in pose_alt)
        m = self.model
        c, s = math.cos(th), math.sin(th)
        dx = c * self.fwd - s * self.left  # world offset per metre of depth below the camera
        dy = s * self.fwd + c * self.left
        gx, gy = x + alt * dx, y + alt * dy
        fp = np.full(gx.shape[0], alt / m.fx)
        plan = ground_plan(self.world, fp[:1])
        plan = [(lo, lg, np.arange(gx.shape[0])) for lo, lg, _ in plan]
        img = sample_ground_plan(self.world, self.bank, plan, gx, gy)
        # depth below the camera of the first surface each ray meets: the ground, so far
        zbuf = np.full(gx.shape[0], alt)
        half_w = alt * math.hypot(m.width / m.fx, m.height / m.fy) / 2
        w = self.world
        H, W = m.height, m.width

        def pixel_block(pts: FloatArray, depths: tuple[float, ...]) -> IntArray | None:
            """Flat indices of the pixel box of ``pts`` (world xy) seen at ``depths``."""
            rel = pts - np.array([x, y])
            fwd = c * rel[:, 0] + s * rel[:, 1]
            left = -s * rel[:, 0] + c * rel[:, 1]
            us = np.concatenate([m.cx - m.fx * left / z for z in depths])
            vs = np.concatenate([m.cy - m.fy * fwd / z for z in depths])
            c0, c1 = max(0, int(us.min()) - 1), min(W, int(us.max()) + 2)
            r0, r1 = max(0, int(vs.min()) - 1), min(H, int(vs.max()) + 2)
            if c0 >= c1 or r0 >= r1:
                return None
            return (np.arange(r0, r1)[:, None] * W + np.arange(c0, c1)[None, :]).ravel()

        zimg = zbuf.reshape(H, W)
        d = np.hypot(self.v_xy[:, 0] - x, self.v_xy[:, 1] - y)
        near = np.flatnonzero((d < half_w + self.v_r + 5) & (self.v_z[:, 1] < alt - 0.5))
        for i in near.tolist():
            r = float(self.v_r[i])
            z_top, z_bot = alt - float(self.v_z[i, 1]), alt - float(self.v_z[i, 0])
            # the axis in the robot frame (forward, left), relative to the camera
            ex, ey = float(self.v_xy[i, 0]) - x, float(self.v_xy[i, 1]) - y
            pf, pl = c * ex + s * ey, -s * ex + c * ey
            # pixel box of the top and the base circles (the solid lies in their hull)
            us = [m.cx - m.fx * (pl + k * r) / z for z in (z_top, z_bot) for k in (-1, 1)]
            vs = [m.cy - m.fy * (pf + k * r) / z for z in (z_top, z_bot) for k in (-1, 1)]
            c0, c1 = max(0, int(min(us)) - 1), min(W, int(max(us)) + 2)
            r0, r1 = max(0, int(min(vs)) - 1), min(H, int(max(vs)) + 2)
            if c0 >= c1 or r0 >= r1:
                continue
            # a pixel's ray at depth z is at (-b z, -a z) in the robot frame: its offset
            # from the axis is q(z), |q|^2 = (b z + pf)^2 + (a z + pl)^2, separable in the
            # row (b) and the column (a). It meets the top disc at z_top, or enters the
            # side (|q| = r, the smaller root) between z_top and z_bot
            av, bv = self.col_a[c0:c1], self.row_b[r0:r1]
            on_top = ((bv * z_top + pf) ** 2)[:, None] + ((av * z_top + pl) ** 2)[None, :] <= r * r
            qa = (bv * bv)[:, None] + (av * av)[None, :]
            qb = (bv * pf)[:, None] + (av * pl)[None, :]
            disc = qb * qb - qa * (pf * pf + pl * pl - r * r)
            z_in = (-qb - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(qa, 1e-12)
            side = (disc >= 0) & (z_in >= z_top) & (z_in <= z_bot)
            z_hit = np.where(on_top, z_top, np.where(side, z_in, np.inf))
            vis = z_hit < zimg[r0:r1, c0:c1]
            if not vis.any():
                continue
            rr_, cc_ = np.nonzero(vis)
            idx = (rr_ + r0) * W + (cc_ + c0)
            zs = z_hit[vis]
            zbuf[idx] = zs
            top = on_top[vis]
            # the hit in world coordinates; top: world-anchored (x, y), shaded darker
            # towards the rim; side: (arc length, height), as dark as the top's rim
            px, py = x + zs * dx[idx], y + zs * dy[idx]
            ox, oy = px - self.v_xy[i, 0], py - self.v_xy[i, 1]
            su = np.where(top, px, r * np.arctan2(oy, ox) + self.v_offset[i])
            sv = np.where(top, py, alt - zs)
            mat = np.where(top, self.v_top[i], self.v_side[i]).astype(np.int64)
            rgb = sample_material(self.bank, mat, su, sv, zs / m.fx)
            rr = np.minimum(np.hypot(ox, oy) / max(r, 1e-6), 1.0)
            shade = np.where(top, 1.0 - 0.45 * rr**2, 0.55) * 255.0
            img[idx] = rgb * shade[:, None].astype(np.float32)
        concrete = MATERIALS.index("concrete")
        walls = self.crowns == "volume"
        for poly, h in w.buildings():
            if h >= alt - 0.5:
                continue
            depth = alt - h
            cen = poly.mean(axis=0)
            rad = float(np.max(np.hypot(*(poly - cen).T)))
            if math.hypot(cen[0] - x, cen[1] - y) >= half_w + rad:
                continue
            # the solid's image lies within the hull of its roof and its base
            block = pixel_block(poly, (depth, alt) if walls else (depth,))
            if block is None:
                continue
            bx, by = dx[block], dy[block]
            px, py = x + depth * bx, y + depth * by
            roof = points_in_polygon(px, py, poly)
            # a ray that misses the roof may enter a wall below it: the nearest crossing of
            # an edge's vertical face between the roof's depth and the ground's
            z_wall = np.full(block.size, np.inf)
            t_wall = np.zeros(block.size)
            for a, b in itertools.pairwise(np.vstack([poly, poly[:1]]) if walls else ()):
                e = b - a
                den = bx * e[1] - by * e[0]
                qx, qy = a[0] - x, a[1] - y
                with np.errstate(divide="ignore", invalid="ignore"):
                    z = (qx * e[1] - qy * e[0]) / den
                    t = (qx * by - qy * bx) / den
                hit = (den != 0) & (t >= 0) & (t <= 1) & (z >= depth) & (z <= alt) & (z < z_wall)
                z_wall = np.where(hit, z, z_wall)
                t_wall = np.where(hit, t * float(np.hypot(*e)), t_wall)
            z_hit = np.where(roof, depth, z_wall)
            sel = np.flatnonzero(z_hit < zbuf[block])
            if sel.size == 0:
                continue
            zbuf[block[sel]] = z_hit[sel]
            on_roof, on_wall = sel[roof[sel]], sel[~roof[sel]]
            if on_roof.size:
                fpi = np.full(1, depth / m.fx)
                plan_r = [
                    (p[0], p[1], np.arange(on_roof.size)) for p in ground_plan(self.world, fpi)
                ]
                img[block[on_roof]] = (
                    sample_ground_plan(self.world, self.bank, plan_r, px[on_roof], py[on_roof])
                    * 0.9
                )
            if on_wall.size:
                zs = z_hit[on_wall]
                mat = np.full(on_wall.size, concrete, np.int64)
                rgb = sample_material(self.bank, mat, t_wall[on_wall], alt - zs, zs / m.fx)
                img[block[on_wall]] = rgb * np.float32(0.55 * 255.0)
        image = np.clip(img, 0, 255).astype(np.uint8).reshape(m.height, m.width, 3)
        return image, zbuf.reshape(H, W)


#: the flight stays this far above every obstacle top it passes near (m), horizontally
#: within this of the top's edge: a canopy seen from a few metres fills the whole image
#: and cannot be located, from 8 m it is a disc with its rim in view
CLEARANCE_M = 8.0
CLEARANCE_XY_M = 5.0
#: the survey covers the ground route plus this much on each side (m): the ground lidar's
#: reach, so every tree the ground robot maps is under the survey
SURVEY_MARGIN_M = 7.0
#: neighbouring survey lines' image footprints overlap by this fraction at the lowest altitude
SURVEY_OVERLAP = 0.3


def companion_route(
    world: World, duration_s: float, cfg: SimulationConfig, ground_rng: np.random.Generator
) -> FloatArray:
    """The route ``(N, 2)`` the ground robot of this seed plans for ``duration_s`` seconds.

    Same loop length and generator state as ``datasets_synthetic.ground.drive``.
    """
    loop_len = max(15.0, min(0.45 * duration_s * cfg.max_speed, 250.0))
    return plan_loop(world, ground_rng, loop_len)


def survey_route(world: World, area: FloatArray, cfg: SimulationConfig) -> FloatArray:
    """A closed back-and-forth survey route ``(N, 2)`` over the points ``area`` (+ margin).

    Parallel lines along the area's long axis, ``SURVEY_OVERLAP`` of a swath apart at the
    minimum altitude, flown there and back; clipped to the world's bounds.
    """
    pts = np.asarray(area, np.float64)
    centre = pts.mean(axis=0)
    # the area's long axis (principal direction): lines run along it
    _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
    ax = vt[0]
    nrm = np.array([-ax[1], ax[0]])
    u, v = (pts - centre) @ ax, (pts - centre) @ nrm
    u0, u1 = float(u.min()) - SURVEY_MARGIN_M, float(u.max()) + SURVEY_MARGIN_M
    v0, v1 = float(v.min()) - SURVEY_MARGIN_M, float(v.max()) + SURVEY_MARGIN_M
    swath = 2 * cfg.aerial_altitude_min * math.tan(math.radians(cfg.aerial_camera_hfov_deg) / 2)
    spacing = max(2.0, (1.0 - SURVEY_OVERLAP) * swath)
    n_lines = max(2, math.ceil((v1 - v0) / spacing) + 1)
    wps = []
    for i, vv in enumerate(np.linspace(v0, v1, n_lines)):
        a, b = (u0, u1) if i % 2 == 0 else (u1, u0)
        wps += [centre + a * ax + vv * nrm, centre + b * ax + vv * nrm]
    there = np.array(wps)
    # there and back: the return flies the lines in the opposite direction, a loop
    loop = np.concatenate([there, there[::-1][1:]])
    x0, y0, x1, y1 = world.bounds
    loop = np.clip(loop, [x0 + 1.0, y0 + 1.0], [x1 - 1.0, y1 - 1.0])
    # densify: the flight integrator interpolates along the polyline's arc length
    out = [loop[:1]]
    for p, q in itertools.pairwise(loop):
        n = max(1, math.ceil(float(np.hypot(*(q - p))) / 0.5))
        out.append(p + np.linspace(0, 1, n + 1)[1:, None] * (q - p))
    route = np.concatenate(out)
    keep = np.concatenate([[True], np.any(np.diff(route, axis=0) != 0, axis=1)])
    return route[keep]


def obstacle_ceiling(world: World, xy: FloatArray) -> FloatArray:
    """Height of the tallest obstacle top within ``CLEARANCE_XY_M`` of each point (0: none)."""
    out = np.zeros(xy.shape[0])
    tops = np.maximum(world.cyl_radius, world.cyl_canopy)
    for (cx, cy), r, h in zip(world.cyl_xy, tops, world.cyl_height, strict=True):
        near = np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) <= r + CLEARANCE_XY_M
        out[near] = np.maximum(out[near], h)
    for (x1, y1, x2, y2), h in zip(world.walls, world.wall_height, strict=True):
        d = np.array([x2 - x1, y2 - y1])
        t = np.clip(((xy - [x1, y1]) @ d) / max(float(d @ d), 1e-12), 0, 1)
        dist = np.hypot(*(xy - ([x1, y1] + t[:, None] * d)).T)
        out[dist <= CLEARANCE_XY_M] = np.maximum(out[dist <= CLEARANCE_XY_M], h)
    for poly, h in world.buildings():
        cen = poly.mean(axis=0)
        rad = float(np.max(np.hypot(*(poly - cen).T))) + CLEARANCE_XY_M
        near = np.hypot(*(xy - cen).T) <= rad
        out[near] = np.maximum(out[near], h)
    return out


def _fly(
    world: World,
    duration_s: float,
    rng: np.random.Generator,
    cfg: SimulationConfig,
    ground_rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Truth on the 10 ms grid: poses ``(N, 3)``, altitude, body velocity ``(N, 2)``, yaw rate."""
    route = survey_route(world, companion_route(world, duration_s, cfg, ground_rng), cfg)
    seg = np.hypot(*np.diff(route, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if total <= 0:
        raise SimulationError(f"world {world.name}: could not plan an aerial route")
    n = round(duration_s * 1e9 / STEP_NS) + 1
    t = np.arange(n) * (STEP_NS / 1e9)
    # speed ramps up over 3 s; arc length along the (repeated) loop
    speed = cfg.aerial_speed * np.clip(t / 3.0, 0, 1)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    q = s % total
    # smooth the route (moving average over ~4 m) so that the heading turns gradually
    xs = np.interp(q, cum, route[:, 0])
    ys = np.interp(q, cum, route[:, 1])
    k = max(1, round(4.0 / max(cfg.aerial_speed, 0.1) / (STEP_NS / 1e9)))
    ker = np.ones(k) / k
    xs = np.convolve(np.pad(xs, (k // 2, k - 1 - k // 2), mode="edge"), ker, mode="valid")
    ys = np.convolve(np.pad(ys, (k // 2, k - 1 - k // 2), mode="edge"), ker, mode="valid")
    vx, vy = np.gradient(xs, t), np.gradient(ys, t)
    heading = np.unwrap(np.arctan2(vy, vx))
    d0 = route[min(3, len(route) - 1)] - route[0]
    h0 = math.atan2(d0[1], d0[0])
    moving = np.hypot(vx, vy) > 0.05
    heading = np.where(moving, heading, h0)
    heading = np.unwrap(heading)
    yaw = np.convolve(np.pad(heading, (k // 2, k - 1 - k // 2), mode="edge"), ker, mode="valid")
    yaw_rate = np.gradient(yaw, t)
    # altitude: a smooth random profile between the limits
    lo, hi = cfg.aerial_altitude_min, cfg.aerial_altitude_max
    n_knots = max(3, int(duration_s / 15.0) + 2)
    knots = rng.uniform(lo + 2, hi - 2, n_knots) if hi - lo > 4 else np.full(n_knots, (lo + hi) / 2)
    kt = np.linspace(0, t[-1], n_knots)
    f = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, n_knots - 2)
    w = (t - kt[f]) / np.maximum(kt[f + 1] - kt[f], 1e-9)
    w = 0.5 - 0.5 * np.cos(np.pi * np.clip(w, 0, 1))
    alt = knots[f] * (1 - w) + knots[f + 1] * w
    # fly over the obstacles (trees, roofs): climb before them, descend after; the moving
    # average of a running maximum over the same window never dips below the floor
    floor = obstacle_ceiling(world, np.stack([xs, ys], axis=1)) + CLEARANCE_M
    if float(floor.max()) > CLEARANCE_M:
        win = max(1, round(3.0 / (STEP_NS / 1e9)))
        floor = ndimage.maximum_filter1d(floor, size=win, mode="nearest")
        floor = ndimage.uniform_filter1d(floor, size=win, mode="nearest")
        alt = np.maximum(alt, floor)
    c, sn = np.cos(yaw), np.sin(yaw)
    body = np.stack([c * vx + sn * vy, -sn * vx + c * vy], axis=1)
    poses = np.stack([xs, ys, yaw], axis=1)
    return poses, alt, body, yaw_rate


def _odometry(
    stamps: NDArray[np.int64], body: FloatArray, yaw_rate: FloatArray, rng: np.random.Generator
) -> FloatArray:
    """Integrate noisy body velocity and yaw rate from the identity."""
    n = stamps.shape[0]
    dt = np.diff(stamps.astype(np.float64)) / 1e9
    vb = body + np.array([rng.normal(0, 0.02), rng.normal(0, 0.02)]) + rng.normal(0, 0.05, (n, 2))
    vb *= 1.0 + rng.normal(0, 0.01)
    wr = yaw_rate + rng.normal(0, 0.003) + rng.normal(0, 0.01, n)
    th = np.concatenate([[0.0], np.cumsum(0.5 * (wr[1:] + wr[:-1]) * dt)])
    c, s = np.cos(th), np.sin(th)
    vx = c * vb[:, 0] - s * vb[:, 1]
    vy = s * vb[:, 0] + c * vb[:, 1]
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return np.stack([x, y, th], axis=1)


def simulate_aerial(
    world: World,
    duration_s: float,
    seed: int,
    cfg: SimulationConfig,
    rngs: dict[str, np.random.Generator],
    progress: ProgressFn,
) -> Run:
    if not (0 < cfg.aerial_altitude_min <= cfg.aerial_altitude_max):
        raise SimulationError("simulation: need 0 < aerial_altitude_min <= aerial_altitude_max")
    from datasets_synthetic.simulate import _config_dict, truth_grid, truth_rasters

    progress(0, 3)
    # a copy: the ground robot's route generator is read, not consumed
    ground_rng = copy.deepcopy(rngs["route"])
    poses, alt, body, yaw_rate = _fly(world, duration_s, rngs["aerial"], cfg, ground_rng)
    stamps = np.arange(poses.shape[0], dtype=np.int64) * STEP_NS
    progress(1, 3)

    def every(rate: float) -> NDArray[np.int64]:
        step = max(1, round(1e9 / rate / STEP_NS))
        return np.arange(0, poses.shape[0], step)

    io = every(cfg.aerial_odometry_rate_hz)
    odom = _odometry(stamps[io], body[io], yaw_rate[io], rngs["aerial"])
    ia = every(cfg.altimeter_rate_hz)
    arng = rngs["altimeter"]
    bias = np.cumsum(arng.normal(0, 0.01, ia.shape[0])) + arng.normal(0, 0.2)
    altimeter = AltimeterSamples(
        stamps[ia], alt[ia] + bias + arng.normal(0, cfg.altimeter_sigma, ia.shape[0])
    )
    cameras = {}
    ic = every(cfg.aerial_camera_rate_hz)
    if cfg.camera:
        model = down_camera_model(cfg)
        renderer = DownRenderer(world, model)
        pa = np.concatenate([poses[ic], alt[ic, None]], axis=1)
        cameras["down"] = lazy_stream("down", model, stamps[ic], pa, renderer.render)
    keep = np.union1d(np.union1d(io, ia), ic if cfg.camera else io)
    grid = truth_grid(world, cfg.truth_resolution)
    terrain, nav = truth_rasters(world, grid)
    truth = GroundTruth(
        trajectory=Trajectory(stamps[keep], poses[keep]),
        landmarks=world.landmark_table(),
        grid=grid,
        terrain=terrain,
        navigable=nav,
        altitude=alt[keep],
    )
    progress(3, 3)
    return Run(
        platform="aerial",
        robot="aerial",
        seed=seed,
        world=world.name,
        odometry=Trajectory(stamps[io], odom),
        altimeter=altimeter,
        cameras=cameras,
        truth=truth,
        info={
            "simulator": "datasets_synthetic",
            "world": world.name,
            "duration_s": duration_s,
            "config": _config_dict(replace(cfg, duration_s=duration_s, seed=seed)),
        },
    )


def with_crowns(run: Run, world: World, crowns: str) -> Run:
    """A copy of the aerial ``run`` whose ``down`` camera draws the cylinders as
    ``crowns`` (:data:`CROWN_MODES`; see :class:`DownRenderer`), at the same stamps and
    true poses; everything else is shared with ``run``."""
    cam = run.cameras.get("down")
    truth = run.truth
    if run.platform != "aerial" or cam is None or truth is None or truth.altitude is None:
        raise SimulationError("with_crowns: needs a simulated aerial run with its down camera")
    renderer = DownRenderer(world, cam.model, crowns)
    rows = np.searchsorted(truth.trajectory.stamps, cam.stamps)
    pa = np.concatenate([truth.trajectory.poses[rows], truth.altitude[rows, None]], axis=1)
    stream = lazy_stream("down", cam.model, cam.stamps, pa, renderer.render)
    return replace(run, cameras={**run.cameras, "down": stream})
