"""Camera fusion: bearing sightings from the camera's pose (not the robot origin), the
triangulation gate on visual tracks, and the camera pose on its keyframe."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.backend import Estimate
from mapping.config import BackendConfig, GraphConfig
from mapping.errors import MappingError
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.odometry import odometry_covariance
from semslam.core.se2 import Pose2, between_poses, compose_poses

BACKENDS = [Isam2Backend, BatchBackend]
#: the simulator's ground camera: 0.15 m ahead of the robot origin
CAMERA = np.array([0.15, 0.0, 0.0])
ODO_COV = np.diag([1e-6, 1e-6, 1e-7])


def _arc(n: int) -> np.ndarray:
    """Keyframe poses along a left-turning arc (0.2 m, 0.08 rad apart)."""
    poses = np.zeros((n, 3))
    for k in range(1, n):
        poses[k] = compose_poses(poses[k - 1], [0.2, 0.0, 0.08])[0]
    return poses


def _true_odometry(poses: np.ndarray, k: int) -> RelativePoseMeasurement | None:
    """The exact odometry into keyframe ``k`` (None for the first)."""
    if k == 0:
        return None
    rel = Pose2.from_array(between_poses(poses[k - 1], poses[k])[0])
    return RelativePoseMeasurement(k - 1, k, rel, ODO_COV)


def _bearings(world_from_sensor: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    d = landmarks - world_from_sensor[:2]
    return np.asarray(np.arctan2(d[:, 1], d[:, 0]) - world_from_sensor[2])


def _offset_estimate(
    cls: type,
    seed: int,
    with_offset: bool,
    config: BackendConfig | None = None,
    sigma: float = 0.001,
) -> tuple[Estimate, np.ndarray, np.ndarray]:
    """Bearings measured from a camera ahead of the robot and 0.1 s of motion after each
    keyframe; returns (the estimate, the true poses, the true landmarks)."""
    rng = np.random.default_rng(seed)
    poses = _arc(25)
    landmarks = rng.uniform([-2.0, 2.0], [5.0, 7.0], size=(12, 2))
    after = np.array([0.08, 0.0, 0.05])  # keyframe_from_robot at the frame's stamp
    sensor = compose_poses(after, CAMERA)[0]
    b = cls(config or BackendConfig())
    for k in range(poses.shape[0]):
        b.add_pose(k, _true_odometry(poses, k))
        z = _bearings(compose_poses(poses[k], sensor)[0], landmarks)
        z = z + rng.normal(size=z.shape) * sigma
        if with_offset:
            b.add_bearing_sightings(
                k, np.arange(12), z, np.full(12, sigma), robot_from_sensor=sensor
            )
        else:
            b.add_bearing_sightings(k, np.arange(12), z, np.full(12, sigma))
        b.update()
    b.finish()
    return b.estimate(), poses, landmarks


def _offset_run(
    cls: type, seed: int, with_offset: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_offset_estimate` as (estimated landmarks, the true positions of those
    landmarks, estimated poses - truth)."""
    est, poses, landmarks = _offset_estimate(cls, seed, with_offset)
    order = np.argsort(est.landmarks.ids)
    ids = est.landmarks.ids[order]
    return est.landmarks.state[order], landmarks[ids], est.poses - poses


