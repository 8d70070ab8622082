"""Isam2Backend and BatchBackend on small synthetic landmark worlds built here with numpy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from mapping.backend import Backend, Estimate
from mapping.config import BackendConfig, GraphConfig
from mapping.errors import MappingError
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.models import line_in_robot, range_bearing
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, between_poses, compose_poses, wrap_angle

BACKENDS = [Isam2Backend, BatchBackend]


@dataclass(frozen=True)
class World:
    truth: np.ndarray  # (N, 3)
    points: np.ndarray  # (P, 2)
    lines: np.ndarray  # (W, 2) Hesse
    visual: np.ndarray  # (V, 2)


def make_world(n: int = 80, radius: float = 8.0) -> World:
    t = np.linspace(0.0, 2.0 * math.pi * 1.1, n)
    truth = np.stack([radius * np.sin(t), radius * (1.0 - np.cos(t)), wrap_angle(t)], axis=1)
    ang = np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)
    points = np.stack([5.0 * np.cos(ang) * 1.0, radius + 5.0 * np.sin(ang)], axis=1)
    # a square room around the loop: x = -12, x = 12, y = -4, y = 20
    lines = np.array([[12.0, math.pi], [12.0, 0.0], [4.0, -math.pi / 2], [20.0, math.pi / 2]])
    visual = np.array([[0.0, radius + 14.0], [14.0, radius], [-14.0, radius - 3.0]])
    return World(truth, points, lines, visual)


def odometry(
    world: World, rng: np.random.Generator, sig: np.ndarray, turn_scale: float = 1.0
) -> np.ndarray:
    rel = between_poses(world.truth[:-1], world.truth[1:])
    rel[:, 2] *= turn_scale  # a wheel-base error scales every turn
    return rel + rng.normal(size=rel.shape) * sig


def drive(
    backend: Backend,
    world: World,
    rng: np.random.Generator,
    *,
    visual: bool = True,
    turn_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Feed the world; returns (odometry-only trajectory, odometry increments)."""
    sig_odo = np.array([0.05, 0.05, 0.02])
    odo = odometry(world, rng, sig_odo, turn_scale)
    cov_odo = np.diag(sig_odo**2)
    sig_rb = np.array([0.05, 0.01])
    sig_line = np.array([0.03, 0.01])
    for k in range(world.truth.shape[0]):
        if k == 0:
            backend.add_pose(0, None)
        else:
            backend.add_pose(
                k * 100_000_000,
                RelativePoseMeasurement(
                    (k - 1) * 100_000_000, k * 100_000_000, Pose2.from_array(odo[k - 1]), cov_odo
                ),
            )
        pose = world.truth[k]
        ids, zs = [], []
        for j, p in enumerate(world.points):
            z = range_bearing(pose, p)
            if z[0] < 9.0 and abs(z[1]) < 1.8:
                ids.append(j)
                zs.append(z + rng.normal(size=2) * sig_rb)
        if ids:
            zz = np.array(zs)
            obs = PointObservations(
                np.full(len(ids), int(LandmarkKind.CYLINDER)),
                zz[:, 0],
                zz[:, 1],
                np.full(len(ids), 0.1),
                np.tile(np.diag(sig_rb**2), (len(ids), 1, 1)),
            )
            backend.add_point_sightings(k, ids, obs)
        lids, lz = [], []
        for j, line in enumerate(world.lines):
            z, _ = line_in_robot(pose, line)
            if z[0] < 25.0:
                lids.append(100 + j)
                lz.append(z + rng.normal(size=2) * sig_line)
        if lids:
            lzz = np.array(lz)
            lobs = LineObservations(
                lzz[:, 0],
                lzz[:, 1],
                np.zeros((len(lids), 2, 2)),
                np.tile(np.diag(sig_line**2), (len(lids), 1, 1)),
            )
            backend.add_line_sightings(k, lids, lobs)
        if visual:
            vb = [range_bearing(pose, v)[1] for v in world.visual]
            backend.add_bearing_sightings(
                k,
                np.arange(len(vb)) + 1000,
                np.array(vb) + rng.normal(size=len(vb)) * 0.005,
                np.full(len(vb), 0.005),
            )
        backend.update()
    backend.finish()
    dead = np.empty_like(world.truth)
    dead[0] = world.truth[0]
    for k in range(1, dead.shape[0]):
        dead[k] = compose_poses(dead[k - 1], odo[k - 1])[0]
    return dead, odo


