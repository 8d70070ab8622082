from __future__ import annotations

import collections
import logging

import numpy as np
import pytest

from perception.camera.geometry import robot_bearings
from perception.camera.tracks import VisualTracker
from perception.config import CameraConfig, TrackingConfig
from semslam.core.records import CameraFrame
from semslam.core.se2 import Pose2, wrap_angle
from tests.perception.camera.cameras import forward_camera
from tests.perception.camera.scenes import render, room

SX, SY = 10.0, 8.0


def _wall_hit(origin: np.ndarray, angle: float) -> tuple[np.ndarray, float]:
    """Where the planar ray first meets the room's walls (the true xy of a wall feature)."""
    d = np.array([np.cos(angle), np.sin(angle)])
    best = np.inf
    for axis, value in ((0, 0.0), (0, SX), (1, 0.0), (1, SY)):
        if abs(d[axis]) < 1e-9:
            continue
        s = (value - origin[axis]) / d[axis]
        other = origin[1 - axis] + s * d[1 - axis]
        if s > 0 and -1e-6 <= other <= (SY if axis == 0 else SX) + 1e-6:
            best = min(best, s)
    return origin + best * d, best


@pytest.fixture(scope="module")
def drive() -> tuple[list[Pose2], list[np.ndarray]]:
    planes = room(np.random.default_rng(0), SX, SY)[:4]  # walls only: every feature is on a wall
    poses = [Pose2(2.0 + 0.15 * i, 2.0 + 0.05 * i, 0.3 + 0.03 * i) for i in range(16)]
    return poses, [render(planes, forward_camera(), p) for p in poses]


def test_tracks_keep_their_ids_on_the_same_wall_point(
    drive: tuple[list[Pose2], list[np.ndarray]],
) -> None:
    poses, images = drive
    cam = forward_camera()
    tracker = VisualTracker(cam)
    sightings: dict[int, list[tuple[np.ndarray, float, float]]] = collections.defaultdict(list)
    for i, (pose, img) in enumerate(zip(poses, images, strict=True)):
        obs = tracker.process(CameraFrame(i * 100_000_000, img))
        assert np.all(np.diff(obs.track_id) > 0)  # one sighting per track, sorted
        assert obs.descriptor.shape == (len(obs), 32)
        centre = np.array([pose.x + 0.1 * np.cos(pose.theta), pose.y + 0.1 * np.sin(pose.theta)])
        for tid, bearing, sigma in zip(obs.track_id, obs.bearing, obs.sigma, strict=True):
            xy, dist = _wall_hit(centre, pose.theta + bearing)
            sightings[int(tid)].append((xy, dist, float(sigma)))
    long_tracks = [v for v in sightings.values() if len(v) >= 5]
    assert len(long_tracks) >= 100
    consistent = 0
    bad = total = 0
    for v in sightings.values():
        xs = np.array([x for x, _, _ in v])
        err = np.linalg.norm(xs - np.median(xs, axis=0), axis=1)
        tol = np.array([0.03 + 4 * s * d for _, d, s in v])
        bad += int(np.sum(err > tol))
        total += len(v)
        consistent += int(np.all(err <= tol))
    assert consistent / len(sightings) > 0.97
    assert bad / total < 0.01


def test_representative_descriptor_is_constant_along_a_track(
    drive: tuple[list[Pose2], list[np.ndarray]],
) -> None:
    _, images = drive
    tracker = VisualTracker(forward_camera())
    first: dict[int, bytes] = {}
    for i, img in enumerate(images[:6]):
        obs = tracker.process(CameraFrame(i * 100_000_000, img))
        for tid, desc in zip(obs.track_id, obs.descriptor, strict=True):
            assert first.setdefault(int(tid), desc.tobytes()) == desc.tobytes()
    assert len(first) > 100


def test_bad_frames_are_skipped_with_a_warning(
    drive: tuple[list[Pose2], list[np.ndarray]], caplog: pytest.LogCaptureFixture
) -> None:
    _, images = drive
    tracker = VisualTracker(forward_camera())
    tracker.process(CameraFrame(0, images[0]))
    ids_before = tracker.process(CameraFrame(100_000_000, images[1])).track_id
    bad = [
        CameraFrame(150_000_000, np.zeros((240, 320, 3), np.uint8)),  # black
        CameraFrame(160_000_000, np.full((240, 320), 255, np.uint8)),  # saturated
        CameraFrame(170_000_000, images[2][:120, :160]),  # wrong size
        CameraFrame(50_000_000, images[2]),  # out of order
        CameraFrame(100_000_000, images[2]),  # repeated stamp
    ]
    with caplog.at_level(logging.WARNING, logger="perception.camera.tracks"):
        for frame in bad:
            assert len(tracker.process(frame)) == 0
    assert len(caplog.records) == len(bad)
    # a missing frame (gap) is reported and tracking continues
    with caplog.at_level(logging.WARNING, logger="perception.camera.tracks"):
        obs = tracker.process(CameraFrame(500_000_000, images[2]))
    assert "missing frames" in caplog.records[-1].getMessage()
    assert len(np.intersect1d(obs.track_id, ids_before)) > 50


def test_tracking_is_deterministic(drive: tuple[list[Pose2], list[np.ndarray]]) -> None:
    _, images = drive
    runs = []
    for _ in range(2):
        tracker = VisualTracker(forward_camera())
        runs.append(
            [tracker.process(CameraFrame(i * 100_000_000, img)) for i, img in enumerate(images[:5])]
        )
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.track_id, b.track_id)
        np.testing.assert_array_equal(a.bearing, b.bearing)
        np.testing.assert_array_equal(a.descriptor, b.descriptor)


def test_tracks_on_the_horizon_are_tracked_but_not_reported(
    drive: tuple[list[Pose2], list[np.ndarray]],
) -> None:
    # the same frames through a tracker that reports every track and one with a horizon
    # band: the tracks are the same, and what the band leaves out is exactly the
    # sightings whose ray is within it of the horizontal plane
    _, images = drive
    cam = forward_camera()
    band = 0.03
    banded = CameraConfig(tracking=TrackingConfig(horizon_band=band))
    every, default = VisualTracker(cam), VisualTracker(cam, banded)
    dropped = kept = 0
    for i, img in enumerate(images):
        frame = CameraFrame(i * 100_000_000, img)
        a, b = every.process(frame), default.process(frame)
        assert every.last_features is not None
        azimuth, elevation = robot_bearings(every.last_features.keypoints, cam)
        reported = dict(zip(b.track_id.tolist(), b.bearing.tolist(), strict=True))
        for tid, bearing in zip(a.track_id.tolist(), a.bearing.tolist(), strict=True):
            # the keypoints of this bearing (several may share a column)
            el = np.abs(elevation[np.abs(wrap_angle(azimuth - bearing)) < 1e-9])
            if tid in reported:
                assert reported.pop(tid) == bearing and np.any(el >= band)
                kept += 1
            else:
                assert np.any(el < band)
                dropped += 1
        assert not reported  # nothing the full tracker does not report
    assert dropped >= 20 and kept >= 2 * dropped


@pytest.mark.parametrize("band", [-0.01, 1.5, float("nan")])
def test_a_horizon_band_outside_0_to_1_5_rad_is_a_config_error(band: float) -> None:
    with pytest.raises(ValueError, match="horizon_band"):
        TrackingConfig(horizon_band=band)
