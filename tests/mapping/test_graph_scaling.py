"""Graph back-ends: bounded belief (spatial selection), odometry-bias variables, cheap
mid-run estimates and poses, and the hand-written factors' Jacobians."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import gtsam
import numpy as np
import pytest

import mapping.graph.gtsam_adapter as ga
from mapping.backend import Belief, Estimate
from mapping.config import BackendConfig, GraphConfig
from mapping.errors import MappingError
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.models import range_bearing
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2, between_poses, compose_poses

SIG_RB = np.array([0.05, 0.01])


def sightings(
    pose: np.ndarray, trees: np.ndarray, rng: np.random.Generator, reach: float
) -> tuple[list[int], PointObservations]:
    ids, zs = [], []
    for j, p in enumerate(trees):
        z = range_bearing(pose, p)
        if z[0] < reach:
            ids.append(j)
            zs.append(z + rng.normal(size=2) * SIG_RB)
    zz = np.array(zs).reshape(-1, 2)
    obs = PointObservations(
        np.full(len(ids), int(LandmarkKind.CYLINDER)),
        zz[:, 0],
        zz[:, 1],
        np.full(len(ids), 0.1),
        np.tile(np.diag(SIG_RB**2), (len(ids), 1, 1)),
    )
    return ids, obs


def truth_odometry(truth: np.ndarray, k: int, cov: np.ndarray) -> RelativePoseMeasurement | None:
    """The exact odometry from keyframe ``k - 1`` to ``k`` of ``truth`` (None for the first)."""
    if k == 0:
        return None
    rel = between_poses(truth[k - 1], truth[k])[0]
    return RelativePoseMeasurement(k - 1, k, Pose2.from_array(rel), cov)


def corridor(n: int = 160, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A straight drive along x past a double row of trees every 2 m (80 m, 82 trees)."""
    truth = np.stack([np.arange(n) * step, np.zeros(n), np.zeros(n)], axis=1)
    xs = np.arange(-1.0, n * step + 1.0, 2.0)
    trees = np.concatenate(
        [np.stack([xs, np.full_like(xs, 3.0)], 1), np.stack([xs, np.full_like(xs, -3.0)], 1)]
    )
    return truth, trees


def test_belief_holds_only_landmarks_a_sighting_could_be_of() -> None:
    truth, trees = corridor()
    rng = np.random.default_rng(0)
    b = Isam2Backend(BackendConfig())
    cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    reach = 6.0
    margin = b.config.graph.belief_margin
    for k in range(truth.shape[0]):
        b.add_pose(k, truth_odometry(truth, k, cov))
        ids, obs = sightings(truth[k], trees, rng, reach)
        b.add_point_sightings(k, ids, obs)
        b.update()
        if k < 120:
            continue
        belief = b.belief()
        got = set(belief.landmarks.ids.tolist())
        d = np.hypot(*(trees - belief.pose[:2]).T)
        sigma = math.sqrt(np.linalg.eigvalsh(belief.pose_covariance[:2, :2])[-1])
        # everything within reach (plus the margin) is there, far landmarks are not
        assert {j for j in range(len(trees)) if d[j] < reach and j < len(trees)} <= got
        assert all(d[j] <= reach + 3 * sigma + margin + 0.5 for j in got)
        assert len(got) < 0.5 * len(b._kind)


def test_belief_returns_small_maps_whole_and_honours_a_fixed_radius() -> None:
    truth, trees = corridor(n=40)
    cfg = BackendConfig()
    rng = np.random.default_rng(1)
    b = Isam2Backend(cfg)
    for k in range(truth.shape[0]):
        b.add_pose(k, truth_odometry(truth, k, np.eye(3) * 1e-4))
        ids, obs = sightings(truth[k], trees, rng, 6.0)
        b.add_point_sightings(k, ids, obs)
        b.update()
    # 22 landmarks: fewer than belief_min_landmarks, so all of them
    assert len(b.belief().landmarks) == len(b._kind)


