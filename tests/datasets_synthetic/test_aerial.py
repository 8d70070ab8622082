"""The aerial robot: downward pixels land on the right world points; flight, odometry, altimeter."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from datasets_synthetic import SimulationConfig, simulate
from datasets_synthetic.aerial import (
    CLEARANCE_M,
    DownRenderer,
    down_camera_model,
    obstacle_ceiling,
)
from datasets_synthetic.builder import WorldBuilder
from datasets_synthetic.world import World
from datasets_synthetic.worlds import load_world
from semslam.core.records import CameraModel
from semslam.core.se2 import between_poses


@functools.lru_cache(maxsize=1)
def _chequer() -> World:
    b = WorldBuilder("chequer", -30, -30, 30, 30, base="sand", texture_seed=3)
    for i in range(-30, 30):
        for j in range(-30, 30):
            if (i + j) % 2 == 0:
                b.box(i, j, i + 1, j + 1, "water")
    b.cylinder(29.0, 29.0, 0.1, 0.5, "post")
    return b.build()


@functools.lru_cache(maxsize=1)
def _renderer() -> tuple[CameraModel, DownRenderer]:
    model = down_camera_model(SimulationConfig())
    return model, DownRenderer(_chequer(), model)


def _ground_point(model, pose: np.ndarray, alt: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """World (x, y) seen by pixels, from the published intrinsics and extrinsics only."""
    rays = np.linalg.inv(model.K) @ np.stack([u, v, np.ones_like(u)])
    robot = model.robot_from_camera[:3, :3] @ rays
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ robot
    t = -(alt + model.robot_from_camera[2, 3]) / world[2]
    return np.stack([pose[0] + t * world[0], pose[1] + t * world[1]], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aerial_pixels_project_to_the_right_world_points(seed: int) -> None:
    model, renderer = _renderer()
    rng = np.random.default_rng(seed)
    for _ in range(3):
        pose = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
        alt = float(rng.uniform(10, 30))
        img = renderer.render(np.append(pose, alt)).astype(int)
        u = rng.uniform(5, model.width - 5, 3000)
        v = rng.uniform(5, model.height - 5, 3000)
        xy = _ground_point(model, pose, alt, u, v)
        frac = xy - np.floor(xy)
        inner = np.all((frac > 0.12) & (frac < 0.88), axis=1)  # away from square edges
        water = (np.floor(xy[:, 0]) + np.floor(xy[:, 1])) % 2 == 0
        px = img[v.astype(int), u.astype(int)]
        looks_water = px[:, 2] > px[:, 0]
        agree = (looks_water == water)[inner]
        assert inner.sum() > 500
        assert agree.mean() > 0.98


@pytest.mark.parametrize(
    ("world", "seed"), [("park", 0), pytest.param("campus", 1, marks=pytest.mark.slow)]
)
def test_aerial_flight_altitude_navigability_and_sensors(world: str, seed: int) -> None:
    cfg = SimulationConfig(camera=False)
    run = simulate(world, "aerial", duration_s=60.0, seed=seed, config=cfg)
    truth = run.truth
    assert truth is not None and truth.altitude is not None
    assert run.platform == "aerial" and run.encoders is None and run.lidar is None
    assert 10.0 <= truth.altitude.min() and truth.altitude.max() <= 40.0
    # the survey overflies trees and roofs: it must stay clear above every obstacle top
    ceiling = obstacle_ceiling(load_world(world), truth.trajectory.poses[:, :2])
    assert (truth.altitude >= ceiling + CLEARANCE_M - 0.1).all()
    length = truth.trajectory.path_length()
    assert length > 100.0
    # odometry starts at the identity and drifts, but not wildly
    odo = run.odometry
    assert odo is not None and np.allclose(odo.poses[0], 0.0)
    true_rel = between_poses(
        np.repeat(truth.trajectory.poses[:1], len(odo), axis=0),
        truth.trajectory.interpolate(odo.stamps),
    )
    err = np.hypot(*(odo.poses[-1, :2] - true_rel[-1, :2]))
    assert 0.0005 * length < err < 0.1 * length
    alt = run.altimeter
    assert alt is not None
    true_alt = np.interp(alt.stamps, truth.trajectory.stamps, truth.altitude)
    assert 0.1 < np.std(alt.altitude - true_alt) < 1.5


def test_aerial_run_has_a_down_camera_with_canopies_in_view() -> None:
    run = simulate("park", "aerial", duration_s=5.0, seed=2)
    cam = run.cameras["down"]
    assert cam.model.width == 640 and cam.model.height == 480 and len(cam) >= 5
    img = cam.frame(len(cam) - 1).image
    assert img.shape == (480, 640, 3)
    assert img.std() > 10.0
