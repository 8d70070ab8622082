"""The lidar check of loops closed by landmark re-sightings (semslam.place_check)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.association import Sightings
from mapping.backend import Belief, LandmarkEstimates
from perception.config import LidarConfig
from semslam.config import LoopClosureConfig, PlaceCheckConfig, load_config
from semslam.core.errors import SemslamError
from semslam.core.observations import LandmarkKind, LineObservations, PointObservations
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2
from semslam.loops import LoopCloser
from semslam.place_check import OccupancyPatch, PlaceCheck, predicted_correction, rms_shift

BEAMS = 720
RANGE_MAX = 40.0


def _trunks(seed: int = 0, n: int = 80) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-25.0, 25.0, size=(n, 2))


def _scan(pose: np.ndarray, trunks: np.ndarray, stamp: int) -> LidarScan:
    """A full-turn scan at ``pose`` of trunks 0.2 m in radius: each trunk's returns on the
    beams it covers (the nearest per beam)."""
    ranges = np.full(BEAMS, np.inf)
    inc = 2.0 * math.pi / BEAMS
    local = Pose2.from_array(pose).inverse().transform_points(trunks)
    for x, y in local:
        d = math.hypot(x, y)
        if d < 0.5 or d > RANGE_MAX:
            continue
        half = math.asin(min(0.2 / d, 1.0))
        centre = math.atan2(y, x)
        for a in np.arange(centre - half, centre + half, inc):
            beam = round((a + math.pi) / inc) % BEAMS
            ranges[beam] = min(ranges[beam], d - 0.2 * math.cos(a - centre))
    return LidarScan(stamp, -math.pi, inc, ranges, 0.1, RANGE_MAX)


def _sightings(pose_index: int, ids: list[int], z: np.ndarray) -> Sightings:
    n = len(ids)
    cov = np.tile(np.diag([0.05**2, math.radians(0.5) ** 2]), (n, 1, 1))
    pts = PointObservations(
        np.full(n, int(LandmarkKind.CYLINDER)), z[:, 0], z[:, 1], np.full(n, 0.2), cov
    )
    return Sightings(
        np.full(n, pose_index, np.int64),
        np.asarray(ids, np.int64),
        pts,
        np.zeros(0, np.int64),
        np.zeros(0, np.int64),
        LineObservations.empty(),
    )


def _observe(pose: np.ndarray, trunks: np.ndarray, ids: list[int]) -> np.ndarray:
    d = trunks[ids] - pose[:2]
    return np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - pose[2]], axis=1)


POSE_COV = np.diag([0.5**2, 0.5**2, math.radians(3.0) ** 2])


class _World:
    """Keyframes 0-59 drive along y = 0 through a park of trunks (right poses, every
    trunk in view sighted); 60-79 are far away; 80-99 come back along y = 3 and keyframe
    100 is at (2, 3) facing +x. ``drift`` is a rigid error of the way back's poses."""

    def __init__(self, drift: Pose2 | None = None) -> None:
        self.trunks = _trunks()
        self.lm = LandmarkEstimates(
            np.arange(len(self.trunks), dtype=np.int64),
            np.full(len(self.trunks), int(LandmarkKind.CYLINDER), np.int8),
            self.trunks.copy(),
            np.tile(np.eye(2) * 0.05**2, (len(self.trunks), 1, 1)),
        )
        self.loops = LoopCloser(LoopClosureConfig(), LidarConfig())
        self.check = PlaceCheck(PlaceCheckConfig(enabled=True), self.loops)
        self.drift = drift or Pose2.identity()
        self.truth: list[np.ndarray] = []
        for k in range(100):
            if k < 60:
                true = np.array([-15.0 + 0.5 * k, 0.0, 0.0])
            elif k < 80:
                true = np.array([200.0 + k, 0.0, 0.0])
            else:
                true = np.array([-8.0 + 0.5 * (k - 80), 3.0, 0.0])
            self.add(k, true)

    def estimate(self, true: np.ndarray, k: int) -> np.ndarray:
        if k < 80:
            return true
        return (self.drift @ Pose2.from_array(true)).as_array()

    def belief(self, pose: np.ndarray) -> Belief:
        return Belief(pose, POSE_COV, self.lm)

    def add(self, k: int, true: np.ndarray) -> None:
        est = self.estimate(true, k)
        scan = _scan(true, self.trunks, k)
        near = np.hypot(*(self.trunks - true[:2]).T) < 20.0
        ids = np.flatnonzero(near).tolist() if k < 60 else []
        if ids:
            self.check.filter(
                self.belief(est), k, scan, _sightings(k, ids, _observe(true, self.trunks, ids))
            )
        self.loops.add_keyframe(est, scan, POSE_COV)
        self.truth.append(true)


