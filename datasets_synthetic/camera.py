"""Camera simulators (numpy only): the ground robot's forward pinhole and the aerial downward one.

Forward camera: the optical axis is horizontal, so every image column is one
horizontal ray. Each column is intersected with every wall, cylinder (tree trunks,
pillars, posts, poles) and tree canopy within range; the nearest few hits are kept as
depth layers and each pixel shows the first layer whose vertical extent covers it,
else the ground (orthophoto, when the pixel looks down) or the sky. Surfaces are
textured with world-anchored materials (:mod:`.textures`), so the same surface point
has the same colour in every frame. Frames are rendered lazily, one per index.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.textures import (
    MATERIALS,
    TILE,
    TILE_METRES,
    cylinder_materials,
    grain_atlas,
    ground_levels,
    periodic_noise,
    sample_ground_trilinear,
    sample_side_levels,
    side_atlas,
    texture_bank,
    trilinear_levels,
    wall_materials,
)
from datasets_synthetic.world import World
from semslam.core.classes import object_code
from semslam.core.records import CameraModel, CameraStream
from semslam.core.types import FloatArray, IntArray

#: trunks of trees end (and canopies begin) at this height (m)
TRUNK_HEIGHT = 2.5
LAYERS = 4


BLUR = 2


def optics(img: NDArray[np.float32], passes: int = 1) -> NDArray[np.float32]:
    """The lens's blur: ``passes`` of a separable [1, 2, 1] / 4 filter (edges replicated),
    applied at once as the binomial filter of ``2 * passes + 1`` taps."""
    if passes <= 0:
        return img
    taps = np.array([1.0], dtype=np.float64)
    for _ in range(passes):
        taps = np.convolve(taps, [0.25, 0.5, 0.25])
    out: NDArray[np.float32] = img
    for axis in (0, 1):
        out = ndimage.correlate1d(out, taps, axis=axis, mode="nearest")
    return out


def pinhole(width: int, height: int, hfov_deg: float) -> tuple[float, float, float, float]:
    """``fx, fy, cx, cy`` of a centred pinhole in OpenCV's convention: pixel ``i``'s
    centre is at coordinate ``i``, so the image centre is at ``(W - 1) / 2``. (Until 18
    Dec the models said ``W / 2`` while the renderers put pixel ``i`` at ``i + 0.5``: every
    bearing a consumer computed was half a pixel off, 1.9 % in the ground-plane
    odometry's scale.)"""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return f, f, (width - 1) / 2, (height - 1) / 2


def forward_camera_model(cfg: SimulationConfig, x: float = 0.15) -> CameraModel:
    fx, fy, cx, cy = pinhole(cfg.camera_width, cfg.camera_height, cfg.camera_hfov_deg)
    # OpenCV camera axes in the robot frame: z forward (robot x), x right (-y), y down (-z)
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [x, 0.0, cfg.camera_height_m]
    return CameraModel(
        cfg.camera_width,
        cfg.camera_height,
        fx,
        fy,
        cx,
        cy,
        robot_from_camera=T,
        rate_hz=cfg.camera_rate_hz,
    )


class ForwardRenderer:
    """Renders ``(H, W, 3)`` uint8 frames of ``world`` for a horizontal pinhole camera."""

    def __init__(self, world: World, model: CameraModel, max_dist: float = 40.0) -> None:
        self.world = world
        self.model = model
        self.max_dist = max_dist
        self.bank = texture_bank(world)
        self.atlas = side_atlas(self.bank)
        T = model.robot_from_camera
        self.cam_xy = T[:2, 3].copy()
        self.zc = float(T[2, 3])
        W, H = model.width, model.height
        self.a = ((np.arange(W) - model.cx) / model.fx).astype(np.float64)  # right
        #: half the horizontal angle spanned by the column rays, plus a margin (radians)
        self.half_fov = float(np.arctan(np.abs(self.a).max())) + 0.01
        self.b = ((np.arange(H) - model.cy) / model.fy).astype(np.float64)  # down
        self.b32 = self.b.astype(np.float32)
        # surfaces: walls, then cylinders (trunks), then canopies
        cyl_mat = cylinder_materials(world)
        tree = world.cyl_cls == object_code("tree")
        trunk_top = np.where(tree, np.minimum(world.cyl_height, TRUNK_HEIGHT), world.cyl_height)
        can = tree & (world.cyl_canopy > world.cyl_radius) & (world.cyl_height > TRUNK_HEIGHT)
        self.walls = world.walls
        ew = world.walls[:, 2:] - world.walls[:, :2]
        self.wall_n = (
            np.stack([-ew[:, 1], ew[:, 0]], axis=1)
            / np.maximum(np.hypot(ew[:, 0], ew[:, 1]), 1e-12)[:, None]
        )
        self.wall_z = np.stack([np.zeros(world.n_walls), world.wall_height], axis=1)
        self.wall_mat = wall_materials(world)
        self.c_xy = np.concatenate([world.cyl_xy, world.cyl_xy[can]])
        self.c_r = np.concatenate([world.cyl_radius, world.cyl_canopy[can]])
        self.c_z = np.concatenate(
            [
                np.stack([np.zeros(world.n_cylinders), trunk_top], axis=1),
                np.stack([np.full(int(can.sum()), TRUNK_HEIGHT), world.cyl_height[can]], axis=1),
            ]
        )
        self.c_mat = np.concatenate(
            [cyl_mat, np.full(int(can.sum()), MATERIALS.index("leaves"), dtype=np.int64)]
        )
        n_s = world.n_walls + self.c_xy.shape[0]
        # each surface shows its own part of its material's tile, mirrored or not, so that
        # two walls of one material do not look alike (perceptual aliasing made the loop
        # detector close false loops in office corridors)
        sid = np.arange(n_s)
        self.offset = (sid * 0.61803398875 * TILE_METRES) % TILE_METRES
        self.offset_z = (sid * 0.75487766625 * TILE_METRES + 1.7) % TILE_METRES
        self.sign_u = np.where(sid % 2 == 0, 1.0, -1.0)
        self.sign_z = np.where((sid // 2) % 2 == 0, 1.0, -1.0)
        self.leaves = MATERIALS.index("leaves")
        t = np.clip(-self.b, 0, 1)[:, None]
        sky = (1 - t) * np.array([200, 215, 235]) + t * np.array([95, 140, 210])
        self.sky = np.ascontiguousarray(
            np.broadcast_to(sky[:, None, :], (H, W, 3)), dtype=np.float32
        )
        # clouds: a band of noise over azimuth x elevation
        crng = np.random.default_rng(world.texture_seed + 31337)
        cn = periodic_noise(crng, 512, 1.3)
        self.clouds = (np.clip((cn - 0.45) * 2.2, 0, 1) * 0.85).astype(np.float32)
        self.col_az = -np.arctan(self.a)
        el = np.arctan2(-self.b[:, None], np.sqrt(1 + self.a[None, :] ** 2))[:, W // 2]
        self.row_el = np.clip((el / (math.pi / 2) * 511).astype(np.int64), 0, 511)
        self.sky_rows = np.flatnonzero(self.b < 0)
        # a cloud of density c turns the sky colour s into s + c * (245 - s)
        self.cloud_gap = np.float32(245.0) - self.sky[: self.sky_rows.size]
        # ground pixels: their point in the camera's horizontal frame is fixed, and so is
        # their footprint, hence their mip level; group them by level once
        rows = np.flatnonzero(self.b > 1e-6)
        mr, mc = np.meshgrid(rows, np.arange(W), indexing="ij")
        rr, cc = mr.ravel(), mc.ravel()
        sv = self.zc / self.b[rr]
        fwd, left = sv, -sv * self.a[cc]
        dist = np.hypot(fwd, left)
        lateral = dist / model.fx
        depth = dist * dist / (model.fy * self.zc)
        # the mip level follows the longer side of the footprint (the depth direction,
        # foreshortened at grazing angles): a finer level aliases, and aliased ground
        # texture gives ORB corners that do not survive the next frame
        fp = np.maximum(depth, lateral)
        keep = np.flatnonzero(dist < 3 * max_dist)
        self.g_levels = ground_levels(world, fp[keep])
        self.g_grain = grain_atlas(self.bank)
        self.g_flat = rr[keep] * W + cc[keep]
        self.g_fwd = np.ascontiguousarray(fwd[keep], dtype=np.float32)
        self.g_left = np.ascontiguousarray(left[keep], dtype=np.float32)
        self.g_fp = fp[keep]
        haze = np.clip(dist[keep] / 60.0, 0, 0.6)[:, None].astype(np.float32)
        self.g_haze = haze
        self.g_haze_rgb = haze * np.array([190, 205, 225], np.float32)

    def render(self, world_from_robot: FloatArray) -> NDArray[np.uint8]:
        m = self.model
        W, H = m.width, m.height
        x, y, th = (float(v) for v in world_from_robot)
        c, s = math.cos(th), math.sin(th)
        px = x + c * self.cam_xy[0] - s * self.cam_xy[1]
        py = y + s * self.cam_xy[0] + c * self.cam_xy[1]
        # unnormalised horizontal ray of each column: forward + a * right
        dx = c + self.a * s
        dy = s - self.a * c
        D2 = dx * dx + dy * dy
        R = self.max_dist
        # outward normals of the two boundary half-planes of the (slightly widened) view
        # wedge: left boundary at heading + half, right at heading - half
        half = self.half_fov
        nlx, nly = -math.sin(th + half), math.cos(th + half)
        nrx, nry = math.sin(th - half), -math.cos(th - half)
        # --- candidate hits per column: (W, K) parameters s (horizontal dist = s * |D|)
        cand_s: list[FloatArray] = []
        cand_u: list[FloatArray] = []
        cand_id: list[IntArray] = []
        cand_lo: list[FloatArray] = []
        cand_hi: list[FloatArray] = []
        wl = self.walls
        if wl.shape[0]:
            wmin = np.minimum(wl[:, :2], wl[:, 2:])
            wmax = np.maximum(wl[:, :2], wl[:, 2:])
            # view culling: a wall whose two ends lie outside the same boundary half-plane
            # of the horizontal field of view is outside it (no column ray can hit it)
            e1 = (wl[:, 0] - px) * nlx + (wl[:, 1] - py) * nly
            e2 = (wl[:, 2] - px) * nlx + (wl[:, 3] - py) * nly
            f1 = (wl[:, 0] - px) * nrx + (wl[:, 1] - py) * nry
            f2 = (wl[:, 2] - px) * nrx + (wl[:, 3] - py) * nry
            sel = np.flatnonzero(
                (wmin[:, 0] <= px + R)
                & (wmax[:, 0] >= px - R)
                & (wmin[:, 1] <= py + R)
                & (wmax[:, 1] >= py - R)
                & ((e1 <= 0) | (e2 <= 0))
                & ((f1 <= 0) | (f2 <= 0))
            )
            if sel.size:
                w = wl[sel]
                ax, ay = w[:, 0] - px, w[:, 1] - py
                ex, ey = w[:, 2] - w[:, 0], w[:, 3] - w[:, 1]
                den = dx[:, None] * ey[None, :] - dy[:, None] * ex[None, :]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (ax * ey - ay * ex)[None, :] / den
                    q = (ax[None, :] * dy[:, None] - ay[None, :] * dx[:, None]) / den
                ok = (np.abs(den) > 1e-12) & (t > 1e-6) & (q >= 0) & (q <= 1)
                cand_s.append(np.where(ok, t, np.inf))
                cand_u.append(q * np.hypot(ex, ey)[None, :])
                cand_id.append(np.broadcast_to(sel, (W, sel.size)))
                cand_lo.append(np.broadcast_to(self.wall_z[sel, 0], (W, sel.size)))
                cand_hi.append(np.broadcast_to(self.wall_z[sel, 1], (W, sel.size)))
        if self.c_xy.shape[0]:
            d2 = (self.c_xy[:, 0] - px) ** 2 + (self.c_xy[:, 1] - py) ** 2
            ox_, oy_ = self.c_xy[:, 0] - px, self.c_xy[:, 1] - py
            sel = np.flatnonzero(
                (d2 <= (R + self.c_r) ** 2)
                & (d2 > self.c_r**2)
                & (ox_ * nlx + oy_ * nly <= self.c_r)
                & (ox_ * nrx + oy_ * nry <= self.c_r)
            )
            if sel.size:
                cx, cy = self.c_xy[sel, 0] - px, self.c_xy[sel, 1] - py
                r = self.c_r[sel]
                proj = dx[:, None] * cx[None, :] + dy[:, None] * cy[None, :]
                disc = proj * proj - D2[:, None] * ((cx * cx + cy * cy) - r * r)[None, :]
                with np.errstate(invalid="ignore"):
                    t = (proj - np.sqrt(disc)) / D2[:, None]
                ok = (disc >= 0) & (t > 1e-6)
                t = np.where(ok, t, np.inf)
                cand_s.append(t)
                # the surface coordinate (arc length) is computed for the chosen layers only
                cand_u.append(np.broadcast_to(np.full(sel.size, np.nan), (W, sel.size)))
                cand_id.append(np.broadcast_to(self.walls.shape[0] + sel, (W, sel.size)))
                # canopies are ellipsoids: thinner towards their silhouette
                zlo, zhi = self.c_z[sel, 0], self.c_z[sel, 1]
                frac = np.sqrt(np.clip(disc, 0, None) / D2[:, None]) / r[None, :]
                bulge = np.where(self.c_mat[sel] == self.leaves, 1.0, 0.0)[None, :]
                shrink = 1.0 - bulge * (1.0 - np.sqrt(np.clip(frac, 0, 1)))
                mid, half = 0.5 * (zlo + zhi), 0.5 * (zhi - zlo)
                cand_lo.append(mid[None, :] - half[None, :] * shrink)
                cand_hi.append(mid[None, :] + half[None, :] * shrink)
        img = np.empty((H, W, 3), dtype=np.float32)
        # clouds: anchored to directions (the sky is at infinity)
        nc = self.clouds.shape[1]
        az = (th + self.col_az) % (2 * math.pi)
        ic = (az / (2 * math.pi) * nc).astype(np.int64) % nc
        ns = self.sky_rows.size  # the rows above the horizon: 0 .. ns - 1
        cl = np.take(self.clouds, self.row_el[:ns, None] * nc + ic[None, :])
        np.multiply(cl[:, :, None], self.cloud_gap, out=img[:ns])
        img[:ns] += self.sky[:ns]
        img[ns:] = self.sky[ns:]
        zc = self.zc
        b = self.b
        covered = np.zeros((H, W), dtype=bool)
        if cand_s:
            S = np.concatenate(cand_s, axis=1)
            U = np.concatenate(cand_u, axis=1)
            I = np.concatenate(cand_id, axis=1)
            ZL = np.concatenate(cand_lo, axis=1)
            ZH = np.concatenate(cand_hi, axis=1)
            k = min(LAYERS, S.shape[1])
            if S.shape[1] > k:
                order = np.argpartition(S, k - 1, axis=1)[:, :k]
                cols = np.arange(W)[:, None]
                sub = np.argsort(S[cols, order], axis=1)
                order = order[cols, sub]
            else:
                order = np.argsort(S, axis=1)
            cols = np.arange(W)[:, None]
            Sk, Uk, Ik = S[cols, order], U[cols, order], I[cols, order]
            ZLk, ZHk = ZL[cols, order], ZH[cols, order]
            # per column and layer: the arc coordinate on trunks and canopies (computed
            # for the drawn layers only) and the cosine of the incidence angle
            nw = self.walls.shape[0]
            fin = np.isfinite(Sk)
            ray_n = np.sqrt(D2)[:, None]
            COSk = np.ones(Sk.shape)
            on_wall = fin & (Ik < nw)
            if on_wall.any():
                wn = self.wall_n[Ik[on_wall]]
                wc = np.nonzero(on_wall)[0]
                COSk[on_wall] = np.abs(wn[:, 0] * dx[wc] + wn[:, 1] * dy[wc]) / ray_n[wc, 0]
            on_cyl = fin & (Ik >= nw)
            if on_cyl.any():
                ci = Ik[on_cyl] - nw
                cc_ = np.nonzero(on_cyl)[0]
                sv_ = Sk[on_cyl]
                hx = dx[cc_] * sv_ - (self.c_xy[ci, 0] - px)
                hy = dy[cc_] * sv_ - (self.c_xy[ci, 1] - py)
                Uk = Uk.copy()
                Uk[on_cyl] = (np.arctan2(hy, hx) + math.pi) * self.c_r[ci]
                hn = np.maximum(np.hypot(hx, hy), 1e-9)
                COSk[on_cyl] = np.abs(hx * dx[cc_] + hy * dy[cc_]) / (hn * ray_n[cc_, 0])
            # per layer and column, the rows whose ray height lies within the surface:
            # zlo <= zc - b * s <= zhi  <=>  (zc - zhi) / s <= b <= (zc - zlo) / s
            layer = np.full((H, W), -1, dtype=np.int8)
            rows = np.arange(H)[:, None]
            for li in range(k):
                sl = Sk[:, li]
                finite = np.isfinite(sl)
                if not finite.any():
                    break
                safe = np.where(finite, sl, 1.0)
                r0 = np.searchsorted(b, (zc - ZHk[:, li]) / safe, side="left")
                r1 = np.searchsorted(b, (zc - ZLk[:, li]) / safe, side="right")
                r1 = np.where(finite, r1, 0)
                hit = (layer < 0) & (rows >= r0[None, :]) & (rows < r1[None, :])
                layer[hit] = li
            covered = layer >= 0
            # everything but the height is a function of (column, layer): compute it per
            # (column, layer) and gather it per pixel from the flattened (W * k) arrays
            fin_cl = np.isfinite(Sk)
            if fin_cl.any():
                ids_cl = np.where(fin_cl, Ik, 0)
                mat_cl, off_cl = self._material(ids_cl.reshape(-1))
                s_cl = np.where(fin_cl, Sk, 0.0).reshape(-1)
                dist_cl = s_cl * np.repeat(np.sqrt(D2), k)
                # the texture footprint grows as 1 / cos(incidence) along an oblique
                # surface: a finer mip level would alias there
                fp_cl = dist_cl / (m.fx * np.maximum(COSk.reshape(-1), 0.2))
                l0_cl, w_cl = trilinear_levels(fp_cl, TILE_METRES / TILE, len(self.bank.side) - 1)
                # float32 surface coordinates: 4 micrometres at 40 m, half the traffic
                sid_cl = ids_cl.reshape(-1)
                su, sz = self.sign_u[sid_cl], self.sign_z[sid_cl]
                u_cl = su * np.where(fin_cl, Uk, 0.0).reshape(-1) + off_cl
                # every 4 m along a surface the tile also shifts vertically by 1.37 m (an
                # incommensurate step), so a long wall does not repeat every tile period
                zoff_cl = sz * zc + self.offset_z[sid_cl] + 1.37 * np.floor(u_cl / TILE_METRES)
                u_cl = u_cl.astype(np.float32)
                zoff_cl = zoff_cl.astype(np.float32)
                s32_cl = (sz * s_cl).astype(np.float32)
                shade_cl = (255.0 / (1.0 + 0.015 * dist_cl)).astype(np.float32)
                pix = np.flatnonzero(covered)
                rr = pix // W
                cl = (pix - rr * W) * k + layer.reshape(-1)[pix]
                z = np.take(zoff_cl, cl) - np.take(self.b32, rr) * np.take(s32_cl, cl)
                mat = np.take(mat_cl, cl)
                rgb = sample_side_levels(
                    self.bank,
                    self.atlas,
                    mat,
                    np.take(u_cl, cl),
                    z,
                    np.take(l0_cl, cl),
                    np.take(w_cl, cl),
                )
                rgb *= np.take(shade_cl, cl)[:, None]
                img.reshape(-1, 3)[pix] = rgb
        # ground: the ground pixels no object covers
        # float32 is exact enough (0.06 mm at 1 km) and halves the memory traffic
        c32, s32 = np.float32(c), np.float32(s)
        gx = np.float32(px) + c32 * self.g_fwd - s32 * self.g_left
        gy = np.float32(py) + s32 * self.g_fwd + c32 * self.g_left
        rgb = sample_ground_trilinear(self.world, self.bank, self.g_levels, gx, gy, self.g_grain)
        rgb -= self.g_haze * rgb
        rgb += self.g_haze_rgb
        flat = img.reshape(-1, 3)
        if covered.any():
            visible = ~np.take(covered.reshape(-1), self.g_flat)
            flat[np.compress(visible, self.g_flat)] = np.compress(visible, rgb, axis=0)
        else:
            flat[self.g_flat] = rgb
        return np.clip(optics(img, BLUR), 0, 255).astype(np.uint8)

    def _material(self, ids: IntArray) -> tuple[NDArray[np.int64], FloatArray]:
        nw = self.walls.shape[0]
        is_w = ids < nw
        mat = np.empty(ids.shape[0], dtype=np.int64)
        mat[is_w] = self.wall_mat[ids[is_w]]
        mat[~is_w] = self.c_mat[ids[~is_w] - nw]
        return mat, self.offset[ids]


#: renders one frame from one row of poses
Render = Callable[[FloatArray], NDArray[np.uint8]]


class _LazyFrames:
    """A ``CameraStream.reader`` that renders frame ``i`` when asked for path ``i``."""

    def __init__(self, render: Render, poses: FloatArray) -> None:
        self._render = render
        self._poses = poses

    def __call__(self, path: Path) -> NDArray[np.uint8]:
        i = int(Path(path).stem)
        return self._render(self._poses[i])


def lazy_stream(
    name: str, model: CameraModel, stamps: IntArray, poses: FloatArray, render: Render
) -> CameraStream:
    paths = tuple(Path(f"memory://{name}/{i:06d}.png") for i in range(stamps.shape[0]))
    return CameraStream(name, model, stamps, paths, _LazyFrames(render, np.array(poses)))


def forward_camera_stream(
    world: World,
    stamps: IntArray,
    poses: FloatArray,
    cfg: SimulationConfig,
    n_frames: int,
    seed: int,
) -> CameraStream:
    """The forward camera at ``camera_rate_hz``, offset half a lidar period from the scans."""
    del seed
    model = forward_camera_model(cfg)
    step = round(1000 / cfg.camera_rate_hz)
    first = min(step // 2, max(stamps.shape[0] - 1, 0))
    idx = np.arange(first, stamps.shape[0], step)[:n_frames]
    renderer = ForwardRenderer(world, model)
    return lazy_stream("front", model, stamps[idx], poses[idx], renderer.render)
