"""Spikes: thin poles by the derivative detector, robust to noise and dropouts."""

from __future__ import annotations

import math

import numpy as np

from perception.config import SpikeConfig
from perception.lidar import extract_landmarks
from perception.lidar._scan import prepare
from perception.lidar.spikes import detect_spikes
from semslam.core.observations import LandmarkKind
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from tests.perception.scenes import Lidar, Scene, random_pose, random_scene, simulate_scan
from tests.perception.scoring import eligible_poles, spike_is_real


def test_poles_are_found_as_spikes_and_spikes_are_real_features() -> None:
    found = eligible = spikes = real = 0
    for seed in range(10):
        rng = np.random.default_rng(300 + seed)
        scene, n_cyl = random_scene(rng)
        for k in range(3):
            pose = random_pose(scene, rng)
            scan, truth = simulate_scan(scene, pose, rng, stamp=k)
            obs = extract_landmarks(scan)
            spk = obs.points.kind == int(LandmarkKind.SPIKE)
            xy = pose.transform_points(obs.points.xy()[spk])
            assert np.all(obs.points.radius[spk] == 0)
            for p in eligible_poles(scene, n_cyl, truth):
                eligible += 1
                d = np.hypot(*(xy - scene.circles[p, :2]).T)
                found += bool(d.size and d.min() < 0.1)
            for q in xy:
                spikes += 1
                # a wall end against open space (a doorway jamb) is a genuine step feature
                real += spike_is_real(scene, q)
    assert eligible >= 20
    assert found / eligible >= 0.9
    # the rest are wall fragments between no-return sectors (edge-on, or leaving the range)
    assert real / spikes >= 0.8, (real, spikes)


def _scan(ranges: np.ndarray) -> LidarScan:
    return LidarScan(0, -math.pi, math.radians(1.0), ranges, 0.05, 6.0)


def test_a_pole_in_front_of_a_wall_is_a_spike_even_next_to_a_dropout() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        r = 4.0 + 0.01 * rng.standard_normal(360)
        b = int(rng.integers(10, 350))
        r[b] = 2.0
        r[b + 1] = np.nan  # a dropout right beside the pole
        spikes = detect_spikes(prepare(_scan(r)), SpikeConfig())
        assert len(spikes) == 1
        assert prepare(_scan(r)).index[spikes[0]].tolist() == [b]


def test_noise_and_lone_dropouts_on_a_wall_make_no_spikes() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        r = 3.0 + 0.03 * rng.standard_normal(360)
        r[rng.random(360) < 0.1] = np.nan
        r[rng.random(360) < 0.05] = np.inf
        obs = extract_landmarks(_scan(r))
        assert int(np.sum(obs.points.kind == int(LandmarkKind.SPIKE))) == 0


def test_an_occluding_edge_is_not_a_spike() -> None:
    r = np.full(360, 5.0)
    r[100:200] = 2.0  # a wide near object: steps down then up, but far too wide
    r[250:253] = 1.0  # three beams closer than 5 m on both sides: a spike
    r[300:303] = 3.0
    r[303:330] = 1.5  # 3.0 -> 1.5 step down: the 3 m beams are closer than the left (5 m) only
    spikes = detect_spikes(prepare(_scan(r)), SpikeConfig())
    beams = [prepare(_scan(r)).index[s].tolist() for s in spikes]
    assert beams == [[250, 251, 252]]


def test_spike_range_and_bearing_are_in_the_robot_frame() -> None:
    scene = Scene(walls=np.zeros((0, 2, 2)), circles=np.array([[2.0, 0.5, 0.02]]))
    for seed in range(5):
        rng = np.random.default_rng(seed)
        mount = Pose2(0.3, -0.1, rng.uniform(-math.pi, math.pi))
        scan, _ = simulate_scan(scene, Pose2(), rng, Lidar(dropout=0.0), robot_from_lidar=mount)
        pts = extract_landmarks(scan).points
        assert len(pts) == 1 and pts.kind[0] == int(LandmarkKind.SPIKE)
        # within the pole's radius plus a beam's width of the truth
        assert np.linalg.norm(pts.xy()[0] - [2.0, 0.5]) < 0.05
        assert np.all(np.linalg.eigvalsh(pts.covariance[0]) > 0)
