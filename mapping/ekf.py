"""EKF-SLAM (seed 001): one joint Gaussian over the latest pose and every landmark.

State ``[x, y, theta, l1, l2, ...]``: point landmarks as world ``[x, y]``, walls as
world Hesse lines ``[rho, alpha]`` (models in :mod:`mapping.models`).

- **Predict** composes the relative odometry ``previous_from_this`` (``add_pose``) or
  applies the differential-drive model of :mod:`semslam.core.motion` to wheel travel
  (``predict_wheels``), with its Jacobians. Only the pose rows and columns of the
  covariance change: O(n).
- **Correct** with range-bearing (points) and Hesse-line (walls) sightings of the current
  keyframe, all rows of one keyframe in one batch. The gain uses only the pose and the
  observed landmarks' columns, the covariance update is one rank-2m downdate
  ``P -= W^T W`` with ``W = chol(S)^-1 (P H^T)^T``: O(m n^2) for m sightings and n
  landmarks, never a full inverse. A batch whose plain step was non-linear (a loop's
  correction of metres) is iterated (``EkfConfig.relinearise_sigma``). Spike sightings are
  lengthened to the trunk's centre by the landmark's radius (``SurfaceRadii``, the graph
  back-ends' ``GraphConfig.spike_surface_correction`` and ``spike_radius_prior``).
- **Augment** with a new landmark from the inverse model: O(n).

What the EKF does not do: sightings of an earlier keyframe (e.g. the buffered sightings an
:class:`mapping.association.Associator` releases when it confirms a landmark) cannot be
applied to a filter that only keeps the latest pose; they are skipped and counted
(``stats["stale_sightings"]``). Bearing-only sightings and relative constraints other
than previous-to-current keyframe (loop closures) are ignored with a one-time warning.

Also in the state: odometry heading-bias and yaw-rate bias states (``EkfConfig``), with the
graph back-ends' priors; yaw rates and scan matches between the previous and the current
keyframe are updates through a clone of the previous pose. ``finish()`` smooths every
keyframe pose against the final map (:meth:`EkfSlam._smooth`).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg.blas import dgemm

from mapping.association import chi2_quantile
from mapping.backend import Backend, Belief, Estimate, LandmarkEstimates
from mapping.config import BackendConfig
from mapping.errors import MappingError
from mapping.models import (
    SurfaceRadii,
    line_in_robot,
    line_in_world,
    line_in_world_jacobians,
    line_jacobians,
    point_from_range_bearing,
    point_from_range_bearing_jacobians,
    range_bearing,
    range_bearing_jacobians,
)
from mapping.smoothing import SMOOTH_HUBER, SmoothingProblem, sightings_batch, smooth_trajectory
from semslam.core.motion import diff_drive_jacobians, diff_drive_step
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, wrap, wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = ["EkfSlam", "compose_jacobians"]

log = logging.getLogger(__name__)

_POINT = 0
_LINE = 1
#: Gauss-Newton iterations of a batch whose plain step is non-linear
#: (``EkfConfig.relinearise_sigma``)
RELIN_ITERATIONS = 10


def compose_jacobians(pose: FloatArray, motion: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Jacobians of ``pose (+) motion`` w.r.t. the pose and the robot-frame motion (3x3 each)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ux, uy = motion[0], motion[1]
    f = np.array([[1.0, 0.0, -s * ux - c * uy], [0.0, 1.0, c * ux - s * uy], [0.0, 0.0, 1.0]])
    g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return f, g


class EkfSlam(Backend):
    """EKF-SLAM back-end (``--backend ekf``); see the module docstring."""

    name = "ekf"
    associates_internally = False

    def __init__(
        self,
        config: BackendConfig,
        initial_pose: Pose2 | None = None,
        initial_covariance: ArrayLike | None = None,
        *,
        outlier_probability: float = 1e-6,
    ) -> None:
        super().__init__(initial_pose, initial_covariance)
        self.config = config
        ekf = config.ekf
        graph = config.graph
        #: bias states after the pose: odometry heading bias (rad/m, rad/rad), yaw-rate bias
        #: (rad/s); -1 when off. Prior sigmas and per-keyframe random-walk variances
        sigmas: list[float] = []
        walks: list[float] = []
        segment = max(int(graph.odometry_bias_segment), 0)
        self._ib = self._ig = -1
        if ekf.odometry_bias:
            self._ib = 3 + len(sigmas)
            sigmas += [config.noise.odom_heading_bias_sigma, graph.odometry_turn_scale_sigma]
            walks += [graph.odometry_bias_walk**2] * 2
        if ekf.yaw_rate:
            self._ig = 3 + len(sigmas)
            sigmas.append(graph.gyro_bias_sigma)
            walks.append(graph.gyro_bias_walk**2)
        #: first landmark offset in the state
        self._base = 3 + len(sigmas)
        self._walk = np.asarray(walks) / segment if segment > 0 else np.zeros(len(walks))
        cap = self._base
        self._mu = np.zeros(cap)
        self._p = np.zeros((cap, cap))
        self._mu[:3] = self.initial_pose.as_array()
        self._p[:3, :3] = self.initial_covariance
        self._p[3 : self._base, 3 : self._base] = np.diag(np.square(sigmas))
        self._n = self._base
        self._iterations = int(ekf.iterations)
        #: spikes are on a trunk's surface: lengthened by its radius (as the graph's)
        self._radii = (
            SurfaceRadii(graph.spike_radius_prior) if graph.spike_surface_correction else None
        )
        self._relin2 = float(ekf.relinearise_sigma) ** 2
        #: landmark id -> state offset; kinds in slot order
        self._slot: dict[int, int] = {}
        self._ids: list[int] = []
        self._kinds: list[int] = []
        #: squared Mahalanobis distance above which a sighting is rejected as an outlier
        self._reject2 = chi2_quantile(1.0 - outlier_probability, 2)
        self._stamps: list[int] = []
        self._poses: list[FloatArray] = []
        self._edges: list[tuple[int, int]] = []
        self._edge_z: list[FloatArray] = []
        self._edge_info: list[FloatArray] = []
        #: per odometry edge: distance, raw turn and the bias correction applied to it
        self._edge_turn: list[tuple[float, float, float]] = []
        #: wheel steps since the last keyframe: distance, turn, correction (for the above)
        self._wheel_turn = np.zeros(3)
        #: what the trajectory smoother (``finish``) re-uses: the applied yaw rates
        #: (a, b, turn, duration, sigma), relative constraints (a, b, z, covariance) and
        #: sightings (pose, family, id, z, covariance)
        self._yaw_log: list[tuple[int, int, float, float, float]] = []
        self._rel_log: list[tuple[int, int, FloatArray, FloatArray]] = []
        self._row_log: list[tuple[int, int, int, FloatArray, FloatArray]] = []
        #: the smoothed keyframe poses after ``finish()`` (None: the filtered ones)
        self._smoothed: FloatArray | None = None
        self._pending: list[tuple[int, int, int, FloatArray, FloatArray]] = []
        #: wheel motion since the last keyframe, in that keyframe's frame, and its covariance
        self._wheel_rel: FloatArray = np.zeros(3)
        self._wheel_cov: FloatArray = np.zeros((3, 3))
        self._wheel_steps = 0
        #: the previous keyframe's pose kept next to the state until the first correction
        #: (stochastic cloning), so that a relative constraint between the previous and the
        #: current keyframe (lidar scan matching) is an ordinary EKF update:
        #: (keyframe index, mean, covariance, cross-covariance with the state (3, n))
        self._clone: tuple[int, FloatArray, FloatArray, FloatArray] | None = None
        self._reject_rel2 = chi2_quantile(1.0 - outlier_probability, 3)
        self._reject_yaw2 = chi2_quantile(1.0 - outlier_probability, 1)
        self._warned: set[str] = set()
        self._stats: dict[str, float] = dict.fromkeys(
            (
                "updates",
                "sightings",
                "rejected",
                "stale_sightings",
                "new_landmarks",
                "relative_applied",
                "relative_rejected",
                "relative_ignored",
                "yaw_rate_applied",
                "yaw_rate_rejected",
                "yaw_rate_ignored",
                "relinearised",
            ),
            0.0,
        )

    # --- prediction ---------------------------------------------------------------------

    def _make_clone(self) -> None:
        n = self._n
        self._clone = (
            len(self._stamps) - 1,
            self._mu[:3].copy(),
            self._p[:3, :3].copy(),
            self._p[:3, :n].copy(),
        )

    def _predict_pose(
        self, f: FloatArray, q: FloatArray, new_pose: FloatArray, turn: tuple[float, float]
    ) -> None:
        """The pose rows of ``P`` through ``x' = g(x, beta)``: ``f = dg/dx``; the bias
        states enter the heading as ``-beta . turn`` (``turn`` = (distance, turn) of the
        step) when they are modelled. O(n)."""
        n, k = self._n, self._base
        p = self._p
        j = np.zeros((3, k))
        j[:, :3] = f
        if self._ib >= 0:
            j[2, self._ib], j[2, self._ib + 1] = -turn[0], -turn[1]
        if self._clone is not None:
            c = self._clone[3]
            c[:, :3] = c[:, :k] @ j.T
        top = j @ p[:k, :n]  # (3, n): rows of the new pose against the whole state
        pp = top[:, :k] @ j.T + q
        p[:3, :n] = top
        p[:n, :3] = top.T
        p[:3, :3] = 0.5 * (pp + pp.T)
        self._mu[:3] = new_pose
        self._mu[2] = wrap(self._mu[2])

    def _unbiased_turn(self, distance: float, turn: float) -> float:
        """The odometry's turn with the estimated heading bias taken off (the graph's
        model: ``turn - beta . (distance, turn)``)."""
        if self._ib < 0:
            return turn
        b = self._mu[self._ib : self._ib + 2]
        return turn - (float(b[0]) * distance + float(b[1]) * turn)

    def predict_relative(self, motion: Pose2, covariance: ArrayLike) -> FloatArray:
        """Compose a robot-frame relative motion ``previous_from_this`` with covariance;
        returns the motion as applied (its turn bias-corrected)."""
        u = motion.as_array()
        dist, turn = math.hypot(float(u[0]), float(u[1])), float(u[2])
        u[2] = self._unbiased_turn(dist, turn)
        f, g = compose_jacobians(self._mu[:3], u)
        pose = Pose2.from_array(self._mu[:3]).compose(Pose2.from_array(u)).as_array()
        self._predict_pose(f, g @ np.asarray(covariance, float) @ g.T, pose, (dist, turn))
        return u

    def predict_wheels(
        self, left: float, right: float, wheel_base: float, sigma: float | ArrayLike
    ) -> None:
        """Differential-drive prediction from wheel travel ``left``/``right`` (m) with
        per-wheel standard deviation ``sigma`` (scalar or ``(left, right)``).

        The motion accumulates until the next ``add_pose(stamp, None)``, which then makes
        the keyframe (and its odometry edge) from it; do not also pass odometry there.
        """
        if self._wheel_steps == 0 and self._stamps:
            self._flush()
            self._poses[-1] = self._mu[:3].copy()
            self._make_clone()
        sig = np.broadcast_to(np.asarray(sigma, float), (2,))
        q_ctrl = np.diag(sig**2)
        step = (0.5 * (left + right), (right - left) / wheel_base)
        fix = self._unbiased_turn(*step) - step[1]  # the heading bias of this step
        g_pose, g_ctrl = diff_drive_jacobians(self._mu[:3], left, right, wheel_base)
        new = diff_drive_step(self._mu[:3], left, right, wheel_base)
        new[2] += fix
        self._predict_pose(g_pose, g_ctrl @ q_ctrl @ g_ctrl.T, new, step)
        # the same step in the frame of the last keyframe, for the odometry edge
        r_pose, r_ctrl = diff_drive_jacobians(self._wheel_rel, left, right, wheel_base)
        self._wheel_cov = r_pose @ self._wheel_cov @ r_pose.T + r_ctrl @ q_ctrl @ r_ctrl.T
        self._wheel_rel = diff_drive_step(self._wheel_rel, left, right, wheel_base)
        self._wheel_rel[2] += fix
        self._wheel_turn += (step[0], step[1], fix)
        self._wheel_steps += 1

    # --- Backend ------------------------------------------------------------------------

    def add_pose(self, stamp: int, odometry: RelativePoseMeasurement | None) -> int:
        self._flush()
        index = len(self._stamps)
        if index > 0:
            if self._wheel_steps == 0:
                self._poses[-1] = self._mu[:3].copy()
                self._make_clone()
            if odometry is not None:
                raw = odometry.a_from_b.as_array()
                z = self.predict_relative(odometry.a_from_b, odometry.covariance)
                cov = odometry.covariance
                dist = math.hypot(float(raw[0]), float(raw[1]))
                self._edge_turn.append((dist, float(raw[2]), float(z[2] - raw[2])))
            else:
                z, cov = self._wheel_rel.copy(), self._wheel_cov.copy()
                self._edge_turn.append(tuple(self._wheel_turn.tolist()))  # type: ignore[arg-type]
            # the biases' random walk, spread over the keyframes of a segment
            k = self._base
            self._p[3:k, 3:k] += np.diag(self._walk)
            self._edges.append((index - 1, index))
            self._edge_z.append(z)
            self._edge_info.append(np.linalg.inv(cov + np.eye(3) * 1e-12))
        elif odometry is not None:
            raise MappingError(
                "the first keyframe is anchored at initial_pose: odometry must be None"
            )
        self._wheel_rel = np.zeros(3)
        self._wheel_cov = np.zeros((3, 3))
        self._wheel_turn = np.zeros(3)
        self._wheel_steps = 0
        self._smoothed = None
        self._stamps.append(int(stamp))
        self._poses.append(self._mu[:3].copy())
        return index

    def _check_pose(self, pose: int, count: int) -> bool:
        current = len(self._stamps) - 1
        if pose == current:
            return True
        if not 0 <= pose < current:
            raise MappingError(f"sightings for pose {pose}, but the latest keyframe is {current}")
        self._stats["stale_sightings"] += count
        self._warn_once(
            "stale",
            "EKF: sightings of earlier keyframes cannot be applied to a filter and are skipped",
        )
        return False

    def add_point_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: PointObservations
    ) -> None:
        ids = np.asarray(landmark_ids, np.int64).reshape(-1)
        if ids.shape[0] != len(observations):
            raise MappingError(f"{ids.shape[0]} landmark ids for {len(observations)} sightings")
        if not self._check_pose(pose, len(ids)):
            return
        if self._radii is not None:
            observations = self._radii.to_centres(ids, observations)
        for k, lid in enumerate(ids):
            if lid < 0:
                continue
            z = np.array([observations.range[k], observations.bearing[k]])
            self._pending.append(
                (_POINT, int(observations.kind[k]), int(lid), z, observations.covariance[k])
            )

    def add_line_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: LineObservations
    ) -> None:
        ids = np.asarray(landmark_ids, np.int64).reshape(-1)
        if ids.shape[0] != len(observations):
            raise MappingError(f"{ids.shape[0]} landmark ids for {len(observations)} lines")
        if not self._check_pose(pose, len(ids)):
            return
        for k, lid in enumerate(ids):
            if lid < 0:
                continue
            z = np.array([observations.rho[k], observations.alpha[k]])
            self._pending.append(
                (_LINE, int(LandmarkKind.LINE), int(lid), z, observations.covariance[k])
            )

    def add_bearing_sightings(
        self, pose: int, landmark_ids: ArrayLike, bearings: ArrayLike, sigmas: ArrayLike
    ) -> None:
        self._warn_once("bearing", "EKF: bearing-only (visual) sightings are ignored")

    def add_relative(
        self, pose_a: int, pose_b: int, measurement: RelativePoseMeasurement, robust: bool = True
    ) -> None:
        """A constraint between the previous and the current keyframe (scan matching) is
        applied through the cloned previous pose, before any sighting of the current
        keyframe; any other pair (loop closures) is ignored with a one-time warning. With
        ``robust``, a constraint beyond the chi-square outlier gate is rejected."""
        if not self._has_clone(pose_a, pose_b):
            self._stats["relative_ignored"] += 1
            self._warn_once(
                "relative",
                "EKF: relative constraints other than previous-to-current keyframe "
                "(loop closures) are ignored",
            )
            return
        assert self._clone is not None
        xa = self._clone[1]
        xb = self._mu[:3]
        ca, sa = math.cos(xa[2]), math.sin(xa[2])
        d = xb[:2] - xa[:2]
        rt = np.array([[ca, sa], [-sa, ca]])
        z_hat = np.array([*(rt @ d), wrap(xb[2] - xa[2])])
        h_a = np.zeros((3, 3))
        h_a[:2, :2] = -rt
        h_a[:2, 2] = np.array([[-sa, ca], [-ca, -sa]]) @ d
        h_a[2, 2] = -1.0
        h_b = np.eye(3)
        h_b[:2, :2] = rt
        nu = measurement.a_from_b.as_array() - z_hat
        nu[2] = wrap(nu[2])
        gate = self._reject_rel2 if robust else math.inf
        if self._clone_update(np.arange(3), h_b, h_a, nu, measurement.covariance, gate):
            self._stats["relative_applied"] += 1
            self._rel_log.append(
                (
                    pose_a,
                    pose_b,
                    measurement.a_from_b.as_array(),
                    np.asarray(measurement.covariance, float),
                )
            )
        else:
            self._stats["relative_rejected"] += 1

    def add_yaw_rate(
        self, pose_a: int, pose_b: int, turn: float, duration_s: float, sigma: float
    ) -> None:
        """The turn from the previous keyframe ``pose_a`` to the current ``pose_b``
        integrated from a yaw-rate sensor over ``duration_s``, with standard deviation
        ``sigma`` (rad): ``turn = theta_b - theta_a + b_g duration`` with the yaw-rate bias
        state ``b_g`` (the graph's model), an update through the cloned previous pose. Other
        pairs, and every call with ``EkfConfig.yaw_rate`` off, are ignored (with a warning)."""
        if self._ig < 0:
            super().add_yaw_rate(pose_a, pose_b, turn, duration_s, sigma)
            return
        if not (math.isfinite(turn) and duration_s > 0.0 and sigma > 0.0):
            raise MappingError(
                f"yaw rate {pose_a} -> {pose_b}: turn, duration and sigma > 0 must be finite"
            )
        if not self._has_clone(pose_a, pose_b):
            self._stats["yaw_rate_ignored"] += 1
            self._warn_once(
                "yaw", "EKF: yaw rates other than previous-to-current keyframe are ignored"
            )
            return
        assert self._clone is not None
        b_g = float(self._mu[self._ig])
        nu = np.array([wrap(turn - (self._mu[2] - self._clone[1][2] + b_g * duration_s))])
        h_state = np.array([[1.0, duration_s]])
        h_clone = np.array([[0.0, 0.0, -1.0]])
        cols = np.array([2, self._ig])
        if self._clone_update(
            cols, h_state, h_clone, nu, np.array([[sigma**2]]), self._reject_yaw2
        ):
            self._stats["yaw_rate_applied"] += 1
            self._yaw_log.append((pose_a, pose_b, float(turn), float(duration_s), float(sigma)))
        else:
            self._stats["yaw_rate_rejected"] += 1

    def _has_clone(self, pose_a: int, pose_b: int) -> bool:
        clone = self._clone
        return clone is not None and pose_a == clone[0] and pose_b == len(self._stamps) - 1

    def _clone_update(
        self,
        cols: IntArray,
        h_state: FloatArray,
        h_clone: FloatArray,
        nu: FloatArray,
        r: FloatArray,
        gate: float,
    ) -> bool:
        """An EKF update with a measurement of the cloned previous pose and the state: its
        Jacobians ``h_clone`` (k, 3) and ``h_state`` (k, len(cols)) on state columns
        ``cols``; the clone's mean, covariance and cross-covariance are updated with it, so
        further constraints on the same pair stay consistent. False (nothing applied) when
        the innovation's ``d^2`` is not below ``gate``. O(n^2)."""
        assert self._clone is not None
        index, xa, paa, c = self._clone
        n = self._n
        p = self._p
        # P H^T for the state: the measured columns and the clone's cross-covariance
        pht = p[:n, cols] @ h_state.T + c.T @ h_clone.T  # (n, k)
        clone_ht = c[:, cols] @ h_state.T + paa @ h_clone.T  # (3, k)
        s_m = h_state @ pht[cols] + h_clone @ clone_ht + r
        s_m = 0.5 * (s_m + s_m.T)
        if not float(nu @ np.linalg.solve(s_m, nu)) < gate:
            return False
        l_inv = np.linalg.inv(np.linalg.cholesky(s_m))
        w = l_inv @ pht.T  # (k, n)
        w_clone = l_inv @ clone_ht.T  # (k, 3)
        v = l_inv @ nu
        self._mu[:n] += w.T @ v
        self._mu[2] = wrap(self._mu[2])
        p[:n, :n] -= w.T @ w
        self._clone = (index, xa + w_clone.T @ v, paa - w_clone.T @ w_clone, c - w_clone.T @ w)
        for off in range(self._base, n, 2):
            if self._kinds[(off - self._base) // 2] == int(LandmarkKind.LINE):
                self._normalise_line(off)
        return True

    def update(self) -> None:
        self._flush()

    def belief(self) -> Belief:
        self._flush()
        n = self._n
        return Belief(
            self._mu[:3].copy(),
            self._p[:3, :3].copy(),
            self._landmarks(),
            self._p[:3, self._base : n].reshape(3, -1, 2).transpose(1, 0, 2).copy(),
        )

    def finish(self) -> None:
        """The last update; with ``EkfConfig.smooth``, every keyframe pose re-estimated
        against the final map (:meth:`_smooth`)."""
        self._flush()
        if self.config.ekf.smooth and len(self._stamps) > 1:
            self._smoothed = self._smooth()

    def estimate(self) -> Estimate:
        self._flush()
        poses = np.array(self._poses).reshape(-1, 3)
        if len(poses) and self._wheel_steps == 0:
            poses[-1] = self._mu[:3]
        if self._smoothed is not None and self._smoothed.shape == poses.shape:
            poses = self._smoothed.copy()
        stats = dict(self._stats)
        stats["landmarks"] = float(len(self._ids))
        return Estimate(
            np.asarray(self._stamps, np.int64),
            poses,
            self._landmarks(),
            np.asarray(self._edges, np.int64).reshape(-1, 2),
            np.asarray(self._edge_z).reshape(-1, 3),
            np.asarray(self._edge_info).reshape(-1, 3, 3),
            self._p[:3, :3].copy(),
            stats,
        )

    # --- access for tests and benchmarks --------------------------------------------------

    @property
    def state_size(self) -> int:
        return self._n

    @property
    def mean(self) -> FloatArray:
        return self._mu[: self._n].copy()

    @property
    def covariance(self) -> FloatArray:
        return self._p[: self._n, : self._n].copy()

    # --- internals ------------------------------------------------------------------------

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)

    def _landmarks(self) -> LandmarkEstimates:
        n_lm = len(self._ids)
        if n_lm == 0:
            return LandmarkEstimates.empty()
        i = self._base + 2 * np.arange(n_lm)
        cov = np.empty((n_lm, 2, 2))
        cov[:, 0, 0] = self._p[i, i]
        cov[:, 0, 1] = self._p[i, i + 1]
        cov[:, 1, 0] = self._p[i + 1, i]
        cov[:, 1, 1] = self._p[i + 1, i + 1]
        return LandmarkEstimates(
            np.asarray(self._ids, np.int64),
            np.asarray(self._kinds, np.int8),
            self._mu[self._base : self._n].reshape(-1, 2).copy(),
            cov,
        )

    def _grow(self, extra: int) -> None:
        need = self._n + extra
        cap = self._mu.shape[0]
        if need <= cap:
            return
        # exact size: the covariance stays one contiguous block, updated in place by BLAS
        new_cap = need
        mu = np.zeros(new_cap)
        p = np.zeros((new_cap, new_cap))
        mu[: self._n] = self._mu[: self._n]
        p[: self._n, : self._n] = self._p[: self._n, : self._n]
        self._mu, self._p = mu, p

    def _flush(self) -> None:
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        known = [s for s in pending if s[2] in self._slot]
        fresh: list[tuple[int, int, int, FloatArray, FloatArray]] = []
        again: list[tuple[int, int, int, FloatArray, FloatArray]] = []
        seen: set[int] = set()
        for s in pending:
            if s[2] in self._slot:
                continue
            (again if s[2] in seen else fresh).append(s)
            seen.add(s[2])
        if known:
            self._correct(known)
        self._grow(2 * len(fresh))  # one reallocation for all new landmarks of a keyframe
        for s in fresh:
            self._augment(*s)
        if again:
            self._correct(again)

    def _smooth(self) -> FloatArray:
        """Every keyframe pose re-estimated against what the whole run learnt.

        A filter's pose at keyframe k knows only the past; once a loop closes, the joint
        covariance corrects the map, but not the poses it left behind. Here the poses alone
        (the map fixed at its final estimate) are solved by Gauss-Newton
        (:func:`mapping.smoothing.smooth_trajectory`) from the prior of the first pose, the
        odometry edges with their turns corrected by the final heading-bias estimate, the
        applied yaw rates (final yaw-rate bias) and relative constraints, and every applied
        sighting, its covariance widened by the landmark's final marginal (Huber-weighted at
        ``SMOOTH_HUBER``)."""
        x = np.array(self._poses)
        if self._wheel_steps == 0:
            x[-1] = self._mu[:3]
        n_k = x.shape[0]
        beta = self._mu[self._ib : self._ib + 2] if self._ib >= 0 else np.zeros(2)
        b_g = float(self._mu[self._ig]) if self._ig >= 0 else 0.0
        ab_idx = np.asarray(self._edges, np.int64).reshape(-1, 2)
        z_b = np.asarray(self._edge_z, float).reshape(-1, 3).copy()
        turns = np.asarray(self._edge_turn, float).reshape(-1, 3)
        z_b[:, 2] += -turns[:, 2] - (beta[0] * turns[:, 0] + beta[1] * turns[:, 1])
        w_b = np.asarray(self._edge_info, float).reshape(-1, 3, 3)
        if self._rel_log:
            ab_idx = np.concatenate([ab_idx, [[a, b] for a, b, _, _ in self._rel_log]])
            z_b = np.concatenate([z_b, [z for _, _, z, _ in self._rel_log]])
            w_b = np.concatenate([w_b, [np.linalg.inv(c) for _, _, _, c in self._rel_log]])
        yaw = np.asarray([y for y in self._yaw_log if y[1] < n_k], float).reshape(-1, 5)
        rows = [r for r in self._row_log if r[2] in self._slot and r[0] < n_k]
        r_pose = np.asarray([r[0] for r in rows], np.int64)
        r_line = np.asarray([r[1] == _LINE for r in rows], bool)
        r_z = np.asarray([r[3] for r in rows], float).reshape(-1, 2)
        r_cov = np.asarray([r[4] for r in rows], float).reshape(-1, 2, 2)
        offs = np.asarray([self._slot[r[2]] for r in rows], np.int64)
        lm = np.stack([self._mu[offs], self._mu[offs + 1]], axis=1) if rows else np.zeros((0, 2))
        p_lm = np.empty((len(rows), 2, 2))
        for d0 in (0, 1):
            for d1 in (0, 1):
                p_lm[:, d0, d1] = self._p[offs + d0, offs + d1]
        result = smooth_trajectory(
            SmoothingProblem(
                poses=x,
                prior_pose=self.initial_pose.as_array(),
                prior_covariance=self.initial_covariance,
                between_ab=ab_idx,
                between_z=z_b,
                between_information=w_b,
                yaw_ab=yaw[:, :2].astype(np.int64),
                yaw_turn=yaw[:, 2],
                yaw_duration=yaw[:, 3],
                yaw_sigma=yaw[:, 4],
                sight_pose=r_pose,
                sight_line=r_line,
                sight_landmark=np.arange(len(rows)),
                sight_z=r_z,
                sight_covariance=r_cov,
                landmarks=lm,
                landmark_covariances=p_lm,
            ),
            free_landmarks=False,
            gyro_bias=b_g,
            huber=SMOOTH_HUBER,
        )
        self._stats["smoothed"] = 1.0
        return result.poses

    def _predict_row(
        self, family: int, state: FloatArray, off: int, z: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Innovation (wrapped) and Jacobian ``(2, 5)`` (pose, landmark) of one sighting,
        linearised at ``state``."""
        pose, lm = state[:3], state[off : off + 2]
        if family == _POINT:
            z_hat = range_bearing(pose, lm)
            h_pose, h_lm = range_bearing_jacobians(pose, lm)
        else:
            z_hat, _ = line_in_robot(pose, lm)
            h_pose, h_lm = line_jacobians(pose, lm)
        return np.array([z[0] - z_hat[0], wrap(z[1] - z_hat[1])]), np.hstack([h_pose, h_lm])

    def _correct(self, rows: list[tuple[int, int, int, FloatArray, FloatArray]]) -> None:
        """One batch EKF correction with the rows of the current keyframe, iterated
        (Gauss-Newton on the batch: the sightings are relinearised at the updated mean, the
        covariance is downdated once with the last linearisation) for
        ``EkfConfig.iterations``, and further (up to ``RELIN_ITERATIONS``) when the plain
        step was non-linear (``EkfConfig.relinearise_sigma``, :meth:`_nonlinear`)."""
        self._clone = None
        kept: list[tuple[int, FloatArray, int]] = []
        rs: list[FloatArray] = []
        lin0: list[tuple[FloatArray, FloatArray]] = []  # the gate's linearisation
        for family, _kind, lid, z, r_cov in rows:
            off = self._slot[lid]
            nu, h = self._predict_row(family, self._mu, off, z)
            # individual outlier gate on the innovation covariance
            idx = np.array([0, 1, 2, off, off + 1])
            s = h @ self._p[np.ix_(idx, idx)] @ h.T + r_cov
            d2 = float(nu @ np.linalg.solve(s, nu))
            if not d2 < self._reject2:
                self._stats["rejected"] += 1
                continue
            kept.append((family, z, off))
            rs.append(r_cov)
            lin0.append((nu, h))
            self._row_log.append((len(self._stamps) - 1, family, lid, z, r_cov))
        m = len(kept)
        if m == 0:
            return
        n = self._n
        offs = sorted({off for _, _, off in kept})
        cols = np.array([0, 1, 2] + [o + d for o in offs for d in (0, 1)])
        where = {o: 3 + 2 * k for k, o in enumerate(offs)}
        #: the angle components of the state columns (wrapped differences)
        angles = np.array(
            [2]
            + [
                3 + 2 * k + 1
                for k, o in enumerate(offs)
                if self._kinds[(o - self._base) // 2] == int(LandmarkKind.LINE)
            ]
        )
        r_big = np.zeros((2 * m, 2 * m))
        for k in range(m):
            r_big[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = rs[k]
        # the batch's innovations (2m,) and Jacobian on ``cols`` (2m, len(cols))
        nus = np.concatenate([nu for nu, _ in lin0])
        h_small: FloatArray = np.zeros((2 * m, cols.size))
        for k, (_, h) in enumerate(lin0):
            c = where[kept[k][2]]
            h_small[2 * k : 2 * k + 2, :3] = h[:, :3]
            h_small[2 * k : 2 * k + 2, c : c + 2] = h[:, 3:]
        rel = _Relinearise(kept, rs, where, cols.size)
        p = self._p
        prior = self._mu[:n].copy()
        lin = prior
        limit, it = self._iterations, 0
        while True:
            nu_eff = nus
            if it > 0:  # the iterated EKF's innovation: z - h(x_i) - H_i (x_0 - x_i)
                dx = lin[cols] - prior[cols]
                dx[angles] = wrap_angle(dx[angles])
                nu_eff = nus + h_small @ dx
            pht = p[:n, cols] @ h_small.T  # (n, 2m): O(n m)
            s_big = h_small @ pht[cols] + r_big  # (2m, 2m)
            # W = L^-1 (P H^T)^T with S = L L^T; L^-1 is small (2m x 2m)
            l_inv = np.linalg.inv(np.linalg.cholesky(s_big))
            w = l_inv @ pht.T  # (2m, n)
            step = prior + w.T @ (l_inv @ nu_eff)
            it += 1
            moved = float(np.max(np.abs(step[cols] - lin[cols])))
            check = it == limit == self._iterations < RELIN_ITERATIONS and self._relin2 > 0.0
            if moved < 1e-9 or (it >= limit and not check):
                lin = step
                break
            if check:
                # the plain step is done: iterate only when the models at the new mean
                # differ from their linearisation by more than the sightings' noise (a
                # loop's correction of metres through near landmarks' bearings)
                dx = step[cols] - lin[cols]
                dx[angles] = wrap_angle(dx[angles])
                if rel.held(step, nus - h_small @ dx, self._relin2):
                    lin = step
                    break
                limit = max(limit, RELIN_ITERATIONS)
                self._stats["relinearised"] += 1
            lin = step
            nus, h_small = rel.linearise(step)
        self._mu[:n] = lin
        if p.shape[0] == n and p.flags.c_contiguous:
            # P -= W^T W in place (P^T is the same symmetric matrix, Fortran-ordered)
            out = dgemm(-1.0, w, w, beta=1.0, c=p.T, trans_a=1, overwrite_c=1)
            if not np.shares_memory(out, p):
                p[:, :] = out.T
        else:
            p[:n, :n] -= w.T @ w  # symmetric by construction
        self._mu[2] = wrap(self._mu[2])
        for o in offs:
            if self._kinds[(o - self._base) // 2] == int(LandmarkKind.LINE):
                self._normalise_line(o)
        self._stats["updates"] += 1
        self._stats["sightings"] += m

    def _normalise_line(self, off: int) -> None:
        if self._mu[off] < 0:
            self._mu[off] = -self._mu[off]
            self._mu[off + 1] += math.pi
            self._p[off, : self._n] *= -1.0
            self._p[: self._n, off] *= -1.0
        self._mu[off + 1] = wrap(self._mu[off + 1])

    def _augment(self, family: int, kind: int, lid: int, z: FloatArray, r_cov: FloatArray) -> None:
        self._clone = None
        pose = self._mu[:3].copy()
        if family == _POINT:
            lm = point_from_range_bearing(pose, z)
            g_pose, g_z = point_from_range_bearing_jacobians(pose, z)
        else:
            lm = line_in_world(pose, z)
            g_pose, g_z = line_in_world_jacobians(pose, z)
        self._grow(2)
        n = self._n
        p = self._p
        self._mu[n : n + 2] = lm
        p[n : n + 2, :n] = g_pose @ p[:3, :n]
        p[:n, n : n + 2] = p[n : n + 2, :n].T
        p[n : n + 2, n : n + 2] = g_pose @ p[:3, :3] @ g_pose.T + g_z @ r_cov @ g_z.T
        self._slot[lid] = n
        self._row_log.append((len(self._stamps) - 1, family, lid, z, r_cov))
        self._ids.append(lid)
        self._kinds.append(kind)
        self._n = n + 2
        self._stats["new_landmarks"] += 1


class _Relinearise:
    """One batch of sightings (``EkfSlam._correct``'s ``kept`` rows and their noise) at
    another state, vectorised (:func:`mapping.smoothing.sightings_batch`): the innovations and the
    Jacobian in ``_correct``'s layout, and the test whether the linearisation held."""

    __slots__ = ("_col", "_line", "_off", "_r_inv", "_size", "_z")

    def __init__(
        self,
        kept: list[tuple[int, FloatArray, int]],
        r_covs: list[FloatArray],
        where: dict[int, int],
        size: int,
    ) -> None:
        self._line = np.array([f == _LINE for f, _, _ in kept], bool)
        self._z = np.array([z for _, z, _ in kept], float).reshape(-1, 2)
        self._off = np.array([off for _, _, off in kept], np.int64)
        self._col = np.array([where[off] for _, _, off in kept], np.int64)
        self._size = size
        r = np.asarray(r_covs, float).reshape(-1, 2, 2)
        det = r[:, 0, 0] * r[:, 1, 1] - r[:, 0, 1] * r[:, 1, 0]
        #: the rows' information: (R^-1)_00, (R^-1)_01, (R^-1)_11
        self._r_inv = np.stack([r[:, 1, 1], -r[:, 0, 1], r[:, 0, 0]]) / det

    def _at(self, state: FloatArray, jacobians: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
        m = self._off.size
        lm = np.stack([state[self._off], state[self._off + 1]], axis=1)
        poses = np.broadcast_to(state[:3], (m, 3))
        return sightings_batch(poses, lm, self._line, self._z, jacobians)

    def linearise(self, state: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Innovations ``(2m,)`` and Jacobian ``(2m, size)`` at ``state``."""
        nu, hp, hl = self._at(state, True)
        m = self._off.size
        h = np.zeros((m, 2, self._size))
        h[:, :, :3] = hp
        rows = np.arange(m)
        h[rows, :, self._col] = hl[:, :, 0]
        h[rows, :, self._col + 1] = hl[:, :, 1]
        return nu.reshape(-1), h.reshape(2 * m, self._size)

    def held(self, state: FloatArray, predicted: FloatArray, limit2: float) -> bool:
        """Whether every sighting's innovation at ``state`` is its linear prediction
        ``predicted`` (2m,) within ``limit2`` (squared, whitened by its own noise)."""
        nu, _, _ = self._at(state, False)
        e = nu - predicted.reshape(-1, 2)
        e[:, 1] = wrap_angle(e[:, 1])
        a, b, c = self._r_inv
        d2 = a * e[:, 0] ** 2 + 2.0 * b * e[:, 0] * e[:, 1] + c * e[:, 1] ** 2
        return bool(np.all(d2 <= limit2))
