"""Scan matching: point-to-line ICP accuracy, covariance and failure detection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.lidar import match_scans
from perception.lidar.icp import match_reference, match_to_reference, merged_reference
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from tests.perception.scenes import (
    Lidar,
    Scene,
    corridor_with_door,
    random_pose,
    random_scene,
    simulate_scan,
)


def _step(rng: np.random.Generator, length: float = 0.3) -> Pose2:
    heading = rng.uniform(-0.6, 0.6)
    return Pose2(length * math.cos(heading), length * math.sin(heading), rng.uniform(-0.15, 0.15))


def test_icp_recovers_0_3_m_steps_within_2_cm_and_half_a_degree() -> None:
    trans: list[float] = []
    rot: list[float] = []
    for seed in range(8):
        rng = np.random.default_rng(400 + seed)
        scene, _ = random_scene(rng)
        for k in range(3):
            world_from_a = random_pose(scene, rng, clearance=1.0)
            a_from_b = _step(rng)
            scan_a, _ = simulate_scan(scene, world_from_a, rng, stamp=2 * k)
            scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=2 * k + 1)
            # no odometry: start from the identity, 0.3 m and up to 8.6 degrees away
            m = match_scans(scan_a, scan_b, Pose2())
            assert m.converged
            assert m.score > 0.8
            assert (m.stamp_a, m.stamp_b) == (2 * k, 2 * k + 1)
            err = a_from_b.inverse() @ m.a_from_b
            trans.append(math.hypot(err.x, err.y))
            rot.append(abs(err.theta))
            assert np.all(np.linalg.eigvalsh(m.covariance) > 0)
    assert max(trans) <= 0.02
    assert math.degrees(max(rot)) <= 0.5


def test_icp_covariance_is_consistent_with_the_errors() -> None:
    """Normalised squared errors average near 3 (chi-square, 3 dof), within a loose factor."""
    nees: list[float] = []
    for seed in range(10):
        rng = np.random.default_rng(500 + seed)
        scene, _ = random_scene(rng)
        world_from_a = random_pose(scene, rng, clearance=1.0)
        a_from_b = _step(rng)
        scan_a, _ = simulate_scan(scene, world_from_a, rng)
        scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=1)
        m = match_scans(scan_a, scan_b, a_from_b @ Pose2(0.05, -0.03, 0.02))
        e = m.a_from_b.as_array() - a_from_b.as_array()
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
    # ICP covariances from J^T J are known to be optimistic; bound the over-confidence
    assert 0.3 < float(np.mean(nees)) < 30.0


def test_matching_scans_of_different_places_is_reported_as_failed() -> None:
    failures = 0
    for seed in range(6):
        rng = np.random.default_rng(600 + seed)
        scene_a, _ = random_scene(rng)
        scene_b, _ = random_scene(rng)
        scan_a, _ = simulate_scan(scene_a, random_pose(scene_a, rng), rng)
        scan_b, _ = simulate_scan(scene_b, random_pose(scene_b, rng), rng, stamp=1)
        m = match_scans(scan_a, scan_b, Pose2())
        failures += not m.converged
    assert failures >= 5


def test_a_featureless_corridor_is_degenerate_and_reported_as_failed() -> None:
    """Two long parallel walls constrain nothing along the corridor."""
    scene = Scene(
        walls=np.array([[[-50.0, 1.0], [50.0, 1.0]], [[-50.0, -1.0], [50.0, -1.0]]]),
        circles=np.zeros((0, 3)),
    )
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scan_a, _ = simulate_scan(scene, Pose2(), rng)
        scan_b, _ = simulate_scan(scene, Pose2(0.3, 0.0, 0.0), rng, stamp=1)
        m = match_scans(scan_a, scan_b, Pose2())
        assert not m.converged
        # the along-corridor direction carries the largest variance
        assert m.covariance[0, 0] > m.covariance[1, 1]


def test_empty_or_tiny_scans_fail_cleanly_and_return_the_guess() -> None:
    guess = Pose2(0.1, 0.2, 0.3)
    empty = LidarScan(0, -math.pi, math.radians(1.0), np.full(360, np.nan), 0.05, 6.0)
    one = LidarScan(
        1, -math.pi, math.radians(1.0), np.where(np.arange(360) == 5, 2.0, np.inf), 0.05, 6.0
    )
    for a, b in ((empty, empty), (empty, one), (one, one)):
        m = match_scans(a, b, guess)
        assert not m.converged
        assert m.a_from_b == guess
        assert m.score == 0.0


def test_a_poor_guess_either_converges_to_the_truth_or_is_flagged() -> None:
    """Guesses up to 0.6 m and 20 degrees off: no match is both wrong and 'converged'."""
    right = 0
    for seed in range(12):
        rng = np.random.default_rng(900 + seed)
        scene, _ = random_scene(rng)
        world_from_a = random_pose(scene, rng, clearance=1.0)
        a_from_b = Pose2(rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5))
        scan_a, _ = simulate_scan(scene, world_from_a, rng)
        scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=1)
        off = Pose2(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.35, 0.35))
        m = match_scans(scan_a, scan_b, a_from_b @ off)
        err = a_from_b.inverse() @ m.a_from_b
        wrong = math.hypot(err.x, err.y) > 0.05 or abs(err.theta) > math.radians(2)
        assert not (m.converged and wrong)
        right += m.converged and not wrong
    assert right >= 9


def _short_returns(
    scan: LidarScan, rng: np.random.Generator, fraction: float, depth: tuple[float, float]
) -> LidarScan:
    """``scan`` with ``fraction`` of its beams replaced by returns ``depth`` metres in front
    of what the beam saw (dust, a person's legs): the ones an isolated-return filter with a
    0.5 m gap lets through."""
    r = np.array(scan.ranges)
    hit = np.flatnonzero(rng.random(r.shape[0]) < fraction)
    seen = np.where(np.isfinite(r[hit]), r[hit], scan.range_max)
    r[hit] = np.maximum(seen - rng.uniform(*depth, hit.shape[0]), scan.range_min)
    return LidarScan(
        scan.stamp,
        scan.angle_min,
        scan.angle_increment,
        r,
        scan.range_min,
        scan.range_max,
        scan.robot_from_lidar,
    )


def test_short_spurious_returns_do_not_make_a_corridor_well_posed() -> None:
    """A few returns floating 0.1-0.45 m in front of the walls are no surface across the
    corridor: the match along it stays undetermined and is reported as failed (taken as
    converged, it was 0.3 m off along the corridor)."""
    scene = Scene(
        walls=np.array([[[-50.0, 1.0], [50.0, 1.0]], [[-50.0, -1.0], [50.0, -1.0]]]),
        circles=np.zeros((0, 3)),
    )
    for seed in range(10):
        rng = np.random.default_rng(seed)
        scan_a, _ = simulate_scan(scene, Pose2(), rng)
        scan_b, _ = simulate_scan(scene, Pose2(0.3, 0.0, 0.0), rng, stamp=1)
        scan_a = _short_returns(scan_a, rng, 0.02, (0.1, 0.45))
        scan_b = _short_returns(scan_b, rng, 0.02, (0.1, 0.45))
        assert not match_scans(scan_a, scan_b, Pose2()).converged


def test_short_spurious_returns_cost_no_accuracy() -> None:
    """5 % of the beams of both scans 0.1-0.45 m short: the matches stay within 5 mm and
    0.1 degrees (clean: 3.7 mm, 0.05 degrees; Huber-weighted pairs alone: 7.8 mm, 0.14)."""
    trans: list[float] = []
    rot: list[float] = []
    for seed in range(8):
        rng = np.random.default_rng(400 + seed)
        scene, _ = random_scene(rng)
        for k in range(3):
            world_from_a = random_pose(scene, rng, clearance=1.0)
            a_from_b = _step(rng)
            scan_a, _ = simulate_scan(scene, world_from_a, rng, stamp=2 * k)
            scan_b, _ = simulate_scan(scene, world_from_a @ a_from_b, rng, stamp=2 * k + 1)
            scan_a = _short_returns(scan_a, rng, 0.05, (0.1, 0.45))
            scan_b = _short_returns(scan_b, rng, 0.05, (0.1, 0.45))
            m = match_scans(scan_a, scan_b, a_from_b @ Pose2(0.03, -0.02, 0.01))
            assert m.converged
            err = a_from_b.inverse() @ m.a_from_b
            trans.append(math.hypot(err.x, err.y))
            rot.append(abs(err.theta))
    assert max(trans) <= 0.005
    assert math.degrees(max(rot)) <= 0.1


def test_bad_robustness_settings_are_rejected_with_the_setting_named() -> None:
    from perception.config import IcpConfig

    for bad in ({"normal_break_angle_deg": 0.0}, {"trim_sigmas": -1.0}, {"min_support": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            IcpConfig(**bad)


def test_a_merged_reference_holds_what_only_an_older_scan_saw() -> None:
    """A 180-degree scanner in a corridor turns round: the previous keyframe faced down
    the corridor (parallel walls only: nothing holds the match along it), the keyframe
    before faced the door frame behind, and so does the new scan. Against the previous scan
    alone the match is undetermined; against both scans merged (the older one placed at
    its pose relative to the previous one) it is held, and lands on the truth."""
    scene = corridor_with_door()
    half = Lidar(beams=181, angle_min=-math.pi / 2)
    world_from = {
        "older": Pose2(0.0, 0.0, math.pi),
        "previous": Pose2(0.2, 0.05, 0.0),
        "new": Pose2(0.1, -0.05, math.pi - 0.1),
    }
    for seed in range(4):
        rng = np.random.default_rng(700 + seed)
        scans = {
            name: simulate_scan(scene, pose, rng, lidar=half, stamp=i)[0]
            for i, (name, pose) in enumerate(world_from.items())
        }
        prev_from_older = world_from["previous"].inverse() @ world_from["older"]
        prev_from_new = world_from["previous"].inverse() @ world_from["new"]
        guess = prev_from_new @ Pose2(0.04, -0.03, 0.01)
        previous = match_reference(scans["previous"])
        assert not match_to_reference(previous, scans["new"], guess).converged
        merged = merged_reference(
            [(Pose2(), previous), (prev_from_older, match_reference(scans["older"]))]
        )
        assert merged.stamp == scans["previous"].stamp
        m = match_to_reference(merged, scans["new"], guess)
        assert m.converged and m.stamp_a == scans["previous"].stamp
        err = prev_from_new.inverse() @ m.a_from_b
        # as close as a direct match against the older scan gets (0.5 m of door frame
        # at 3 m in 1-degree beams: 2-13 mm, up to 0.43 degrees on these seeds)
        assert math.hypot(err.x, err.y) < 0.02
        assert abs(err.theta) < math.radians(0.5)


def test_a_merged_reference_of_one_scan_is_that_scan_and_configurations_do_not_mix() -> None:
    from perception.config import IcpConfig, LidarConfig

    rng = np.random.default_rng(3)
    scene, _ = random_scene(rng)
    scan, _ = simulate_scan(scene, random_pose(scene, rng), rng)
    ref = match_reference(scan)
    assert merged_reference([(Pose2(), ref)]) is ref
    other = match_reference(scan, LidarConfig(icp=IcpConfig(max_correspondence=0.3)))
    with pytest.raises(ValueError, match="configurations"):
        merged_reference([(Pose2(), ref), (Pose2(1.0, 0.0, 0.0), other)])
    with pytest.raises(ValueError, match="at least one"):
        merged_reference([])
