"""Isam2Backend and BatchBackend on small synthetic landmark worlds built here with numpy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from mapping.backend import Backend
from mapping.config import BackendConfig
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


def odometry(world: World, rng: np.random.Generator, sig: np.ndarray) -> np.ndarray:
    rel = between_poses(world.truth[:-1], world.truth[1:])
    return rel + rng.normal(size=rel.shape) * sig


def drive(
    backend: Backend, world: World, rng: np.random.Generator, *, visual: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Feed the world; returns (odometry-only trajectory, odometry increments)."""
    sig_odo = np.array([0.05, 0.05, 0.02])
    odo = odometry(world, rng, sig_odo)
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
    assert np.all(np.linalg.eigvalsh(est.landmarks.covariance) > 0)
    assert np.all(np.linalg.eigvalsh(est.last_pose_covariance) > 0)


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
