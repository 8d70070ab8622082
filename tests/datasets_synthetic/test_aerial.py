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
    with_crowns,
)
from datasets_synthetic.builder import WorldBuilder
from datasets_synthetic.errors import SimulationError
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


@functools.lru_cache(maxsize=1)
def _one_tree() -> World:
    """Sand, and one tree at (8, 0): trunk 0.3 m, 15 m tall, canopy radius 3 m."""
    b = WorldBuilder("one_tree", -30, -30, 30, 30, base="sand", texture_seed=5)
    b.cylinder(8.0, 0.0, 0.3, 15.0, "tree", canopy=3.0)
    return b.build()


def _green(img: np.ndarray) -> np.ndarray:
    f = img.astype(int)
    return f[..., 1] - np.maximum(f[..., 0], f[..., 2]) > 20


def _seen_ground(model: CameraModel, pose: np.ndarray, alt: float) -> tuple[np.ndarray, ...]:
    v, u = np.mgrid[0 : model.height, 0 : model.width]
    xy = _ground_point(model, pose, alt, u.ravel(), v.ravel())
    return xy[:, 0].reshape(v.shape), xy[:, 1].reshape(v.shape)


def test_crowns_as_volumes_hide_the_ground_under_them_from_oblique_views() -> None:
    model = down_camera_model(SimulationConfig())
    world = _one_tree()
    disc, volume = DownRenderer(world, model), DownRenderer(world, model, crowns="volume")
    pose, alt = np.array([0.0, 0.0, 0.0]), 25.0
    gx, gy = _seen_ground(model, pose, alt)
    # pixels whose ground point lies within 1 m of the trunk: 8 m off the nadir, so their
    # rays pass below the canopy's top (at 15 m they are 3.2 m out) but through the crown
    under = np.hypot(gx - 8.0, gy) < 1.0
    assert under.sum() > 1000
    a, b = disc.render(np.append(pose, alt)), volume.render(np.append(pose, alt))
    assert _green(a)[under].mean() < 0.02  # a flat disc at the top: the sand under it shows
    assert _green(b)[under].mean() > 0.98  # a crown from 2.5 m up: leaves
    # seen from straight above, the canopy's top is the same in both
    above = np.array([8.0, 0.0, 0.3])
    ta, tb = disc.render(np.append(above, alt)), volume.render(np.append(above, alt))
    mid = (slice(200, 280), slice(280, 360))
    assert np.array_equal(ta[mid], tb[mid]) and _green(tb[mid]).all()


