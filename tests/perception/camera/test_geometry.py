from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.camera import (
    Features,
    GeometryError,
    estimate_relative_pose,
    relative_pose_from_features,
    robot_bearings,
    rotation_angle,
    stereo_match,
    triangulate_bearings,
    undistort_points,
)
from perception.camera.geometry import b_from_a_extrinsics
from perception.config import CameraConfig
from semslam.core.records import CameraModel
from tests.conftest import shared_data
from tests.perception.camera.cameras import forward_camera
from tests.perception.camera.euroc import camera_model, frame_paths, read_grey


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _project(points: np.ndarray, cam: CameraModel) -> np.ndarray:
    uv = points[:, :2] / points[:, 2:]
    return np.column_stack([cam.fx * uv[:, 0] + cam.cx, cam.fy * uv[:, 1] + cam.cy])


def _features(pixels: np.ndarray, desc: np.ndarray) -> Features:
    n = pixels.shape[0]
    z = np.zeros(n)
    return Features(pixels, z, z, z, np.zeros(n, np.int64), desc, (320, 240))


def test_relative_pose_recovers_a_synthetic_motion_despite_outliers() -> None:
    rng = np.random.default_rng(0)
    cam = forward_camera()
    pts_a = np.column_stack(
        [rng.uniform(-4, 4, 400), rng.uniform(-2, 2, 400), rng.uniform(3, 12, 400)]
    )
    rotation = _rot(np.array([0.1, 1.0, 0.05]), np.radians(8.0))
    t = np.array([0.4, 0.05, 0.3])
    pts_b = pts_a @ rotation.T + t
    px_a = _project(pts_a, cam) + rng.normal(0, 0.3, (400, 2))
    px_b = _project(pts_b, cam) + rng.normal(0, 0.3, (400, 2))
    px_b[:120] = rng.uniform(0, 300, (120, 2))  # 30 % outliers
    desc = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    pose = relative_pose_from_features(_features(px_a, desc), _features(px_b, desc), cam)
    assert np.degrees(rotation_angle(pose.rotation @ rotation.T)) < 0.2
    angle = np.degrees(np.arccos(pose.translation @ (t / np.linalg.norm(t))))
    assert angle < 2.0
    assert 250 <= pose.inliers <= 285
    assert set(pose.matches.pairs[:, 0].tolist()).isdisjoint(range(120)) or (
        np.sum(pose.matches.pairs[:, 0] < 120) < 5
    )
    # a_from_b is the inverse motion
    m = pose.a_from_b()
    np.testing.assert_allclose(m[:3, :3] @ pose.rotation, np.eye(3), atol=1e-9)


def test_relative_pose_raises_with_too_few_matches() -> None:
    rng = np.random.default_rng(1)
    desc = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    f = _features(rng.uniform(0, 300, (6, 2)), desc)
    with pytest.raises(GeometryError):
        relative_pose_from_features(f, f, forward_camera())


def test_robot_bearings_follow_the_extrinsics() -> None:
    cam = forward_camera()
    az, el = robot_bearings(np.array([[cam.cx, cam.cy], [cam.cx + cam.fx, cam.cy]]), cam)
    np.testing.assert_allclose(az, [0.0, -np.pi / 4], atol=1e-9)
    np.testing.assert_allclose(el, [0.0, 0.0], atol=1e-9)
    # a pixel above the centre looks up
    _, el_up = robot_bearings(np.array([[cam.cx, cam.cy - cam.fy]]), cam)
    assert el_up[0] == pytest.approx(np.pi / 4)


def test_undistort_points_inverts_the_distortion_model() -> None:
    cam = CameraModel(
        752, 480, 458.0, 457.0, 367.0, 248.0, np.array([-0.28, 0.07, 2e-4, 2e-5, 0.0])
    )
    rng = np.random.default_rng(2)
    n = np.column_stack([rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.4, 0.4, 50)])
    k1, k2, p1, p2, _ = cam.distortion
    x, y = n[:, 0], n[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    px = np.column_stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy])
    np.testing.assert_allclose(undistort_points(px, cam), n, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-10, 10),
    y=st.floats(-10, 10),
    seed=st.integers(0, 2**16),
)
def test_triangulate_bearings_recovers_the_point(x: float, y: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    target = np.array([x, y])
    poses = np.column_stack(
        [rng.uniform(-15, 15, 6), rng.uniform(-15, 15, 6), rng.uniform(-np.pi, np.pi, 6)]
    )
    d = target - poses[:, :2]
    if np.min(np.linalg.norm(d, axis=1)) < 1.0:
        return
    bearings = np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2]
    xy, cov = triangulate_bearings(poses, bearings + rng.normal(0, 1e-3, 6), sigma=1e-3)
    assert np.linalg.norm(xy - target) < 0.2
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # the error is consistent with the covariance (chi2, 2 dof, generous)
    err = xy - target
    assert float(err @ np.linalg.solve(cov, err)) < 40.0


def test_triangulate_bearings_rejects_parallel_rays() -> None:
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(GeometryError):
        triangulate_bearings(poses, np.array([0.0, 0.0]))
    with pytest.raises(GeometryError):
        triangulate_bearings(poses[:1], np.array([0.0]))


@pytest.mark.realdata
def test_euroc_stereo_relative_pose_matches_the_calibration() -> None:
    root = shared_data("euroc_v1_01_easy")
    cam0, cam1 = camera_model(root / "cam0"), camera_model(root / "cam1")
    truth = b_from_a_extrinsics(cam0, cam1)  # cam1_from_cam0
    t_dir = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    cfg = CameraConfig(orb_features=2000)
    rot_err, t_err = [], []
    for left, right in list(zip(frame_paths(root, "cam0"), frame_paths(root, "cam1"), strict=True))[
        ::2
    ]:
        pose = estimate_relative_pose(read_grey(left), read_grey(right), cam0, cfg, camera_b=cam1)
        assert pose.inliers >= 300
        rot_err.append(np.degrees(rotation_angle(pose.rotation @ truth[:3, :3].T)))
        t_err.append(np.degrees(np.arccos(np.clip(pose.translation @ t_dir, -1, 1))))
    assert max(rot_err) < 1.0
    # The translation direction of this short baseline (0.11 m at ~2 m depth) has two
    # near-equal-cost solutions, ~1 deg and ~6.5 deg from the calibration: frames land in
    # either (the rotation stays within 0.3 deg in both).
    assert max(t_err) < 8.0
    assert float(np.median(t_err)) < 6.0
    assert min(t_err) < 2.0


@pytest.mark.realdata
def test_euroc_stereo_disparities_agree_with_the_rectified_calibration() -> None:
    root = shared_data("euroc_v1_01_easy")
    cam0, cam1 = camera_model(root / "cam0"), camera_model(root / "cam1")
    left, right = frame_paths(root, "cam0")[0], frame_paths(root, "cam1")[0]
    sm = stereo_match(
        read_grey(left), read_grey(right), cam0, cam1, CameraConfig(orb_features=2000)
    )
    assert len(sm) >= 300
    assert sm.baseline == pytest.approx(0.110, abs=0.002)
    # rectified rows agree to a fraction of a pixel: the calibration is consistent
    assert float(np.median(np.abs(sm.left[:, 1] - sm.right[:, 1]))) < 0.3
    assert np.all(sm.disparity > 0)
    # the room: depths between 0.5 m and 10 m, in front of the camera
    depth = sm.points[:, 2]
    assert 1.0 < float(np.median(depth)) < 4.0
    assert np.mean((depth > 0.5) & (depth < 15.0)) > 0.95