def ate(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_landmark_world_ate_is_well_below_odometry_only(cls: type, seed: int) -> None:
    world = make_world()
    rng = np.random.default_rng(seed)
    backend = cls(BackendConfig(), initial_pose=Pose2.from_array(world.truth[0]))
    dead, _ = drive(backend, world, rng)
    est = backend.estimate()
    assert est.poses.shape == world.truth.shape
    ate_odo, ate_slam = ate(dead, world.truth), ate(est.poses, world.truth)
    assert ate_slam < 0.3 * ate_odo, (ate_slam, ate_odo)
    assert ate_slam < 0.15
    # landmarks: points, lines and triangulated visual ones near the truth
    by_id = dict(zip(est.landmarks.ids.tolist(), est.landmarks.state, strict=True))
    for j, p in enumerate(world.points):
        assert np.linalg.norm(by_id[j] - p) < 0.3
    for j, line in enumerate(world.lines):
        got = by_id[100 + j]
        assert abs(got[0] - line[0]) < 0.2
        assert abs(float(wrap_angle(got[1] - line[1]))) < 0.03
    for j, v in enumerate(world.visual):
        assert np.linalg.norm(by_id[1000 + j] - v) < 1.0
    assert est.stats["graph_error"] > 0
    if cls is Isam2Backend:  # a normal run never trips the divergence check
        assert est.stats["isam2_recoveries"] == 0
    assert np.all(np.linalg.eigvalsh(est.landmarks.covariance) > 0)
    assert np.all(np.linalg.eigvalsh(est.last_pose_covariance) > 0)


@pytest.mark.parametrize("cls", BACKENDS)
def test_a_wide_parallax_gate_still_places_every_visual_landmark(cls: type) -> None:
    # seed 2 at 0.1 rad: the track of the landmark 6 m outside the loop reaches the gate
    # at keyframe 6, whose dead-reckoned guess is 0.26 m and 0.011 rad off; its ray missed
    # the other rays' point by 0.04 rad and the track was dropped as a feature jump
    # (KeyError 1001) until the pose guesses' heading uncertainty entered the ray gate
    world = make_world()
    config = BackendConfig(graph=GraphConfig(visual_min_parallax=0.1))
    backend = cls(config, initial_pose=Pose2.from_array(world.truth[0]))
    drive(backend, world, np.random.default_rng(2))
    est = backend.estimate()
    assert est.stats["rejected_bearing_landmarks"] == 0
    by_id = dict(zip(est.landmarks.ids.tolist(), est.landmarks.state, strict=True))
    for j, v in enumerate(world.visual):
        assert np.linalg.norm(by_id[1000 + j] - v) < 0.1


def test_isam2_and_batch_agree_on_the_same_world() -> None:
    world = make_world()
    ests = []
    for cls in BACKENDS:
        backend = cls(BackendConfig(), initial_pose=Pose2.from_array(world.truth[0]))
        drive(backend, world, np.random.default_rng(7))
        ests.append(backend.estimate())
    e_i, e_b = (e.stats["graph_error"] for e in ests)
    assert abs(e_i - e_b) <= 1e-3 * e_b
    assert np.max(np.abs(ests[0].poses[:, :2] - ests[1].poses[:, :2])) < 1e-2


class _FailsOnce:
    """An iSAM2 whose update raises once, as GTSAM does on a nearly singular system."""

    def __init__(self, inner: object, fail_at: int) -> None:
        self._inner, self._left = inner, fail_at

    def update(self, *args: object) -> object:
        self._left -= 1
        if self._left == 0:
            raise RuntimeError("Indeterminate linear system detected while working near x3")
        return self._inner.update(*args)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self._inner, name)


def test_isam2_recovers_from_an_update_it_cannot_eliminate() -> None:
    # the run goes on from a whole-graph re-solve and ends where an undisturbed run ends
    world = make_world()
    ests = []
    for fail in (False, True):
        backend = Isam2Backend(BackendConfig(), initial_pose=Pose2.from_array(world.truth[0]))
        if fail:
            solver = backend._isam
            solver._isam = _FailsOnce(solver._isam, fail_at=30)
        drive(backend, world, np.random.default_rng(7))
        ests.append(backend.estimate())
        assert backend._isam.recoveries == int(fail)
    assert np.max(np.abs(ests[0].poses[:, :2] - ests[1].poses[:, :2])) < 1e-2
    e0, e1 = (e.stats["graph_error"] for e in ests)
    assert abs(e0 - e1) <= 1e-3 * e0