@pytest.mark.parametrize("cls", BACKENDS)
def test_the_sigma_scale_widens_the_bearing_factors_and_keeps_the_gate(cls: type) -> None:
    # bearings of 10 mrad and odometry of 1 mm: a landmark's marginal is mostly its
    # bearings', so widening every bearing factor 4x widens it 3-4x; the gate
    # (on the tracker's sigma) creates the same landmarks, at the same places within
    # their uncertainty
    runs = [
        _offset_estimate(
            cls, 0, True, BackendConfig(graph=GraphConfig(visual_sigma_scale=k)), sigma=0.01
        )
        for k in (1.0, 4.0)
    ]
    (base, _, truth), (wide, _, _) = runs
    assert sorted(wide.landmarks.ids.tolist()) == sorted(base.landmarks.ids.tolist())
    assert len(base.landmarks) == 12
    sd = [np.sqrt(np.linalg.eigvalsh(e.landmarks.covariance)[:, 1]) for e in (base, wide)]
    ratio = sd[1] / sd[0]  # the poses' share of it does not widen
    assert np.all((ratio > 3.0) & (ratio < 4.05)), ratio
    err = np.hypot(*(wide.landmarks.state - base.landmarks.state).T)
    assert np.all(err < 3.0 * sd[0])
    assert np.all(np.hypot(*(wide.landmarks.state - truth[wide.landmarks.ids]).T) < 4.0 * sd[0])


def test_a_sigma_scale_of_zero_is_refused() -> None:
    with pytest.raises(ValueError, match="visual_sigma_scale"):
        GraphConfig(visual_sigma_scale=0.0)


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bearings_from_an_offset_camera_place_landmarks_only_with_the_offset(
    cls: type, seed: int
) -> None:
    got, truth, _ = _offset_run(cls, seed, with_offset=True)
    assert got.shape == (12, 2)  # every landmark placed
    err = np.hypot(*(got - truth).T)
    assert err.max() < 0.03
    # the same bearings taken as if from the robot origin misplace the landmarks (those
    # whose wrongly modelled rays still meet within the parallax and range gates)
    biased, biased_truth, _ = _offset_run(cls, seed, with_offset=False)
    assert biased.shape[0] >= 6
    assert np.median(np.hypot(*(biased - biased_truth).T)) > 3 * np.median(err) + 0.03


def test_a_track_that_jumps_between_features_is_dropped() -> None:
    b = Isam2Backend(BackendConfig())
    poses = _arc(8)
    a, c = np.array([3.0, 4.0]), np.array([1.0, 5.0])
    for k in range(poses.shape[0]):
        b.add_pose(k, _true_odometry(poses, k))
        world = compose_poses(poses[k], CAMERA)[0]
        # track 7 jumps from feature a to c before it is triangulated; track 8 stays on a
        z = _bearings(world, np.stack([a if k < 2 else c, a]))
        b.add_bearing_sightings(k, [7, 8], z, np.full(2, 0.002), robot_from_sensor=CAMERA)
        b.update()
    b.finish()
    est = b.estimate()
    assert est.landmarks.ids.tolist() == [8]
    np.testing.assert_allclose(est.landmarks.state[0], a, atol=1e-3)
    assert est.stats["rejected_bearing_landmarks"] == 1


def _drifting_track(recheck: int) -> tuple[Estimate, np.ndarray, np.ndarray]:
    """Track 7 follows point ``a`` for 8 keyframes, then slides off it 0.1 m a keyframe
    (a corner sliding along an edge, a trunk's silhouette); track 8 stays on ``a``.
    Returns the estimate, the true poses and ``a``."""
    graph = GraphConfig(visual_gate_sigma_scale=0.35, visual_recheck_every=recheck)
    b = Isam2Backend(BackendConfig(graph=graph))
    poses = _arc(20)
    a = np.array([3.0, 4.0])
    rng = np.random.default_rng(4)
    for k in range(poses.shape[0]):
        b.add_pose(k, _true_odometry(poses, k))
        world = compose_poses(poses[k], CAMERA)[0]
        slid = a + max(0, k - 8) * np.array([0.1, 0.0])
        z = _bearings(world, np.stack([slid, a])) + rng.normal(size=2) * 0.0005
        b.add_bearing_sightings(k, [7, 8], z, np.full(2, 0.002), robot_from_sensor=CAMERA)
        b.update()
    b.finish()
    return b.estimate(), poses, a