def test_a_crown_beside_the_footprint_at_its_height_shows_its_side() -> None:
    model = down_camera_model(SimulationConfig())
    world = _one_tree()
    # 9 m to the side at 25 m: at the canopy's height (10 m below the camera) the image
    # spans +-5.8 m sideways, the canopy starts 6 m out; its side reaches 2.5 m above ground
    pose, alt = np.array([8.0, -9.0, 0.0]), 25.0
    a = DownRenderer(world, model).render(np.append(pose, alt))
    b = DownRenderer(world, model, crowns="volume").render(np.append(pose, alt))
    assert _green(a).sum() == 0
    side = _green(b)
    assert side.sum() > 2000
    # on the image's left (the robot's left: +y, towards the tree) only
    assert side[:, : model.width // 2].sum() == side.sum()


def test_crown_mode_is_checked_and_a_run_can_be_redrawn_with_volumes() -> None:
    model = down_camera_model(SimulationConfig())
    with pytest.raises(SimulationError, match="crowns must be one of"):
        DownRenderer(_one_tree(), model, crowns="cone")
    run = simulate("park", "aerial", duration_s=3.0, seed=2)
    same = with_crowns(run, load_world("park"), "disc").cameras["down"]
    vol = with_crowns(run, load_world("park"), "volume").cameras["down"]
    cam = run.cameras["down"]
    assert np.array_equal(same.stamps, cam.stamps) and np.array_equal(vol.stamps, cam.stamps)
    assert np.array_equal(same.frame(2).image, cam.frame(2).image)
    # the park's crowns beside the flight show their sides
    assert any(not np.array_equal(vol.frame(i).image, cam.frame(i).image) for i in range(len(cam)))


@pytest.mark.parametrize("crowns", ["disc", "volume"])
def test_the_depth_rendered_with_the_image_is_that_of_the_surface_shown(crowns: str) -> None:
    """``render_with_depth``: the same image as ``render``, and each pixel's depth below
    the camera: the altitude on the ground, the altitude less the tree's height on its
    canopy's top, and between the top and the crown's base on a volume's side."""
    model = down_camera_model(SimulationConfig())
    r = DownRenderer(_one_tree(), model, crowns=crowns)
    pose_alt = np.array([8.0, -9.0, 0.0, 25.0])
    image, depth = r.render_with_depth(pose_alt)
    assert np.array_equal(image, r.render(pose_alt)) and depth.shape == image.shape[:2]
    leaves = _green(image)
    raised = depth < 25.0 - 1e-9
    assert np.allclose(depth[~raised], 25.0) and not leaves[~raised].any()
    # the crown's shaded side is mostly still green; the trunk lies hidden behind it
    assert leaves[raised].mean() > 0.9 if raised.any() else True
    if crowns == "volume":
        side = depth[raised]
        assert side.size > 2000 and np.all((side >= 10.0 - 1e-9) & (side <= 22.5 + 1e-9))
        assert np.ptp(side) > 5.0  # a side spans heights
    else:
        assert not raised.any()
    above = r.render_with_depth(np.array([8.0, 0.0, 0.3, 25.0]))[1]
    assert np.allclose(above[200:280, 280:360], 10.0)


def _one_building() -> World:
    """Sand, and one 15 m building over x 6..10, y -2..2."""
    b = WorldBuilder("one_building", -30, -30, 30, 30, base="sand", texture_seed=5)
    b.building([[6.0, -2.0], [10.0, -2.0], [10.0, 2.0], [6.0, 2.0]], 15.0)
    return b.build()


def test_volumes_draw_a_building_with_its_walls_so_oblique_rays_do_not_see_inside() -> None:
    """With ``crowns="volume"`` a ray that misses a roof meets the wall below it, not the
    ground inside the footprint, which a roof drawn alone (the disc mode) lets oblique
    views see under a 15 m roof."""
    model = down_camera_model(SimulationConfig())
    pose_alt = np.array([0.0, 0.0, 0.0, 25.0])
    solid = DownRenderer(_one_building(), model, crowns="volume")
    depth = solid.render_with_depth(pose_alt)[1]
    gx, gy = _seen_ground(model, pose_alt[:3], 25.0)
    inside = (gx > 6.5) & (gx < 9.5) & (np.abs(gy) < 1.5)
    assert inside.sum() > 1000
    # every pixel whose ground point lies inside the footprint shows the roof (10 m down)
    # or a wall (10-25 m down), none the ground
    assert np.all(depth[inside] < 25.0 - 1e-6) and np.all(depth[inside] >= 10.0 - 1e-6)
    wall = inside & (depth > 10.0 + 1e-6)
    assert wall.sum() > 500
    # the wall facing the camera is the one at x = 6: its points lie on that plane
    ix = np.flatnonzero(wall.ravel())
    v, u = np.divmod(ix, model.width)
    hit = _ground_point(model, pose_alt[:3], depth.ravel()[ix], u, v)
    assert np.allclose(hit[:, 0], 6.0, atol=1e-6)
    # seen from straight above only the roof shows
    top = solid.render_with_depth(np.array([8.0, 0.0, 0.0, 25.0]))
    assert np.allclose(top[1][200:280, 280:360], 10.0)
    # the roof alone: the ground inside the footprint shows to the oblique rays
    flat = DownRenderer(_one_building(), model).render_with_depth(pose_alt)[1]
    assert np.isclose(flat[inside], 25.0).mean() > 0.3 and np.array_equal(
        flat <= 10.0, depth <= 10.0
    )