HERE = np.array([2.0, 3.0, 0.0])


def test_a_chance_fit_that_would_turn_a_right_estimate_is_refused() -> None:
    w = _World()
    # the trunk nearest 18 m away, taken for another 5 degrees off in bearing
    ids = [int(np.argmin(np.abs(np.hypot(*(w.trunks - HERE[:2]).T) - 18.0)))]
    z = _observe(HERE, w.trunks, ids)
    z[:, 1] += math.radians(5.0)
    got = w.check.filter(w.belief(HERE), 100, _scan(HERE, w.trunks, 100), _sightings(100, ids, z))
    assert len(got) == 0
    assert w.check.rejected == 1 and w.check.dropped == 1
    k, n, shift, _m2, o_est, o_cor, verdict = w.check.events[-1]
    assert (k, n, verdict) == (100, 1, -1)
    assert shift > 1.0 and o_est > 0.8 and o_cor < o_est - 0.3


def test_right_re_sightings_that_correct_a_drifted_estimate_are_kept() -> None:
    drift = Pose2(0.6, -0.4, math.radians(4.0))
    w = _World(drift)
    est = w.estimate(HERE, 100)
    ids = [int(i) for i in np.argsort(np.hypot(*(w.trunks - HERE[:2]).T))[:4]]
    z = _observe(HERE, w.trunks, ids)
    got = w.check.filter(w.belief(est), 100, _scan(HERE, w.trunks, 100), _sightings(100, ids, z))
    assert sorted(got.point_ids.tolist()) == sorted(ids)
    assert w.check.rejected == 0 and w.check.confirmed == 1
    *_, o_est, o_cor, verdict = w.check.events[-1]
    assert verdict == 1 and o_cor > o_est + 0.3


def test_recent_sightings_and_small_corrections_are_not_checked() -> None:
    w = _World()
    ids = [int(i) for i in np.argsort(np.hypot(*(w.trunks - HERE[:2]).T))[:3]]
    z = _observe(HERE, w.trunks, ids)
    z[:, 1] += math.radians(0.3)  # a loop sighting a little off: shift under a metre
    got = w.check.filter(w.belief(HERE), 100, _scan(HERE, w.trunks, 100), _sightings(100, ids, z))
    assert len(got) == 3 and w.check.checks == 0
    # seen at keyframe 100 now: at 101, 5 degrees off, they are not loop sightings
    z[:, 1] += math.radians(5.0)
    got = w.check.filter(w.belief(HERE), 101, _scan(HERE, w.trunks, 101), _sightings(101, ids, z))
    assert len(got) == 3 and w.check.checks == 0


def test_new_ground_gives_no_verdict() -> None:
    w = _World()
    far = np.array([260.0, 0.0, 0.0])  # among the far keyframes (too recent) only
    ids = [0]
    z = _observe(far, w.trunks, ids)
    z[:, 1] += math.radians(5.0)
    got = w.check.filter(w.belief(far), 100, _scan(far, w.trunks, 100), _sightings(100, ids, z))
    assert len(got) == 1 and w.check.rejected == 0