def test_a_track_that_drifts_off_its_point_after_creation_is_retired() -> None:
    # bearings of 0.5 mrad (the tracker says 2 mrad; the gate takes 0.35 of it). The
    # recheck retires track 7 a few keyframes into its drift, and the path and both
    # points stay where the consistent rays put them. Unchecked, the odometry's bias
    # variables (turn scale, heading bias) let the drifting rays bend the path
    est, poses, a = _drifting_track(recheck=2)
    assert est.stats["retired_bearing_landmarks"] == 1
    assert sorted(est.landmarks.ids.tolist()) == [7, 8]
    assert np.max(np.hypot(*(est.landmarks.state - a).T)) < 0.03
    assert np.max(np.abs(est.poses - poses)) < 0.01
    est, poses, a = _drifting_track(recheck=0)
    assert est.stats["retired_bearing_landmarks"] == 0
    assert np.max(np.hypot(*(est.poses - poses)[:, :2].T)) > 0.1


def test_bad_visual_gate_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="visual_gate_sigma_scale"):
        GraphConfig(visual_gate_sigma_scale=0.0)
    with pytest.raises(ValueError, match="visual_recheck_every"):
        GraphConfig(visual_recheck_every=-1)


@pytest.mark.parametrize("cls", BACKENDS)
def test_features_near_the_direction_of_travel_wait_for_parallax_the_poses_can_bear(
    cls: type,
) -> None:
    # a straight drive whose odometry turns 3 mrad per 0.23 m step (within its model, bias
    # included) and tight scan matches; features 15-25 m ahead within 2 degrees of the
    # direction of travel, and two beside the path. With a fixed parallax gate the pose
    # guesses' drift made the rays ahead converge a few metres out (batch: 13-22 m short
    # at entry, 39-201 sigma); such a point slid onto a camera in a later solve, where its
    # bearing is singular, and the marginals found the system indeterminate (plaza seed 0)
    step, n = 0.23, 60
    truth = np.zeros((n, 3))
    truth[:, 0] = step * np.arange(n)
    features = np.array([[18.0, 0.9], [20.0, -0.8], [25.0, 0.5], [6.0, 3.0], [9.0, -2.5]])
    rng = np.random.default_rng(0)
    b = cls(BackendConfig())
    entry: dict[int, float] = {}
    for k in range(n):
        odo = None
        if k:
            meas = np.array([step, 0.0, 0.003])
            cov = odometry_covariance(meas, 0.05, 0.1)
            odo = RelativePoseMeasurement(k - 1, k, Pose2.from_array(meas), cov)
        b.add_pose(k, odo)
        if k:
            scan = RelativePoseMeasurement(
                k - 1, k, Pose2.from_array([step, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-6])
            )
            b.add_relative(k - 1, k, scan)
        z = _bearings(compose_poses(truth[k], CAMERA)[0], features)
        z = z + rng.normal(size=z.shape) * 0.001
        b.add_bearing_sightings(k, np.arange(5), z, np.full(5, 0.005), robot_from_sensor=CAMERA)
        b.update()
        belief = b.belief()
        for lid, state in zip(belief.landmarks.ids.tolist(), belief.landmarks.state, strict=True):
            if lid not in entry:  # error at entry relative to the distance then
                far = np.hypot(*(features[lid] - truth[k, :2]))
                entry[lid] = float(np.hypot(*(state - features[lid])) / far)
    b.finish()
    est = b.estimate()
    assert {3, 4} <= set(entry)  # the features beside the path are mapped
    # (the batch back-end's guesses beside the path drift too: up to 0.32 there)
    assert max(entry.values()) < 0.5, entry
    placed = features[est.landmarks.ids]
    assert np.max(np.hypot(*(est.landmarks.state - placed).T)) < 0.1