class _RunsAway:
    """An iSAM2 whose estimate runs away at one update without throwing, as park 600 s
    seeds 2 and 4 did (turn-scale bias estimates of 24 and 9e8): the inner solver gets,
    once, a tight prior that the back-end's graph does not hold (``key`` at ``value``)."""

    def __init__(self, inner: object, at: int, key: int, value: object) -> None:
        self._inner, self._left, self._key, self._value = inner, at, key, value

    def update(self, *args: object) -> object:
        self._left -= 1
        if self._left == 0 and args:
            import gtsam

            graph = gtsam.NonlinearFactorGraph()
            graph.push_back(args[0])
            if isinstance(self._value, gtsam.Pose2):
                tight = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
                graph.add(gtsam.PriorFactorPose2(self._key, self._value, tight))
            else:
                tight = gtsam.noiseModel.Isotropic.Sigma(2, 1e-6)
                graph.add(gtsam.PriorFactorPoint2(self._key, self._value, tight))
            return self._inner.update(graph, *args[1:])  # type: ignore[attr-defined]
        return self._inner.update(*args)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self._inner, name)


def _poisoned_run(
    config: BackendConfig, key: int | None, value: object, at: int = 35
) -> tuple[Isam2Backend, Estimate]:
    world = make_world()
    backend = Isam2Backend(config, initial_pose=Pose2.from_array(world.truth[0]))
    if key is not None:
        solver = backend._isam
        solver._isam = _RunsAway(solver._isam, at, key, value)
    drive(backend, world, np.random.default_rng(7))
    return backend, backend.estimate()


@pytest.mark.parametrize("what", ["turn-scale bias", "pose"])
def test_isam2_catches_an_estimate_that_runs_away_without_throwing(
    what: str, caplog: pytest.LogCaptureFixture
) -> None:
    import gtsam

    from mapping.graph.gtsam_adapter import bias_key, pose_key

    key, value = (
        (bias_key(0), np.array([0.0, 24.0]))
        if what == "turn-scale bias"
        else (pose_key(20), gtsam.Pose2(150.0, -100.0, 1.0))
    )
    _, ref = _poisoned_run(BackendConfig(), None, None)
    with caplog.at_level("WARNING"):
        _, est = _poisoned_run(BackendConfig(), key, value)
    # caught at the next check (every relinearize_skip = 10 updates), re-solved from the
    # last good estimate, and the run ends where the undisturbed one ends
    assert est.stats["isam2_recoveries"] == 1 and est.stats["isam2_divergences"] == 1
    assert "iSAM2 estimate diverged" in caplog.text
    assert ("turn-scale bias" if what != "pose" else "m from the first after") in caplog.text
    assert ref.stats["isam2_recoveries"] == 0 and ref.stats["isam2_divergences"] == 0
    assert np.max(np.abs(est.poses[:, :2] - ref.poses[:, :2])) < 1e-2
    assert est.stats["graph_error"] == pytest.approx(ref.stats["graph_error"], rel=1e-3)
    assert abs(est.stats["odometry_turn_scale_bias"]) < 0.1


def test_a_divergence_the_re_solve_cannot_mend_is_one_clear_error() -> None:
    # the graph itself puts keyframe 6 ten kilometres away (a tight, wrong relative
    # constraint): the whole-graph optimum is impossible too, so the run stops
    backend = Isam2Backend(BackendConfig())
    cov = np.diag([0.01, 0.01, 0.001])
    far = RelativePoseMeasurement(0, 6, Pose2(1e4, 0.0, 0.0), np.diag([1e-8, 1e-8, 1e-8]))
    message = r"iSAM2 estimate diverged: keyframe \d+ is .* m from the first after .* re-solve"
    with pytest.raises(MappingError, match=message):
        for k in range(12):
            step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(1, 0, 0), cov)
            backend.add_pose(k, step)
            if k == 6:
                backend.add_relative(0, 6, far, robust=False)
            backend.update()
        backend.finish()