def test_the_predicted_correction_moves_the_pose_onto_many_sightings() -> None:
    trunks = _trunks(1, 30)
    true = np.array([1.0, -2.0, 0.3])
    ids = list(range(30))
    z = _observe(true, trunks, ids)
    prior = true + np.array([0.3, -0.2, math.radians(2.0)])
    delta, m2 = predicted_correction(
        prior,
        np.diag([4.0, 4.0, 1.0]),
        trunks,
        np.tile(np.eye(2) * 1e-4, (30, 1, 1)),
        z,
        np.tile(np.diag([0.01**2, 1e-4**2]), (30, 1, 1)),
    )
    np.testing.assert_allclose(prior + delta, true, atol=2e-3)
    assert m2 == pytest.approx(delta @ np.linalg.solve(np.diag([4.0, 4.0, 1.0]), delta))


def test_rms_shift_of_a_turn_is_the_chord_at_the_points_range() -> None:
    pts = np.array([[20.0, 0.0], [0.0, -20.0]])
    assert rms_shift(np.array([0.0, 0.0, 0.1]), pts) == pytest.approx(2 * 20 * math.sin(0.05))
    assert rms_shift(np.array([0.3, 0.4, 0.0]), pts) == pytest.approx(0.5)


def test_the_patch_finds_points_on_themselves_and_nowhere_else() -> None:
    pts = _trunks(2, 200)
    patch = OccupancyPatch.of(pts, 0.25)
    o, pose = patch.best_overlap(np.zeros(3), pts, 0.0, 0.0)
    assert o == 1.0 and np.allclose(pose, 0.0)
    moved = Pose2(0.5, -0.5, 0.0).inverse().transform_points(pts)
    o, pose = patch.best_overlap(np.zeros(3), moved, 0.6, 0.0)
    assert o == 1.0 and np.allclose(pose[:2], [0.5, -0.5], atol=0.26)  # within a cell
    o, _ = patch.best_overlap(np.array([3.0, 3.0, 0.0]), moved, 0.0, 0.0)
    assert o < 0.2


def test_the_check_is_off_by_default_and_loads_from_toml(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert not load_config().pipeline.loops.place_check.enabled
    path = tmp_path / "c.toml"
    path.write_text("[pipeline.loops.place_check]\nenabled = true\nmin_shift = 2.0\n")
    cfg = load_config(path).pipeline.loops.place_check
    assert cfg.enabled and cfg.min_shift == 2.0
    path.write_text("[pipeline.loops.place_check]\ncell = 0.0\n")
    with pytest.raises((SemslamError, ValueError), match="cell"):
        load_config(path)


@pytest.mark.slow
def test_a_check_that_refuses_nothing_leaves_the_pipelines_map_as_it_was() -> None:
    """Park 60 s seed 1, lidar and odometry: the check on every loop sighting
    (``min_shift = 0``) with a margin it never reaches gives the map of the check off,
    and reports its counts."""
    import dataclasses

    from datasets_synthetic import simulate
    from semslam.config import SemslamConfig
    from semslam.facade import map_from_run

    base = SemslamConfig()
    run = simulate(
        "park",
        "ground",
        duration_s=60.0,
        seed=1,
        config=dataclasses.replace(base.simulation, camera=False),
    )
    loops = base.pipeline.loops
    watching = dataclasses.replace(
        base,
        pipeline=dataclasses.replace(
            base.pipeline,
            loops=dataclasses.replace(
                loops, place_check=PlaceCheckConfig(enabled=True, min_shift=0.0, margin=2.0)
            ),
        ),
    )
    off = map_from_run(run, base).map
    on = map_from_run(run, watching).map
    np.testing.assert_array_equal(on.trajectory.poses, off.trajectory.poses)
    stats = on.provenance["stats"]
    assert stats["place_checks"] > 0 and stats["place_checks_refused"] == 0
    assert "place_checks" not in off.provenance["stats"]