def test_bad_sensor_pose_is_one_clear_error() -> None:
    b = Isam2Backend(BackendConfig())
    b.add_pose(0, None)
    with pytest.raises(MappingError, match="robot_from_sensor"):
        b.add_bearing_sightings(0, [1], [0.1], [0.01], robot_from_sensor=[0.1, math.nan, 0.0])
    with pytest.raises(MappingError, match="robot_from_sensor"):
        b.add_bearing_sightings(0, [1], [0.1], [0.01], robot_from_sensor=[0.1, 0.0])
    with pytest.raises(MappingError, match="not positive definite"):
        b.add_bearing_sightings(
            0, [1], [0.1], [0.01], robot_from_sensor=CAMERA, sensor_covariance=-np.eye(3)
        )


def test_camera_pose_on_its_keyframe_follows_the_odometry() -> None:
    from datasets_synthetic import simulate
    from semslam.camera_stage import CameraFusion
    from semslam.config import SemslamConfig

    run = simulate("plaza", "ground", 6.0, seed=1)
    assert run.truth is not None
    fusion = CameraFusion.for_run(run, SemslamConfig())
    truth = run.truth.trajectory
    m = fusion.stream.model.robot_from_camera
    robot_from_camera = np.array([m[0, 3], m[1, 3], 0.0])
    worst, moved = 0.0, 0.0
    for frame_stamp in fusion.stream.stamps[5:25]:
        keyframe_stamp = int(frame_stamp) - 100_000_000
        got, cov = fusion.camera_on_keyframe(keyframe_stamp, int(frame_stamp))
        ends = truth.interpolate([keyframe_stamp, int(frame_stamp)])
        want = compose_poses(between_poses(ends[0], ends[1])[0], robot_from_camera)[0]
        worst = max(worst, float(np.hypot(*(got[:2] - want[:2]))))
        moved = max(moved, float(np.hypot(*(got[:2] - robot_from_camera[:2]))))
        assert abs(got[2] - want[2]) < 2e-3
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert worst < 5e-3
    # the robot moves during those 100 ms: the camera is not simply 0.15 m ahead
    assert moved > 0.03


def test_detect_gives_the_features_tracking_gives_without_touching_the_tracks() -> None:
    from perception.camera.tracks import VisualTracker
    from semslam.core.records import CameraFrame, CameraModel

    rng = np.random.default_rng(3)
    model = CameraModel(160, 120, 120.0, 120.0, 80.0, 60.0, rate_hz=5.0)
    base = (rng.random((120, 160)) * 255).astype(np.uint8)
    frames = [CameraFrame(k * 200_000_000, np.roll(base, 2 * k, axis=1)) for k in range(3)]
    tracking, detecting = VisualTracker(model), VisualTracker(model)
    for f in frames:
        tracking.process(f)
        feats = detecting.detect(f)
        assert feats is not None and tracking.last_features is not None
        assert np.array_equal(feats.keypoints, tracking.last_features.keypoints)
        assert np.array_equal(feats.descriptors, tracking.last_features.descriptors)
    assert tracking.track_count > 0 and detecting.track_count == 0
    # a frame that is not after the last one is skipped and keeps the last features
    assert detecting.detect(frames[0]) is None
    assert detecting.last_features is feats


