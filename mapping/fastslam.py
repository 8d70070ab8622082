"""FastSLAM: a particle filter over the robot path, one small EKF per landmark and
particle (Montemerlo et al., 2002; the 2.0 proposal of 2003 by default).

- **Proposal**: each particle samples its motion from the odometry (``add_pose``),
  conditioned on the yaw rate (a yaw-rate bias per particle) and the scan match of that
  motion, and (FastSLAM 2.0, ``FastSlamConfig.sighting_proposal``) on the keyframe's
  sightings: see :meth:`FastSlam._propose_from_sightings`; or from the differential-drive
  model with noisy wheel travel (``predict_wheels``).
- **Correction**: each sighting updates that particle's 2x2 landmark EKF (range-bearing
  for points, Hesse line for walls, :mod:`mapping.models`) and multiplies the particle's
  weight by the sighting's likelihood ``N(nu; 0, S)``.
- **Association**: ``associates_internally = True``. Sightings with ``landmark_ids == -1``
  are associated per particle by maximum likelihood among that particle's landmarks of the
  same kind; when the best squared Mahalanobis distance exceeds the new-landmark gate
  (chi-square, ``new_landmark_probability``), the particle starts a new landmark and its
  weight is multiplied by the likelihood at the gate. Known ids (``>= 0``) are used as
  given. A landmark seen fewer than twice within ``prune_after`` scans is removed from a
  particle (spurious detections).
- **Resampling**: low-variance (systematic) resampling when the effective sample size
  ``1 / sum(w^2)`` drops below ``resample_threshold * particles``.
- **Unknown initial pose**: ``initial_region=(low, high)`` (or :meth:`FastSlam.spread`)
  spreads the particles uniformly over a box of ``[x, y, theta]``; with a prior map
  (:meth:`FastSlam.set_prior_landmarks`) the filter then localises globally within the box
  while it keeps mapping.

Landmarks are stored column-wise, shared by all particles: one column per landmark
hypothesis, valid in the particles that hold it, so every step is vectorised over the
particles. ``belief()`` gives the weighted mean pose and sample covariance with the best
particle's landmarks; ``estimate()`` gives the best particle's path and map (best: highest
accumulated log-likelihood, inherited through resampling), smoothed at ``finish()``
(``FastSlamConfig.smooth``): by default the poses, landmarks and yaw-rate bias solved
together from every sighting the best particle associated, the odometry, yaw rates, scan
matches and loop closures (:mod:`mapping.smoothing`, :meth:`FastSlam._smooth`); then the
landmarks of that map that are one object mapped twice (a revisit no particle associated,
a trunk mapped from its cylinder and from its spike sightings) are merged and the map
smoothed again (``FastSlamConfig.merge_duplicates``, :meth:`FastSlam._merge_duplicates`).

Bearing-only sightings are ignored with a one-time warning; relative constraints other
than previous-to-current keyframe (loop closures) reach only the smoother;
sightings of an earlier keyframe are skipped and counted (``stats["stale_sightings"]``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from mapping.association import chi2_quantile
from mapping.backend import Backend, Belief, Estimate, LandmarkEstimates
from mapping.config import BackendConfig
from mapping.duplicates import MapSightings, duplicate_pairs
from mapping.errors import MappingError
from mapping.fastslam_labels import SightingLabels
from mapping.models import SurfaceRadii
from mapping.smoothing import (
    GyroBiasModel,
    SmoothingProblem,
    SmoothingResult,
    smooth_trajectory,
)
from semslam.core.motion import diff_drive_step
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = ["FastSlam", "low_variance_resample"]

log = logging.getLogger(__name__)

_LOG_2PI = math.log(2.0 * math.pi)
#: association pre-filter: landmarks farther than this (m) from a sighting are not candidates
NEAR = 1.5
#: ... for lines, metres per radian of normal direction in that distance
NEAR_LINE_SCALE = 5.0
#: a spread particle cloud counts as localised below these standard deviations (m, rad)
LOCALISED_POSITION_STD = 0.05
LOCALISED_HEADING_STD = 0.01
#: ... for this many consecutive scans; until then the kernel is at least this (m, m, rad)
LOCALISED_SCANS = 15
KERNEL_FLOOR_STD = np.array([0.02, 0.02, 0.003])
#: a landmark hypothesis is reported (estimate / belief) once seen this many times
REPORT_AFTER = 2
#: merging duplicates after the smoothing (``FastSlamConfig.merge_duplicates``): at most
#: this many rounds (merge, smooth again) ...
MERGE_ROUNDS = 4


def low_variance_resample(
    weights: FloatArray, rng: np.random.Generator, count: int | None = None
) -> IntArray:
    """Systematic resampling: indices of ``count`` (default ``len(weights)``) draws with
    one uniform offset."""
    w = np.asarray(weights, float)
    n = w.shape[0] if count is None else int(count)
    c = np.cumsum(w / w.sum())
    c[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(c, u, side="right").astype(np.int64)


def _inv2(s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Inverse and determinant of stacks of 2x2 matrices."""
    a, b, c, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 0], s[..., 1, 1]
    det = np.maximum(a * d - b * c, 1e-300)
    inv = np.empty_like(s)
    inv[..., 0, 0], inv[..., 0, 1] = d / det, -b / det
    inv[..., 1, 0], inv[..., 1, 1] = -c / det, a / det
    return inv, det