def biased_loop(
    rng: np.random.Generator, bias: float, n: int = 300
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2.2-lap circle (r = 10 m, 0.3 m steps) with trees around; the odometry's turn
    is biased by ``bias`` rad per metre and noisy."""
    t = np.arange(n) * 0.03
    r = 10.0
    truth = np.stack([r * np.sin(t), r * (1 - np.cos(t)), t], axis=1)
    truth[:, 2] = np.arctan2(np.sin(truth[:, 2]), np.cos(truth[:, 2]))
    ang = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    trees = np.stack([13.0 * np.cos(ang), r + 13.0 * np.sin(ang)], 1)
    rel = between_poses(truth[:-1], truth[1:])
    dist = np.hypot(rel[:, 0], rel[:, 1])
    odo = rel.copy()
    odo[:, :2] += rng.normal(size=(n - 1, 2)) * 0.01
    odo[:, 2] += bias * dist + rng.normal(size=n - 1) * 0.003
    return truth, trees, odo


def run_loop(cls: type, bias_model: bool, seed: int, bias: float = 0.008) -> tuple[Estimate, float]:
    rng = np.random.default_rng(seed)
    truth, trees, odo = biased_loop(rng, bias)
    b = cls(BackendConfig(), initial_pose=Pose2.from_array(truth[0]))
    b.model_odometry_bias = bias_model
    cov = np.diag([0.015**2, 0.015**2, 0.006**2])
    for k in range(truth.shape[0]):
        step = None
        if k:
            step = RelativePoseMeasurement(k - 1, k, Pose2.from_array(odo[k - 1]), cov)
        b.add_pose(k, step)
        # sparse landmarks: seen only every 15th keyframe, within 5 m
        if k % 15 == 0:
            ids, obs = sightings(truth[k], trees, rng, 5.0)
            if ids:
                b.add_point_sightings(k, ids, obs)
        b.update()
    b.finish()
    est = b.estimate()
    err = float(np.sqrt(np.mean(np.sum((est.poses[:, :2] - truth[:, :2]) ** 2, axis=1))))
    return est, err


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_odometry_bias_is_estimated_and_takes_the_bend_out_of_the_estimate(seed: int) -> None:
    est, with_bias = run_loop(Isam2Backend, True, seed)
    _, without = run_loop(Isam2Backend, False, seed)
    assert est.stats["odometry_heading_bias_rad_per_m"] == pytest.approx(0.008, abs=0.002)
    assert with_bias < 0.6 * without, (with_bias, without)
    # the exported odometry edges are the bias-corrected ones the graph used
    odo_edges = np.flatnonzero(est.edges[:, 1] - est.edges[:, 0] == 1)
    rel = between_poses(est.poses[est.edges[odo_edges, 0]], est.poses[est.edges[odo_edges, 1]])
    assert abs(float(np.mean(est.edge_measurements[odo_edges, 2] - rel[:, 2]))) < 5e-4


def test_isam2_and_batch_agree_with_bias_variables() -> None:
    e_i, _ = run_loop(Isam2Backend, True, 3)
    e_b, _ = run_loop(BatchBackend, True, 3)
    assert e_i.stats["graph_error"] == pytest.approx(e_b.stats["graph_error"], rel=1e-3)
    np.testing.assert_allclose(e_i.poses[:, :2], e_b.poses[:, :2], atol=1e-2)


@pytest.mark.parametrize("cls", [Isam2Backend, BatchBackend])
def test_mid_run_estimate_and_poses_are_cheap_and_final_estimate_exact(cls: type) -> None:
    rng = np.random.default_rng(4)
    truth, trees, odo = biased_loop(rng, 0.0, n=60)
    b = cls(BackendConfig(), initial_pose=Pose2.from_array(truth[0]))
    cov = np.diag([0.015**2, 0.015**2, 0.006**2])
    for k in range(truth.shape[0]):
        step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(*odo[k - 1]), cov)
        b.add_pose(k, step)
        ids, obs = sightings(truth[k], trees, rng, 6.0)
        if ids:
            b.add_point_sightings(k, ids, obs)
        b.update()
    mid = b.estimate()
    assert math.isnan(mid.stats["graph_error"])
    np.testing.assert_allclose(b.poses(), mid.poses, atol=1e-9)
    b.add_pose(60, RelativePoseMeasurement(59, 60, Pose2(0.3, 0.0, 0.0), cov))
    poses = b.poses()  # the pending keyframe is dead-reckoned, nothing is solved for it
    assert poses.shape == (61, 3)
    np.testing.assert_allclose(poses[60], compose_poses(poses[59], [0.3, 0.0, 0.0])[0], atol=0.05)
    b.finish()
    final = b.estimate()
    assert final.stats["graph_error"] > 0
    # a cached marginal is conservative (up to relinearisation): not smaller than the exact
    for lid, c_mid in zip(mid.landmarks.ids.tolist(), mid.landmarks.covariance, strict=True):
        k = final.landmarks.ids.tolist().index(lid)
        assert np.trace(final.landmarks.covariance[k]) <= 1.02 * np.trace(c_mid)


def numeric_jacobian(factor: Any, values: Any, keys_dims: list[tuple[int, int]]) -> np.ndarray:
    e0 = factor.unwhitenedError(values)
    cols = []
    for key, dim in keys_dims:
        for j in range(dim):
            d = np.zeros(dim)
            d[j] = 1e-7
            v2 = gtsam.Values(values)
            if dim == 3:
                v2.update(key, values.atPose2(key).retract(d))
            else:
                v2.update(key, values.atPoint2(key) + d)
            cols.append((factor.unwhitenedError(v2) - e0) / 1e-7)
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_line_and_biased_odometry_factor_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fb = ga.FactorBatch()
    pose = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3)])
    fb.insert_pose(0, pose)
    fb.insert_pose(1, compose_poses(pose, [0.3, 0.02, 0.1])[0] + rng.normal(size=3) * 0.02)
    fb.insert_landmark(5, [rng.uniform(-6, 6), rng.uniform(-3, 3)])
    fb.insert_bias(0, rng.normal(size=2) * 0.01)
    cov3 = np.diag([1e-4, 1e-4, 1e-5])
    fb.biased_between(0, 1, [0.3, 0.02, 0.1], cov3, 0)
    fb.line(0, 5, abs(rng.normal()) + 0.5, rng.uniform(-3, 3), np.diag([1e-3, 1e-4]))
    sig = [np.sqrt(np.diag(cov3)), np.array([math.sqrt(1e-3), 1e-2])]
    keys = [
        [(ga.pose_key(0), 3), (ga.pose_key(1), 3), (ga.bias_key(0), 2)],
        [(ga.pose_key(0), 3), (ga.landmark_key(5), 2)],
    ]
    for i in range(2):
        f = fb.graph.at(i)
        a, _ = f.linearize(fb.values).jacobian()
        np.testing.assert_allclose(
            a * sig[i][:, None], numeric_jacobian(f, fb.values, keys[i]), atol=2e-5
        )


def _biased_odometry_reference(
    pa: Any, pb: Any, beta: np.ndarray, meas: np.ndarray
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The biased odometry error and Jacobians composed of GTSAM's own Pose2 operations."""
    dist = math.hypot(meas[0], meas[1])
    corrected = gtsam.Pose2(meas[0], meas[1], meas[2] - (beta[0] * dist + beta[1] * meas[2]))
    h = pa.between(pb)
    e = corrected.between(h)
    d_log = np.zeros((3, 3), order="F")
    r = np.asarray(gtsam.Pose2.Logmap(e, d_log))
    left = e.inverse().AdjointMap()[:, 2]
    return r, [d_log @ -h.inverse().AdjointMap(), d_log, np.outer(d_log @ left, [dist, meas[2]])]


@pytest.mark.parametrize("turn_scale", [1.0, 1e-6, 1e-11, 3.1])
def test_the_scalar_biased_odometry_factor_equals_gtsam_pose2_operations(
    turn_scale: float,
) -> None:
    """The factor's scalar error and Jacobians against GTSAM's Pose2 between / Logmap /
    AdjointMap, at ordinary turns, at the small-angle branches of the Logmap and its
    derivative, and near +-pi."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        meas = np.array([*rng.normal(size=2) * 0.4, rng.normal() * turn_scale])
        pa = gtsam.Pose2(*rng.normal(size=2) * 20, rng.uniform(-math.pi, math.pi))
        beta = rng.normal(size=2) * 0.01
        noise = rng.normal(size=3) * [0.02, 0.02, 0.01 * min(turn_scale, 1.0)]
        step = gtsam.Pose2(meas[0] + noise[0], meas[1] + noise[1], meas[2] + noise[2])
        pb = pa.compose(step)
        values = gtsam.Values()
        values.insert(1, pa)
        values.insert(2, pb)
        values.insert(3, beta)
        jac: list[Any] = [None, None, None]
        r = ga._biased_odometry_error(meas, 1, 2, 3)(None, values, jac)
        r_ref, jac_ref = _biased_odometry_reference(pa, pb, beta, meas)
        np.testing.assert_allclose(r, r_ref, atol=1e-12)
        np.testing.assert_allclose(
            ga._biased_odometry_error(meas, 1, 2, 3)(None, values, None), r_ref, atol=1e-12
        )
        # GTSAM's Logmap derivative computes 1 - cos(a) of the residual's rotation a: it
        # loses digits below 0.01 rad (the scalar factor uses series there); below
        # 1e-5 rad it switches to its limit, which is off by O(a)
        a = abs(r_ref[2])
        atol = 1e-9 + (a if a <= 1e-5 else 1e-15 / a**3)
        for got, want in zip(jac, jac_ref, strict=True):
            np.testing.assert_allclose(got, want, atol=atol)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_biased_yaw_rate_sensor_carries_the_heading_between_landmark_fixes(seed: int) -> None:
    def run(gyro: bool) -> float:
        rng = np.random.default_rng(seed)
        truth, trees, odo = biased_loop(rng, 0.008)
        odo[:, 2] += rng.normal(size=odo.shape[0]) * 0.01  # noisy wheels
        turn = between_poses(truth[:-1], truth[1:])[:, 2]
        dt = 0.4
        measured = turn - 0.004 * dt + rng.normal(size=turn.shape) * 0.0008  # bias -0.004 rad/s
        b = Isam2Backend(BackendConfig(), initial_pose=Pose2.from_array(truth[0]))
        cov = np.diag([0.015**2, 0.015**2, 0.012**2])
        for k in range(truth.shape[0]):
            step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(*odo[k - 1]), cov)
            b.add_pose(k, step)
            if k and gyro:
                b.add_yaw_rate(k - 1, k, float(measured[k - 1]), dt, 0.001)
            if k % 20 == 0:
                ids, obs = sightings(truth[k], trees, rng, 5.0)
                if ids:
                    b.add_point_sightings(k, ids, obs)
            b.update()
        b.finish()
        poses = b.estimate().poses
        return float(np.sqrt(np.mean(np.sum((poses[:, :2] - truth[:, :2]) ** 2, axis=1))))

    with_gyro, without = run(True), run(False)
    assert with_gyro < 0.6 * without, (with_gyro, without)


def test_yaw_rate_needs_two_existing_keyframes() -> None:
    b = Isam2Backend(BackendConfig())
    b.add_pose(0, None)
    with pytest.raises(MappingError, match="does not exist"):
        b.add_yaw_rate(0, 1, 0.1, 0.4, 0.001)
    b.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(0.3, 0.0, 0.1), np.eye(3) * 1e-4))
    with pytest.raises(MappingError, match="sigma"):
        b.add_yaw_rate(0, 1, 0.1, 0.4, 0.0)


class CountingIsam2(Isam2Backend):
    """iSAM2 back-end that counts what its belief() asks of the solver."""

    ASKS = ("pose", "landmark", "landmark_states", "pose_covariance", "pose_bias_covariance")

    def __init__(self, config: BackendConfig) -> None:
        super().__init__(config)
        self.asked = 0
        self._in_belief = False
        for name in self.ASKS:
            setattr(self._solver, name, self._counted(getattr(self._solver, name)))

    def _counted(self, f: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            self.asked += int(self._in_belief)
            return f(*args, **kwargs)

        return call

    def belief(self) -> Belief:
        self._in_belief = True
        try:
            return super().belief()
        finally:
            self._in_belief = False


def drive_corridor(
    b: Isam2Backend, n: int, seed: int = 0, back: bool = False
) -> Iterator[tuple[int, Belief]]:
    """Drive the corridor the way the pipeline does (add_pose, belief, sightings, update)
    and yield each keyframe's belief; with ``back``, turn round and drive it back (past
    the trees mapped on the way out)."""
    truth, trees = corridor(n)
    if back:
        ret = truth[::-1].copy()
        ret[:, 2] = math.pi - 1e-9
        truth = np.concatenate([truth, ret])
    rng = np.random.default_rng(seed)
    cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    for k in range(truth.shape[0]):
        b.add_pose(k, truth_odometry(truth, k, cov))
        yield k, b.belief()
        ids, obs = sightings(truth[k], trees, rng, 6.0)
        b.add_point_sightings(k, ids, obs)
        b.update()


def test_belief_asks_the_solver_for_estimates_only_every_marginals_every_keyframes() -> None:
    """For iSAM2 each such question is a back-substitution over the part of the Bayes tree
    the last update changed (it grows with the map): between snapshots belief() works
    from cached states, the dead-reckoned pose and a propagated covariance."""
    every = 10
    b = CountingIsam2(BackendConfig(graph=GraphConfig(marginals_every=every)))
    asked = []
    for _, _ in drive_corridor(b, 100, back=True):
        asked.append(b.asked)
        b.asked = 0
    # on the way back every tree is mapped: a snapshot (the landmark states, the newest
    # solved pose's marginal and estimate) at most every ``every`` keyframes, nothing on
    # the keyframes between
    way_back = asked[110:]
    per_window = [sum(way_back[i : i + every]) for i in range(0, len(way_back) - every, every)]
    # (the pose covariance is still asked for every keyframe: 3 questions)
    assert max(per_window) <= 3 * every + 6, per_window


def test_belief_pose_covariance_is_conservative_and_exact_at_each_refresh() -> None:
    """The newest pose's covariance between marginals is the last marginal propagated
    through the odometry since: never smaller than the exact one (landmark sightings
    only add information), and equal to it whenever the marginal is refreshed."""
    exact = Isam2Backend(BackendConfig(graph=GraphConfig(marginals_every=1)))
    lazy = Isam2Backend(BackendConfig(graph=GraphConfig(marginals_every=8)))
    equal = 0
    for (k, b_exact), (_, b_lazy) in zip(
        drive_corridor(exact, 100), drive_corridor(lazy, 100), strict=True
    ):
        np.testing.assert_allclose(b_lazy.pose, b_exact.pose, atol=1e-9)
        gap = np.linalg.eigvalsh(b_lazy.pose_covariance - b_exact.pose_covariance)
        assert gap.min() >= -1e-9 * np.trace(b_exact.pose_covariance), (k, gap)
        equal += bool(np.allclose(b_lazy.pose_covariance, b_exact.pose_covariance, rtol=1e-9))
        if k > 8:
            # the lazy one may be wider, but not by orders of magnitude
            assert np.trace(b_lazy.pose_covariance) < 10 * np.trace(b_exact.pose_covariance)
    assert equal >= 100 // 8


def test_belief_states_are_a_snapshot_except_for_landmarks_handed_over_since() -> None:
    """Between snapshots belief() reports the states of the last snapshot (the solver's
    estimate has moved on since); landmarks handed to the solver after the snapshot are
    reported at the solver's current estimate."""
    b = Isam2Backend(BackendConfig(graph=GraphConfig(marginals_every=10)))
    stale = fresh = 0
    for k, belief in drive_corridor(b, 120):
        lm = belief.landmarks
        for row, lid in enumerate(lm.ids.tolist()):
            if b._pending.has_landmark(lid):
                continue
            now = b._solver.landmark(lid)
            if lid in b._solved_since_pos:
                np.testing.assert_array_equal(lm.state[row], now)
                fresh += 1
            elif b._pos_at < k and not np.array_equal(lm.state[row], now):
                # the snapshot's state: near the current one, but not it
                assert np.hypot(*(lm.state[row] - now)) < 0.2
                stale += 1
    assert fresh > 20 and stale > 100, (fresh, stale)
    b.finish()
    final = b.belief()  # finish() re-solves: the snapshot is refreshed
    est = b.estimate()
    ids = est.landmarks.ids.tolist()
    for row, lid in enumerate(final.landmarks.ids.tolist()):
        np.testing.assert_allclose(final.landmarks.state[row], est.landmarks.state[ids.index(lid)])