def test_ground_odometry_goes_onto_the_keyframes_and_is_checked_against_the_wheels() -> None:
    from dataclasses import replace

    from datasets_synthetic import simulate
    from semslam.camera_stage import CameraFusion
    from semslam.config import SemslamConfig

    run = simulate("plaza", "ground", 6.0, seed=1)
    assert run.truth is not None
    base = SemslamConfig()
    cam = replace(base.camera, ground_vo=replace(base.camera.ground_vo, enabled=True))
    fusion = CameraFusion.for_run(run, replace(base, camera=cam))
    assert fusion.ground_vo is not None
    truth = run.truth.trajectory
    moved, checked = 0.0, 0
    for i in range(5, 25, 2):
        fa, fb = (int(s) for s in fusion.stream.stamps[[i, i + 2]])
        ka, kb = fa - 100_000_000, fb - 100_000_000  # the keyframes, 100 ms before
        t = truth.interpolate([ka, kb, fa, fb])
        frames = Pose2.from_array(between_poses(t[2], t[3])[0])
        meas = RelativePoseMeasurement(fa, fb, frames, np.diag([1e-6, 1e-6, 1e-6]))
        got = fusion.on_keyframes(meas, ka, kb)
        assert got is not None and (got.stamp_a, got.stamp_b) == (ka, kb)
        want = between_poses(t[0], t[1])[0]
        assert np.hypot(*(got.a_from_b.as_array()[:2] - want[:2])) < 2e-3
        assert abs(got.a_from_b.theta - want[2]) < 2e-3
        moved = max(moved, float(np.hypot(*(want[:2] - frames.as_array()[:2]))))
        # the factor is for the distance: widened across the travel and in heading
        sd = np.sqrt(np.diag(got.covariance))
        assert sd[0] < 0.01 and sd[1] >= 0.02 and sd[2] >= 0.02
        # a step 20 % longer than the wheels' (a wall taken for ground) is dropped
        long = RelativePoseMeasurement(
            fa, fb, Pose2(1.2 * frames.x, 1.2 * frames.y, frames.theta), meas.covariance
        )
        if np.hypot(frames.x, frames.y) > 0.1:
            assert fusion.on_keyframes(long, ka, kb) is None
            checked += 1
    # the keyframes' motion is not the frames' (the robot turns and speeds up)
    assert moved > 1e-3 and checked >= 3


def test_deferred_keyframe_features_are_the_features_detected_at_once() -> None:
    from dataclasses import replace
    from pathlib import Path

    from datasets_synthetic import simulate
    from perception.camera.orb import detect
    from semslam.camera_stage import CameraFusion, DeferredFeatures
    from semslam.config import SemslamConfig
    from semslam.core.records import CameraStream

    run = simulate("plaza", "ground", 8.0, seed=2)
    cam = next(iter(run.cameras.values()))
    # some frames black (a bad frame keeps the last good frame's features), some flat
    # but for a few squares (fewer features than the pipeline asks for)
    bad, sparse = set(cam.paths[6:9]), set(cam.paths[12:15])

    def reader(path: Path) -> np.ndarray:
        img = cam.reader(path)
        if path in bad:
            return np.zeros_like(img)
        if path in sparse:
            out = np.full_like(img, 90)
            out[100:106, 150:156] = 220
            return out
        return img

    stream = CameraStream(cam.name, cam.model, cam.stamps, cam.paths, reader)
    run = replace(run, cameras={cam.name: stream})
    fusion = CameraFusion.for_run(run, SemslamConfig())
    assert fusion.eager_every > 1
    last = None
    deferred = 0
    for k, stamp in enumerate(cam.stamps.tolist()):
        fusion.process_until(None, k, int(stamp))  # type: ignore[arg-type]  # no VO, no bearings
        frame = stream.frame(k)
        if frame.image.any():
            last = detect(frame.image, fusion.tracker.config)
        entry = fusion.keyframe_features.get(k)
        deferred += isinstance(entry, DeferredFeatures)
        for minimum in (1, 20, 200, 10_000):
            assert fusion.featureless(k, minimum) == (last is None or len(last) < minimum)
        feats = entry.features() if isinstance(entry, DeferredFeatures) else entry
        assert feats is not None and last is not None
        assert np.array_equal(feats.keypoints, last.keypoints)
        assert np.array_equal(feats.descriptors, last.descriptors)
        # an older keyframe's deferred image is not kept
        older = [j for j, e in fusion.keyframe_features.items() if isinstance(e, DeferredFeatures)]
        assert older in ([], [k])
        # deferred or not, a loop query detects them and indexes them
        if k % 2 == 0:
            size = len(fusion.detector.database)
            fusion.loop_candidates(k)
            assert len(fusion.detector.database) == size + 1
            assert fusion.detector.database.features(k) is feats
    assert deferred > len(cam.stamps) // 2