class FastSlam(Backend):
    """FastSLAM 1.0 back-end (``--backend fastslam``); see the module docstring."""

    name = "fastslam"
    associates_internally = True

    def __init__(
        self,
        config: BackendConfig,
        initial_pose: Pose2 | None = None,
        initial_covariance: ArrayLike | None = None,
        *,
        seed: int = 0,
        rng: np.random.Generator | None = None,
        initial_region: tuple[ArrayLike, ArrayLike] | None = None,
        resample_threshold: float = 0.5,
        new_landmark_probability: float = 0.999,
        prune_after: int = 10,
        localisation_particles: int | None = None,
    ) -> None:
        super().__init__(initial_pose, initial_covariance)
        if config.particles < 1:
            raise MappingError(f"FastSLAM needs at least one particle, got {config.particles}")
        self.config = config
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self.n_particles = m = int(config.particles)
        self.resample_threshold = float(resample_threshold)
        self.prune_after = int(prune_after)
        self._gate2 = chi2_quantile(new_landmark_probability, 2)
        self._stamps: list[int] = []
        self._localising = False
        self._pose = self._sample_gaussian(self.initial_pose.as_array(), self.initial_covariance, m)
        self.localisation_particles = (
            10 * m if localisation_particles is None else int(localisation_particles)
        )
        self._logw = np.zeros(m)
        self._score = np.zeros(m)
        cap = 32
        self._lm = np.zeros((m, cap, 2))
        self._cov = np.zeros((m, cap, 2, 2))
        self._valid = np.zeros((m, cap), bool)
        self._count = np.zeros((m, cap), np.int64)
        self._born = np.zeros((m, cap), np.int64)
        self._col_id = np.zeros(cap, np.int64)
        self._col_kind = np.zeros(cap, np.int8)
        self._col_prior = np.zeros(cap, bool)
        self._n_cols = 0
        self._id_col: dict[int, int] = {}
        self._next_id = 0
        self._hist = np.zeros((64, m, 3))
        self._edges: list[tuple[int, int]] = []
        self._edge_z: list[FloatArray] = []
        self._edge_info: list[FloatArray] = []
        self._wheel_steps = 0
        #: the newest keyframe's motion, not sampled yet: per-particle mean ``(M, 3)`` and
        #: the common covariance, conditioned on yaw rates and scan matches as they come
        self._motion: tuple[FloatArray, FloatArray] | None = None
        #: sightings of the newest keyframe held for the FastSLAM 2.0 proposal:
        #: (family, kinds, ids, z, covariances)
        self._held: list[tuple[int, IntArray, IntArray, FloatArray, FloatArray]] = []
        #: per-particle yaw-rate bias (rad/s), drawn at the first yaw rate
        self._gyro_bias: FloatArray | None = None
        segment = int(config.graph.odometry_bias_segment)
        self._gyro_walk = (
            float(config.graph.gyro_bias_walk) / math.sqrt(segment) if segment > 0 else 0.0
        )
        self._reject_rel2 = chi2_quantile(1.0 - 1e-6, 3)
        self._reject_yaw2 = chi2_quantile(1.0 - 1e-6, 1)
        self._scan = -1
        #: the landmark each particle gave every sighting (:meth:`sighting_labels`)
        self._labels = SightingLabels()
        #: what the smoother (``finish``) re-uses: per keyframe, the point and line
        #: sightings (z, covariance) in the order of the labels; the applied yaw rates
        #: (a, b, turn, duration, sigma) and scan matches (a, b, z, covariance)
        self._sight_log: dict[int, tuple[list[tuple[FloatArray, FloatArray]], ...]] = {}
        #: per keyframe, the kind and fitted radius of each point sighting, in that order
        self._point_meta: dict[int, list[tuple[int, float]]] = {}
        self._yaw_log: list[tuple[int, int, float, float, float]] = []
        self._rel_log: list[tuple[int, int, FloatArray, FloatArray]] = []
        #: relative constraints the filter could not use (loop closures): (a, b, z,
        #: covariance, robust)
        self._loop_log: list[tuple[int, int, FloatArray, FloatArray, bool]] = []
        #: the best particle's smoothed path and map after ``finish()`` (None: unsmoothed)
        self._smoothed: tuple[FloatArray, LandmarkEstimates] | None = None
        #: landmarks the smoother merged: id -> the id of the landmark it became
        self._merged: dict[int, int] = {}
        self._spread = False
        self._warned: set[str] = set()
        self._stats: dict[str, float] = {
            "particles": float(m),
            "ess": float(m),
            "ess_min": float(m),
            "resamples": 0.0,
            "sightings": 0.0,
            "stale_sightings": 0.0,
            "new_landmarks": 0.0,
            "pruned": 0.0,
            "yaw_rate_applied": 0.0,
            "yaw_rate_rejected": 0.0,
            "relative_applied": 0.0,
            "relative_rejected": 0.0,
            "relative_ignored": 0.0,
        }
        if initial_region is not None:
            self.spread(*initial_region)

    # --- set-up ---------------------------------------------------------------------------

    def _sample_gaussian(self, mean: FloatArray, cov: ArrayLike, n: int) -> FloatArray:
        c = np.asarray(cov, float)
        vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
        root = vecs * np.sqrt(np.clip(vals, 0.0, None))
        out = mean + self.rng.standard_normal((n, mean.shape[0])) @ root.T
        if out.shape[1] == 3:
            out[:, 2] = wrap_angle(out[:, 2])
        return out

    def spread(self, low: ArrayLike, high: ArrayLike) -> None:
        """Unknown initial pose: spread the particles uniformly over the box
        ``low <= [x, y, theta] <= high`` (before the first keyframe)."""
        if self._stamps:
            raise MappingError("spread() must be called before the first keyframe")
        lo, hi = np.asarray(low, float).reshape(3), np.asarray(high, float).reshape(3)
        if np.any(hi < lo):
            raise MappingError(f"initial region: high {hi} below low {lo}")
        m = max(self.localisation_particles, int(self.config.particles))
        self._resample(np.zeros(m, np.int64))  # resize every per-particle array to m
        self._stats["resamples"] = 0.0
        self._pose = lo + (hi - lo) * self.rng.random((m, 3))
        self._pose[:, 2] = wrap_angle(self._pose[:, 2])
        self._localising = True
        self._spread = True
        self._tight_scans = 0
        self._tight_scan = -1

    def set_prior_landmarks(
        self, ids: ArrayLike, kinds: ArrayLike, states: ArrayLike, covariances: ArrayLike
    ) -> None:
        """Start every particle with known world landmarks (a prior map): points ``[x, y]``,
        lines Hesse ``[rho, alpha]``; they are associated like any other landmark."""
        ids_a = np.asarray(ids, np.int64).reshape(-1)
        kinds_a = np.asarray(kinds).reshape(-1)
        st = np.asarray(states, float).reshape(-1, 2)
        cv = np.asarray(covariances, float).reshape(-1, 2, 2)
        if not (ids_a.size == kinds_a.size == st.shape[0] == cv.shape[0]):
            raise MappingError("prior landmarks: ids, kinds, states, covariances differ in length")
        for lid, kind, s, c in zip(ids_a, kinds_a, st, cv, strict=True):
            col = self._new_column(int(lid), int(kind))
            self._col_prior[col] = True
            self._lm[:, col] = s
            self._cov[:, col] = c
            self._valid[:, col] = True
            self._count[:, col] = 1_000_000
        self._next_id = max(self._next_id, int(ids_a.max(initial=-1)) + 1)

    # --- prediction -----------------------------------------------------------------------

    def predict_relative(self, motion: Pose2, covariance: ArrayLike) -> None:
        """Each particle composes ``motion`` perturbed by a draw from ``covariance``."""
        self._move(self._sample_gaussian(motion.as_array(), covariance, self.n_particles))

    def _move(self, u: FloatArray) -> None:
        """Each particle composes its own relative motion ``u[i]`` (robot frame)."""
        p = self._pose
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        self._pose = np.stack(
            [
                p[:, 0] + c * u[:, 0] - s * u[:, 1],
                p[:, 1] + s * u[:, 0] + c * u[:, 1],
                wrap_angle(p[:, 2] + u[:, 2]),
            ],
            axis=1,
        )

    def _most_likely(
        self,
        cand: IntArray,
        innovation: FloatArray,
        s: FloatArray,
        used: np.ndarray,
        best_col: IntArray,
    ) -> None:
        """Per particle, the most likely of the candidate columns ``cand`` (innovations
        ``(m, c, 2)`` with covariances ``s``) that it holds and has not used in this scan,
        written to ``best_col`` when inside the gate. A point landmark takes at most one
        sighting per scan; a line landmark may take several, because a wall cut by a door
        or an occluder is several segments of one line in one scan (the Associator's
        collinear clusters)."""
        s_inv, det = _inv2(s)
        nu = innovation
        nu[..., 1] = wrap_angle(nu[..., 1])
        d2 = np.einsum("mci,mcij,mcj->mc", nu, s_inv, nu)
        ok = self._valid[:, cand]
        if cand.size and int(self._col_kind[cand[0]]) != int(LandmarkKind.LINE):
            ok = ok & ~used[:, cand]
        ll = np.where(ok, -0.5 * d2 - 0.5 * np.log(det), -np.inf)
        j = np.argmax(ll, axis=1)
        rows = np.arange(j.shape[0])
        best_d2 = np.where(ok[rows, j], d2[rows, j], np.inf)
        hit = best_d2 < self._gate2
        best_col[hit] = cand[j[hit]]

    def predict_wheels(
        self, left: float, right: float, wheel_base: float, sigma: float | ArrayLike
    ) -> None:
        """Differential-drive proposal: each particle moves by wheel travel perturbed with
        per-wheel std ``sigma``. The next ``add_pose(stamp, None)`` makes the keyframe."""
        self._sample_motion()
        sig = np.broadcast_to(np.asarray(sigma, float), (2,))
        noise = self.rng.standard_normal((self.n_particles, 2)) * sig
        self._pose = diff_drive_step(
            self._pose, left + noise[:, 0], right + noise[:, 1], wheel_base
        )
        self._wheel_steps += 1

    # --- Backend --------------------------------------------------------------------------

    def add_pose(self, stamp: int, odometry: RelativePoseMeasurement | None) -> int:
        self._sample_motion()
        index = len(self._stamps)
        if index > 0 and odometry is not None:
            # sampled at the first use, after the yaw rate and scan match of this keyframe
            u = odometry.a_from_b.as_array()
            self._motion = (
                np.repeat(u[None], self.n_particles, axis=0),
                np.asarray(odometry.covariance, float).copy(),
            )
            self._edges.append((index - 1, index))
            self._edge_z.append(odometry.a_from_b.as_array())
            self._edge_info.append(np.linalg.inv(odometry.covariance + np.eye(3) * 1e-12))
        elif index == 0 and odometry is not None:
            raise MappingError(
                "the first keyframe is anchored at initial_pose: odometry must be None"
            )
        self._wheel_steps = 0
        self._smoothed = None
        self._merged = {}
        if index >= self._hist.shape[0]:
            grown = np.zeros((2 * self._hist.shape[0], self.n_particles, 3))
            grown[:index] = self._hist[:index]
            self._hist = grown
        self._stamps.append(int(stamp))
        self._scan += 1
        self._hist[index] = self._pose
        self._prune()
        return index

    def _current(self, pose: int, count: int) -> bool:
        current = len(self._stamps) - 1
        if pose == current:
            return True
        if not 0 <= pose < current:
            raise MappingError(f"sightings for pose {pose}, but the latest keyframe is {current}")
        self._stats["stale_sightings"] += count
        self._warn_once("stale", "FastSLAM: sightings of earlier keyframes are skipped")
        return False

    def add_point_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: PointObservations
    ) -> None:
        ids = np.asarray(landmark_ids, np.int64).reshape(-1)
        if ids.shape[0] != len(observations):
            raise MappingError(f"{ids.shape[0]} landmark ids for {len(observations)} sightings")
        if not self._current(pose, len(ids)) or not len(ids):
            return
        z = np.stack([observations.range, observations.bearing], axis=1)
        kinds = observations.kind.astype(np.int64)
        # the smoother's spike surface correction (in the order the labels are recorded)
        self._point_meta.setdefault(pose, []).extend(
            zip(kinds.tolist(), np.asarray(observations.radius, float).tolist(), strict=True)
        )
        self._add_sightings(0, kinds, ids, z, observations.covariance)

    def add_line_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: LineObservations
    ) -> None:
        ids = np.asarray(landmark_ids, np.int64).reshape(-1)
        if ids.shape[0] != len(observations):
            raise MappingError(f"{ids.shape[0]} landmark ids for {len(observations)} lines")
        if not self._current(pose, len(ids)) or not len(ids):
            return
        z = np.stack([observations.rho, observations.alpha], axis=1)
        kinds = np.full(len(ids), int(LandmarkKind.LINE), np.int64)
        self._add_sightings(1, kinds, ids, z, observations.covariance)

    def add_bearing_sightings(
        self, pose: int, landmark_ids: ArrayLike, bearings: ArrayLike, sigmas: ArrayLike
    ) -> None:
        self._warn_once("bearing", "FastSLAM: bearing-only (visual) sightings are ignored")

    def add_relative(
        self, pose_a: int, pose_b: int, measurement: RelativePoseMeasurement, robust: bool = True
    ) -> None:
        """A constraint between the previous and the current keyframe (scan matching),
        before the sightings: the keyframe's motion is sampled from the odometry
        conditioned on it (with ``robust``, not when it is beyond the chi-square outlier
        gate). Other pairs (loop closures) cannot shape a particle's path: they are kept
        for the smoother (``finish``, a Huber kernel with ``robust``) and otherwise ignored
        with a one-time warning."""
        if not (self.config.fastslam.scan_matches and self._pending(pose_a, pose_b)):
            self._stats["relative_ignored"] += 1
            n = len(self._stamps)
            if (
                self.config.fastslam.scan_matches
                and pose_a != pose_b
                and 0 <= min(pose_a, pose_b)
                and max(pose_a, pose_b) < n
            ):
                self._loop_log.append(
                    (
                        int(pose_a),
                        int(pose_b),
                        measurement.a_from_b.as_array(),
                        np.asarray(measurement.covariance, float),
                        bool(robust),
                    )
                )
            self._warn_once(
                "relative",
                "FastSLAM: relative constraints other than previous-to-current keyframe "
                "before its sightings are left to the smoother at finish()",
            )
            return
        y = np.repeat(measurement.a_from_b.as_array()[None], self.n_particles, axis=0)
        gate = self._reject_rel2 if robust else math.inf
        cov = np.asarray(measurement.covariance, float)
        ok = self._condition(np.eye(3), y, cov, gate)
        self._stats["relative_applied" if ok else "relative_rejected"] += 1
        if ok:
            self._rel_log.append((pose_a, pose_b, measurement.a_from_b.as_array(), cov))

    def add_yaw_rate(
        self, pose_a: int, pose_b: int, turn: float, duration_s: float, sigma: float
    ) -> None:
        """The turn from the previous to the current keyframe integrated from a yaw-rate
        sensor, ``turn = theta_b - theta_a + b_g duration`` with a yaw-rate bias ``b_g``
        per particle (the graph's model): the keyframe's motion is sampled conditioned on
        it, and each particle's weight is multiplied by its likelihood given the odometry
        (which informs the biases). Other pairs, and every call with
        ``FastSlamConfig.yaw_rate`` off, are ignored with a warning."""
        if not self.config.fastslam.yaw_rate:
            super().add_yaw_rate(pose_a, pose_b, turn, duration_s, sigma)
            return
        if not (math.isfinite(turn) and duration_s > 0.0 and sigma > 0.0):
            raise MappingError(
                f"yaw rate {pose_a} -> {pose_b}: turn, duration and sigma > 0 must be finite"
            )
        if not self._pending(pose_a, pose_b):
            self._warn_once(
                "yaw", "FastSLAM: yaw rates other than previous-to-current keyframe are ignored"
            )
            return
        m = self.n_particles
        if self._gyro_bias is None:
            self._gyro_bias = self.rng.normal(0.0, float(self.config.graph.gyro_bias_sigma), m)
        elif self._gyro_walk > 0.0:
            self._gyro_bias = self._gyro_bias + self.rng.normal(0.0, self._gyro_walk, m)
        y = (turn - self._gyro_bias * duration_s)[:, None]
        ok = self._condition(
            np.array([[0.0, 0.0, 1.0]]), y, np.array([[sigma**2]]), self._reject_yaw2
        )
        self._stats["yaw_rate_applied" if ok else "yaw_rate_rejected"] += 1
        if ok:
            self._yaw_log.append((pose_a, pose_b, float(turn), float(duration_s), float(sigma)))

    def _pending(self, pose_a: int, pose_b: int) -> bool:
        """Whether the motion from ``pose_a`` to the newest keyframe ``pose_b`` is not
        sampled yet (so a measurement of it can shape the proposal)."""
        k = len(self._stamps) - 1
        return self._motion is not None and pose_b == k and pose_a == k - 1

    def _condition(self, h: FloatArray, y: FloatArray, r: FloatArray, gate: float) -> bool:
        """Condition the pending motion ``u ~ N(mean_i, Q)`` on ``y_i = H u + e``,
        ``e ~ N(0, R)``, per particle (rows of ``y``); angles (the rows of ``H`` on the
        turn) are wrapped. The weights are multiplied by ``N(y_i; H mean_i, H Q H^T + R)``.
        False (nothing applied) when the weighted mean innovation's ``d^2`` is not below
        ``gate``."""
        assert self._motion is not None
        mean, q = self._motion
        s = h @ q @ h.T + r
        s = 0.5 * (s + s.T)
        nu = y - mean @ h.T
        turn = h[:, 2] != 0.0
        nu[:, turn] = wrap_angle(nu[:, turn])
        s_inv = np.linalg.inv(s)
        w = self._weights()
        nu_mean = w @ nu
        if not float(nu_mean @ s_inv @ nu_mean) < gate:
            return False
        k = q @ h.T @ s_inv  # (3, k)
        q_new = q - k @ h @ q
        self._motion = (mean + nu @ k.T, 0.5 * (q_new + q_new.T))
        _, logdet = np.linalg.slogdet(2.0 * math.pi * s)
        ll = -0.5 * np.einsum("mi,ij,mj->m", nu, s_inv, nu) - 0.5 * logdet
        self._logw += ll
        self._score += ll
        return True

    def _add_sightings(
        self, family: int, kinds: IntArray, ids: IntArray, z: FloatArray, r_cov: FloatArray
    ) -> None:
        """Sightings of the newest keyframe: held for the FastSLAM 2.0 proposal while its
        motion is not sampled (``FastSlamConfig.sighting_proposal``, not while localising),
        else applied at once (FastSLAM 1.0)."""
        if (
            self._motion is not None
            and self.config.fastslam.sighting_proposal
            and not (self._localising)
        ):
            self._held.append((family, kinds, ids, z, r_cov))
            return
        self._sample_motion()
        self._sightings(family, kinds, ids, z, r_cov)

    def _sample_motion(self) -> None:
        """Sample the pending keyframe motion (if any) and move the particles; with held
        sightings, from the FastSLAM 2.0 proposal (:meth:`_propose_from_sightings`)."""
        if self._motion is None:
            return
        if self._held:
            self._propose_from_sightings()
            return
        mean, q = self._motion
        self._motion = None
        self._move(self._sample_gaussian(np.zeros(3), q, self.n_particles) + mean)
        self._hist[len(self._stamps) - 1] = self._pose

    def update(self) -> None:
        """Resample when the effective sample size is low."""
        self._sample_motion()
        kernel = self._kernel()  # may end the localisation phase (fewer particles)
        w = self._weights()
        ess = float(1.0 / np.sum(w * w))
        self._stats["ess"] = ess
        self._stats["ess_min"] = min(self._stats["ess_min"], ess)
        if ess < self.resample_threshold * self.n_particles:
            self._resample(low_variance_resample(w, self.rng))
            if kernel is not None:  # regularised resampling (roughening) while localising
                self._pose = (
                    self._sample_gaussian(np.zeros(3), kernel, self.n_particles) + self._pose
                )
                self._pose[:, 2] = wrap_angle(self._pose[:, 2])

    def belief(self) -> Belief:
        self._sample_motion()
        w = self._weights()
        p = self._pose
        th = math.atan2(float(w @ np.sin(p[:, 2])), float(w @ np.cos(p[:, 2])))
        mean = np.array([float(w @ p[:, 0]), float(w @ p[:, 1]), th])
        d = p - mean
        d[:, 2] = wrap_angle(d[:, 2])
        cov = (d * w[:, None]).T @ d + np.eye(3) * 1e-12
        return Belief(mean, cov, self._landmarks(self.best_particle()), None)

    def finish(self) -> None:
        """The last update, then the best particle's path (and map) smoothed with the
        sightings it associated (``FastSlamConfig.smooth``, :meth:`_smooth`)."""
        self.update()
        mode = self.config.fastslam.smooth
        if mode != "off" and self._stamps and self._wheel_steps == 0:
            self._smoothed = self._smooth(free_landmarks=mode == "map")

    def _smooth(self, *, free_landmarks: bool) -> tuple[FloatArray, LandmarkEstimates] | None:
        """The best particle's keyframe poses re-estimated by Gauss-Newton
        (:func:`mapping.smoothing.smooth_trajectory`) from the first pose's prior, the
        odometry, the applied yaw rates and scan matches, and every sighting the particle
        gave a landmark of its final map. With ``free_landmarks`` the landmarks and the
        yaw-rate biases (the graph's per-segment model) are solved with the poses: a
        particle's map was built along its own path, so a heading that drifted during a
        long exploration bent the map too, and only the loop closure at the end of the
        exploration says how; without, the map and the particle's bias are held fixed.
        None (unsmoothed) when a keyframe has no odometry edge to its predecessor
        (``predict_wheels``) or the filter started from a spread prior."""
        n_k = len(self._stamps)
        if self._spread or len(self._edges) != n_k - 1:
            self._stats["smoothed"] = 0.0
            return None
        best = self.best_particle()
        poses, lms = self._best_path_and_map(best)
        sight = self._particle_sightings(best)
        ab = np.asarray(self._edges, np.int64).reshape(-1, 2)
        z_b = np.asarray(self._edge_z, float).reshape(-1, 3)
        w_b = np.asarray(self._edge_info, float).reshape(-1, 3, 3)
        rel = [(a, b, z, c, False) for a, b, z, c in self._rel_log]
        if self.config.fastslam.smooth_loop_closures:
            rel += self._loop_log
        huber = np.full(ab.shape[0], math.inf)
        if rel:
            ab = np.concatenate([ab, [[a, b] for a, b, *_ in rel]])
            z_b = np.concatenate([z_b, [r[2] for r in rel]])
            w_b = np.concatenate([w_b, [np.linalg.inv(r[3]) for r in rel]])
            k = float(self.config.robust_threshold)
            huber = np.concatenate([huber, [k if r[4] else math.inf for r in rel]])
        yaw = np.asarray(self._yaw_log, float).reshape(-1, 5)
        graph = self.config.graph
        bias: float | GyroBiasModel
        if free_landmarks:
            constant = self.config.fastslam.smooth_gyro_bias == "constant"
            bias = GyroBiasModel(
                float(graph.gyro_bias_sigma),
                float(graph.gyro_bias_walk),
                0 if constant else int(graph.odometry_bias_segment),
            )
        else:
            bias = float(self._gyro_bias[best]) if self._gyro_bias is not None else 0.0
        motion = SmoothingProblem(
            poses=poses,
            prior_pose=self.initial_pose.as_array(),
            prior_covariance=self.initial_covariance,
            between_ab=ab,
            between_z=z_b,
            between_information=w_b,
            between_huber=huber,
            yaw_ab=yaw[:, :2].astype(np.int64),
            yaw_turn=yaw[:, 2],
            yaw_duration=yaw[:, 3],
            yaw_sigma=yaw[:, 4],
        )
        problem = self._with_sightings(motion, sight, lms, free_landmarks)
        result = smooth_trajectory(problem, free_landmarks=free_landmarks, gyro_bias=bias)
        self._stats["smoothed"] = 1.0
        self._stats["smooth_iterations"] = float(result.iterations)
        self._stats["smooth_sightings"] = float(problem.sight_pose.size)
        if free_landmarks:
            lms = LandmarkEstimates(
                lms.ids, lms.kind, result.landmarks, result.landmark_covariances
            )
            if self.config.fastslam.merge_duplicates and isinstance(bias, GyroBiasModel):
                result, lms = self._merge_duplicates(motion, sight, lms, result, bias)
            if result.gyro_bias.size:
                self._stats["smooth_gyro_bias"] = float(result.gyro_bias[-1])
        return result.poses, lms

    def _merge_duplicates(
        self,
        motion: SmoothingProblem,
        sight: MapSightings,
        lms: LandmarkEstimates,
        result: SmoothingResult,
        bias: GyroBiasModel,
    ) -> tuple[SmoothingResult, LandmarkEstimates]:
        """Landmarks of the smoothed map (``lms``, solved in ``result``) that are one object
        mapped twice, merged: their sightings given to one landmark, the map smoothed again
        from the last solution. Up to :data:`MERGE_ROUNDS` rounds of
        :func:`mapping.duplicates.duplicate_pairs`; a round stands when the merged problem's cost rose by
        less than the chi-square quantile (``merge_probability``) of 2 dof per merge, else
        merging stops there. Of a pair, the landmark with more sightings stays (its id and
        kind). ``self._merged`` maps the ids merged away to the one they became."""
        cfg = self.config.fastslam
        ids = sight.landmark.copy()
        merged: dict[int, int] = {}
        self._stats["merged_landmarks"] = 0.0
        self._stats["merge_rejected"] = 0.0
        for _ in range(MERGE_ROUNDS):
            kept = np.isin(ids, lms.ids)
            graph = self.config.graph
            pairs = duplicate_pairs(
                result,
                lms,
                dataclasses.replace(sight, landmark=ids).subset(kept),
                cfg.merge_probability,
                cfg.merge_constellation_min,
                graph.spike_radius_prior if graph.spike_surface_correction else None,
                NEAR_LINE_SCALE,
            )
            if not pairs:
                break
            count = dict(zip(*np.unique(ids[kept], return_counts=True), strict=True))
            into: dict[int, int] = {}
            for a, b in pairs:
                ia, ib = int(lms.ids[a]), int(lms.ids[b])
                keep, drop = (ia, ib) if count.get(ia, 0) >= count.get(ib, 0) else (ib, ia)
                into[drop] = keep
            new_ids = np.array([into.get(int(i), int(i)) for i in ids.tolist()], np.int64)
            stay = np.array([int(i) not in into for i in lms.ids.tolist()], bool)
            new_lms = LandmarkEstimates(
                lms.ids[stay],
                lms.kind[stay],
                result.landmarks[stay],
                result.landmark_covariances[stay],
            )
            problem = self._with_sightings(
                dataclasses.replace(motion, poses=result.poses),
                dataclasses.replace(sight, landmark=new_ids),
                new_lms,
                True,
            )
            again = smooth_trajectory(problem, free_landmarks=True, gyro_bias=bias)
            if not again.cost - result.cost < chi2_quantile(cfg.merge_probability, 2 * len(pairs)):
                self._stats["merge_rejected"] += len(pairs)
                break
            self._stats["merged_landmarks"] += len(pairs)
            for drop, keep in into.items():
                merged[drop] = keep
            for k, v in merged.items():
                merged[k] = into.get(v, v)
            ids, result = new_ids, again
            lms = LandmarkEstimates(
                new_lms.ids, new_lms.kind, again.landmarks, again.landmark_covariances
            )
        self._merged = merged
        return result, lms

    def _particle_sightings(self, particle: int) -> MapSightings:
        """Every sighting ``particle`` gave a landmark, from its label lineage, in the
        order they were recorded."""
        s_pose: list[int] = []
        s_line: list[bool] = []
        s_z: list[FloatArray] = []
        s_r: list[FloatArray] = []
        s_id: list[int] = []
        s_kind: list[int] = []
        s_radius: list[float] = []
        line_kind = int(LandmarkKind.LINE)
        for pose, families in self._labels.lineage(particle).items():
            logged = self._sight_log.get(pose, ([], []))
            meta = self._point_meta.get(pose, [])
            for fam, (labels, rows) in enumerate(zip(families, logged, strict=True)):
                kinds = meta if fam == 0 else [(line_kind, math.nan)] * len(rows)
                for lab, (z, r), (kind, radius) in zip(labels, rows, kinds, strict=True):
                    s_pose.append(pose)
                    s_line.append(fam == 1)
                    s_z.append(z)
                    s_r.append(r)
                    s_id.append(int(lab))
                    s_kind.append(kind)
                    s_radius.append(radius)
        return MapSightings(
            np.asarray(s_pose, np.int64),
            np.asarray(s_line, bool),
            np.asarray(s_id, np.int64),
            np.asarray(s_z, float).reshape(-1, 2),
            np.asarray(s_r, float).reshape(-1, 2, 2),
            np.asarray(s_kind, np.int64),
            np.asarray(s_radius, float),
        )

    def _with_sightings(
        self,
        motion: SmoothingProblem,
        sight: MapSightings,
        lms: LandmarkEstimates,
        free_landmarks: bool,
    ) -> SmoothingProblem:
        """``motion`` with the map ``lms`` and the sightings of its landmarks (the others
        left out). Solving the map, spike sightings are lengthened to the trunk's centre
        (a spike is the nearest surface, a landmark the centre: the graph's correction,
        :class:`mapping.models.SurfaceRadii`, with the landmark's cylinder radii)."""
        row = {int(lid): i for i, lid in enumerate(lms.ids.tolist())}
        lm_row = np.array([row.get(int(lid), -1) for lid in sight.landmark.tolist()], np.int64)
        keep = lm_row >= 0
        z_s = sight.z[keep].copy()
        graph = self.config.graph
        if free_landmarks and graph.spike_surface_correction:
            ids, kinds = sight.landmark[keep], sight.kind[keep]
            radii = SurfaceRadii(graph.spike_radius_prior)
            radii.record(ids.tolist(), kinds.tolist(), sight.radius[keep].tolist())
            spike = kinds == int(LandmarkKind.SPIKE)
            z_s[spike, 0] += radii.radii(ids[spike])
        return dataclasses.replace(
            motion,
            sight_pose=sight.pose[keep],
            sight_line=sight.line[keep],
            sight_landmark=lm_row[keep],
            sight_z=z_s,
            sight_covariance=sight.covariance[keep],
            landmarks=lms.state,
            landmark_covariances=lms.covariance,
            landmark_line=lms.kind == int(LandmarkKind.LINE),
        )

    def _best_path_and_map(self, best: int) -> tuple[FloatArray, LandmarkEstimates]:
        """Particle ``best``'s keyframe poses and reported landmarks."""
        k = len(self._stamps)
        poses = self._hist[:k, best].copy()
        if k and self._wheel_steps == 0:
            poses[-1] = self._pose[best]
        return poses, self._landmarks(best)

    def estimate(self) -> Estimate:
        self._sample_motion()
        best = self.best_particle()
        if self._smoothed is not None:
            poses, lms = (self._smoothed[0].copy(), self._smoothed[1])
        else:
            poses, lms = self._best_path_and_map(best)
        stats = dict(self._stats)
        stats["landmarks"] = float(len(lms))
        d = self._pose - self._pose[best]
        d[:, 2] = wrap_angle(d[:, 2])
        w = self._weights()
        return Estimate(
            np.asarray(self._stamps, np.int64),
            poses,
            lms,
            np.asarray(self._edges, np.int64).reshape(-1, 2),
            np.asarray(self._edge_z).reshape(-1, 3),
            np.asarray(self._edge_info).reshape(-1, 3, 3),
            (d * w[:, None]).T @ d,
            stats,
        )

    # --- access ---------------------------------------------------------------------------

    def sighting_labels(self) -> dict[int, tuple[IntArray, IntArray]]:
        """The best particle's association (:meth:`Backend.sighting_labels`): per
        keyframe, the landmark id its point and line sightings went to in that particle's
        history, -1 where the landmark is not in its map (a hypothesis pruned as
        spurious, or seen fewer than twice)."""
        self._sample_motion()
        best = self.best_particle()
        mapped = set(self._landmarks(best).ids.tolist())
        merged = self._merged
        out: dict[int, tuple[IntArray, IntArray]] = {}
        for pose, families in self._labels.lineage(best).items():
            p, q = (
                np.array([merged.get(lab, lab) if lab in mapped else -1 for lab in fam], np.int64)
                for fam in families
            )
            out[pose] = (p, q)
        return out

    def best_particle(self) -> int:
        """Index of the particle with the highest accumulated log-likelihood."""
        return int(np.argmax(self._score))

    @property
    def particle_poses(self) -> FloatArray:
        self._sample_motion()
        return self._pose.copy()

    def weights(self) -> FloatArray:
        return self._weights()

    # --- internals ------------------------------------------------------------------------

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)

    def _kernel(self) -> FloatArray | None:
        """While localising from a spread initial pose: the kernel covariance (Silverman's
        factor ``M^(-1/7)`` squared times the weighted cloud covariance); None once the
        cloud has converged (then the filter is plain FastSLAM 1.0 for good)."""
        if not self._localising:
            return None
        w = self._weights()
        p = self._pose
        th = math.atan2(float(w @ np.sin(p[:, 2])), float(w @ np.cos(p[:, 2])))
        d = p - np.array([float(w @ p[:, 0]), float(w @ p[:, 1]), th])
        d[:, 2] = wrap_angle(d[:, 2])
        cov = (d * w[:, None]).T @ d
        tight = (
            math.sqrt(0.5 * (cov[0, 0] + cov[1, 1])) < LOCALISED_POSITION_STD
            and math.sqrt(cov[2, 2]) < LOCALISED_HEADING_STD
        )
        if tight and self._scan != self._tight_scan:
            self._tight_scan = self._scan
            self._tight_scans += 1
        elif not tight:
            self._tight_scans = 0
        if self._tight_scans >= LOCALISED_SCANS:
            self._localising = False
            self._stats["localised_at_scan"] = float(self._scan)
            if self.n_particles != self.config.particles:
                self._resample(low_variance_resample(w, self.rng, self.config.particles))
            return None
        kernel = float(self.n_particles) ** (-2.0 / 7.0) * cov
        return kernel + np.diag(KERNEL_FLOOR_STD**2)

    def _propose_from_sightings(self) -> None:
        """FastSLAM 2.0 (Montemerlo et al., 2003): each particle's pose is sampled from its
        motion Gaussian updated with the held sightings of the keyframe.

        The motion ``u ~ N(mean_i, Q)`` is linear in the world pose given the previous one,
        so the proposal starts as the exact Gaussian ``N(x_prev (+) mean_i, G Q G^T)``. Each
        sighting in turn is associated per particle at the proposal's mean (known id, or
        maximum likelihood with ``S = H_x Sigma H_x^T + H_l P H_l^T + R`` under the
        new-landmark gate), multiplies the weight by ``N(nu; 0, S)`` and updates the
        proposal (an EKF step on the pose alone). The pose is then drawn from the proposal
        and the landmark EKFs are updated, or new landmarks initialised, at the drawn pose.
        Cost: as FastSLAM 1.0 plus 3x3 algebra per particle and sighting."""
        assert self._motion is not None
        mean_u, q = self._motion
        held, self._held = self._held, []
        self._motion = None
        m = self.n_particles
        prev = self._pose
        c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
        g = np.zeros((m, 3, 3))
        g[:, 0, 0], g[:, 0, 1], g[:, 1, 0], g[:, 1, 1], g[:, 2, 2] = c, -s, s, c, 1.0
        mu = np.stack(
            [
                prev[:, 0] + c * mean_u[:, 0] - s * mean_u[:, 1],
                prev[:, 1] + s * mean_u[:, 0] + c * mean_u[:, 1],
                prev[:, 2] + mean_u[:, 2],
            ],
            axis=1,
        )
        sig = g @ q @ g.transpose(0, 2, 1)
        self._pose = mu  # association at the proposal's mean (``_near``, ``_predict``)
        used = np.zeros((m, self._col_id.shape[0]), bool)
        plan: list[tuple[bool, int, IntArray, IntArray, FloatArray, FloatArray]] = []
        for family, kinds, ids, z, r_cov in held:
            for i in range(ids.shape[0]):
                self._stats["sightings"] += 1
                lid, kind = int(ids[i]), int(kinds[i])
                best_col = np.full(m, -1, np.int64)
                new_col = -1
                if lid >= 0:
                    col = self._id_col.get(lid)
                    if col is None:
                        col = self._new_column(lid, kind)
                    best_col[self._valid[:, col]] = col
                    new_col = col
                else:
                    cand = np.flatnonzero(self._col_kind[: self._n_cols] == kind)
                    if cand.size:
                        cand = cand[self._near(family, cand, z[i])]
                    if cand.size:
                        z_hat, h, p = self._predict(family, cand)
                        hx = _pose_jacobian_batch(
                            family,
                            np.repeat(mu, cand.size, axis=0),
                            self._lm[:, cand].reshape(-1, 2),
                        ).reshape(m, cand.size, 2, 3)
                        s_c = (
                            h @ p @ h.transpose(0, 1, 3, 2)
                            + hx @ sig[:, None] @ hx.transpose(0, 1, 3, 2)
                            + r_cov[i]
                        )
                        if used.shape[1] < self._col_id.shape[0]:
                            used = np.pad(
                                used, ((0, 0), (0, self._col_id.shape[0] - used.shape[1]))
                            )
                        self._most_likely(cand, z[i] - z_hat, s_c, used, best_col)
                if used.shape[1] < self._col_id.shape[0]:
                    used = np.pad(used, ((0, 0), (0, self._col_id.shape[0] - used.shape[1])))
                rows = np.flatnonzero(best_col >= 0)
                if rows.size:
                    cols = best_col[rows]
                    lm = self._lm[rows, cols]
                    z_hat, h = _predict_batch(family, mu[rows], lm)
                    hx = _pose_jacobian_batch(family, mu[rows], lm)
                    sr = sig[rows]
                    s_r = (
                        h @ self._cov[rows, cols] @ h.transpose(0, 2, 1)
                        + hx @ sr @ hx.transpose(0, 2, 1)
                        + r_cov[i]
                    )
                    s_inv, det = _inv2(s_r)
                    nu = z[i] - z_hat
                    nu[:, 1] = wrap_angle(nu[:, 1])
                    ll = -0.5 * np.einsum("ni,nij,nj->n", nu, s_inv, nu) - _LOG_2PI
                    ll = ll - 0.5 * np.log(det)
                    self._logw[rows] += ll
                    self._score[rows] += ll
                    k = sr @ hx.transpose(0, 2, 1) @ s_inv  # (r, 3, 2)
                    mu[rows] += np.einsum("nij,nj->ni", k, nu)
                    new_sig = sr - k @ hx @ sr
                    sig[rows] = 0.5 * (new_sig + new_sig.transpose(0, 2, 1))
                    used[rows, cols] = True
                    plan.append((True, family, rows, cols, z[i], r_cov[i]))
                fresh = np.flatnonzero(best_col < 0)
                if fresh.size:
                    if new_col < 0:
                        new_col = self._new_column(self._auto_id(), kind)
                        _, det0 = _inv2(2.0 * r_cov[i][None])
                        log_p0 = -0.5 * self._gate2 - _LOG_2PI - 0.5 * float(np.log(det0[0]))
                        self._logw[fresh] += log_p0
                        self._score[fresh] += log_p0
                    if used.shape[1] < self._col_id.shape[0]:
                        used = np.pad(used, ((0, 0), (0, self._col_id.shape[0] - used.shape[1])))
                    used[fresh, new_col] = True
                    plan.append(
                        (False, family, fresh, np.full(fresh.size, new_col), z[i], r_cov[i])
                    )
                self._record_labels(family, best_col, new_col, z[i], r_cov[i])
        vals, vecs = np.linalg.eigh(sig)
        root = vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]
        pose = mu + np.einsum("nij,nj->ni", root, self.rng.standard_normal((m, 3)))
        pose[:, 2] = wrap_angle(pose[:, 2])
        self._pose = pose
        self._hist[len(self._stamps) - 1] = pose
        for update, fam, p_rows, p_cols, z_i, r_i in plan:
            if update:
                self._ekf_update(fam, p_rows, p_cols, np.repeat(z_i[None], p_rows.size, 0), r_i)
            else:
                self._init_landmark(fam, int(p_cols[0]), p_rows, z_i, r_i)

    def _record_labels(
        self, family: int, best_col: IntArray, new_col: int, z: FloatArray, r_cov: FloatArray
    ) -> None:
        """The landmark id each particle gave the sighting ``z`` (covariance ``r_cov``)
        just decided: column ``best_col[i]``, or ``new_col`` where that is -1. The sighting
        is kept for the smoother, in the same order."""
        cols = np.where(best_col >= 0, best_col, new_col)
        pose = len(self._stamps) - 1
        self._labels.record(pose, family, self._col_id[cols])
        self._sight_log.setdefault(pose, ([], []))[family].append((z, r_cov))

    def _weights(self) -> FloatArray:
        w = np.exp(self._logw - self._logw.max())
        return w / w.sum()

    def _new_column(self, lid: int, kind: int) -> int:
        if lid in self._id_col:
            raise MappingError(f"landmark id {lid} exists already")
        col = self._n_cols
        if col >= self._col_id.shape[0]:
            self._grow()
        self._col_id[col] = lid
        self._col_kind[col] = kind
        self._col_prior[col] = False
        self._valid[:, col] = False
        self._count[:, col] = 0
        self._id_col[lid] = col
        self._n_cols += 1
        return col

    def _grow(self) -> None:
        cap = self._col_id.shape[0]
        new = 2 * cap
        m = self.n_particles

        def pad(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
            out = np.zeros(shape, a.dtype)
            out[:, :cap] = a
            return out

        self._lm = pad(self._lm, (m, new, 2))
        self._cov = pad(self._cov, (m, new, 2, 2))
        self._valid = pad(self._valid, (m, new))
        self._count = pad(self._count, (m, new))
        self._born = pad(self._born, (m, new))
        for name in ("_col_id", "_col_kind", "_col_prior"):
            a = getattr(self, name)
            b = np.zeros(new, a.dtype)
            b[:cap] = a
            setattr(self, name, b)

    def _auto_id(self) -> int:
        while self._next_id in self._id_col:
            self._next_id += 1
        lid = self._next_id
        self._next_id += 1
        return lid

    def _predict(self, family: int, cols: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per particle predictions ``(M, C, 2)`` and landmark Jacobians ``(M, C, 2, 2)``
        of the landmark columns ``cols``; and the landmark covariances."""
        m, c = self.n_particles, cols.size
        lm = self._lm[:, cols].reshape(m * c, 2)
        poses = np.repeat(self._pose, c, axis=0)
        z_hat, h_lm = _predict_batch(family, poses, lm)
        return z_hat.reshape(m, c, 2), h_lm.reshape(m, c, 2, 2), self._cov[:, cols]

    def _init_landmark(
        self, family: int, col: int, rows: IntArray, z: FloatArray, r_cov: FloatArray
    ) -> None:
        """Initialise column ``col`` in particles ``rows`` from sighting ``z``."""
        if rows.size == 0:
            return
        state, cov = _inverse_batch(
            family, self._pose[rows], np.repeat(z[None], rows.size, axis=0), r_cov
        )
        self._lm[rows, col] = state
        self._cov[rows, col] = cov
        self._valid[rows, col] = True
        self._count[rows, col] = 1
        self._born[rows, col] = self._scan
        self._stats["new_landmarks"] += 1

    def _ekf_update(
        self,
        family: int,
        rows: IntArray,
        cols: IntArray,
        z: FloatArray,
        r_cov: FloatArray,
    ) -> FloatArray:
        """Update landmark ``cols[k]`` of particle ``rows[k]`` with ``z``; returns the
        log-likelihoods."""
        lm = self._lm[rows, cols]
        z_hat, h = _predict_batch(family, self._pose[rows], lm)
        p = self._cov[rows, cols]
        nu = z - z_hat
        nu[:, 1] = wrap_angle(nu[:, 1])
        s = h @ p @ h.transpose(0, 2, 1) + r_cov
        s_inv, det = _inv2(s)
        k = p @ h.transpose(0, 2, 1) @ s_inv
        self._lm[rows, cols] = lm + np.einsum("nij,nj->ni", k, nu)
        new_p = (np.eye(2) - k @ h) @ p
        self._cov[rows, cols] = 0.5 * (new_p + new_p.transpose(0, 2, 1))
        if family == 1:
            self._normalise_lines(rows, cols)
        self._count[rows, cols] += 1
        d2 = np.einsum("ni,nij,nj->n", nu, s_inv, nu)
        return -0.5 * d2 - _LOG_2PI - 0.5 * np.log(det)

    def _normalise_lines(self, rows: IntArray, cols: IntArray) -> None:
        lm = self._lm[rows, cols]
        neg = lm[:, 0] < 0
        lm[neg, 0] *= -1.0
        lm[neg, 1] += math.pi
        lm[:, 1] = wrap_angle(lm[:, 1])
        self._lm[rows, cols] = lm

    def _sightings(
        self, family: int, kinds: IntArray, ids: IntArray, z: FloatArray, r_cov: FloatArray
    ) -> None:
        kernel = self._kernel()  # may end the localisation phase (fewer particles)
        m = self.n_particles
        used = np.zeros((m, self._col_id.shape[0]), bool)
        r_sensor = r_cov
        if kernel is not None:
            # localising from a spread prior: each particle stands for a neighbourhood of
            # poses (kernel density), so its sightings are as uncertain as that neighbourhood
            pos_var = 0.5 * float(np.trace(kernel[:2, :2]))
            extra = np.zeros((ids.shape[0], 2, 2))
            if family == 0:
                extra[:, 0, 0] = pos_var
                extra[:, 1, 1] = pos_var / np.maximum(z[:, 0], 0.5) ** 2 + kernel[2, 2]
            else:
                extra[:, 0, 0] = pos_var
                extra[:, 1, 1] = kernel[2, 2]
            r_cov = r_cov + extra
        for i in range(ids.shape[0]):
            self._stats["sightings"] += 1
            lid, kind = int(ids[i]), int(kinds[i])
            if lid >= 0:
                col = self._id_col.get(lid)
                if col is None:
                    col = self._new_column(lid, kind)
                    if used.shape[1] < self._col_id.shape[0]:
                        used = np.pad(used, ((0, 0), (0, self._col_id.shape[0] - used.shape[1])))
                have = self._valid[:, col]
                rows = np.flatnonzero(have)
                if rows.size:
                    ll = self._ekf_update(
                        family, rows, np.full(rows.size, col), z[i : i + 1], r_cov[i]
                    )
                    self._logw[rows] += ll
                    self._score[rows] += ll
                self._init_landmark(family, col, np.flatnonzero(~have), z[i], r_cov[i])
                self._record_labels(family, np.full(m, col), col, z[i], r_sensor[i])
                continue
            # unknown identity: maximum likelihood per particle among same-kind landmarks
            cand = np.flatnonzero(self._col_kind[: self._n_cols] == kind)
            if cand.size:
                cand = cand[self._near(family, cand, z[i])]
            best_col = np.full(m, -1, np.int64)
            if cand.size:
                z_hat, h, p = self._predict(family, cand)
                s = h @ p @ h.transpose(0, 1, 3, 2) + r_cov[i]
                self._most_likely(cand, z[i] - z_hat, s, used, best_col)
            rows = np.flatnonzero(best_col >= 0)
            if rows.size:
                cols = best_col[rows]
                ll = self._ekf_update(
                    family, rows, cols, np.repeat(z[i : i + 1], rows.size, 0), r_cov[i]
                )
                self._logw[rows] += ll
                self._score[rows] += ll
                used[rows, cols] = True
            fresh = np.flatnonzero(best_col < 0)
            new_col = -1
            if fresh.size:
                new_col = self._new_column(self._auto_id(), kind)
                if used.shape[1] < self._col_id.shape[0]:
                    used = np.pad(used, ((0, 0), (0, self._col_id.shape[0] - used.shape[1])))
                self._init_landmark(family, new_col, fresh, z[i], r_cov[i])
                used[fresh, new_col] = True
                _, det0 = _inv2(2.0 * r_cov[i][None])
                log_p0 = -0.5 * self._gate2 - _LOG_2PI - 0.5 * float(np.log(det0[0]))
                self._logw[fresh] += log_p0
                self._score[fresh] += log_p0
            self._record_labels(family, best_col, new_col, z[i], r_sensor[i])

    def _near(self, family: int, cand: IntArray, z: FloatArray) -> IntArray:
        """Which of the columns ``cand`` lie within :data:`NEAR` of the sighting in at
        least one particle (a cheap pre-filter before the Mahalanobis test)."""
        w, _ = _inverse_batch(
            family, self._pose, np.repeat(z[None], self.n_particles, 0), np.zeros((2, 2))
        )
        d = self._lm[:, cand] - w[:, None, :]
        if family == 1:
            d[..., 1] = wrap_angle(d[..., 1]) * NEAR_LINE_SCALE
        close = (d[..., 0] ** 2 + d[..., 1] ** 2 < NEAR**2) & self._valid[:, cand]
        return np.flatnonzero(close.any(axis=0))

    def _prune(self) -> None:
        """Remove landmark hypotheses seen fewer than twice within ``prune_after`` scans."""
        n = self._n_cols
        if n == 0:
            return
        stale = (
            self._valid[:, :n]
            & (self._count[:, :n] < REPORT_AFTER)
            & (self._scan - self._born[:, :n] >= self.prune_after)
            & ~self._col_prior[:n]
        )
        if stale.any():
            self._stats["pruned"] += int(stale.sum())
            self._valid[:, :n] &= ~stale
            self._compact()

    def _resample(self, idx: IntArray) -> None:
        """Keep particles ``idx`` (with repeats); ``len(idx)`` may differ from the current
        count (the localisation phase runs with more particles)."""
        self.n_particles = int(idx.shape[0])
        self._labels.resampled(idx)
        self._pose = self._pose[idx]
        if self._gyro_bias is not None:
            self._gyro_bias = self._gyro_bias[idx]
        self._score = self._score[idx]
        self._logw = np.zeros(self.n_particles)
        self._hist = self._hist[:, idx]
        self._lm = self._lm[idx]
        self._cov = self._cov[idx]
        self._valid = self._valid[idx]
        self._count = self._count[idx]
        self._born = self._born[idx]
        self._stats["resamples"] += 1
        self._stats["particles"] = float(self.n_particles)
        self._compact()

    def _compact(self) -> None:
        """Drop columns no particle holds any more."""
        n = self._n_cols
        keep = np.flatnonzero(self._valid[:, :n].any(axis=0) | self._col_prior[:n])
        if keep.size == n:
            return
        for lid in self._col_id[np.setdiff1d(np.arange(n), keep)]:
            del self._id_col[int(lid)]
        k = keep.size
        for name in ("_lm", "_cov", "_valid", "_count", "_born"):
            a = getattr(self, name)
            a[:, :k] = a[:, keep]
            a[:, k:n] = 0
        for name in ("_col_id", "_col_kind", "_col_prior"):
            a = getattr(self, name)
            a[:k] = a[keep]
        self._n_cols = k
        self._id_col = {int(self._col_id[c]): c for c in range(k)}

    def _landmarks(self, particle: int) -> LandmarkEstimates:
        n = self._n_cols
        sel = np.flatnonzero(
            self._valid[particle, :n] & (self._count[particle, :n] >= REPORT_AFTER)
        )
        if sel.size == 0:
            return LandmarkEstimates.empty()
        return LandmarkEstimates(
            self._col_id[sel].copy(),
            self._col_kind[sel].copy(),
            self._lm[particle, sel].copy(),
            self._cov[particle, sel].copy(),
        )


def _predict_batch(family: int, poses: FloatArray, lm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Row-wise predictions of landmarks ``lm`` ``(N, 2)`` from ``poses`` ``(N, 3)`` and
    the Jacobians w.r.t. the landmark ``(N, 2, 2)``."""
    if family == 0:
        dx, dy = lm[:, 0] - poses[:, 0], lm[:, 1] - poses[:, 1]
        q = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(q)
        z = np.stack([r, wrap_angle(np.arctan2(dy, dx) - poses[:, 2])], axis=1)
        h = np.empty((lm.shape[0], 2, 2))
        h[:, 0, 0], h[:, 0, 1] = dx / r, dy / r
        h[:, 1, 0], h[:, 1, 1] = -dy / q, dx / q
        return z, h
    x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
    c, s = np.cos(lm[:, 1]), np.sin(lm[:, 1])
    rho = lm[:, 0] - (x * c + y * s)
    sign = np.where(rho < 0, -1.0, 1.0)
    z = np.stack([sign * rho, wrap_angle(lm[:, 1] - th + np.where(rho < 0, math.pi, 0.0))], axis=1)
    h = np.zeros((lm.shape[0], 2, 2))
    h[:, 0, 0], h[:, 0, 1] = sign, sign * (x * s - y * c)
    h[:, 1, 1] = 1.0
    return z, h


def _inverse_batch(
    family: int, poses: FloatArray, z: FloatArray, r_cov: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Row-wise inverse models (world landmark from a sighting) and the landmark
    covariances ``G_z R G_z^T`` (FastSLAM conditions on the particle's pose)."""
    n = poses.shape[0]
    g = np.zeros((n, 2, 2))
    if family == 0:
        a = poses[:, 2] + z[:, 1]
        c, s = np.cos(a), np.sin(a)
        state = np.stack([poses[:, 0] + z[:, 0] * c, poses[:, 1] + z[:, 0] * s], axis=1)
        g[:, 0, 0], g[:, 0, 1] = c, -z[:, 0] * s
        g[:, 1, 0], g[:, 1, 1] = s, z[:, 0] * c
    else:
        x, y = poses[:, 0], poses[:, 1]
        a = z[:, 1] + poses[:, 2]
        c, s = np.cos(a), np.sin(a)
        rho = z[:, 0] + x * c + y * s
        sign = np.where(rho < 0, -1.0, 1.0)
        state = np.stack([sign * rho, wrap_angle(a + np.where(rho < 0, math.pi, 0.0))], axis=1)
        g[:, 0, 0], g[:, 0, 1] = sign, sign * (-x * s + y * c)
        g[:, 1, 1] = 1.0
    return state, g @ r_cov @ g.transpose(0, 2, 1)


def _pose_jacobian_batch(family: int, poses: FloatArray, lm: FloatArray) -> FloatArray:
    """Row-wise Jacobians ``(N, 2, 3)`` of :func:`_predict_batch` w.r.t. the pose."""
    h = np.zeros((lm.shape[0], 2, 3))
    if family == 0:
        dx, dy = lm[:, 0] - poses[:, 0], lm[:, 1] - poses[:, 1]
        q = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(q)
        h[:, 0, 0], h[:, 0, 1] = -dx / r, -dy / r
        h[:, 1, 0], h[:, 1, 1], h[:, 1, 2] = dy / q, -dx / q, -1.0
        return h
    c, s = np.cos(lm[:, 1]), np.sin(lm[:, 1])
    rho = lm[:, 0] - (poses[:, 0] * c + poses[:, 1] * s)
    sign = np.where(rho < 0, -1.0, 1.0)
    h[:, 0, 0], h[:, 0, 1] = -sign * c, -sign * s
    h[:, 1, 2] = -1.0
    return h
