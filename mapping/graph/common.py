"""What the iSAM2 and batch back-ends share: bookkeeping of keyframes, landmarks, edges,
landmark initialisation (inverse models, bearing-only triangulation) and factor building.

The solver behind (``Isam2Solver`` or ``BatchSolver`` from the GTSAM adapter) only ever
sees new factors and new values.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from mapping.backend import Backend, Belief, Estimate, LandmarkEstimates
from mapping.config import BackendConfig
from mapping.errors import MappingError
from mapping.graph.gtsam_adapter import (
    FactorBatch,
    GraphSolution,
    Kernel,
    fast_wrap,
    normalise_line,
)
from mapping.models import (
    SurfaceRadii,
    line_in_world,
    point_from_range_bearing,
    point_from_range_bearing_jacobians,
)
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

_LINE = int(LandmarkKind.LINE)
_VISUAL = int(LandmarkKind.VISUAL)
#: a visual landmark is initialised from at least this many rays: two rays always meet,
#: so only a third can show that a track jumped between features
_VISUAL_MIN_RAYS = 3
#: a track is triangulated from at most this many of its buffered rays, spread over the
#: track (both ends kept: the widest baseline); every buffered ray becomes a factor, so
#: the graph does not depend on when the gate opened (iSAM2 and batch differ there)
_VISUAL_MAX_RAYS = 8
#: the rays kept for the later checks of visual landmarks whose track was not seen for
#: this many keyframes are dropped (checked every this many keyframes)
_VISUAL_RAYS_PRUNE_EVERY = 50
#: a buffered ray off the triangulated point by more than this many of its sigmas, plus
#: an allowance for the relative error of the pose guesses (rad), rejects the track
_VISUAL_GATE_SIGMAS = 4.0
_VISUAL_GATE_FLOOR = 0.004
#: default sigmas (x, y, theta) of a bearing sensor's pose on its keyframe
_SENSOR_SIGMAS = (1e-3, 1e-3, 1e-4)
#: belief() recomputes a landmark's marginal once it has aged by this fraction of its age
#: at the previous computation (and by ``marginals_every`` keyframes)
_MARGINAL_GROWTH = 0.5


class Solver(Protocol):
    def add(self, batch: FactorBatch) -> None: ...
    def pose(self, index: int) -> FloatArray: ...
    def landmark(self, landmark_id: int) -> FloatArray: ...
    def error(self) -> float: ...
    def size(self) -> int: ...
    def pose_covariance(self, index: int) -> FloatArray: ...
    def linear_pose(self, index: int) -> FloatArray: ...
    def bias(self, segment: int) -> FloatArray: ...
    def scale(self, segment: int) -> float: ...
    def pose_bias_covariance(self, index: int, segment: int) -> FloatArray: ...
    def landmark_covariance(self, landmark_id: int) -> FloatArray: ...
    def solution(
        self, n_poses: int, landmark_ids: Any, with_error: bool = True
    ) -> GraphSolution: ...
    def poses(self, n_poses: int) -> FloatArray: ...
    def landmark_states(self, landmark_ids: Any) -> FloatArray: ...


@dataclass(frozen=True, slots=True)
class _InverseModelCov:
    """A new landmark's inverse-model covariance, not computed yet: ``g_pose`` (2x3) times
    the covariance of keyframe ``pose`` times its transpose, plus ``sighting`` (2x2, the
    sighting noise mapped to the world)."""

    pose: int
    g_pose: FloatArray
    sighting: FloatArray


def _ids(landmark_ids: ArrayLike, n: int, what: str) -> np.ndarray:
    ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
    if ids.shape[0] != n:
        raise MappingError(f"{what}: {ids.shape[0]} landmark ids for {n} observations")
    if n and ids.min() < 0:
        raise MappingError(f"{what}: landmark ids must be non-negative (known association)")
    return ids


class GraphBackend(Backend):
    """Shared implementation; subclasses pick the solver and the update policy."""

    def __init__(
        self,
        config: BackendConfig,
        solver: Solver,
        initial_pose: Pose2 | None = None,
        initial_covariance: ArrayLike | None = None,
    ) -> None:
        super().__init__(initial_pose, initial_covariance)
        self.config = config
        self._solver = solver
        #: spikes are on a trunk's surface: lengthened by its radius when configured
        self._radii = (
            SurfaceRadii(config.graph.spike_radius_prior)
            if config.graph.spike_surface_correction
            else None
        )
        self._pending = FactorBatch()
        self._stamps: list[int] = []
        #: poses already handed to the solver are ``< self._n_solved``
        self._n_solved = 0
        #: landmark id -> kind, and insertion order
        self._kind: dict[int, int] = {}
        #: bearing-only sightings buffered until the landmark can be triangulated:
        #: (pose, bearing, sigma, sensor id or -1 for the robot origin)
        self._rays: dict[int, list[tuple[int, float, float, int]]] = {}
        #: bearing sensors: robot_from_sensor per sensor id (its keyframe's frame)
        self._sensor_offsets: list[FloatArray] = []
        #: tracks whose rays did not meet in one point: their sightings are ignored
        self._rejected_visual: set[int] = set()
        #: rays of the visual landmarks created so far, for the gate's later checks
        #: (``GraphConfig.visual_recheck_every``; at most ``2 * _VISUAL_MAX_RAYS`` each)
        self._visual_rays: dict[int, list[tuple[int, float, float, int]]] = {}
        #: visual landmarks whose rays stopped meeting in one point after creation
        self._retired_visual = 0
        #: from keyframe 0 to each keyframe, extended on demand: the odometry's heading
        #: variance (rad^2), distance (m) and turn (rad); how far the pose guesses'
        #: relative headings can be off (``_heading_vars``)
        self._odometry_sums: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
        # edges (odometry and relatives) for the estimate's pose graph
        self._edges: list[tuple[int, int]] = []
        self._edge_meas: list[FloatArray] = []
        self._edge_cov: list[FloatArray] = []
        #: estimate (or dead-reckoned guess) of the newest keyframe, the next one's anchor
        self._tip: FloatArray = np.zeros(3)
        #: covariance of the newest keyframe: ``(5, 5)`` joint with the newest bias segment
        #: (or ``(3, 3)`` without bias variables), a solved pose's marginal propagated
        #: through the odometry since (see ``_latest_pose_covariance``); ``_tip_cov_base``
        #: is that solved pose (-1: the prior of the first keyframe)
        self._tip_cov: FloatArray | None = None
        self._tip_cov_base = -1
        #: pose index -> index of its odometry edge in ``_edges`` (-1 for the anchor)
        self._odom_edge: list[int] = []
        # lazily refreshed landmark marginals: id -> (keyframe count when computed, cov)
        self._lm_cov: dict[int, tuple[int, FloatArray]] = {}
        self._lm_seen: dict[int, int] = {}
        #: keyframe count when belief() first computed a landmark's marginal (its age)
        self._lm_born: dict[int, int] = {}
        #: covariances of landmarks not yet handed to the solver (inverse-model propagation):
        #: belief() between add_pose and update() reports unsolved landmarks with them
        self._pending_cov: dict[int, FloatArray | _InverseModelCov] = {}
        # belief()'s snapshot of the solver's landmark estimates as of keyframe ``_pos_at``
        # (stale after a loop closure is folded in): ids, states (row ``_pos_row[id]``),
        # which are lines; and the landmarks handed to the solver since
        self._pos_ids = np.zeros(0, np.int64)
        self._pos: FloatArray = np.zeros((0, 2))
        self._pos_line = np.zeros(0, bool)
        self._pos_row: dict[int, int] = {}
        self._pos_at = -1
        self._pos_stale = False
        self._solved_since_pos: set[int] = set()
        #: a loop closure was added and is not handed to the solver yet
        self._loop_pending = False
        #: longest range (points) or distance (lines) sighted so far: the sensor's reach
        self._max_range = 0.0
        #: True between finish() and the next addition: estimate() is then final
        self._finished = False
        #: wheel odometry with a heading bias variable per segment of keyframes (see
        #: ``_bias_segment``); run_planar turns it off for files that bring their own model
        self.model_odometry_bias = bool(config.graph.odometry_bias)
        self._bias_segments = 0
        #: latest estimate of the current segment's bias (dead reckoning of new keyframes)
        self._bias_est: FloatArray = np.zeros(2)
        #: wheel odometry with a distance-scale variable per bias segment (``_scale_segment``)
        self.model_odometry_scale = bool(config.graph.odometry_scale)
        self._scale_segments = 0
        #: latest estimate of the current segment's scale
        self._scale_est = 1.0
        self._gyro_segments = 0
        k = config.robust_kernel
        self._kernel: Kernel = (k, float(config.robust_threshold))
        self._sight_kernel: Kernel = (
            self._kernel if config.graph.robust_sightings else ("none", 0.0)
        )

    # --- helpers ---------------------------------------------------------------------
    def _segment_of(self, pose: int) -> int:
        """The bias segment of the odometry edge into ``pose``."""
        length = int(self.config.graph.odometry_bias_segment)
        return (pose - 1) // length if length > 0 else 0

    def _bias_segment(self, pose: int) -> int:
        """The bias segment of the odometry edge into ``pose``, creating its variable.

        Wheel odometry's turn carries a *bias* (a wheel-radius mismatch of 0.2 % turns a
        robot with a 0.4 m base by 0.007 rad per metre; a wheel-base error scales every
        turn), which the per-step random noise of the odometry model cannot represent: it
        bends the estimate between landmark fixes. Each segment of
        ``odometry_bias_segment`` keyframes has a bias ``beta`` (rad per metre driven, rad
        per rad turned); the first has a zero-mean prior (``NoiseConfig``'s
        ``odom_heading_bias_sigma``, ``odometry_turn_scale_sigma``), later ones a random
        walk from the one before (``odometry_bias_walk``)."""
        seg = self._segment_of(pose)
        while self._bias_segments <= seg:
            k = self._bias_segments
            self._pending.insert_bias(k, self._bias_est)
            if k == 0:
                heading = self.config.noise.odom_heading_bias_sigma
                turn = float(self.config.graph.odometry_turn_scale_sigma)
                self._pending.prior_bias(0, (heading, turn))
            else:
                walk = float(self.config.graph.odometry_bias_walk)
                self._pending.bias_walk(k - 1, k, (walk, walk))
            self._bias_segments += 1
        return seg

    def _scale_segment(self, pose: int) -> int:
        """The distance-scale segment of the odometry edge into ``pose`` (the bias
        segments'), creating its variable.

        Wheel odometry's distance carries a *scale* error (a wheel radius 1 % off, tyre
        pressure, slip) that its per-step random noise cannot represent: over 30 m a 1.5 %
        scale puts a tree seen again 0.45 m nearer than the map has it, where the random
        walk of 0.05 per metre allows 0.15 m, and the association maps it again. Each
        segment has a scale ``s`` (distance driven over distance measured); the first has
        a prior around 1 (``odometry_scale_sigma``), later ones a random walk from the one
        before (``odometry_scale_walk``)."""
        seg = self._segment_of(pose)
        while self._scale_segments <= seg:
            k = self._scale_segments
            self._pending.insert_scale(k, self._scale_est)
            if k == 0:
                self._pending.prior_scale(0, float(self.config.graph.odometry_scale_sigma))
            else:
                walk = float(self.config.graph.odometry_scale_walk)
                self._pending.scale_walk(k - 1, k, walk)
            self._scale_segments += 1
        return seg

    def _corrected(self, meas: FloatArray) -> FloatArray:
        """An odometry increment as the graph's factor models it with the current
        estimates: its heading bias taken out and/or its distance scaled."""
        if self.model_odometry_bias:
            meas = _unbias(meas, self._bias_est)
        if self.model_odometry_scale:
            meas = _scaled(meas, self._scale_est)
        return meas

    def add_yaw_rate(
        self, pose_a: int, pose_b: int, turn: float, duration_s: float, sigma: float
    ) -> None:
        """The turn from keyframe ``pose_a`` to ``pose_b`` integrated from a yaw-rate
        sensor (a gyro, or a logged yaw rate) over ``duration_s``, with standard deviation
        ``sigma`` (rad). Such a turn is far less noisy than the wheels' (park: 0.8 mrad per
        keyframe against 4.9) but drifts with a constant bias: a variable (rad/s) per bias
        segment, prior ``gyro_bias_sigma``, random walk ``gyro_bias_walk``."""
        self._check_pose(pose_a, "yaw rate")
        self._check_pose(pose_b, "yaw rate")
        if pose_a == pose_b:
            raise MappingError(f"yaw rate from pose {pose_a} to itself")
        length = int(self.config.graph.odometry_bias_segment)
        seg = (max(pose_a, pose_b) - 1) // length if length > 0 else 0
        # the factor first: it validates its inputs before a variable is created
        self._pending.gyro(pose_a, pose_b, float(turn), float(duration_s), float(sigma), seg)
        while self._gyro_segments <= seg:
            k = self._gyro_segments
            self._pending.insert_gyro_bias(k, 0.0)
            if k == 0:
                self._pending.gyro_bias_prior(0, float(self.config.graph.gyro_bias_sigma))
            else:
                walk = float(self.config.graph.gyro_bias_walk)
                self._pending.gyro_bias_walk(k - 1, k, walk)
            self._gyro_segments += 1

    def _refresh_bias(self) -> None:
        """The current segment's bias and scale from the solver (after the segment was
        handed over)."""
        seg = self._bias_segments - 1
        if seg >= 0 and not self._pending.has_bias(seg):
            self._bias_est = self._solver.bias(seg)
        seg = self._scale_segments - 1
        if seg >= 0 and not self._pending.has_scale(seg):
            self._scale_est = self._solver.scale(seg)

    @property
    def n_poses(self) -> int:
        return len(self._stamps)

    def _check_pose(self, pose: int, what: str) -> None:
        if not 0 <= pose < self.n_poses:
            raise MappingError(f"{what}: pose {pose} does not exist ({self.n_poses} poses)")

    def _pose_guess(self, index: int) -> FloatArray:
        if index >= self._n_solved:
            return self._pending.pose(index)
        return self._solver.pose(index)

    def _new_landmark(
        self,
        lid: int,
        kind: int,
        state: FloatArray,
        cov: FloatArray | _InverseModelCov | None = None,
    ) -> None:
        self._kind[lid] = kind
        self._pending.insert_landmark(lid, state)
        if cov is not None:
            self._pending_cov[lid] = cov

    def _pose_cov_at(self, pose: int) -> FloatArray:
        """Covariance of keyframe ``pose``: the newest one's (``_latest_pose_covariance``)
        for a pose not solved yet, else the solver's marginal of that pose."""
        if pose >= self._n_solved:
            return self._latest_pose_covariance()
        return self._solver.pose_covariance(pose)

    def _inverse_model_cov(
        self, pose: int, g_pose: FloatArray, sighting: FloatArray
    ) -> FloatArray | _InverseModelCov:
        """A new landmark's covariance by the inverse sighting model,
        ``g_pose P g_pose^T + sighting`` with ``P`` the covariance of the keyframe it was
        first sighted from. For a pose not solved yet ``P`` is the newest pose's (cached,
        and it moves with the next ``add_pose``): computed now. For a solved one (the
        buffered sightings of a confirmed tentative) ``P`` is an iSAM2 marginal of an old
        pose, a pass over the Bayes tree that cost 29 % of the CPU late in Victoria Park's
        log; it is left to ``_pending_cov_of``, which only ``belief()`` before the next
        ``update()`` asks. The solver does not change until then, so the value is the
        same."""
        if pose >= self._n_solved:
            p_cov = self._latest_pose_covariance()
            return np.asarray(g_pose @ p_cov @ g_pose.T + sighting, np.float64)
        return _InverseModelCov(pose, g_pose, sighting)

    def _pending_cov_of(self, lid: int) -> FloatArray | None:
        """The inverse-model covariance of a landmark not handed to the solver yet."""
        cov = self._pending_cov.get(lid)
        if isinstance(cov, _InverseModelCov):
            p_cov = self._pose_cov_at(cov.pose)
            cov = np.asarray(cov.g_pose @ p_cov @ cov.g_pose.T + cov.sighting, np.float64)
            self._pending_cov[lid] = cov
        return cov

    def _check_kind(self, lid: int, kind: int, what: str) -> bool:
        """True when ``lid`` exists already (with a compatible kind)."""
        known = self._kind.get(lid)
        if known is None:
            return False
        if (known == _LINE) != (kind == _LINE):
            raise MappingError(
                f"{what}: landmark {lid} is a {LandmarkKind(known).name.lower()}, "
                f"not a {LandmarkKind(kind).name.lower()}"
            )
        return True

    # --- Backend interface -------------------------------------------------------------
    def add_pose(self, stamp: int, odometry: RelativePoseMeasurement | None) -> int:
        i = self.n_poses
        if odometry is None:
            if i != 0:
                raise MappingError(f"keyframe {i} (stamp {stamp}) has no odometry")
            guess = self.initial_pose.as_array()
            self._pending.prior_pose(0, guess, self.initial_covariance)
            self._pending.insert_pose(0, guess)
            self._tip = guess
            self._odom_edge.append(-1)
            self._tip_cov, self._tip_cov_base = None, -1
        else:
            if i == 0:
                raise MappingError("the first keyframe is anchored: it takes no odometry")
            meas = odometry.a_from_b.as_array()
            # the factor first: it validates the covariance before anything is changed
            segments = self._bias_segments
            if self.model_odometry_bias or self.model_odometry_scale:
                seg = self._bias_segment(i) if self.model_odometry_bias else None
                s_seg = self._scale_segment(i) if self.model_odometry_scale else None
                self._pending.biased_between(i - 1, i, meas, odometry.covariance, seg, s_seg)
                guess = _compose(self._tip, self._corrected(meas))
            else:
                self._pending.between(i - 1, i, meas, covariance=odometry.covariance)
                guess = _compose(self._tip, meas)
            self._pending.insert_pose(i, guess)
            self._odom_edge.append(len(self._edges))
            if self._tip_cov is not None:
                self._tip_cov = self._propagate_tip(
                    self._tip_cov, self._tip, meas, odometry.covariance, segments
                )
            self._tip = guess
            self._record_edge(i - 1, i, meas, odometry.covariance)
        self._stamps.append(int(stamp))
        return i

    def _record_edge(self, a: int, b: int, meas: FloatArray, cov: FloatArray) -> None:
        self._edges.append((a, b))
        self._edge_meas.append(np.asarray(meas, dtype=np.float64))
        self._edge_cov.append(np.asarray(cov, dtype=np.float64))

    def add_point_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: PointObservations
    ) -> None:
        n = len(observations)
        ids = _ids(landmark_ids, n, "point sightings")
        if n == 0:
            return
        self._check_pose(pose, "point sightings")
        if self._radii is not None:
            observations = self._radii.to_centres(ids, observations)
        p = self._pose_guess(pose)
        rng, brg, cov, kind = (
            observations.range,
            observations.bearing,
            observations.covariance,
            observations.kind,
        )
        if not (np.all(np.isfinite(rng)) and np.all(np.isfinite(brg)) and np.all(rng > 0)):
            raise MappingError(f"point sightings at pose {pose}: ranges must be finite and > 0")
        self._max_range = max(self._max_range, float(np.max(rng)))
        for k in range(n):
            lid = int(ids[k])
            known = self._check_kind(lid, int(kind[k]), "point sighting")
            # the factor first: it validates the covariance before a landmark is created
            self._pending.range_bearing(
                pose, lid, float(rng[k]), float(brg[k]), cov[k], self._sight_kernel
            )
            if not known:
                z = (float(rng[k]), float(brg[k]))
                g_pose, g_z = point_from_range_bearing_jacobians(p, z)
                lm_cov = self._inverse_model_cov(pose, g_pose, g_z @ cov[k] @ g_z.T)
                self._new_landmark(lid, int(kind[k]), point_from_range_bearing(p, z), lm_cov)
            self._lm_seen[lid] = self.n_poses

    def add_line_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: LineObservations
    ) -> None:
        n = len(observations)
        ids = _ids(landmark_ids, n, "line sightings")
        if n == 0:
            return
        self._check_pose(pose, "line sightings")
        if not (np.all(np.isfinite(observations.rho)) and np.all(np.isfinite(observations.alpha))):
            raise MappingError(f"line sightings at pose {pose}: rho and alpha must be finite")
        self._max_range = max(self._max_range, float(np.max(np.abs(observations.rho))))
        p = self._pose_guess(pose)
        for k in range(n):
            lid = int(ids[k])
            z = (float(observations.rho[k]), float(observations.alpha[k]))
            known = self._check_kind(lid, _LINE, "line sighting")
            self._pending.line(
                pose, lid, z[0], z[1], observations.covariance[k], self._sight_kernel
            )
            if not known:
                state = line_in_world(p, z)
                g_pose, g_z = _line_in_world_jacobians(p, state, z)
                r_part = g_z @ observations.covariance[k] @ g_z.T
                self._new_landmark(lid, _LINE, state, self._inverse_model_cov(pose, g_pose, r_part))
            self._lm_seen[lid] = self.n_poses

    def add_bearing_sightings(
        self,
        pose: int,
        landmark_ids: ArrayLike,
        bearings: ArrayLike,
        sigmas: ArrayLike,
        robot_from_sensor: ArrayLike | None = None,
        sensor_covariance: ArrayLike | None = None,
    ) -> None:
        """Bearing-only sightings (visual landmarks) at keyframe ``pose``.

        With ``robot_from_sensor`` (``[x, y, theta]`` in the keyframe's robot frame) the
        bearings are measured from that point, relative to that heading: a camera ahead of
        the robot origin, moved by the odometry between the keyframe's stamp and the
        frame's. That sensor pose becomes a variable tied to the keyframe with
        ``sensor_covariance`` (default: 1 mm, 0.1 mrad). Without it the bearings are from
        the robot origin. A landmark is initialised from at least three buffered rays with
        enough parallax; a track whose rays do not meet in one point (the tracker jumped
        between features) is dropped and its later sightings are ignored. Visual bearings
        always carry the robust kernel.
        """
        b = np.asarray(bearings, dtype=np.float64).reshape(-1)
        s = np.asarray(sigmas, dtype=np.float64).reshape(-1)
        ids = _ids(landmark_ids, b.shape[0], "bearing sightings")
        if s.shape != b.shape:
            raise MappingError(f"bearing sightings: {s.shape[0]} sigmas for {b.shape[0]} bearings")
        if b.shape[0] == 0:
            return
        self._check_pose(pose, "bearing sightings")
        if not np.all(np.isfinite(b)):
            raise MappingError(f"bearing sightings at pose {pose}: bearings must be finite")
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise MappingError(f"bearing sightings at pose {pose}: sigma must be > 0")
        sensor = -1
        if robot_from_sensor is not None:
            off = np.asarray(robot_from_sensor, dtype=np.float64).reshape(-1)
            if off.shape != (3,) or not np.all(np.isfinite(off)):
                raise MappingError(
                    f"bearing sightings at pose {pose}: robot_from_sensor must be a finite "
                    f"[x, y, theta], got {np.asarray(robot_from_sensor).tolist()}"
                )
            cov = (
                np.diag(np.square(_SENSOR_SIGMAS))
                if sensor_covariance is None
                else np.asarray(sensor_covariance, dtype=np.float64)
            )
            sensor = len(self._sensor_offsets)
            # the factor first: it validates the covariance
            self._pending.sensor_on_pose(pose, sensor, off, cov)
            self._pending.insert_sensor(sensor, _compose(self._pose_guess(pose), off))
            self._sensor_offsets.append(off)
        kernel = self._kernel  # a track can jump to another feature
        origin = None if sensor < 0 else sensor
        # the factors' sigma is the tracker's times GraphConfig.visual_sigma_scale, the
        # gate's (rays) times visual_gate_sigma_scale
        g = self.config.graph
        widen = g.visual_sigma_scale / g.visual_gate_sigma_scale
        gate_s = g.visual_gate_sigma_scale * s
        guesses: dict[int, FloatArray] = {}
        for k in range(b.shape[0]):
            lid = int(ids[k])
            if lid in self._rejected_visual:
                continue
            ray = (pose, float(b[k]), float(gate_s[k]), sensor)
            if self._check_kind(lid, _VISUAL, "bearing sighting"):
                if not self._still_consistent(lid, ray, guesses):
                    continue
                self._pending.bearing(pose, lid, ray[1], widen * ray[2], kernel, origin)
                self._lm_seen[lid] = self.n_poses
                continue
            rays = self._rays.setdefault(lid, [])
            rays.append(ray)
            point, lm_cov, consistent = self._triangulate(_spread(rays), guesses)
            if not consistent:
                del self._rays[lid]
                self._rejected_visual.add(lid)
                continue
            if point is not None and lm_cov is not None:
                self._new_landmark(lid, _VISUAL, point, lm_cov)
                # bearing-only landmarks far away or seen along nearly parallel rays make
                # iSAM2's Cholesky factorisation indeterminate; a weak prior at the
                # triangulated point (wider than any depth error) keeps it well posed
                self._pending.prior_landmark(lid, point, g.visual_prior_sigma)
                for q, bq, sq, cq in rays:
                    self._pending.bearing(q, lid, bq, widen * sq, kernel, None if cq < 0 else cq)
                del self._rays[lid]
                if g.visual_recheck_every > 0:
                    self._visual_rays[lid] = _spread(rays, 2 * _VISUAL_MAX_RAYS)
                self._lm_seen[lid] = self.n_poses
        if g.visual_recheck_every > 0 and pose % _VISUAL_RAYS_PRUNE_EVERY == 0:
            # tracks are not seen again once the tracker lost them: forget their rays
            old = self.n_poses - _VISUAL_RAYS_PRUNE_EVERY
            for lid in [q for q in self._visual_rays if self._lm_seen.get(q, 0) < old]:
                del self._visual_rays[lid]

    def _still_consistent(
        self, lid: int, ray: tuple[int, float, float, int], guesses: dict[int, FloatArray]
    ) -> bool:
        """Whether visual landmark ``lid``'s rays, ``ray`` included, still meet in one point
        (the creation gate of ``_triangulate``, every ``visual_recheck_every``-th ray).

        A track can pass the gate over its first few rays and drift off later: a corner
        sliding along a horizontal edge, the silhouette of a trunk (its tangent point moves
        round the trunk with the camera). On the true poses such tracks are the ones
        whose rays miss their point by more than a few mrad, and the graph bent the path
        to fit them (park 200 s seed 1: camera + lidar 18 % above lidar-only; docs/camera.md).
        A track that fails is retired: ``ray`` and its later sightings are ignored (its
        factors so far stay; the robust kernel bounds them)."""
        every = self.config.graph.visual_recheck_every
        rays = self._visual_rays.get(lid)
        if every <= 0 or rays is None:
            return True
        rays.append(ray)
        if len(rays) % every:
            return True
        _, _, consistent = self._triangulate(_spread(rays), guesses)
        if not consistent:
            del self._visual_rays[lid]
            self._rejected_visual.add(lid)
            self._retired_visual += 1
            return False
        if len(rays) > 2 * _VISUAL_MAX_RAYS:
            rays[:] = _spread(rays)
        return True

    def _ray_origin(self, pose: int, sensor: int, guesses: dict[int, FloatArray]) -> FloatArray:
        """World ``[x, y, theta]`` a buffered ray starts from (the sensor's, else the pose's)."""
        guess = self._current_pose(pose, guesses)
        return guess if sensor < 0 else _compose(guess, self._sensor_offsets[sensor])

    def _current_pose(self, pose: int, guesses: dict[int, FloatArray]) -> FloatArray:
        """Keyframe ``pose`` as the solver has it now, or dead-reckoned from the newest
        solved keyframe (the pending guesses chain from an estimate read back up to
        ``relinearize_skip`` updates ago in iSAM2)."""
        got = guesses.get(pose)
        if got is not None:
            return got
        solved = self._n_solved - 1
        if pose <= solved or solved < 0:
            got = guesses[pose] = self._pose_guess(pose)
            return got
        start = pose
        while start - 1 > solved and start - 1 not in guesses:
            start -= 1
        got = guesses.get(start - 1)
        if got is None:
            got = guesses[solved] = self._solver.pose(solved)
        for q in range(start, pose + 1):
            meas = self._corrected(self._edge_meas[self._odom_edge[q]])
            got = guesses[q] = _compose(got, meas)
        return got

    def _heading_vars(self, poses: list[int]) -> FloatArray:
        """``(K, K)`` variances (rad^2) of the heading of keyframe ``poses[j]`` relative to
        keyframe ``poses[i]`` as the odometry knows it: its own variances between them,
        plus its heading bias and turn scale (their current uncertainty, else their
        priors) acting coherently over the distance driven and the angle turned. An
        upper bound for poses solved with other constraints."""
        sums = self._odometry_sums
        while len(sums) <= max(poses):
            e = self._odom_edge[len(sums)]
            var, dist, turn = sums[-1]
            if e >= 0:
                meas = self._edge_meas[e]
                var += float(self._edge_cov[e][2, 2])
                dist += math.hypot(float(meas[0]), float(meas[1]))
                turn += abs(float(meas[2]))
            sums.append((var, dist, turn))
        at = np.array([sums[q] for q in poses])
        diff = np.abs(at[None, :, :] - at[:, None, :])
        out = diff[:, :, 0]
        if self.model_odometry_bias:
            tip = self._tip_cov
            if tip is None or tip.shape[0] != 5:
                tip = self._with_bias_prior(np.zeros((3, 3)))
            out = (
                out + float(tip[3, 3]) * diff[:, :, 1] ** 2 + float(tip[4, 4]) * diff[:, :, 2] ** 2
            )
        return np.asarray(out)

    def _triangulate(
        self, rays: list[tuple[int, float, float, int]], guesses: dict[int, FloatArray]
    ) -> tuple[FloatArray | None, FloatArray | None, bool]:
        """The point where the buffered rays meet and its covariance, once there are
        enough of them with enough parallax (else ``None``), and whether they are
        consistent with one point.

        A ray's angle in the world is its bearing plus its pose's heading
        (``_current_pose``), so its uncertainty relative to the newest ray's is the
        bearing's sigma plus the heading variance of the odometry between the two
        keyframes (``_heading_vars``). The pair whose parallax is the most significant
        must subtend ``visual_min_parallax`` and ``visual_parallax_sigmas`` times its own
        sigma: odometry drifting within its model between two pose guesses makes the rays
        of a feature near the direction of travel converge metres short of it, and such a
        point (its depth not determined by the rays) slid along them onto a camera in a
        batch solve, where its bearing is singular (plaza seed 0: the marginals found the
        system indeterminate). The pair gives the first guess; Gauss-Newton on every ray's
        wrapped residual (weighted by those sigmas) refines it, every ray must then pass
        the gate, and the covariance is the inverse of its information."""
        if len(rays) < _VISUAL_MIN_RAYS:
            return None, None, True
        g = self.config.graph
        origins = np.array([self._ray_origin(q, c, guesses) for q, _, _, c in rays])
        angles = origins[:, 2] + np.array([r[1] for r in rays])
        bearing_var = np.square([r[2] for r in rays])
        heading_var = self._heading_vars([r[0] for r in rays])
        var = bearing_var + heading_var[-1]  # relative to the newest ray
        par = np.abs(wrap_angle(angles[None, :] - angles[:, None]))
        pair_sigma = np.sqrt(bearing_var[None, :] + bearing_var[:, None] + heading_var)
        # the pair whose parallax is the most significant
        a, c = np.unravel_index(int(np.argmax(par / pair_sigma)), par.shape)
        if par[a, c] < max(g.visual_min_parallax, g.visual_parallax_sigmas * pair_sigma[a, c]):
            return None, None, True
        da = np.array([math.cos(angles[a]), math.sin(angles[a])])
        dc = np.array([math.cos(angles[c]), math.sin(angles[c])])
        # p_a + s da = p_c + t dc
        m = np.stack([da, -dc], axis=1)
        if abs(np.linalg.det(m)) < 1e-9:
            return None, None, True
        s, t = np.linalg.solve(m, origins[c, :2] - origins[a, :2])
        if s < 0 or t < 0:  # the widest pair diverges: no point in front of both cameras
            return None, None, False
        point = origins[a, :2] + s * da
        w = 1.0 / var
        h = np.eye(2)
        for _ in range(4):
            d = point - origins[:, :2]
            r2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
            res = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - angles)
            jac = np.stack([-d[:, 1], d[:, 0]], axis=1) / r2[:, None]
            h = jac.T @ (jac * w[:, None])
            if abs(np.linalg.det(h)) < 1e-12:
                return None, None, True
            point = point - np.linalg.solve(h, jac.T @ (w * res))
        d = point - origins[:, :2]
        res = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - angles)
        if np.any(np.abs(res) > _VISUAL_GATE_SIGMAS * np.sqrt(var) + _VISUAL_GATE_FLOOR):
            return None, None, False
        # a point (nearly) at one of the camera positions has no defined bearing: its
        # factor's Jacobian blows up and iSAM2 finds the system indeterminate
        dist = np.hypot(d[:, 0], d[:, 1])
        if dist.min() < g.visual_min_range or dist.max() > g.visual_max_range:
            return None, None, True
        cov = np.linalg.inv(h)
        return np.asarray(point), 0.5 * (cov + cov.T), True

    def add_relative(
        self, pose_a: int, pose_b: int, measurement: RelativePoseMeasurement, robust: bool = True
    ) -> None:
        self._check_pose(pose_a, "relative constraint")
        self._check_pose(pose_b, "relative constraint")
        if pose_a == pose_b:
            raise MappingError(f"relative constraint from pose {pose_a} to itself")
        meas = measurement.a_from_b.as_array()
        kernel: Kernel = self._kernel if robust else ("none", 0.0)
        self._pending.between(
            pose_a, pose_b, meas, covariance=measurement.covariance, kernel=kernel
        )
        self._record_edge(pose_a, pose_b, meas, measurement.covariance)
        if abs(pose_a - pose_b) > 1:  # a loop closure can move the whole map
            self._loop_pending = True

    # --- solving -------------------------------------------------------------------
    def _flush(self) -> None:
        if len(self._pending) == 0 and self._n_solved == self.n_poses:
            return
        self._solver.add(self._pending)
        self._solved_since_pos.update(self._pending.landmark_ids)
        self._pending = FactorBatch()
        self._n_solved = self.n_poses
        self._pending_cov.clear()
        if self._loop_pending:
            # the closure moved the estimate: the next keyframe's anchor and belief()'s
            # snapshot come from the corrected one
            self._loop_pending = False
            self._pos_stale = True
            self._tip = self._solver.pose(self.n_poses - 1)
            self._refresh_bias()
        self._finished = False

    def _landmark_cov(self, lid: int, state: FloatArray, cov: FloatArray) -> FloatArray:
        """A line stored with ``rho < 0`` is reported flipped: ``diag(-1, 1)`` on its covariance."""
        if self._kind[lid] == _LINE and state[0] < 0:
            out = cov.copy()
            out[0, 1] = -out[0, 1]
            out[1, 0] = -out[1, 0]
            return out
        return cov

    def _landmark_state(self, lid: int, state: FloatArray) -> FloatArray:
        return normalise_line(state) if self._kind[lid] == _LINE else state

    def belief(self) -> Belief:
        """The latest pose with its covariance, and the landmarks a sighting from it could
        be of, with their marginal covariances (no pose-landmark cross-covariance: the
        association models it).

        "Could be of": points whose estimate lies within ``radius`` of the pose, lines
        whose (infinite) line passes within it, visual landmarks as points. ``radius`` is
        ``GraphConfig.belief_radius`` when positive, else the longest range (or wall
        distance) sighted so far plus three sigmas of the pose position plus
        ``belief_margin`` (2 m). That bounds the work per keyframe by the local map
        instead of the whole map; maps of at most ``belief_min_landmarks`` (64) landmarks
        are returned whole.

        What this asks of the solver does not grow with the map on most keyframes: for
        iSAM2 any question about the current estimate costs a back-substitution over the
        part of the Bayes tree the last update changed, and a marginal a pass over the
        tree. The states are a snapshot of the solver's estimate taken every
        ``marginals_every`` keyframes and after each loop closure is folded in (the pose
        is dead-reckoned from an estimate as well); only landmarks handed to the solver
        since the snapshot are asked for their current state, as a new landmark's
        estimate moves most over its first sightings (reporting its initial state
        instead lowered park 600 s seed 0's association recall from 0.89 to 0.85). The
        pose covariance is a marginal propagated through the odometry since (see
        ``_latest_pose_covariance``) and the landmark marginals are cached (recomputed
        once a landmark seen since is ``marginals_every`` keyframes old, and
        ``_MARGINAL_GROWTH`` of its age at the previous computation): both are
        conservative, as a marginal only shrinks as information arrives.
        """
        if self.n_poses == 0:
            raise MappingError("belief(): no keyframe yet")
        self._before_belief()
        last = self.n_poses - 1
        pose = self._pose_guess(last)
        pose_cov = self._latest_pose_covariance()
        self._refresh_positions()
        ids, looked_up = self._nearby_landmarks(pose, pose_cov)
        n = len(ids)
        kinds = np.fromiter((self._kind[lid] for lid in ids), np.int8, n)
        # states: the snapshot's rows at once; the others (looked up, or when the whole map
        # is reported) one at a time, with a pending landmark's covariance
        rows = np.fromiter(
            (-1 if lid in looked_up else self._pos_row.get(lid, -1) for lid in ids), np.int64, n
        )
        raw = np.empty((n, 2))
        raw[rows >= 0] = self._pos[rows[rows >= 0]]
        covs = np.empty((n, 2, 2))
        initial = np.zeros(n, bool)
        for k in np.flatnonzero(rows < 0).tolist():
            got = looked_up.get(ids[k])
            state, initial_cov = got if got is not None else self._belief_state(ids[k])
            raw[k] = state
            if initial_cov is not None:
                covs[k] = initial_cov
                initial[k] = True
        now = self.n_poses
        every = max(1, self.config.graph.marginals_every)
        lm_cov, lm_seen, lm_born = self._lm_cov, self._lm_seen, self._lm_born
        for k, lid in enumerate(ids):
            if initial[k]:
                continue
            cached = lm_cov.get(lid)
            # a marginal only shrinks as information arrives: a cached one is conservative.
            # Recomputed once the landmark, seen since, has aged by ``every`` keyframes and
            # by a fraction of its age at the last computation: its information grows
            # about with its sightings, so a tree seen on every keyframe for hundreds of
            # them (Victoria Park's 80 m reach) is not asked for again every ``every``
            if cached is None or (
                lm_seen.get(lid, 0) > cached[0]
                and now - cached[0]
                >= max(every, _MARGINAL_GROWTH * (cached[0] - lm_born.get(lid, 0)))
            ):
                lm_born.setdefault(lid, now)
                cached = (now, self._solver.landmark_covariance(lid))
                lm_cov[lid] = cached
            covs[k] = cached[1]
        # a line stored with ``rho < 0`` is reported flipped (``_landmark_state``,
        # ``_landmark_cov``)
        states = raw.copy()
        for k in np.flatnonzero(kinds == _LINE).tolist():
            states[k] = normalise_line(raw[k])
            if raw[k, 0] < 0 and not initial[k]:
                covs[k, 0, 1] = -covs[k, 0, 1]
                covs[k, 1, 0] = -covs[k, 1, 0]
        return Belief(
            pose=pose,
            pose_covariance=pose_cov,
            landmarks=LandmarkEstimates(np.array(ids, np.int64), kinds, states, covs),
        )

    def _belief_state(self, lid: int) -> tuple[FloatArray, FloatArray | None]:
        """A landmark's state as ``belief()`` reports it, and its covariance when that is
        not the solver's marginal (a pending landmark's inverse-model one)."""
        if self._pending.has_landmark(lid):
            return self._pending.landmark(lid), self._pending_cov_of(lid)
        row = self._pos_row.get(lid)
        if row is not None:
            return self._pos[row], None
        return self._solver.landmark(lid), None

    def _before_belief(self) -> None:
        """Hook: make the solver's answer current enough for ``belief()``."""

    def _belief_radius(self, pose_cov: FloatArray) -> float:
        fixed = float(self.config.graph.belief_radius)
        if fixed > 0:
            return fixed
        if self._max_range <= 0:  # nothing sighted yet (bearing-only maps): no bound
            return math.inf
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(pose_cov[:2, :2])[-1]), 0.0))
        return self._max_range + 3.0 * sigma + float(self.config.graph.belief_margin)

    def _nearby_landmarks(
        self, pose: FloatArray, pose_cov: FloatArray
    ) -> tuple[list[int], dict[int, tuple[FloatArray, FloatArray | None]]]:
        """Ids (in insertion order) of the landmarks ``belief()`` reports (see there), and
        the ``_belief_state`` of those it had to look up (asking iSAM2 for a landmark's
        current state is a back-substitution: once per keyframe is enough)."""
        ids = list(self._kind)
        radius = self._belief_radius(pose_cov)
        if len(ids) <= int(self.config.graph.belief_min_landmarks) or not (math.isfinite(radius)):
            return ids, {}
        near: set[int] = set()
        if self._pos_ids.size:
            d = _landmark_distances(pose, self._pos, self._pos_line)
            near.update(self._pos_ids[d <= radius].tolist())
        # landmarks the snapshot does not have yet: judged by the state belief() reports
        fresh = [lid for lid in ids if lid not in self._pos_row and lid not in near]
        looked_up = {lid: self._belief_state(lid) for lid in fresh}
        if fresh:
            states = np.array([looked_up[lid][0] for lid in fresh]).reshape(-1, 2)
            lines = np.array([self._kind[lid] == _LINE for lid in fresh])
            d = _landmark_distances(pose, states, lines)
            near.update(lid for lid, dk in zip(fresh, d.tolist(), strict=True) if dk <= radius)
        return [lid for lid in ids if lid in near], looked_up

    def _refresh_positions(self) -> None:
        """Snapshot every solved landmark's state, at most every ``marginals_every``
        keyframes unless a loop closure was folded in since (or the estimate was
        re-solved)."""
        every = max(1, self.config.graph.marginals_every)
        if self._pos_at >= 0 and not self._pos_stale and self.n_poses - self._pos_at < every:
            return
        solved = [lid for lid in self._kind if not self._pending.has_landmark(lid)]
        self._pos_ids = np.array(solved, np.int64)
        if len(solved) < self._n_solved // 4:
            # one landmark at a time: the whole estimate would copy every pose as well
            # (about 7 ms at 7000 keyframes)
            states = np.array([self._solver.landmark(lid) for lid in solved])
        else:
            states = self._solver.landmark_states(solved) if solved else np.zeros((0, 2))
        self._pos = np.asarray(states, np.float64).reshape(-1, 2)
        self._pos_line = np.array([self._kind[lid] == _LINE for lid in solved], bool)
        self._pos_row = {lid: k for k, lid in enumerate(solved)}
        self._pos_at = self.n_poses
        self._pos_stale = False
        self._solved_since_pos.clear()

    def poses(self) -> FloatArray:
        """Every keyframe's current estimate ``(N, 3)``: without handing pending factors
        to the solver, without marginals or graph error (what loop search needs)."""
        solved = self._solver.poses(self._n_solved) if self._n_solved else np.zeros((0, 3))
        rest = [self._pending.pose(i) for i in range(self._n_solved, self.n_poses)]
        return np.vstack([solved, *rest]) if rest else solved

    def _marginal(self, lid: int) -> FloatArray:
        """A landmark's cached marginal, computed when it has none (mid-run estimates)."""
        cached = self._lm_cov.get(lid)
        if cached is None:
            self._lm_born.setdefault(lid, self.n_poses)
            cached = (self.n_poses, self._solver.landmark_covariance(lid))
            self._lm_cov[lid] = cached
        return cached[1]

    def _latest_pose_covariance(self) -> FloatArray:
        """Covariance of the newest keyframe: the marginal of the newest solved pose (joint
        with the newest bias segment when the odometry carries one: the bias is common to
        every step, so it adds up coherently) propagated through the odometry since.

        The marginal is asked of the solver whenever a newer pose has been solved; until
        then ``add_pose`` carries it forward one odometry step at a time. (Refreshing it
        only every ``marginals_every`` keyframes would save a Bayes-tree pass per
        keyframe, but the propagated covariance leaves out what scan matches, landmarks
        and yaw rates told, and that made Freiburg 079's ATE 0.131 m instead of 0.113 m.)"""
        last = self.n_poses - 1
        base = min(last, self._n_solved - 1)
        if base < 0:
            return np.array(self.initial_covariance, dtype=np.float64)
        if self._tip_cov is None or base > self._tip_cov_base:
            biased = self.model_odometry_bias and self._bias_segments > 0
            cov = self._pose_bias_covariance(base) if biased else self._solver.pose_covariance(base)
            for b in range(base + 1, last + 1):
                e = self._odom_edge[b]
                # the marginal's own linearisation point: no back-substitution
                at = self._solver.linear_pose(b - 1) if b <= self._n_solved else None
                cov = self._propagate_tip(
                    cov,
                    self._pose_guess(b - 1) if at is None else at,
                    self._edge_meas[e],
                    self._edge_cov[e],
                )
            self._tip_cov, self._tip_cov_base = cov, base
        return np.array(self._tip_cov[:3, :3])

    def _propagate_tip(
        self,
        cov: FloatArray,
        pose: FloatArray,
        meas: FloatArray,
        q: FloatArray,
        segments: int | None = None,
    ) -> FloatArray:
        """``cov`` (``(5, 5)`` with the bias, else ``(3, 3)``) of ``pose`` carried through
        one odometry increment ``meas`` with covariance ``q``; ``segments`` is the number
        of bias segments before this increment's (when it started new ones: the bias
        becomes the first one's prior, or takes the random-walk steps). The distance scale
        enters through its estimate only: the solved pose's marginal holds what its
        uncertainty did up to there, and the few steps since add little."""
        if self.model_odometry_scale:
            meas = _scaled(meas, self._scale_est)
        if not (self.model_odometry_bias and self._bias_segments):
            return _propagate(cov[:3, :3], pose, meas, q)
        if cov.shape[0] == 3:
            cov = self._with_bias_prior(cov)
        elif segments is not None and self._bias_segments > segments > 0:
            walk = float(self.config.graph.odometry_bias_walk)
            cov = cov.copy()
            cov[3:, 3:] += np.eye(2) * walk**2 * (self._bias_segments - segments)
        return _propagate_biased(cov, pose, meas, self._bias_est, q)

    def _pose_bias_covariance(self, base: int) -> FloatArray:
        """``(5, 5)`` joint marginal of solved pose ``base`` and the newest bias segment
        (a segment still pending is its predecessor plus random-walk steps, or the prior)."""
        seg = self._bias_segments - 1
        solved = seg if not self._pending.has_bias(seg) else seg - 1
        walk = float(self.config.graph.odometry_bias_walk)
        if solved < 0:
            return self._with_bias_prior(self._solver.pose_covariance(base))
        joint = np.array(self._solver.pose_bias_covariance(base, solved), dtype=np.float64)
        joint[3:, 3:] += np.eye(2) * walk**2 * (seg - solved)
        return joint

    def _with_bias_prior(self, pose_cov: FloatArray) -> FloatArray:
        """``(5, 5)`` joint of a pose and the first bias segment before anything else is
        known of that: independent, the bias at its prior."""
        joint = np.zeros((5, 5))
        joint[:3, :3] = pose_cov
        heading = self.config.noise.odom_heading_bias_sigma
        turn = float(self.config.graph.odometry_turn_scale_sigma)
        joint[3:, 3:] = np.diag([heading**2, turn**2])
        return joint

    def estimate(self) -> Estimate:
        if self.n_poses == 0:
            return Estimate(np.zeros(0, np.int64), np.zeros((0, 3)), LandmarkEstimates.empty())
        self._flush()
        ids = list(self._kind)
        # after finish(): exact marginals and the graph error. Mid-run (the pipeline asks
        # after every loop closure) cached marginals, which are conservative, and no error:
        # both cost a pass over the whole graph
        final = self._finished
        sol = self._solver.solution(self.n_poses, ids, with_error=final)
        states = np.array(
            [self._landmark_state(lid, sol.landmarks[k]) for k, lid in enumerate(ids)]
        ).reshape(-1, 2)
        covs = np.array(
            [self._solver.landmark_covariance(lid) if final else self._marginal(lid) for lid in ids]
        ).reshape(-1, 2, 2)
        for k, lid in enumerate(ids):
            covs[k] = self._landmark_cov(lid, sol.landmarks[k], covs[k])
        kinds = np.array([self._kind[lid] for lid in ids], np.int8)
        e = len(self._edges)
        return Estimate(
            stamps=np.array(self._stamps, np.int64),
            poses=sol.poses,
            landmarks=LandmarkEstimates(np.array(ids, np.int64), kinds, states, covs),
            edges=np.array(self._edges, np.int64).reshape(e, 2),
            edge_measurements=self._edge_measurements(),
            edge_information=np.linalg.inv(np.array(self._edge_cov).reshape(e, 3, 3)),
            last_pose_covariance=self._solver.pose_covariance(self.n_poses - 1),
            stats=self._stats(sol),
        )

    def _biases(self) -> FloatArray:
        """``(segments, 2)`` current bias estimates."""
        return np.array([self._solver.bias(k) for k in range(self._bias_segments)]).reshape(-1, 2)

    def _edge_measurements(self) -> FloatArray:
        """Edge measurements as the graph uses them: odometry with its bias taken out
        (vectorised: the pipeline asks for an estimate after every loop closure)."""
        meas = np.array(self._edge_meas).reshape(-1, 3)
        biased = self.model_odometry_bias and self._bias_segments
        scaled = self.model_odometry_scale and self._scale_segments
        if not (biased or scaled) or self.n_poses < 2:
            return meas
        length = int(self.config.graph.odometry_bias_segment)
        b = np.arange(1, self.n_poses)
        edges = np.asarray(self._odom_edge[1:], np.int64)
        seg = (b - 1) // length if length > 0 else np.zeros_like(b)
        odo = meas[edges]
        if biased:
            biases = self._biases()
            beta = biases[np.minimum(seg, biases.shape[0] - 1)]
            dist = np.hypot(odo[:, 0], odo[:, 1])
            meas[edges, 2] = odo[:, 2] - (beta[:, 0] * dist + beta[:, 1] * odo[:, 2])
        if scaled:
            scales = self._scales()
            meas[edges, :2] = odo[:, :2] * scales[np.minimum(seg, scales.shape[0] - 1), None]
        return meas

    def _scales(self) -> FloatArray:
        """``(segments,)`` current distance-scale estimates."""
        return np.array([self._solver.scale(k) for k in range(self._scale_segments)])

    def _stats(self, sol: GraphSolution) -> dict[str, float]:
        stats = {
            "graph_error": sol.error,
            "poses": float(self.n_poses),
            "landmarks": float(len(self._kind)),
            "factors": float(self._solver.size()),
            "buffered_bearing_landmarks": float(len(self._rays)),
            "rejected_bearing_landmarks": float(len(self._rejected_visual)),
            "retired_bearing_landmarks": float(self._retired_visual),
        }
        if self.model_odometry_bias and self._bias_segments:
            bias = self._biases()[-1]
            stats["odometry_heading_bias_rad_per_m"] = float(bias[0])
            stats["odometry_turn_scale_bias"] = float(bias[1])
        if self.model_odometry_scale and self._scale_segments:
            scales = self._scales()
            stats["odometry_distance_scale"] = float(scales[-1])
            stats["odometry_distance_scale_min"] = float(scales.min())
            stats["odometry_distance_scale_max"] = float(scales.max())
        return stats