def test_isam2_hands_python_factors_its_linearisation_point_without_copying_it() -> None:
    # GTSAM's binding copies a C++ Values that no Python object wraps into every
    # CustomFactor call: all variables per call, which made each update cost grow with
    # the run. Every call inside one iSAM2 must see one and the same Values (the seen
    # objects are kept alive, so a copy could not reuse a freed one's id)
    seen: list[Any] = []

    def error(this: Any, values: Any, jacobians: Any) -> np.ndarray:
        seen.append(values)
        d = values.atPose2(this.keys()[1]).theta() - values.atPose2(this.keys()[0]).theta()
        if jacobians is not None:
            jacobians[0] = np.array([[0.0, 0.0, -1.0]])
            jacobians[1] = np.array([[0.0, 0.0, 1.0]])
        return np.array([d - 0.01])

    model = gtsam.noiseModel.Isotropic.Sigma(1, 0.01)
    solver = ga.Isam2Solver()

    def add(i: int) -> None:
        batch = ga.FactorBatch()
        batch.insert_pose(i, [0.5 * i, 0.0, 0.01 * i])
        if i == 0:
            batch.prior_pose(0, [0.0, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-6]))
        else:
            batch.between(i - 1, i, [0.5, 0.0, 0.01], covariance=np.diag([1e-3, 1e-3, 1e-2]))
            keys = [ga.pose_key(i - 1), ga.pose_key(i)]
            batch.graph.add(gtsam.CustomFactor(model, keys, error))
        solver.add(batch)

    for i in range(30):
        add(i)
    assert len(seen) >= 29
    assert len({id(v) for v in seen}) == 1
    assert seen[-1].size() == 30  # the live linearisation point, not a snapshot
    solver.polish(10)
    seen.clear()
    for i in range(30, 40):  # the re-seeded iSAM2 linearises without copies too
        add(i)
    assert len(seen) >= 10
    assert len({id(v) for v in seen}) == 1
    np.testing.assert_allclose(solver.poses(40)[:, 2], 0.01 * np.arange(40), atol=1e-6)


