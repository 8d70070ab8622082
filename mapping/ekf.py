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
  landmarks, never a full inverse.
- **Augment** with a new landmark from the inverse model: O(n).

What the EKF does not do: sightings of an earlier keyframe (e.g. the buffered sightings an
:class:`mapping.association.Associator` releases when it confirms a landmark) cannot be
applied to a filter that only keeps the latest pose; they are skipped and counted
(``stats["stale_sightings"]``). Bearing-only sightings and relative constraints are
ignored with a one-time warning.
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
    line_in_robot,
    line_in_world,
    line_in_world_jacobians,
    line_jacobians,
    point_from_range_bearing,
    point_from_range_bearing_jacobians,
    range_bearing,
    range_bearing_jacobians,
)
from semslam.core.motion import diff_drive_jacobians, diff_drive_step
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, wrap
from semslam.core.types import FloatArray

__all__ = ["EkfSlam", "compose_jacobians"]

log = logging.getLogger(__name__)

_POINT = 0
_LINE = 1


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
        cap = 3
        self._mu = np.zeros(cap)
        self._p = np.zeros((cap, cap))
        self._mu[:3] = self.initial_pose.as_array()
        self._p[:3, :3] = self.initial_covariance
        self._n = 3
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

    def _predict_pose(self, f: FloatArray, q: FloatArray, new_pose: FloatArray) -> None:
        n = self._n
        p = self._p
        if self._clone is not None:
            c = self._clone[3]
            c[:, :3] = c[:, :3] @ f.T
        p[:3, :3] = f @ p[:3, :3] @ f.T + q
        if n > 3:
            p[:3, 3:n] = f @ p[:3, 3:n]
            p[3:n, :3] = p[:3, 3:n].T
        self._mu[:3] = new_pose
        self._mu[2] = wrap(self._mu[2])

    def predict_relative(self, motion: Pose2, covariance: ArrayLike) -> None:
        """Compose a robot-frame relative motion ``previous_from_this`` with covariance."""
        u = motion.as_array()
        f, g = compose_jacobians(self._mu[:3], u)
        pose = Pose2.from_array(self._mu[:3]).compose(motion).as_array()
        self._predict_pose(f, g @ np.asarray(covariance, float) @ g.T, pose)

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
        g_pose, g_ctrl = diff_drive_jacobians(self._mu[:3], left, right, wheel_base)
        new = diff_drive_step(self._mu[:3], left, right, wheel_base)
        self._predict_pose(g_pose, g_ctrl @ q_ctrl @ g_ctrl.T, new)
        # the same step in the frame of the last keyframe, for the odometry edge
        r_pose, r_ctrl = diff_drive_jacobians(self._wheel_rel, left, right, wheel_base)
        self._wheel_cov = r_pose @ self._wheel_cov @ r_pose.T + r_ctrl @ q_ctrl @ r_ctrl.T
        self._wheel_rel = diff_drive_step(self._wheel_rel, left, right, wheel_base)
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
                self.predict_relative(odometry.a_from_b, odometry.covariance)
                z, cov = odometry.a_from_b.as_array(), odometry.covariance
            else:
                z, cov = self._wheel_rel.copy(), self._wheel_cov.copy()
            self._edges.append((index - 1, index))
            self._edge_z.append(z)
            self._edge_info.append(np.linalg.inv(cov + np.eye(3) * 1e-12))
        elif odometry is not None:
            raise MappingError(
                "the first keyframe is anchored at initial_pose: odometry must be None"
            )
        self._wheel_rel = np.zeros(3)
        self._wheel_cov = np.zeros((3, 3))
        self._wheel_steps = 0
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
        clone = self._clone
        current = len(self._stamps) - 1
        if clone is None or pose_a != clone[0] or pose_b != current:
            self._stats["relative_ignored"] += 1
            self._warn_once(
                "relative",
                "EKF: relative constraints other than previous-to-current keyframe "
                "(loop closures) are ignored",
            )
            return
        _, xa, paa, c = clone
        n = self._n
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
        p = self._p
        # P H^T for the state: the current pose's columns and the clone's cross-covariance
        pht = p[:n, :3] @ h_b.T + c.T @ h_a.T  # (n, 3)
        s_rel = h_b @ pht[:3] + h_a @ (c[:, :3] @ h_b.T + paa @ h_a.T) + measurement.covariance
        s_rel = 0.5 * (s_rel + s_rel.T)
        if robust and not float(nu @ np.linalg.solve(s_rel, nu)) < self._reject_rel2:
            self._stats["relative_rejected"] += 1
            return
        l_inv = np.linalg.inv(np.linalg.cholesky(s_rel))
        w = l_inv @ pht.T  # (3, n)
        # the clone's own rows, so a second constraint on the same pair stays consistent
        w_clone = l_inv @ (c[:, :3] @ h_b.T + paa @ h_a.T).T  # (3, 3)
        v = l_inv @ nu
        self._mu[:n] += w.T @ v
        self._mu[2] = wrap(self._mu[2])
        p[:n, :n] -= w.T @ w
        new_xa = xa + w_clone.T @ v
        self._clone = (clone[0], new_xa, paa - w_clone.T @ w_clone, c - w_clone.T @ w)
        for off in range(3, n, 2):
            if self._kinds[(off - 3) // 2] == int(LandmarkKind.LINE):
                self._normalise_line(off)
        self._stats["relative_applied"] += 1

    def update(self) -> None:
        self._flush()

    def belief(self) -> Belief:
        self._flush()
        n = self._n
        return Belief(
            self._mu[:3].copy(),
            self._p[:3, :3].copy(),
            self._landmarks(),
            self._p[:3, 3:n].reshape(3, -1, 2).transpose(1, 0, 2).copy(),
        )

    def estimate(self) -> Estimate:
        self._flush()
        poses = np.array(self._poses).reshape(-1, 3)
        if len(poses) and self._wheel_steps == 0:
            poses[-1] = self._mu[:3]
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
        i = 3 + 2 * np.arange(n_lm)
        cov = np.empty((n_lm, 2, 2))
        cov[:, 0, 0] = self._p[i, i]
        cov[:, 0, 1] = self._p[i, i + 1]
        cov[:, 1, 0] = self._p[i + 1, i]
        cov[:, 1, 1] = self._p[i + 1, i + 1]
        return LandmarkEstimates(
            np.asarray(self._ids, np.int64),
            np.asarray(self._kinds, np.int8),
            self._mu[3 : self._n].reshape(-1, 2).copy(),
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

    def _correct(self, rows: list[tuple[int, int, int, FloatArray, FloatArray]]) -> None:
        """One batch EKF correction with the rows of the current keyframe."""
        self._clone = None
        pose = self._mu[:3]
        nus, hs, rs, cols_of = [], [], [], []
        for family, _kind, lid, z, r_cov in rows:
            off = self._slot[lid]
            lm = self._mu[off : off + 2]
            if family == _POINT:
                z_hat = range_bearing(pose, lm)
                h_pose, h_lm = range_bearing_jacobians(pose, lm)
            else:
                z_hat, _ = line_in_robot(pose, lm)
                h_pose, h_lm = line_jacobians(pose, lm)
            nu = np.array([z[0] - z_hat[0], wrap(z[1] - z_hat[1])])
            # individual outlier gate on the innovation covariance
            idx = np.array([0, 1, 2, off, off + 1])
            h = np.hstack([h_pose, h_lm])
            s = h @ self._p[np.ix_(idx, idx)] @ h.T + r_cov
            d2 = float(nu @ np.linalg.solve(s, nu))
            if not d2 < self._reject2:
                self._stats["rejected"] += 1
                continue
            nus.append(nu)
            hs.append(h)
            rs.append(r_cov)
            cols_of.append(off)
        m = len(nus)
        if m == 0:
            return
        n = self._n
        offs = sorted(set(cols_of))
        cols = np.array([0, 1, 2] + [o + d for o in offs for d in (0, 1)])
        where = {o: 3 + 2 * k for k, o in enumerate(offs)}
        h_small = np.zeros((2 * m, cols.size))
        r_big = np.zeros((2 * m, 2 * m))
        for k in range(m):
            h_small[2 * k : 2 * k + 2, :3] = hs[k][:, :3]
            c = where[cols_of[k]]
            h_small[2 * k : 2 * k + 2, c : c + 2] = hs[k][:, 3:]
            r_big[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = rs[k]
        p = self._p
        pht = p[:n, cols] @ h_small.T  # (n, 2m): O(n m)
        s_big = h_small @ pht[cols] + r_big  # (2m, 2m)
        # W = L^-1 (P H^T)^T with S = L L^T; L^-1 is small (2m x 2m)
        l_inv = np.linalg.inv(np.linalg.cholesky(s_big))
        w = l_inv @ pht.T  # (2m, n)
        v = l_inv @ np.concatenate(nus)
        self._mu[:n] += w.T @ v
        if p.shape[0] == n and p.flags.c_contiguous:
            # P -= W^T W in place (P^T is the same symmetric matrix, Fortran-ordered)
            out = dgemm(-1.0, w, w, beta=1.0, c=p.T, trans_a=1, overwrite_c=1)
            if not np.shares_memory(out, p):
                p[:, :] = out.T
        else:
            p[:n, :n] -= w.T @ w  # symmetric by construction
        self._mu[2] = wrap(self._mu[2])
        for o in offs:
            if self._kinds[(o - 3) // 2] == int(LandmarkKind.LINE):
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
        self._ids.append(lid)
        self._kinds.append(kind)
        self._n = n + 2
        self._stats["new_landmarks"] += 1
