"""The forward camera: world-anchored textures, ORB features and their agreement with truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets_synthetic import SimulationConfig, load_world, simulate
from datasets_synthetic.camera import ForwardRenderer, forward_camera_model


def _grey(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


@pytest.mark.parametrize(("world", "seed"), [("office", 0), ("park", 1), ("plaza", 2)])
def test_textures_are_anchored_to_the_world(world: str, seed: int) -> None:
    """A pure rotation about the camera centre maps pixels by a known warp, at any depth."""
    w = load_world(world)
    model = forward_camera_model(SimulationConfig())
    r = ForwardRenderer(w, model)
    run = simulate(world, duration_s=6.0, seed=seed, config=SimulationConfig(camera=False))
    rng = np.random.default_rng(seed)
    cam_x = model.robot_from_camera[0, 3]
    diffs, base = [], []
    for k in (1000, 3000, 5000):
        p = run.truth.trajectory.poses[k]  # type: ignore[union-attr]
        d = rng.uniform(0.03, 0.08) * rng.choice([-1, 1])
        # rotate the robot about the camera centre by d
        cx, cy = p[0] + cam_x * math.cos(p[2]), p[1] + cam_x * math.sin(p[2])
        q = np.array([cx - cam_x * math.cos(p[2] + d), cy - cam_x * math.sin(p[2] + d), p[2] + d])
        a, b = _grey(r.render(p)), _grey(r.render(q))
        u1 = rng.uniform(40, model.width - 40, 4000)
        v1 = rng.uniform(10, model.height - 10, 4000)
        a1 = (u1 - model.cx) / model.fx
        a2 = np.tan(np.arctan(a1) + d)  # columns move right when the camera turns left
        b1 = (v1 - model.cy) / model.fy
        u2 = model.cx + model.fx * a2
        v2 = model.cy + model.fy * b1 * np.sqrt(1 + a2**2) / np.sqrt(1 + a1**2)
        ok = (u2 > 1) & (u2 < model.width - 2) & (v2 > 1) & (v2 < model.height - 2)
        va = a[v1[ok].astype(int), u1[ok].astype(int)]
        vb = b[np.rint(v2[ok] - 0.5).astype(int), np.rint(u2[ok] - 0.5).astype(int)]
        diffs.append(np.median(np.abs(va - vb)))
        base.append(np.median(np.abs(va - rng.permutation(vb))))
    assert np.median(diffs) < 6.0
    assert np.median(base) > 3 * np.median(diffs)


def _sampson(K: np.ndarray, T21: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    R, t = T21[:3, :3], T21[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ (tx @ R) @ Ki
    x1 = np.c_[p1, np.ones(len(p1))]
    x2 = np.c_[p2, np.ones(len(p2))]
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.sum(x2 * Fx1, 1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def _world_from_cam(pose: np.ndarray, T: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    W = np.eye(4)
    W[:2, :2] = [[c, -s], [s, c]]
    W[:2, 3] = pose[:2]
    return W @ T


@pytest.mark.parametrize(
    ("world", "seed"),
    [("office", 0), ("park", 1), ("plaza", 2), pytest.param("campus", 3, marks=pytest.mark.slow)],
)
def test_orb_features_are_plentiful_and_matches_agree_with_true_motion(
    world: str, seed: int
) -> None:
    """Issue 3's bounds on every named world: typical frames (the median of 50 frame
    pairs) give >= 150 cv2 ORB keypoints (500 features) and >= 50 % of them are matched
    (0.75 ratio test) in the next frame, the robot having moved <= 0.3 m; the matches
    obey the epipolar geometry of the true motion."""
    cv2 = pytest.importorskip("cv2")
    run = simulate(world, duration_s=60.0, seed=seed)
    cam = run.cameras["front"]
    truth = run.truth.trajectory  # type: ignore[union-attr]
    orb = cv2.ORB_create(500)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    kps, fracs, agree = [], [], []
    for i in range(3, len(cam) - 1, 6):
        pi, pj = truth.interpolate(cam.stamps[[i, i + 1]])
        assert np.hypot(*(pi[:2] - pj[:2])) <= 0.3
        g1 = cv2.cvtColor(np.ascontiguousarray(cam.frame(i).image), cv2.COLOR_RGB2GRAY)
        g2 = cv2.cvtColor(np.ascontiguousarray(cam.frame(i + 1).image), cv2.COLOR_RGB2GRAY)
        k1, d1 = orb.detectAndCompute(g1, None)
        k2, d2 = orb.detectAndCompute(g2, None)
        kps.append(len(k1))
        if d1 is None or d2 is None or len(k2) < 2:
            fracs.append(0.0)
            continue
        ms = [
            m[0]
            for m in bf.knnMatch(d1, d2, k=2)
            if len(m) == 2 and m[0].distance < 0.75 * m[1].distance
        ]
        fracs.append(len(ms) / max(len(k1), 1))
        if len(ms) >= 10:
            T = cam.model.robot_from_camera
            T21 = np.linalg.inv(_world_from_cam(pj, T)) @ _world_from_cam(pi, T)
            p1 = np.array([k1[m.queryIdx].pt for m in ms])
            p2 = np.array([k2[m.trainIdx].pt for m in ms])
            agree.append(float(np.mean(_sampson(cam.model.K, T21, p1, p2) < 2.0)))
    assert len(fracs) >= 45
    assert np.median(kps) >= 150
    assert np.median(fracs) >= 0.5
    assert np.median(agree) > 0.9  # matches obey the epipolar geometry of the true motion