def test_isam2_hands_keyframes_over_in_groups_once_its_tree_is_large() -> None:
    """Every iSAM2 update walks the whole Bayes tree below what it re-eliminates, so past
    ``isam2_group_from`` cliques keyframes are handed over in groups that grow with the
    tree: fewer updates, the keyframes between dead-reckoned by belief(), a loop closure
    handed over at once, and the same final estimate."""
    truth, trees = corridor(160)
    cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    solved: list[int] = []

    def drive(group_from: int, group_cliques: int) -> tuple[Isam2Backend, list[int], list[float]]:
        graph = GraphConfig(isam2_group_from=group_from, isam2_group_cliques=group_cliques)
        b = Isam2Backend(BackendConfig(graph=graph))
        rng = np.random.default_rng(0)
        updates, errors = [], []
        solved.clear()
        for k in range(truth.shape[0]):
            b.add_pose(k, truth_odometry(truth, k, cov))
            errors.append(float(np.hypot(*(b.belief().pose[:2] - truth[k, :2]))))
            ids, obs = sightings(truth[k], trees, rng, 6.0)
            b.add_point_sightings(k, ids, obs)
            if k == 150:  # an exact loop closure to a keyframe 100 back
                rel = between_poses(truth[50], truth[150])[0]
                b.add_relative(
                    50, 150, RelativePoseMeasurement(50, 150, Pose2.from_array(rel), cov)
                )
            b.update()
            updates.append(b._isam.updates)
            solved.append(b._n_solved)
        return b, updates, errors

    one, one_updates, one_errors = drive(10**9, 1)
    grouped, updates, errors = drive(0, 40)
    assert one_updates[-1] == truth.shape[0]  # one update per keyframe
    assert updates[20] == 21  # below 40 cliques: one keyframe at a time
    # then groups of 1 + cliques // 40 keyframes
    assert updates[-1] < 0.5 * one_updates[-1], updates[-1]
    # the loop closure is handed over with the keyframe that made it
    assert updates[150] == updates[149] + 1 and solved[150] == 151
    assert solved[149] < 150  # (keyframes were waiting)
    # between groups the pose is dead-reckoned: still within centimetres of the truth
    assert max(errors) < max(one_errors) + 0.02, (max(errors), max(one_errors))
    one.finish()
    grouped.finish()
    np.testing.assert_allclose(grouped.estimate().poses, one.estimate().poses, atol=1e-6)


def test_keyframe_groups_start_past_the_configured_tree_size() -> None:
    """One keyframe per update below ``isam2_group_from`` cliques (runs of ~2000
    keyframes are unchanged by the default), then one more per ``isam2_group_cliques``;
    0 / 2000 is the rule before 18 Dec (``1 + cliques // 2000``) that Victoria Park keeps."""
    from mapping.graph.isam2 import keyframe_group

    g = GraphConfig()
    sizes = range(0, 12001, 7)
    assert [keyframe_group(c, g.isam2_group_from, g.isam2_group_cliques) for c in sizes] == [
        max(1, c // 1000) for c in sizes
    ]
    assert [keyframe_group(c, 0, 2000) for c in sizes] == [1 + c // 2000 for c in sizes]
    with pytest.raises(ValueError, match="isam2_group_cliques"):
        GraphConfig(isam2_group_cliques=0)
