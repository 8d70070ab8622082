"""localize() on synthetic landmark maps: tracking from a known start, global localization
from an unknown start, and bad input."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from mapping.errors import MappingError
from mapping.localize import LocalizeConfig, localize
from mapping.merge.synthetic import ParkWorld, park_world
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import LabelledMap, MapLandmarks, SemanticLayers
from semslam.core.observations import LandmarkKind, PointObservations, ScanObservations
from semslam.core.se2 import Pose2, between_poses, wrap_angle


def landmark_map(world: ParkWorld, rng: np.random.Generator, sigma: float = 0.02) -> LabelledMap:
    n = world.tree_xy.shape[0]
    lms = MapLandmarks(
        np.arange(n),
        np.full(n, LandmarkKind.CYLINDER),
        np.full(n, 2),
        world.tree_xy + rng.normal(0, sigma, (n, 2)),
        world.tree_xy,
        world.trunk_radius,
        np.tile(np.eye(2) * sigma**2, (n, 1, 1)),
        np.zeros((n, 32), np.uint8),
        np.zeros(n, bool),
    )
    g: GridSpec = world.grid
    occ = world.occupied.astype(np.float32) * 0.9 + 0.05
    layers = SemanticLayers(
        g,
        occ,
        np.ones(g.shape, bool),
        world.terrain,
        np.ones(g.shape, np.float32),
        {},
        {},
        np.full(g.shape, -1, np.int16),
        (),
    )
    return LabelledMap(layers, lms)


def simulate(
    world: ParkWorld, rng: np.random.Generator, steps: int = 120, max_range: float = 12.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[ScanObservations]]:
    """A wandering path through the park; odometry with 3 % / 2 % noise; tree sightings."""
    w, h = world.grid.extent[1], world.grid.extent[3]
    t = np.arange(steps) * 0.5
    cx, cy = w / 2 + rng.uniform(-3, 3), h / 2 + rng.uniform(-3, 3)
    phase = rng.uniform(0, 2 * math.pi)
    x = cx + 0.35 * w * np.sin(0.05 * t + phase)
    y = cy + 0.3 * h * np.sin(0.08 * t + 2 * phase)
    th = np.arctan2(np.gradient(y), np.gradient(x))
    truth = np.c_[x, y, th]
    inc = between_poses(truth[:-1], truth[1:])
    d = np.hypot(inc[:, 0], inc[:, 1])
    noisy = (
        inc
        + rng.normal(0, 1, inc.shape) * np.c_[0.03 * d, 0.03 * d, 0.02 * np.abs(inc[:, 2]) + 0.002]
    )
    odo = np.vstack([np.zeros((1, 3)), noisy])
    scans = []
    for k in range(steps):
        rel = world.tree_xy - truth[k, :2]
        r = np.hypot(rel[:, 0], rel[:, 1])
        b = wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - truth[k, 2])
        seen = (r < max_range) & (rng.random(r.size) > 0.1)
        m = int(seen.sum())
        pts = PointObservations(
            np.full(m, LandmarkKind.CYLINDER),
            r[seen] + rng.normal(0, 0.03, m),
            b[seen] + rng.normal(0, 0.01, m),
            world.trunk_radius[seen],
            np.tile(np.diag([0.03**2, 0.01**2]), (m, 1, 1)),
        )
        scans.append(ScanObservations(int(k * 500_000_000), pts))
    stamps = (np.arange(steps) * 500_000_000).astype(np.int64)
    return stamps, truth, odo, scans


def _errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.hypot(est[:, 0] - truth[:, 0], est[:, 1] - truth[:, 1])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_global_localization_from_an_unknown_start_converges_quickly_and_tracks_within_10cm(
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    world = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
    m = landmark_map(world, rng)
    stamps, truth, odo, scans = simulate(world, rng)
    res = localize(m, stamps, odo, scans, config=LocalizeConfig(seed=seed))
    assert 0 <= res.converged_index <= 5
    err = _errors(res.trajectory.poses, truth)[res.converged_index :]
    assert err.max() <= 0.10, (err.max(), int(err.argmax()))
    dth = np.abs(wrap_angle(res.trajectory.poses[:, 2] - truth[:, 2]))[res.converged_index :]
    assert np.degrees(dth.max()) <= 2.0


@pytest.mark.parametrize("seed", [4, 5])
def test_tracking_from_a_known_start_stays_within_10cm(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
    m = landmark_map(world, rng)
    stamps, truth, odo, scans = simulate(world, rng, steps=80)
    start = Pose2.from_array(truth[0] + np.array([0.05, -0.05, 0.02]))
    res = localize(m, stamps, odo, scans, initial_pose=start)
    assert res.converged_index == 0
    assert _errors(res.trajectory.poses, truth).max() <= 0.10
    assert res.refined.all()


def test_odometry_alone_drifts_and_localization_does_not() -> None:
    rng = np.random.default_rng(9)
    world = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
    m = landmark_map(world, rng)
    stamps, truth, odo, scans = simulate(world, rng)
    from semslam.core.se2 import integrate_increments

    dead = integrate_increments(Pose2.from_array(truth[0]), odo[1:])
    res = localize(m, stamps, odo, scans, initial_pose=Pose2.from_array(truth[0]))
    assert _errors(dead, truth).max() > 5 * _errors(res.trajectory.poses, truth).max()


def test_localize_rejects_inconsistent_inputs() -> None:
    rng = np.random.default_rng(0)
    world = park_world(rng, width=30.0, height=20.0, trees=20, resolution=0.5)
    m = landmark_map(world, rng)
    stamps, _, odo, scans = simulate(world, rng, steps=5)
    with pytest.raises(MappingError, match="5 stamps, 3 odometry rows"):
        localize(m, stamps, odo[:3], scans)
    with pytest.raises(MappingError, match="odometry: expected shape"):
        localize(m, stamps, odo[:, :2], scans)
    bad = odo.copy()
    bad[2, 0] = np.nan
    with pytest.raises(MappingError, match="NaN"):
        localize(m, stamps, bad, scans)
    empty = LabelledMap(m.layers)
    with pytest.raises(MappingError, match="no point or wall landmarks"):
        localize(empty, stamps, odo, scans)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_run_in_another_place_is_not_reported_as_converged(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mapped = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
    elsewhere = park_world(rng, width=50.0, height=40.0, trees=80, resolution=0.25)
    m = landmark_map(mapped, rng)
    stamps, _, odo, scans = simulate(elsewhere, rng, steps=40)
    res = localize(m, stamps, odo, scans, config=LocalizeConfig(seed=seed))
    assert res.converged_index == -1
    assert not res.refined.any()


def _occupancy_map(occ: np.ndarray) -> LabelledMap:
    """An occupancy map (10 cm cells from the origin), with one point landmark outside it
    that no scan sees."""
    g = GridSpec(0.1, 0.0, 0.0, occ.shape[0], occ.shape[1])
    lms = MapLandmarks(
        np.array([0]),
        np.array([LandmarkKind.CYLINDER]),
        np.array([2]),
        np.array([[50.0, 50.0]]),
        np.array([[50.0, 50.0]]),
        np.array([0.2]),
        np.eye(2)[None] * 1e-4,
        np.zeros((1, 32), np.uint8),
        np.zeros(1, bool),
    )
    layers = SemanticLayers(
        g,
        occ.astype(np.float32),
        np.ones(g.shape, bool),
        np.zeros(g.shape, np.uint8),
        np.ones(g.shape, np.float32),
        {},
        {},
        np.full(g.shape, -1, np.int16),
        (),
    )
    return LabelledMap(layers, lms)


def _room_map() -> LabelledMap:
    """An asymmetric room (12 m x 8 m, a wall stub, a pillar block)."""
    occ = np.zeros((80, 120))
    occ[[0, -1], :] = occ[:, [0, -1]] = 1.0
    occ[0:35, 70:72] = 1.0  # a wall stub from the bottom wall
    occ[55:62, 20:28] = 1.0  # a block in the upper-left part
    return _occupancy_map(occ)


def _ray_cast(
    m: LabelledMap, pose: np.ndarray, beams: int = 90, max_range: float = 10.0
) -> np.ndarray:
    """Robot-frame end points of ``beams`` rays (5 cm steps, up to ``max_range``)."""
    g = m.grid
    a = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    steps = np.arange(1, round(max_range / 0.05)) * 0.05
    d = np.stack([np.cos(a + pose[2]), np.sin(a + pose[2])], -1)
    p = pose[:2] + steps[None, :, None] * d[:, None, :]
    col = np.clip(((p[..., 0] - g.origin_x) / g.resolution).astype(int), 0, g.cols - 1)
    row = np.clip(((p[..., 1] - g.origin_y) / g.resolution).astype(int), 0, g.rows - 1)
    hit = m.layers.occupancy[row, col] > 0.5
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), -1)
    ok = first >= 0
    r = steps[first[ok]]
    return np.stack([r * np.cos(a[ok]), r * np.sin(a[ok])], -1)


def _circling_without_landmarks(m: LabelledMap) -> tuple[Any, Any, Any, Any, Any]:
    """20 s circling in the room: truth, stamps, noisy odometry increments, scans with no
    landmark sightings and the ray-cast beam end points (1 cm noise)."""
    rng = np.random.default_rng(3)
    t = np.arange(40) * 0.5
    truth = np.c_[3.5 + 2.0 * np.cos(0.1 * t), 4.0 + 2.0 * np.sin(0.1 * t), 0.1 * t + math.pi / 2]
    inc = between_poses(truth[:-1], truth[1:])
    odo = np.vstack([np.zeros((1, 3)), inc + rng.normal(0, 0.005, inc.shape)])
    stamps = (np.arange(40) * 500_000_000).astype(np.int64)
    blind = [ScanObservations(int(s)) for s in stamps]
    scans = [_ray_cast(m, p) + rng.normal(0, 0.01, (1, 2)) for p in truth]
    return truth, stamps, odo, blind, scans


def test_lidar_scans_localize_globally_where_no_landmark_is_seen() -> None:
    m = _room_map()
    truth, stamps, odo, blind, scans = _circling_without_landmarks(m)
    res = localize(m, stamps, odo, blind, scans=scans)
    k = res.converged_index
    assert 0 <= k <= 15
    assert _errors(res.trajectory.poses[k:], truth[k:]).max() <= 0.15
    # without the scans nothing is observed: no convergence
    assert localize(m, stamps, odo, blind).converged_index == -1
    with pytest.raises(MappingError, match="40 stamps but 39 lidar scans"):
        localize(m, stamps, odo, blind, scans=scans[:-1])


def test_a_symmetric_room_stays_ambiguous_until_the_feature_that_breaks_the_symmetry() -> None:
    """A 16 m x 6 m room looks the same from (x, y, theta) and from its half-turn
    (16 - x, 6 - y, theta + pi); one block near the east end breaks the symmetry. A robot
    with a 4 m lidar starts in the west and drives east: until it sees the block the
    filter must keep both places (no convergence, at least two modes), then converge on
    the right one."""
    occ = np.zeros((60, 160))
    occ[[0, -1], :] = occ[:, [0, -1]] = 1.0
    plain = _occupancy_map(occ.copy())
    occ[10:20, 110:116] = 1.0  # the block: x 11-11.6 m, y 1-2 m
    m = _occupancy_map(occ)
    rng = np.random.default_rng(5)
    steps = 36
    truth = np.c_[3.0 + 0.25 * np.arange(steps), np.full(steps, 3.0), np.zeros(steps)]
    inc = between_poses(truth[:-1], truth[1:])
    odo = np.vstack([np.zeros((1, 3)), inc + rng.normal(0, 0.003, inc.shape)])
    stamps = (np.arange(steps) * 500_000_000).astype(np.int64)
    blind = [ScanObservations(int(s)) for s in stamps]
    scans = [_ray_cast(m, p, max_range=4.0) + rng.normal(0, 0.01, (1, 2)) for p in truth]

    def block_in_view(pose: np.ndarray) -> bool:
        a, b = _ray_cast(m, pose, max_range=4.0), _ray_cast(plain, pose, max_range=4.0)
        return a.shape != b.shape or not np.allclose(a, b)

    seen = next(k for k, p in enumerate(truth) if block_in_view(p))
    assert 10 <= seen <= 20  # the scenario: ambiguous for a while, then the block in view
    res = localize(m, stamps, odo, blind, config=LocalizeConfig(particles=1500), scans=scans)
    assert not res.converged[:seen].any()
    assert res.modes[:seen].max() >= 2  # the mirrored place is kept as a mode
    assert res.mode_mass[seen - 1] < 0.99
    k = res.converged_index
    assert seen <= k <= seen + 10, (seen, k)
    err = _errors(res.trajectory.poses, truth)
    # the right place (the mirrored one is 10 m off), tightening as the block is tracked
    assert err[k:].max() <= 0.25, err[k:].max()
    assert err[-3:].max() <= 0.10, err[-3:]
    assert res.converged[k:].all()


def test_an_occupancy_only_map_localizes_on_the_beams_alone() -> None:
    """A map without landmarks (an imported nav2 map): the beams' likelihood field alone
    localizes globally and tracks."""
    m = LabelledMap(_room_map().layers)
    truth, stamps, odo, blind, scans = _circling_without_landmarks(m)
    res = localize(m, stamps, odo, blind, scans=scans)
    assert res.model == "beams"
    k = res.converged_index
    assert 0 <= k <= 15
    assert _errors(res.trajectory.poses[k:], truth[k:]).max() <= 0.06
    with pytest.raises(MappingError, match="no point or wall landmarks"):
        localize(m, stamps, odo, blind)
    with pytest.raises(MappingError, match="no point or wall landmarks"):
        localize(m, stamps, odo, blind, config=LocalizeConfig(model="landmarks"), scans=scans)
    with pytest.raises(MappingError, match="model must be auto, landmarks or beams"):
        localize(m, stamps, odo, blind, config=LocalizeConfig(model="sonar"), scans=scans)