def test_max_recoveries_bounds_the_re_solves() -> None:
    import gtsam

    from mapping.graph.gtsam_adapter import pose_key

    config = BackendConfig(graph=GraphConfig(max_recoveries=0))
    with pytest.raises(MappingError, match="giving up after 0 whole-graph re-solves"):
        _poisoned_run(config, pose_key(20), gtsam.Pose2(150.0, -100.0, 1.0))


def test_a_re_solve_bounded_to_few_iterations_still_mends_a_run_away() -> None:
    # the re-solve starts from the last good estimate, so a few Levenberg-Marquardt
    # iterations suffice (an unbounded one stalled a whole real log)
    import gtsam

    from mapping.graph.gtsam_adapter import pose_key

    _, ref = _poisoned_run(BackendConfig(), None, None)
    config = BackendConfig(graph=GraphConfig(recovery_iterations=2))
    _, est = _poisoned_run(config, pose_key(20), gtsam.Pose2(150.0, -100.0, 1.0))
    assert est.stats["isam2_recoveries"] == 1
    assert np.max(np.abs(est.poses[:, :2] - ref.poses[:, :2])) < 1e-2
    with pytest.raises(ValueError, match="recovery_iterations must be >= 1"):
        GraphConfig(recovery_iterations=0)


def test_a_bias_the_whole_graph_optimum_agrees_with_widens_the_bound() -> None:
    # with a 1-sigma bound, the loop's genuine turn-scale bias (its wheels turn 8 % too
    # much; the estimate is beyond 1 sigma of the prior) looks like a run-away; the
    # re-solve puts it there too, so the bound widens and the run ends as one without
    # the check
    world = make_world()
    ests = []
    for sigmas in (0.0, 1.0):
        config = BackendConfig(graph=GraphConfig(divergence_sigmas=sigmas))
        backend = Isam2Backend(config, initial_pose=Pose2.from_array(world.truth[0]))
        drive(backend, world, np.random.default_rng(3), turn_scale=1.08)
        ests.append(backend.estimate())
    off, on = ests
    assert off.stats["isam2_recoveries"] == 0
    assert on.stats["isam2_recoveries"] >= 1
    assert off.stats["odometry_turn_scale_bias"] > 0.02  # beyond the 1-sigma bound
    assert np.max(np.abs(on.poses[:, :2] - off.poses[:, :2])) < 1e-2


def test_isam2_finish_recovers_when_the_final_re_seed_is_indeterminate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import mapping.graph.gtsam_adapter as adapter

    world = make_world()
    ref_backend = Isam2Backend(BackendConfig(), initial_pose=Pose2.from_array(world.truth[0]))
    drive(ref_backend, world, np.random.default_rng(7))
    ref = ref_backend.estimate()

    real = adapter.gtsam.ISAM2
    made: list[int] = []

    def first_fails(*args: object) -> object:
        made.append(1)
        inner = real(*args)
        return _FailsOnce(inner, fail_at=1) if len(made) == 1 else inner

    backend = Isam2Backend(BackendConfig(), initial_pose=Pose2.from_array(world.truth[0]))
    original_finish = backend.finish

    def finish() -> None:
        monkeypatch.setattr(adapter.gtsam, "ISAM2", first_fails)
        original_finish()
        monkeypatch.setattr(adapter.gtsam, "ISAM2", real)

    backend.finish = finish  # type: ignore[method-assign]
    drive(backend, world, np.random.default_rng(7))
    est = backend.estimate()
    assert est.stats["isam2_recoveries"] == 1
    assert est.stats["graph_error"] == pytest.approx(ref.stats["graph_error"], rel=1e-6)


def test_isam2_finish_without_lm_recovers_from_a_forced_update_that_throws() -> None:
    world = make_world()
    config = BackendConfig(graph=GraphConfig(finish_lm=False))
    backend = Isam2Backend(config, initial_pose=Pose2.from_array(world.truth[0]))
    original_finish = backend.finish

    def finish() -> None:
        solver = backend._isam
        solver._isam = _FailsOnce(solver._isam, fail_at=1)
        original_finish()

    backend.finish = finish  # type: ignore[method-assign]
    drive(backend, world, np.random.default_rng(7))
    est = backend.estimate()
    assert est.stats["isam2_recoveries"] == 1
    assert np.all(np.isfinite(est.poses))
