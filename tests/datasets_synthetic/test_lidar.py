"""The lidar simulator against analytic distances, and beam identities against geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets_synthetic.builder import WorldBuilder
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.geometry import segment_distance
from datasets_synthetic.lidar import LidarNoise, LidarSimulator, piccolo_spec
from datasets_synthetic.simulate import simulate
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2


def _box_world():
    b = WorldBuilder("box", -6, -6, 6, 6, base="floor")
    b.wall(3.0, -5.0, 3.0, 5.0, 2.0)  # x = 3
    b.wall(-5.0, -4.0, 5.0, -4.0, 2.0)  # y = -4
    b.cylinder(0.0, 2.5, 0.5, 2.0, "pillar")
    b.cylinder(-2.0, 0.0, 0.06, 3.0, "pole")
    b.cylinder(-1.0, -2.0, 0.3, 0.1, "post")  # lower than the lidar: invisible
    return b.build()


def _analytic(ox: float, oy: float, a: float) -> float:
    """First hit along the ray by closed forms, independent of the simulator's code."""
    c, s = math.cos(a), math.sin(a)
    best = math.inf
    if c > 1e-12:
        t = (3.0 - ox) / c
        if -5 <= oy + t * s <= 5:
            best = min(best, t)
    if s < -1e-12:
        t = (-4.0 - oy) / s
        if -5 <= ox + t * c <= 5:
            best = min(best, t)
    for cx, cy, r in ((0.0, 2.5, 0.5), (-2.0, 0.0, 0.06)):
        fx, fy = ox - cx, oy - cy
        bq = fx * c + fy * s
        disc = bq * bq - (fx * fx + fy * fy - r * r)
        if disc >= 0:
            t = -bq - math.sqrt(disc)
            if t > 0:
                best = min(best, t)
    return best


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lidar_ranges_equal_analytic_distances(seed: int) -> None:
    world = _box_world()
    rng = np.random.default_rng(seed)
    spec = piccolo_spec(range_max=20.0, robot_from_lidar=Pose2(0.1, 0.05, 0.02))
    sim = LidarSimulator(world, spec, LidarNoise())
    for _ in range(5):
        pose = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(-3, 3)])
        lidar = Pose2.from_array(pose).compose(spec.robot_from_lidar)
        ranges, _ = sim.exact(pose)
        expected = np.array([_analytic(lidar.x, lidar.y, lidar.theta + a) for a in spec.angles()])
        finite = np.isfinite(expected)
        assert np.array_equal(np.isfinite(ranges), finite)
        np.testing.assert_allclose(ranges[finite], expected[finite], atol=1e-9)


def test_lidar_defaults_are_the_piccolo() -> None:
    spec = piccolo_spec()
    assert spec.beams == 360
    assert spec.angle_increment == pytest.approx(math.radians(1.0))
    assert spec.range_max == 6.0 and spec.rate_hz == 5.0
    wide = piccolo_spec(beams=361, fov_deg=180.0, range_max=80.0)
    assert wide.angles()[0] == pytest.approx(-math.pi / 2)
    assert wide.angles()[-1] == pytest.approx(math.pi / 2)


def test_noisy_scans_keep_errors_small_and_mark_no_return_as_inf() -> None:
    world = _box_world()
    spec = piccolo_spec(range_max=4.0)
    noise = LidarNoise(range_sigma=0.01, dropout=0.05)
    sim = LidarSimulator(world, spec, noise)
    poses = np.array([[0.0, 0.0, 0.0], [0.5, -0.5, 1.0], [-0.5, 0.5, -2.0]] * 20)
    ranges, hits = sim.scans(poses, np.random.default_rng(5))
    exact = np.stack([sim.exact(p)[0] for p in poses])
    ok = np.isfinite(ranges)
    assert ranges.dtype == np.float32
    assert np.all(np.isinf(ranges[~np.isfinite(exact)]))  # beyond range: no return
    err = ranges[ok] - exact[ok]
    assert 0.005 < float(np.std(err)) < 0.03
    assert abs(float(np.mean(err))) < 0.003
    dropped = np.isfinite(exact) & ~ok
    assert 0.02 < dropped.sum() / np.isfinite(exact).sum() < 0.15
    assert np.all(hits[~ok] == -1)
    # quantised to millimetres
    assert np.allclose(np.round(ranges[ok].astype(np.float64) * 1000), ranges[ok] * 1000, atol=2e-3)


@pytest.mark.parametrize(("world", "seed"), [("office", 0), ("park", 1), ("campus", 2)])
def test_beam_hits_name_the_landmark_at_the_measured_range(world: str, seed: int) -> None:
    run = simulate(world, duration_s=12.0, seed=seed, config=SimulationConfig(camera=False))
    assert run.lidar is not None and run.truth is not None
    truth = run.truth
    lm = truth.landmarks
    hits = truth.beam_hits
    assert hits is not None and hits.shape == run.lidar.ranges.shape
    poses = truth.trajectory.interpolate(run.lidar.stamps)
    checked = 0
    for i in range(0, len(run.lidar), 2):
        scan = run.lidar.scan(i)
        ok = scan.valid()
        if not ok.any():
            continue
        world_pts = Pose2.from_array(poses[i]).transform_points(scan.points("robot"))
        ids = hits[i][ok]
        assert np.all(ids >= 0)
        for p, k in zip(world_pts, ids, strict=True):
            if lm.kind[k] == LandmarkKind.LINE:
                d = float(segment_distance(np.array(p[0]), np.array(p[1]), *lm.xy[k], *lm.xy2[k]))
            else:
                d = abs(float(np.hypot(*(p - lm.xy[k]))) - float(lm.radius[k]))
            assert d < 0.08
            checked += 1
    assert checked > 20