def _scaled(meas: FloatArray, scale: float) -> FloatArray:
    """An odometry increment ``[dx, dy, dtheta]`` with its distance times ``scale``."""
    return np.array([meas[0] * scale, meas[1] * scale, meas[2]])


def _spread(
    rays: list[tuple[int, float, float, int]], n: int = _VISUAL_MAX_RAYS
) -> list[tuple[int, float, float, int]]:
    """At most ``n`` of a track's ``rays`` spread over it, both ends kept (the widest
    baseline)."""
    if len(rays) <= n:
        return rays
    pick = np.linspace(0, len(rays) - 1, n).round().astype(int)
    return [rays[j] for j in pick]


def _line_in_world_jacobians(
    pose: FloatArray, line_w: FloatArray, z: tuple[float, float]
) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`mapping.models.line_in_world` w.r.t. the pose and ``z``."""
    x, y, th = pose
    a_w = z[1] + th
    c, s = math.cos(a_w), math.sin(a_w)
    d = -x * s + y * c
    g_pose = np.array([[c, s, d], [0.0, 0.0, 1.0]])
    g_z = np.array([[1.0, d], [0.0, 1.0]])
    if z[0] + x * c + y * s < 0:  # the world normal was flipped
        g_pose[0] *= -1.0
        g_z[0] *= -1.0
    return g_pose, g_z


def _landmark_distances(pose: FloatArray, states: FloatArray, is_line: np.ndarray) -> FloatArray:
    """Distance from the pose's position to each landmark: to the point, or to the line
    (Hesse ``[rho, alpha]``)."""
    dx = states[:, 0] - pose[0]
    dy = states[:, 1] - pose[1]
    point = np.hypot(dx, dy)
    line = np.abs(states[:, 0] - pose[0] * np.cos(states[:, 1]) - pose[1] * np.sin(states[:, 1]))
    return np.where(is_line, line, point)


def _unbias(a_from_b: FloatArray, beta: FloatArray) -> FloatArray:
    """Odometry increment with the heading bias ``beta`` taken out (the factor's model)."""
    dist = math.hypot(float(a_from_b[0]), float(a_from_b[1]))
    turn = float(a_from_b[2])
    return np.array(
        [a_from_b[0], a_from_b[1], turn - (float(beta[0]) * dist + float(beta[1]) * turn)]
    )


def _compose(a: FloatArray, b: FloatArray) -> FloatArray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], fast_wrap(float(a[2] + b[2]))]
    )


def _propagate_biased(
    joint: FloatArray, pose: FloatArray, meas: FloatArray, beta: FloatArray, q: FloatArray
) -> FloatArray:
    """First-order ``(5, 5)`` covariance of ``[pose * unbias(meas, beta), beta]``."""
    step = _unbias(meas, beta)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = step[0], step[1]
    f = np.eye(5)
    f[0, 2] = -s * dx - c * dy
    f[1, 2] = c * dx - s * dy
    # the corrected turn is turn - beta . (distance, turn)
    f[2, 3] = -math.hypot(float(meas[0]), float(meas[1]))
    f[2, 4] = -float(meas[2])
    g = np.zeros((5, 3))
    g[:3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    out = f @ joint @ f.T + g @ q @ g.T
    return 0.5 * (out + out.T)


def _propagate(cov: FloatArray, pose: FloatArray, meas: FloatArray, q: FloatArray) -> FloatArray:
    """First-order covariance of ``pose * meas`` (world ``x, y, theta``)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = meas[0], meas[1]
    f = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = f @ cov @ f.T + g @ q @ g.T
    return 0.5 * (out + out.T)
