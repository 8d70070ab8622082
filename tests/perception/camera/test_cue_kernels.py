"""The compiled terrain-cue statistics (``perception.camera._cue_kernels``) against the
numpy code they replaced (kept here as the reference): bit for bit, on rendered and
random images, every patch size, the ground and the aerial camera, with patch heights."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from perception.camera._cue_kernels import _sum
from perception.camera.terrain_cues import _patch_geometry, ground_cues
from perception.config import CameraConfig, CueConfig
from semslam.core.records import CameraFrame, CameraModel
from semslam.core.se2 import Pose2
from tests.perception.camera.cameras import downward_camera, forward_camera
from tests.perception.camera.scenes import ground, render


def _reference(
    image: np.ndarray, camera: CameraModel, altitude: float, p: int, limit: float, lift=None
) -> np.ndarray:
    """The ``(N, 17)`` features as ``ground_cues`` computed them with numpy (7c86176)."""
    img = image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    rows, cols = camera.height // p, camera.width // p
    depth = -altitude - float(camera.robot_from_camera[2, 3])
    if lift is None:
        geo = _patch_geometry(camera, p, depth, limit)
    else:
        geo = _patch_geometry(
            camera,
            p,
            depth + np.nan_to_num(lift.ravel(), nan=0.0),
            limit,
            np.isfinite(lift.ravel()),
        )
    okr = geo.ok.reshape(rows, cols)
    used = np.flatnonzero(okr.any(axis=1))
    r0, r1 = int(used[0]), int(used[-1]) + 1
    top_px, bottom_px = r0 * p, r1 * p
    pad0 = 1 if top_px > 0 else 0
    pad1 = 1 if r1 < rows else 0
    sel = okr[r0:r1].ravel()
    rows = r1 - r0
    crop = img[top_px:bottom_px, : cols * p].astype(np.float32)
    hsv = cv2.cvtColor(img[top_px:bottom_px, : cols * p], cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    g_ctx = grey[top_px - pad0 : bottom_px + pad1, : cols * p].astype(np.float32)
    inner = slice(pad0, pad0 + bottom_px - top_px)
    g = g_ctx[inner]
    gx = cv2.Sobel(g_ctx, cv2.CV_32F, 1, 0, ksize=3)[inner] / 8.0
    gy = cv2.Sobel(g_ctx, cv2.CV_32F, 0, 1, ksize=3)[inner] / 8.0
    grad = np.sqrt(gx * gx + gy * gy)

    def blocks(a: np.ndarray) -> np.ndarray:
        return (
            a.reshape(rows, p, cols, p, -1)
            .transpose(0, 2, 1, 3, 4)
            .reshape(rows * cols, p * p, -1)[sel]
        )

    rgb = blocks(crop).mean(axis=1)
    cb = blocks(crop)
    hb = blocks(hsv)
    hue = hb[:, :, 0] * (2 * math.pi / 256.0)
    sat = hb[:, :, 1] / 255.0
    wsum = np.maximum(sat.sum(axis=1), 1e-6)
    hue_cos = (sat * np.cos(hue)).sum(axis=1) / wsum
    hue_sin = (sat * np.sin(hue)).sum(axis=1) / wsum
    mean_sat = sat.mean(axis=1)
    gb = blocks(g[:, :, None])[:, :, 0]
    gmean = np.maximum(gb.mean(axis=1), 1.0)
    chrom = cb / np.maximum(cb.sum(axis=2, keepdims=True), 1.0)
    lap = cv2.Laplacian(g_ctx, cv2.CV_32F, ksize=1)[inner]
    gxx = blocks((gx * gx)[:, :, None])[:, :, 0].mean(axis=1)
    gyy = blocks((gy * gy)[:, :, None])[:, :, 0].mean(axis=1)
    gxy = blocks((gx * gy)[:, :, None])[:, :, 0].mean(axis=1)
    coherence = np.sqrt((gxx - gyy) ** 2 + 4 * gxy**2) / np.maximum(gxx + gyy, 1e-3)
    q = 4 if p % 4 == 0 and p >= 8 else 1
    coarse = gb.reshape(-1, p // q, q, p // q, q).mean(axis=(2, 4)).reshape(gb.shape[0], -1)
    p10, p90 = np.percentile(gb, [10, 90], axis=1)
    feats = np.column_stack(
        [
            hue_cos * mean_sat,
            hue_sin * mean_sat,
            mean_sat,
            hb[:, :, 2].mean(axis=1) / 255.0,
            rgb,
            gb.std(axis=1) / 255.0,
            blocks(grad[:, :, None]).mean(axis=1)[:, 0] / 255.0,
            chrom.std(axis=1).mean(axis=1) * 10.0,
            p10 / gmean,
            p90 / gmean,
            blocks(np.abs(lap)[:, :, None]).mean(axis=1)[:, 0] / 255.0,
            coherence,
            coarse.std(axis=1) / 255.0,
        ]
    )
    return np.column_stack([feats, geo.view]).astype(np.float64)


def _scene(seed: int) -> list:
    rng = np.random.default_rng(seed)
    squares = rng.integers(0, 256, (40, 40, 3)).astype(np.uint8)
    tex = np.repeat(np.repeat(squares, 50, axis=0), 50, axis=1)
    noise = rng.integers(-40, 41, tex.shape)
    tex = np.clip(tex.astype(int) + noise, 0, 255).astype(np.uint8)
    return [ground(rng, 0.0, 0.0, 40.0, 40.0, 0.02, image=tex)]


def _check(
    image: np.ndarray, camera: CameraModel, altitude: float, p: int, limit: float, lift=None
):
    cfg = CameraConfig(cues=CueConfig(patch_px=p))
    cues = ground_cues(CameraFrame(0, image), camera, Pose2(), altitude, cfg, limit, lift)
    want = _reference(image, camera, altitude, p, limit, lift)
    assert len(cues) > 0 and cues.features.shape == want.shape
    for j in range(want.shape[1]):
        assert cues.features[:, j].tobytes() == want[:, j].tobytes(), cues.feature_names[j]


@pytest.mark.parametrize("p", [16, 8, 12, 6, 20, 32])
def test_ground_camera_statistics_are_numpys_bit_for_bit(p: int) -> None:
    cam = forward_camera()
    for seed in range(3):
        image = render(_scene(seed), cam, Pose2(20.0, 20.0, 0.4 * seed))
        _check(image, cam, 0.0, p, 8.0)
    # all hues, saturations and levels; a grey image; a near-uniform one
    rng = np.random.default_rng(9)
    _check(rng.integers(0, 256, (240, 320, 3)).astype(np.uint8), cam, 0.0, p, math.inf)
    _check(rng.integers(0, 256, (240, 320)).astype(np.uint8), cam, 0.0, p, 5.0)
    flat = np.full((240, 320, 3), 90, np.uint8)
    flat[::7, ::5] = 91
    _check(flat, cam, 0.0, p, 8.0)


def test_aerial_statistics_with_patch_heights_are_numpys_bit_for_bit() -> None:
    cam = downward_camera()
    rng = np.random.default_rng(4)
    image = render(_scene(4), cam, Pose2(20.0, 20.0, -0.4), 12.0)
    _check(image, cam, 12.0, 16, math.inf)
    lift = rng.uniform(0.0, 6.0, (cam.height // 16, cam.width // 16))
    lift[rng.random(lift.shape) < 0.2] = np.nan
    _check(image, cam, 12.0, 16, math.inf, lift)


def test_sums_follow_numpys_pairwise_order() -> None:
    rng = np.random.default_rng(0)
    for n in [*range(0, 300), 511, 1000, 1024, 4097]:
        a = (rng.standard_normal(n) * 10 ** rng.uniform(-3, 3, n)).astype(np.float32)
        assert np.float32(_sum(a, n)).tobytes() == a.sum().tobytes(), n
