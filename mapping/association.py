"""Data association without identities: Mahalanobis nearest neighbour with chi-square
gating, JCBB (joint compatibility branch and bound) for ambiguous sets, and a tentative
landmark track that is confirmed after ``confirm_after`` sightings and pruned when it is
not confirmed within ``prune_after`` scans.

Observations are associated within their family: point observations (cylinders and
spikes) with point landmarks, lines with lines. A thin pole is a spike to one scan and a
small cylinder to the next, so keeping the two point kinds apart would map it twice. A
landmark keeps the kind of its first sighting. New landmark ids are allocated here,
monotonically, never reused.

One call per scan::

    sightings = associator.associate(backend.belief(), pose_index, scan)
    for pose, ids, rows in sightings.point_groups():
        backend.add_point_sightings(pose, ids, rows)
    for pose, ids, rows in sightings.line_groups():
        backend.add_line_sightings(pose, ids, rows)

``sightings`` holds the sightings of confirmed landmarks from this scan plus the buffered
earlier sightings (older pose indices) of tentative landmarks confirmed in this scan.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import gammaincinv

from mapping.backend import Belief
from mapping.config import AssociationConfig, BackendConfig, NoiseConfig
from mapping.errors import MappingError
from mapping.models import SurfaceRadii
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    ScanObservations,
)
from semslam.core.se2 import wrap, wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = ["Associator", "Sightings", "chi2_quantile"]

#: JCBB explores at most this many nodes per ambiguous set before keeping its best so far
JCBB_MAX_NODES = 20_000
#: ambiguous sets with more observations than this use greedy unique nearest neighbour
JCBB_MAX_OBSERVATIONS = 12
#: constellation matching uses at most this many (the most recently seen) tentatives
_CONSTELLATION_MAX_TENTATIVES = 8
#: ... and runs every this many scans while contested tentatives wait (it costs ms)
_CONSTELLATION_EVERY = 5
#: two mapped points closer than this that both explain a sighting are one object
DUPLICATE_M = 1.0
#: weight of the newest back-end correction of the pose in their running second moment
_CORRECTION_WEIGHT = 0.2

_EYE3 = np.eye(3)
_EYE3.setflags(write=False)

_POINT = 0
_LINE = 1
_SPIKE = int(LandmarkKind.SPIKE)
#: the landmark kinds of each family
_FAMILY_KINDS = {
    _POINT: (int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)),
    _LINE: (int(LandmarkKind.LINE),),
}


def _compose(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """``compose_poses`` of two single poses, in scalar math (the same operations)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])


def _invert(a: Sequence[float]) -> list[float]:
    """``invert_poses`` of a single pose, in scalar math (the same operations)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return [-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])]


def _family_of(kind: int) -> int:
    return _LINE if kind == int(LandmarkKind.LINE) else _POINT


@lru_cache(maxsize=256)
def chi2_quantile(probability: float, dof: int) -> float:
    """The chi-square quantile ``P(X <= q) = probability`` for ``dof`` degrees of freedom."""
    if not 0.0 < probability < 1.0:
        raise MappingError(f"gate probability must be in (0, 1), got {probability}")
    return float(2.0 * gammaincinv(0.5 * dof, probability))


@dataclass(frozen=True, slots=True)
class Sightings:
    """What the back-end should receive now, for points and for lines separately: the pose
    index of each sighting, the landmark id, and the observation rows."""

    point_poses: IntArray
    point_ids: IntArray
    points: PointObservations
    line_poses: IntArray
    line_ids: IntArray
    lines: LineObservations

    @classmethod
    def empty(cls) -> Sightings:
        return cls(
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            PointObservations.empty(),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            LineObservations.empty(),
        )

    def __len__(self) -> int:
        return int(self.point_ids.shape[0] + self.line_ids.shape[0])

    def point_groups(self) -> Iterator[tuple[int, IntArray, PointObservations]]:
        """``(pose, landmark_ids, rows)`` per pose index, in increasing pose order."""
        for pose in np.unique(self.point_poses):
            sel = np.flatnonzero(self.point_poses == pose)
            yield int(pose), self.point_ids[sel], self.points.take(sel)

    def line_groups(self) -> Iterator[tuple[int, IntArray, LineObservations]]:
        """``(pose, landmark_ids, rows)`` per pose index, in increasing pose order."""
        for pose in np.unique(self.line_poses):
            sel = np.flatnonzero(self.line_poses == pose)
            yield int(pose), self.line_ids[sel], self.lines.take(sel)


# --- vectorised measurement models --------------------------------------------------------


def predict_points(pose: FloatArray, lm: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Range-bearing predictions ``(C, 2)`` of world points ``lm`` and the Jacobians w.r.t.
    the pose ``(C, 2, 3)`` and the landmark ``(C, 2, 2)``."""
    dx, dy = lm[:, 0] - pose[0], lm[:, 1] - pose[1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    z = np.stack([r, wrap_angle(np.arctan2(dy, dx) - pose[2])], axis=1)
    h_lm = np.empty((lm.shape[0], 2, 2))
    h_lm[:, 0, 0], h_lm[:, 0, 1] = dx / r, dy / r
    h_lm[:, 1, 0], h_lm[:, 1, 1] = -dy / q, dx / q
    h_pose = np.zeros((lm.shape[0], 2, 3))
    h_pose[:, :, :2] = -h_lm
    h_pose[:, 1, 2] = -1.0
    return z, h_pose, h_lm


def predict_lines(pose: FloatArray, lm: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Robot-frame Hesse predictions of world lines ``lm`` (``rho >= 0``) and Jacobians."""
    x, y, th = pose
    c, s = np.cos(lm[:, 1]), np.sin(lm[:, 1])
    rho = lm[:, 0] - (x * c + y * s)
    alpha = lm[:, 1] - th
    sign = np.where(rho < 0, -1.0, 1.0)
    z = np.stack([sign * rho, wrap_angle(alpha + np.where(rho < 0, math.pi, 0.0))], axis=1)
    h_pose = np.zeros((lm.shape[0], 2, 3))
    h_pose[:, 0, 0], h_pose[:, 0, 1] = -c * sign, -s * sign
    h_pose[:, 1, 2] = -1.0
    h_lm = np.zeros((lm.shape[0], 2, 2))
    h_lm[:, 0, 0], h_lm[:, 0, 1] = sign, sign * (x * s - y * c)
    h_lm[:, 1, 1] = 1.0
    return z, h_pose, h_lm


def points_to_world(
    pose: FloatArray, pose_cov: FloatArray, z: FloatArray, r_cov: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """World points ``(M, 2)`` of range-bearing rows ``z`` and their covariances."""
    a = pose[2] + z[:, 1]
    c, s = np.cos(a), np.sin(a)
    p = np.stack([pose[0] + z[:, 0] * c, pose[1] + z[:, 0] * s], axis=1)
    g_pose = np.zeros((z.shape[0], 2, 3))
    g_pose[:, 0, 0] = g_pose[:, 1, 1] = 1.0
    g_pose[:, 0, 2], g_pose[:, 1, 2] = -z[:, 0] * s, z[:, 0] * c
    # [[c, -r s], [s, r c]] per row (filled in place: the stacks it replaced built the
    # same C-ordered array)
    g_z = np.empty((z.shape[0], 2, 2))
    g_z[:, 0, 0], g_z[:, 0, 1] = c, -z[:, 0] * s
    g_z[:, 1, 0], g_z[:, 1, 1] = s, z[:, 0] * c
    cov = g_pose @ pose_cov @ g_pose.transpose(0, 2, 1) + g_z @ r_cov @ g_z.transpose(0, 2, 1)
    return p, cov


def lines_to_world(
    pose: FloatArray, pose_cov: FloatArray, z: FloatArray, r_cov: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """World Hesse lines ``(M, 2)`` of robot-frame rows ``z`` and their covariances."""
    x, y, th = pose
    a = z[:, 1] + th
    c, s = np.cos(a), np.sin(a)
    rho = z[:, 0] + x * c + y * s
    sign = np.where(rho < 0, -1.0, 1.0)
    world = np.stack([sign * rho, wrap_angle(a + np.where(rho < 0, math.pi, 0.0))], axis=1)
    d_a = -x * s + y * c
    g_pose = np.zeros((z.shape[0], 2, 3))
    g_pose[:, 0, 0], g_pose[:, 0, 1], g_pose[:, 0, 2] = sign * c, sign * s, sign * d_a
    g_pose[:, 1, 2] = 1.0
    g_z = np.zeros((z.shape[0], 2, 2))
    g_z[:, 0, 0], g_z[:, 0, 1] = sign, sign * d_a
    g_z[:, 1, 1] = 1.0
    cov = g_pose @ pose_cov @ g_pose.transpose(0, 2, 1) + g_z @ r_cov @ g_z.transpose(0, 2, 1)
    return world, cov


def _innovations(z: FloatArray, z_hat: FloatArray) -> FloatArray:
    """``(M, C, 2)`` innovations of every observation against every prediction, wrapped."""
    nu = z[:, None, :] - z_hat[None, :, :]
    nu[..., 1] = wrap_angle(nu[..., 1])
    return nu


def _positive_definite(s: FloatArray) -> np.ndarray:
    """Which of a stack of symmetric 2x2 matrices are positive definite."""
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    return np.asarray((s[..., 0, 0] > 0.0) & (det > 0.0))


def _joint_psd(pose_cov: FloatArray, cross: FloatArray, lm_cov: FloatArray) -> np.ndarray:
    """Which ``[[Pxx, Pxl], [Pxl^T, Pll]]`` (one per candidate) are positive semidefinite."""
    n = cross.shape[0]
    if n == 0 or not np.any(cross):
        return np.ones(n, bool)
    joint = np.empty((n, 5, 5))
    joint[:, :3, :3] = pose_cov
    joint[:, :3, 3:] = cross
    joint[:, 3:, :3] = cross.transpose(0, 2, 1)
    joint[:, 3:, 3:] = lm_cov
    tol = 1e-9 * np.maximum(np.abs(joint).max(axis=(1, 2)), 1e-12)
    return np.asarray(np.linalg.eigvalsh(joint)[:, 0] >= -tol)


def _det2(s: FloatArray) -> FloatArray:
    return np.asarray(s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0])


def _mahalanobis2(nu: FloatArray, s: FloatArray) -> FloatArray:
    """``nu^T S^-1 nu`` for stacks of 2-vectors and 2x2 matrices (closed-form inverse)."""
    a, b, c, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 0], s[..., 1, 1]
    det = a * d - b * c
    det = np.where(det > 1e-300, det, 1e-300)
    x, y = nu[..., 0], nu[..., 1]
    return (d * x * x - (b + c) * x * y + a * y * y) / det


#: where a row of ``_Anchors`` holds dr (3), cov (3x3), jb (3) and w (2x2)
_ANCHOR_SLICES = (slice(0, 3), slice(3, 12), slice(12, 15), slice(15, 19))
_ANCHOR_WIDTH = 19


class _Anchors:
    """Where landmarks were last sighted, in the associator's dead-reckoning chain: per
    anchor (an int handle, in the order they were taken) the chain's step, and its pose,
    covariance and bias Jacobian then with the landmark's covariance relative to that
    pose (the sighting's own noise, no pose error) in one row (``_ANCHOR_SLICES``).
    ``_relative`` gathers hundreds of anchors per scan with one fancy index; ``of``
    maps a confirmed landmark id to its newest anchor (-1: none) without a Python loop
    over the candidates."""

    def __init__(self) -> None:
        self.rows = np.zeros((256, _ANCHOR_WIDTH))
        self.steps = np.zeros(256, np.int64)
        self.n = 0
        self._of = np.full(256, -1, np.int64)

    def add(self, step: int, dr: FloatArray, cov: FloatArray, jb: FloatArray, w: FloatArray) -> int:
        if self.n == self.rows.shape[0]:
            self.rows = np.concatenate([self.rows, np.zeros_like(self.rows)])
            self.steps = np.concatenate([self.steps, np.zeros_like(self.steps)])
        row = self.rows[self.n]
        row[0:3] = dr
        row[3:12] = cov.ravel()
        row[12:15] = jb
        row[15:19] = np.asarray(w, np.float64).ravel()
        self.steps[self.n] = step
        self.n += 1
        return self.n - 1

    def set_of(self, landmark_id: int, anchor: int) -> None:
        if landmark_id >= self._of.shape[0]:
            grown = np.full(max(2 * self._of.shape[0], landmark_id + 1), -1, np.int64)
            grown[: self._of.shape[0]] = self._of
            self._of = grown
        self._of[landmark_id] = anchor

    def of(self, ids: IntArray) -> IntArray:
        """The newest anchor of each landmark id (-1: none)."""
        ids = np.asarray(ids, np.int64)
        inside = (ids >= 0) & (ids < self._of.shape[0])
        return np.where(inside, self._of[np.where(inside, ids, 0)], -1)


@dataclass(slots=True)
class _Tentative:
    id: int
    kind: int
    state: FloatArray
    cov: FloatArray
    created: int
    count: int = 1
    last_scan: int = -1
    #: buffered sightings: (pose index, observation row)
    rows: list[tuple[int, tuple[object, ...]]] = field(default_factory=list)
    #: fused covariance relative to the sighting poses, and the last sighting's anchor
    #: (a handle into ``Associator._anchors``, -1: none)
    rel_cov: FloatArray | None = None
    anchor: int = -1
    #: started inside a mapped landmark's gate without being explained by it
    contested: bool = False


@dataclass(slots=True)
class _Problem:
    """One kind's observations against that kind's candidate landmarks."""

    z: FloatArray
    r_cov: FloatArray
    nu: FloatArray
    #: ``(C, 2, 3)`` and ``(C, 2, 2)`` Jacobians; ``(C, 3, 2)`` pose-landmark cross-covariance
    h_pose: FloatArray
    h_lm: FloatArray
    lm_cov: FloatArray
    cross: FloatArray
    pose_cov: FloatArray
    #: ``(C, 2)`` candidate states
    state: FloatArray
    #: ``(M, C)`` squared Mahalanobis distances and ``(M, C, 2, 2)`` innovation covariances
    d2: FloatArray
    s: FloatArray
    #: relative model (see ``Associator._relative``): which candidates use it, and the
    #: random-walk part, bias Jacobian and chain step of each candidate's relative pose error
    use_rel: np.ndarray | None = None
    q_rw: FloatArray | None = None
    jb: FloatArray | None = None
    step: IntArray | None = None


class Associator:
    """Scan-to-map data association with a tentative-landmark track; see the module doc."""

    @classmethod
    def for_backend(cls, config: AssociationConfig, backend: BackendConfig) -> Associator:
        """The associator that matches ``backend``'s measurement model: spikes predicted on
        the trunk's surface exactly when the back-end lengthens them to the centre (the graph
        back-ends and, since 44586c4, the EKF; FastSLAM takes spikes as they are)."""
        lengthens = ("isam2", "batch", "ekf")
        surface = backend.graph.spike_surface_correction and backend.name in lengthens
        return cls(
            config,
            backend.noise,
            spike_surface=surface,
            spike_radius_prior=backend.graph.spike_radius_prior,
        )

    @property
    def spike_surface(self) -> bool:
        """Whether spikes are predicted on the trunk's surface (see ``__init__``)."""
        return self._radii is not None

    def __init__(
        self,
        config: AssociationConfig,
        noise: NoiseConfig,
        *,
        spike_surface: bool = False,
        follow_corrections: bool | None = None,
        spike_radius_prior: float = 0.0,
    ) -> None:
        """``spike_surface``: predict a spike on the trunk's surface (``_surface``); it
        belongs with a back-end that lengthens spikes to the centre
        (``GraphConfig.spike_surface_correction``): against landmarks fused from uncorrected
        spikes and centres it is as far off as the centre prediction.

        ``spike_radius_prior``: the radius of a landmark with too few cylinder sightings
        (``GraphConfig.spike_radius_prior``, the back-end's).

        ``follow_corrections``: tentatives move with the back-end's corrections of the
        pose, mapped landmarks' gates include their size, and a constellation pairing may
        put two tentatives of one object on one landmark (``_follow_correction``); None
        takes ``config.follow_corrections`` (on by default): on park 600 s it mends the
        revisits (seed 0 with the spike settings ATE 0.977 -> 0.128 m, recall 0.846 ->
        0.968), but Victoria Park's first 300 s go from 1.08 to 4.5 m, so its config turns
        it off (docs/backends_graph.md)."""
        if config.confirm_after < 1 or config.prune_after < 1:
            raise MappingError("confirm_after and prune_after must be >= 1")
        if not config.line_contest_scale >= 0.0:
            raise MappingError(f"line_contest_scale must be >= 0, got {config.line_contest_scale}")
        self.config = config
        self.noise = noise
        self._gate2 = chi2_quantile(config.gate_probability, 2)
        #: the loose gate of walls (``line_contest_scale``)
        self._contest2 = self._gate2 * config.line_contest_scale**2
        #: used for observation rows that come without a covariance (all zero)
        self._point_cov = np.diag([noise.range_sigma**2, noise.bearing_sigma**2])
        self._line_cov = np.diag([noise.line_rho_sigma**2, noise.line_alpha_sigma**2])
        self._next_id = 0
        self._scan = -1
        self._tentative: dict[int, _Tentative] = {}
        #: confirmed id -> (kind, state, covariance) at confirmation, a fallback for a
        #: back-end whose belief does not hold the landmark yet
        self._confirmed: dict[int, tuple[int, FloatArray, FloatArray]] = {}
        #: confirmed id -> (pose, pose covariance) of the belief when it was last sighted:
        #: the model of the pose-landmark cross-covariance for back-ends without one
        self._last_seen: dict[int, tuple[FloatArray, FloatArray]] = {}
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "scans",
                "observations",
                "associated",
                "tentative_created",
                "tentative_matched",
                "confirmed",
                "pruned",
                "gated_dropped",
                "jcbb_sets",
                "jcbb_nodes",
                "unexplained",
                "ambiguous",
                "constellation_matches",
                "constellation_ambiguous",
                "constellation_implausible",
                "merged",
                "released_held",
            ),
            0,
        )
        self._last_point_labels = np.zeros(0, np.int64)
        self._last_line_labels = np.zeros(0, np.int64)
        self._scan_pose = np.zeros(3)
        self._scan_pose_cov = np.zeros((3, 3))
        #: the belief pose and the dead-reckoning chain's pose at the previous scan: what
        #: the back-end corrected since (see ``_follow_correction``)
        self._follow = (
            config.follow_corrections if follow_corrections is None else follow_corrections
        )
        self._prev_pose: FloatArray | None = None
        self._prev_dr = np.zeros(3)
        #: second moment of those corrections (x, y, theta), a running mean over the
        #: scans that had one: the belief's pose between two corrections is off the
        #: back-end's current landmarks by about as much
        self._correction_cov = np.zeros((3, 3))
        #: covariance of the odometry since the previous scan (world frame)
        self._moved_cov = np.zeros((3, 3))
        #: the confirmations of the last ``prune_after`` scans (id -> scan, in scan order):
        #: the fallback above is for these only
        self._recent_confirmed: dict[int, int] = {}
        #: tentative id -> the mapped landmark a constellation match found it to be
        self._absorbed: dict[int, int] = {}
        #: mapped id -> the buffered sightings ``(tentative id, pose index, row)`` of the
        #: tentatives a constellation match took for it, held until a regular association
        #: finds that landmark again (``_release_held``)
        self._held: dict[int, list[tuple[int, int, tuple[object, ...]]]] = {}
        #: tentative id -> the mapped landmark its buffered sightings went to (it
        #: coincided with it, ``_coinciding``, or its held rows were released)
        self._merged: dict[int, int] = {}
        #: this scan's belief and its candidates per family (``_scan_candidates``), and
        #: the tentatives given to mapped landmarks in this scan
        self._belief: Belief | None = None
        self._scan_cands: dict[int, tuple[IntArray, FloatArray, FloatArray, FloatArray]] = {}
        self._merged_now: dict[int, int] = {}
        # dead reckoning of the odometry handed to add_motion(): pose, covariance, and the
        # Jacobian of the pose w.r.t. a constant heading bias per metre
        self._motion = False
        self._steps = 0
        self._dr = np.zeros(3)
        self._dr_cov = np.zeros((3, 3))
        self._dr_jb = np.zeros(3)
        #: where each landmark was last sighted (relative model; only with add_motion)
        self._anchors = _Anchors()
        #: trunk radii per point landmark (confirmed or tentative) from its cylinder
        #: sightings: a spike is the trunk's surface, predicted that much short of the
        #: centre the landmark stands for (the graph back-ends lengthen it as much)
        self._radii: SurfaceRadii | None = (
            SurfaceRadii(spike_radius_prior) if spike_surface else None
        )

    # --- public -------------------------------------------------------------------------

    def stats(self) -> dict[str, int]:
        """Counts since construction (scans, observations, associations, tentative
        landmarks created / confirmed / pruned, JCBB sets and nodes, ...)."""
        out = dict(self._counts)
        out["tentative_active"] = len(self._tentative)
        out["landmarks_confirmed"] = len(self._confirmed)
        out["next_id"] = self._next_id
        return out

    @property
    def last_point_labels(self) -> IntArray:
        """Per point row of the last scan: the landmark id it went to (confirmed or
        tentative), or -1 when it was dropped as ambiguous."""
        return self._last_point_labels.copy()

    @property
    def last_line_labels(self) -> IntArray:
        return self._last_line_labels.copy()

    def is_confirmed(self, landmark_id: int) -> bool:
        return landmark_id in self._confirmed

    def final_id(self, label: int) -> int:
        """The landmark id a label's rows were given to the back-end as: the label when it
        was confirmed, the mapped landmark a tentative's rows went to (it coincided with
        it, or a constellation match took it for it and that landmark was found again),
        else -1 (pruned, still tentative, or held after a constellation match)."""
        if label in self._confirmed:
            return label
        return self._merged.get(label, -1)

    def add_motion(self, increment: FloatArray, covariance: FloatArray) -> None:
        """The odometry from the previous keyframe to the next one (``a_from_b`` and its
        3x3 covariance), before that keyframe's :meth:`associate`.

        With it, gates against a graph belief (marginals only) use the uncertainty of the
        robot *relative to where each landmark was last seen*: the odometry noise since then
        plus a constant heading bias (``odom_heading_bias_sigma``, the wheel-scale error a
        random walk does not model). That is what matters for re-observing it, and it stays
        small while the absolute marginals grow to metres; the marginals are used where
        they are tighter (a landmark not seen for long whose pose others pinned down).
        """
        u = np.asarray(increment, np.float64).reshape(3)
        q = np.asarray(covariance, np.float64).reshape(3, 3)
        c, s = math.cos(self._dr[2]), math.sin(self._dr[2])
        f = np.eye(3)
        f[0, 2], f[1, 2] = -s * u[0] - c * u[1], c * u[0] - s * u[1]
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._dr_cov = f @ self._dr_cov @ f.T + g @ q @ g.T
        self._moved_cov = f @ self._moved_cov @ f.T + g @ q @ g.T
        self._dr_jb = f @ self._dr_jb + g @ np.array([0.0, 0.0, math.hypot(u[0], u[1])])
        self._dr = np.array(
            [
                self._dr[0] + c * u[0] - s * u[1],
                self._dr[1] + s * u[0] + c * u[1],
                float(wrap_angle(self._dr[2] + u[2])),
            ]
        )
        self._steps += 1
        self._motion = True

    def associate(
        self, belief: Belief, pose_index: int, observations: ScanObservations
    ) -> Sightings:
        """Associate one scan taken at keyframe ``pose_index`` against ``belief``."""
        self._scan += 1
        self._counts["scans"] += 1
        pose = np.asarray(belief.pose, np.float64)
        pose_cov = np.asarray(belief.pose_covariance, np.float64)
        self._scan_pose, self._scan_pose_cov = pose, pose_cov
        self._belief, self._scan_cands, self._merged_now = belief, {}, {}
        self._follow_correction(pose)
        pts, lns = observations.points, observations.lines
        self._counts["observations"] += len(pts) + len(lns)
        out_pose: dict[int, list[int]] = {_POINT: [], _LINE: []}
        out_ids: dict[int, list[int]] = {_POINT: [], _LINE: []}
        out_rows: dict[int, list[tuple[object, ...]]] = {_POINT: [], _LINE: []}

        point_labels = np.full(len(pts), -1, np.int64)
        line_labels = np.full(len(lns), -1, np.int64)
        groups: list[tuple[int, IntArray]] = []
        if len(pts):
            groups.append((_POINT, np.arange(len(pts))))
        if len(lns):
            groups.append((_LINE, np.arange(len(lns))))
        for family, sel in groups:
            if family == _POINT:
                z = np.stack([pts.range[sel], pts.bearing[sel]], axis=1)
                r_cov = self._with_default(pts.covariance[sel], self._point_cov)
                rows: list[tuple[object, ...]] = [
                    (
                        int(pts.kind[i]),
                        pts.range[i],
                        pts.bearing[i],
                        pts.radius[i],
                        pts.covariance[i],
                    )
                    for i in sel
                ]
            else:
                z = np.stack([lns.rho[sel], lns.alpha[sel]], axis=1)
                r_cov = self._with_default(lns.covariance[sel], self._line_cov)
                rows = [
                    (lns.rho[i], lns.alpha[i], lns.endpoints[i], lns.covariance[i]) for i in sel
                ]
            kinds = (
                pts.kind[sel].astype(np.int64)
                if family == _POINT
                else np.full(sel.size, int(LandmarkKind.LINE), np.int64)
            )
            # segments of one wall in one scan (cut by a door or an occluder) are sightings
            # of one Hesse line: associate them together, by their best-measured member
            if family == _LINE:
                cluster = self._same_line_clusters(z, r_cov)
                # each cluster's rows in increasing order, and its first row of the least
                # covariance determinant (the dets of the stack, the same as one by one)
                in_cluster: list[list[int]] = [[] for _ in range(int(cluster.max()) + 1)]
                for i, c in enumerate(cluster.tolist()):
                    in_cluster[c].append(i)
                dets: list[float] = np.linalg.det(r_cov).tolist()
                reps = np.array([min(g, key=lambda i: dets[i]) for g in in_cluster], np.int64)
                members = [[rows[i] for i in g] for g in in_cluster]
            else:  # every point row is its own cluster
                cluster = reps = np.arange(sel.size, dtype=np.int64)
                members = [[row] for row in rows]
            labels = self._associate_family(
                family, kinds[reps], pose, pose_cov, belief, pose_index, z[reps], r_cov[reps],
                members, out_pose, out_ids, out_rows,
            )  # fmt: skip
            (point_labels if family == _POINT else line_labels)[sel] = labels[cluster]
        waiting = dict(self._tentative)
        released = self._match_constellation(belief, out_pose, out_ids, out_rows)
        self._hold_absorbed(waiting, released)
        self._settle(out_pose, out_ids, out_rows)
        for tid, lid in (released | self._merged_now).items():
            point_labels[point_labels == tid] = lid
            line_labels[line_labels == tid] = lid
        if self._radii is not None and len(pts):
            self._radii.record(point_labels, pts.kind, pts.radius)
        self._last_point_labels = point_labels
        self._last_line_labels = line_labels
        return self._sightings(out_pose, out_ids, out_rows)

    # --- internals ----------------------------------------------------------------------

    def _follow_correction(self, pose: FloatArray) -> None:
        """Move the tentative landmarks with the back-end's correction of the pose.

        A tentative landmark is the associator's own, in the frame of the poses it was
        seen from. The belief's pose is the back-end's newest estimate carried forward by
        the odometry, and the back-end corrects it in jumps (iSAM2 hands its estimate back
        every ``relinearize_skip`` updates: park 600 s seed 0, 27 jumps over 0.1 m, up to
        0.6 m and 3 degrees). After such a jump a tentative seen a keyframe earlier is as
        far off in the new frame, and its tight relative gate turned its next sighting
        into a second tentative of the same tree (0.19 m away), which blocked the
        constellation match of a revisit. The correction is the belief pose against the
        previous one carried forward by the odometry since; it moves the recent poses
        (and so the tentatives seen from them) rigidly with the newest one."""
        if not self._follow:
            return
        prev, self._prev_pose = self._prev_pose, pose.copy()
        prev_dr, self._prev_dr = self._prev_dr, self._dr.copy()
        moved_cov, self._moved_cov = self._moved_cov, np.zeros((3, 3))
        # without the odometry (add_motion) every move of the robot would look like one
        if prev is None or not self._motion:
            return
        # (single poses in scalar math: the batch functions' formulas, bit for bit)
        moved = _compose(_invert(prev_dr.tolist()), self._dr.tolist())
        predicted = np.array(_compose(prev.tolist(), moved))
        jump = pose - predicted
        jump[2] = wrap(float(jump[2]))
        # the back-end carries its pose forward with its own odometry model (its bias
        # estimates): a difference within the odometry's noise is that, not a correction
        try:
            d2 = float(jump @ np.linalg.solve(moved_cov, jump))
        except np.linalg.LinAlgError:
            d2 = math.inf
        if d2 < chi2_quantile(self.config.gate_probability, 3):
            return
        if np.any(jump != 0.0):
            self._correction_cov += _CORRECTION_WEIGHT * (
                np.outer(jump, jump) - self._correction_cov
            )
        if not self._tentative:
            return
        fix = np.array(_compose(pose.tolist(), _invert(predicted.tolist())))
        if abs(fix[0]) + abs(fix[1]) + abs(fix[2]) < 1e-9:
            return
        c, s = math.cos(fix[2]), math.sin(fix[2])
        rot = np.array([[c, -s], [s, c]])
        for t in self._tentative.values():
            if _family_of(t.kind) == _POINT:
                t.state = rot @ t.state + fix[:2]
                t.cov = rot @ t.cov @ rot.T
            else:
                alpha = float(wrap_angle(t.state[1] + fix[2]))
                rho = float(t.state[0] + fix[0] * math.cos(alpha) + fix[1] * math.sin(alpha))
                t.state = np.array(
                    [abs(rho), float(wrap_angle(alpha + (math.pi if rho < 0 else 0.0)))]
                )

    @staticmethod
    def _with_default(cov: FloatArray, default: FloatArray) -> FloatArray:
        """Rows whose covariance the front-end left all zero get the configured noise."""
        missing = ~np.any(cov != 0.0, axis=(1, 2))
        if not missing.any():
            return cov
        out = np.array(cov, dtype=np.float64)
        out[missing] = default
        return out

    def _same_line_clusters(self, z: FloatArray, r_cov: FloatArray) -> IntArray:
        """Cluster index per line row: rows whose Hesse parameters agree within the gate
        (``d^2`` of their difference under ``R_i + R_j``) are one line, transitively."""
        m = z.shape[0]
        parent = list(range(m))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        if m > 1:
            nu = z[:, None, :] - z[None, :, :]
            nu[..., 1] = wrap_angle(nu[..., 1])
            # the same line with the opposite normal (rho near zero)
            flip = z[:, None, :] + z[None, :, :] * np.array([1.0, 0.0])
            flip[..., 1] = wrap_angle(nu[..., 1] + math.pi)
            s = r_cov[:, None] + r_cov[None, :]
            d2 = np.minimum(_mahalanobis2(nu, s), _mahalanobis2(flip, s))
            for i, j in np.argwhere(np.triu(d2 < self._gate2, 1)).tolist():
                parent[root(i)] = root(j)
        roots = [root(i) for i in range(m)]
        # the index of each root among the sorted distinct roots (np.unique's inverse)
        rank = {r: k for k, r in enumerate(sorted(set(roots)))}
        return np.array([rank[r] for r in roots], np.int64)

    def _candidates(
        self, family: int, belief: Belief
    ) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
        lm = belief.landmarks
        kinds = _FAMILY_KINDS[family]
        if len(lm):
            kind = np.asarray(lm.kind)
            inside = kind == kinds[0]
            for other in kinds[1:]:  # (np.isin costs more than this for two kinds)
                inside |= kind == other
            sel = np.flatnonzero(inside)
        else:
            sel = np.zeros(0, np.int64)
        ids = np.asarray(lm.ids, np.int64)[sel]
        state = np.asarray(lm.state, np.float64)[sel].reshape(-1, 2)
        cov = np.asarray(lm.covariance, np.float64)[sel].reshape(-1, 2, 2)
        cross: FloatArray
        if belief.cross_covariance is not None:
            cross = np.asarray(belief.cross_covariance, np.float64)[sel].reshape(-1, 3, 2)
        elif self._motion:
            cross = np.zeros((ids.size, 3, 2))  # the relative model replaces it
        else:
            cross = self._modelled_cross(family, ids, state)
        # landmarks confirmed so recently that the back-end may not hold them yet; older
        # ones missing from the belief are left out on purpose (a belief may hold only the
        # landmarks near the robot)
        recent = self._scan - self.config.prune_after
        # confirmations arrive in scan order: drop the old ones from the front, so the
        # cost is that of the recent confirmations, not of the whole map
        while self._recent_confirmed:
            first = next(iter(self._recent_confirmed))
            if self._recent_confirmed[first] >= recent:
                break
            del self._recent_confirmed[first]
        known = set(ids.tolist()) if self._recent_confirmed else set()
        extra = [
            i for i in self._recent_confirmed if self._confirmed[i][0] in kinds and i not in known
        ]
        if extra:
            ids = np.concatenate([ids, np.asarray(extra, np.int64)])
            state = np.concatenate([state, np.stack([self._confirmed[i][1] for i in extra])])
            cov = np.concatenate([cov, np.stack([self._confirmed[i][2] for i in extra])])
            cross = np.concatenate([cross, np.zeros((len(extra), 3, 2))])
        return ids, state, cov, cross

    def _anchor_now(self, w: FloatArray) -> int:
        return self._anchors.add(self._steps, self._dr, self._dr_cov, self._dr_jb, w)

    def _relative(
        self, anchors: IntArray, heading: float
    ) -> tuple[np.ndarray, FloatArray, FloatArray, IntArray, FloatArray]:
        """Per candidate (its anchor in ``_anchors``, -1: none): whether it has an anchor,
        the random-walk covariance ``(C, 3, 3)`` and the bias Jacobian ``(C, 3)`` of the
        current pose error given the pose of the last sighting, that sighting's chain
        step, and the landmark's relative covariance.

        The chain is linear in its errors: ``e_now = Phi e_0 + r`` with ``Phi`` the SE(2)
        error transport from the anchor to now, so ``Cov(r) = C_now - Phi C_0 Phi^T`` and
        the bias Jacobian of ``r`` is ``J_now - Phi J_0``. Both are rotated from the chain's
        frame into the belief's (headings differ by the corrections the back-end made).
        """
        anchors = np.asarray(anchors, np.int64).reshape(-1)
        n = anchors.size
        has = anchors >= 0
        q_rw = np.zeros((n, 3, 3))
        jb = np.zeros((n, 3))
        step = np.full(n, -1, np.int64)
        w = np.zeros((n, 2, 2))
        idx = np.flatnonzero(has)
        if idx.size == 0:
            return has, q_rw, jb, step, w
        got = anchors[idx]
        rows = self._anchors.rows[got]
        s_dr, s_cov, s_jb, s_w = _ANCHOR_SLICES
        # contiguous copies, laid out as stacks of the fields were: the products below
        # then take the same code paths (bit-identical results)
        d0 = np.ascontiguousarray(rows[:, s_dr])
        c0 = np.ascontiguousarray(rows[:, s_cov]).reshape(-1, 3, 3)
        j0 = np.ascontiguousarray(rows[:, s_jb])
        phi = np.empty((idx.size, 3, 3))
        phi[:] = _EYE3
        phi[:, 0, 2] = -(self._dr[1] - d0[:, 1])
        phi[:, 1, 2] = self._dr[0] - d0[:, 0]
        q = self._dr_cov[None] - phi @ c0 @ phi.transpose(0, 2, 1)
        j = self._dr_jb[None] - np.einsum("nij,nj->ni", phi, j0)
        delta = heading - float(self._dr[2])
        c, s = math.cos(delta), math.sin(delta)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q = rot @ q @ rot.T
        q_rw[idx] = 0.5 * (q + q.transpose(0, 2, 1))
        jb[idx] = j @ rot.T
        step[idx] = self._anchors.steps[got]
        w[idx] = rows[:, s_w].reshape(-1, 2, 2)
        return has, q_rw, jb, step, w

    def _modelled_cross(self, family: int, ids: IntArray, state: FloatArray) -> FloatArray:
        """``(C, 3, 2)`` pose-landmark cross-covariance for a belief that has none (the
        graph back-ends give marginals only).

        A landmark's error is mostly the error of the pose it was last seen from, mapped
        through the inverse model: ``e_l = G e_0 + w``. The current pose error is that same
        ``e_0`` plus the drift since, independent of it. So ``Cov(x, l) = P_0 G^T`` with
        ``P_0`` the pose covariance at the last sighting. Without this term the innovation
        covariance adds two large marginals that are in fact strongly correlated, the gates
        grow to metres after some drift, and nearby landmarks become indistinguishable.
        Landmarks without a recorded sighting get zero (see ``_problem`` for the guard).
        """
        cross = np.zeros((ids.size, 3, 2))
        for k, lid in enumerate(ids.tolist()):
            seen = self._last_seen.get(lid)
            if seen is None:
                continue
            pose0, cov0 = seen
            g = np.zeros((2, 3))
            if family == _POINT:
                g[0, 0] = g[1, 1] = 1.0
                g[0, 2] = -(state[k, 1] - pose0[1])
                g[1, 2] = state[k, 0] - pose0[0]
            else:
                c, s = math.cos(state[k, 1]), math.sin(state[k, 1])
                g[0] = [c, s, -pose0[0] * s + pose0[1] * c]
                g[1, 2] = 1.0
            cross[k] = cov0 @ g.T
        return cross

    def _problem(
        self,
        family: int,
        pose: FloatArray,
        pose_cov: FloatArray,
        z: FloatArray,
        r_cov: FloatArray,
        state: FloatArray,
        lm_cov: FloatArray,
        cross: FloatArray,
        rel: tuple[np.ndarray, FloatArray, FloatArray, IntArray, FloatArray] | None = None,
        range_offset: FloatArray | None = None,
    ) -> _Problem:
        """``range_offset`` ``(M, C)``: added to the predicted-minus-measured range of
        each pair (a spike's surface short of the candidate's centre, see ``_surface``)."""
        predict = predict_points if family == _POINT else predict_lines
        z_hat, h_pose, h_lm = predict(pose, state)
        hp_t = h_pose.transpose(0, 2, 1)
        hl_t = h_lm.transpose(0, 2, 1)
        marginal = h_pose @ pose_cov @ hp_t + h_lm @ lm_cov @ hl_t
        hxl = h_pose @ cross @ hl_t
        s_c = marginal + hxl + hxl.transpose(0, 2, 1)
        # a cross-covariance inconsistent with the marginals (a modelled one after the
        # marginals shrank, e.g. at a loop closure) is no joint covariance and makes S too
        # small or indefinite: scale it down until the joint pose-landmark matrix is PSD
        scale = np.ones(cross.shape[0])
        cross0 = cross
        for f in (0.5, 0.25, 0.0):
            bad = ~_positive_definite(s_c) | ~_joint_psd(pose_cov, cross, lm_cov)
            if not bad.any():
                break
            scale[bad] = f
            cross = cross0 * scale[:, None, None]
            hxl = h_pose @ cross @ hl_t
            s_c = marginal + hxl + hxl.transpose(0, 2, 1)
        use_rel = q_rw = jb = step = None
        if rel is not None:
            has, q_rw, jb, step, w = rel
            b2 = self.noise.odom_heading_bias_sigma**2
            q = q_rw + b2 * jb[:, :, None] * jb[:, None, :]
            s_r = h_pose @ q @ hp_t + h_lm @ w @ hl_t
            # both are upper bounds of the true innovation covariance: take the tighter
            use_rel = has & (_det2(s_r) < _det2(s_c))
            s_c = np.where(use_rel[:, None, None], s_r, s_c)
        s = s_c[None, :, :, :] + r_cov[:, None, :, :]
        nu = _innovations(z, z_hat)
        if range_offset is not None:
            nu[..., 0] += range_offset
        d2 = _mahalanobis2(nu, s)
        return _Problem(
            z, r_cov, nu, h_pose, h_lm, lm_cov, cross, pose_cov, state, d2, s, use_rel, q_rw, jb,
            step,
        )  # fmt: skip

    def _associate_family(
        self,
        family: int,
        kinds: IntArray,
        pose: FloatArray,
        pose_cov: FloatArray,
        belief: Belief,
        pose_index: int,
        z: FloatArray,
        r_cov: FloatArray,
        rows: list[list[tuple[object, ...]]],
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> IntArray:
        m = z.shape[0]
        labels = np.full(m, -1, np.int64)
        gated = np.zeros(m, bool)
        contested = np.zeros(m, bool)
        to_world = points_to_world if family == _POINT else lines_to_world
        # relative model: a graph belief (no cross-covariance) and the odometry known
        relative = self._motion and belief.cross_covariance is None
        # each sighting's own world covariance (no pose error): the landmark relative to
        # the pose it is seen from
        w_rel = to_world(pose, np.zeros((3, 3)), z, r_cov)[1]
        # 1. confirmed landmarks: NN, JCBB on ambiguous sets
        ids, state, lm_cov, cross = self._scan_candidates(family)
        if ids.size:
            rel = self._relative(self._anchors.of(ids), float(pose[2])) if relative else None
            if rel is not None:
                # the back-end's landmarks are current, the pose is carried forward from
                # its last correction: they disagree by about a correction's size
                rel = (rel[0], rel[1] + self._correction_cov, *rel[2:])
            prob = self._problem(
                family, pose, pose_cov, z, r_cov, state, lm_cov, cross, rel,
                self._surface(family, kinds, ids),
            )  # fmt: skip
            compatible = prob.d2 < self._gate2
            lam = self.config.new_point_density
            dens: FloatArray | None = None
            if family == _POINT and lam > 0.0:
                # a landmark explains a sighting only where its innovation density (in
                # world x, y: the range-bearing density over the predicted range, where S
                # was linearised) beats that of a landmark not mapped yet; a wide gate
                # alone is no evidence
                r_pred = np.maximum(z[:, None, 0] - prob.nu[..., 0], 1e-3)
                dens = np.exp(-0.5 * prob.d2) / (
                    2.0 * math.pi * np.sqrt(np.maximum(_det2(prob.s), 1e-300)) * r_pred
                )
                explained = compatible & (dens >= lam)
                contested = np.asarray(compatible.any(axis=1) & ~explained.any(axis=1))
                self._counts["unexplained"] += int(contested.sum())
                compatible = explained
            elif family == _LINE and self._contest2 > self._gate2:
                # a wall just outside a mapped one's gate: most likely that wall from a
                # pose the back-end has not corrected yet (the belief's pose is carried
                # forward from its last estimate): its tentative waits (``_coinciding``)
                near = np.asarray(prob.d2 < self._contest2)
                contested = np.asarray(near.any(axis=1) & ~compatible.any(axis=1))
            assignment, ambiguous = self._assign(prob, compatible, dens)
            contested |= ambiguous
            gated |= compatible.any(axis=1) & ~ambiguous
            for i in np.flatnonzero(assignment >= 0):
                lid = int(ids[assignment[i]])
                labels[i] = lid
                for row in rows[i]:
                    out_pose[family].append(pose_index)
                    out_ids[family].append(lid)
                    out_rows[family].append(row)
                self._last_seen[lid] = (pose.copy(), pose_cov.copy())
                # (recorded before any motion too: the chain starts at the first keyframe)
                self._anchors.set_of(lid, self._anchor_now(w_rel[i]))
                self._counts["associated"] += len(rows[i])
                if lid in self._held:
                    self._release_held(lid, family, out_pose, out_ids, out_rows)
        # 2. tentative landmarks of this family: gated unique NN
        free = np.flatnonzero(labels < 0)
        tent = [t for t in self._tentative.values() if _family_of(t.kind) == family]
        if free.size and tent:
            # a tentative is the associator's own: no back-end holds its correlation with
            # the pose, so its world covariance and the pose marginal count the shared
            # pose error twice. The relative model (when the odometry is known) gates it
            # against the sighting's own noise and the drift since its last sighting, for
            # a filter belief too: EKF park 600 s seed 4, 3.3 m pose sigma, a tentative of
            # one tree took the sightings of another 7.7 m away and no constellation fitted
            rel_t = (
                self._relative(np.array([t.anchor for t in tent], np.int64), float(pose[2]))
                if self._motion
                else None
            )
            t_state = np.stack([t.state for t in tent])
            t_cov = np.stack([t.cov for t in tent])
            t_off = self._surface(family, kinds[free], np.array([t.id for t in tent], np.int64))
            prob = self._problem(
                family,
                pose,
                pose_cov,
                z[free],
                r_cov[free],
                t_state,
                t_cov,
                np.zeros((len(tent), 3, 2)),
                rel_t,
                t_off,
            )
            compatible = prob.d2 < self._gate2
            gated[free] |= compatible.any(axis=1)
            taken: set[int] = set()
            pairs = np.argwhere(compatible)
            order = np.argsort(prob.d2[compatible], kind="stable")
            used_obs: set[int] = set()
            matches: list[tuple[int, int]] = []
            for a_raw, b_raw in pairs[order].tolist():
                a, b = int(a_raw), int(b_raw)
                if a in used_obs or b in taken:
                    continue
                used_obs.add(a)
                taken.add(b)
                matches.append((a, b))
            if matches:
                # the sightings in the world, all at once (row for row the same numbers)
                m_obs = free[[a for a, _ in matches]]
                z_m = z[m_obs]
                if t_off is not None:  # the spikes' ranges to the centres
                    z_m[:, 0] += t_off[tuple(np.array(matches).T)]
                world = to_world(pose, pose_cov, z_m, r_cov[m_obs])
            for k, (a, b) in enumerate(matches):
                obs_i = int(free[a])
                labels[obs_i] = tent[b].id
                self._update_tentative(family, tent[b], world[0][k], world[1][k], w_rel[obs_i])
                tent[b].rows.extend((pose_index, r) for r in rows[obs_i])
                self._counts["tentative_matched"] += 1
                if self._ripe(tent[b]):
                    self._confirm(tent[b], family, out_pose, out_ids, out_rows)
        # 3. what is left and outside every gate starts a tentative landmark
        left = np.flatnonzero(labels < 0)
        new = left[~gated[left]]
        if new.size:  # their world points, all at once (row for row the same numbers)
            w_new, w_new_cov = to_world(pose, pose_cov, z[new], r_cov[new])
        k = 0
        for i in left:
            if gated[i]:
                self._counts["gated_dropped"] += 1
                continue
            t = _Tentative(
                self._next_id,
                int(kinds[i]),
                w_new[k].copy(),
                w_new_cov[k].copy(),
                self._scan,
                last_scan=self._scan,
            )
            k += 1
            t.rel_cov = w_rel[i].copy()
            t.anchor = self._anchor_now(t.rel_cov)
            t.contested = bool(contested[i])
            t.rows.extend((pose_index, r) for r in rows[i])
            self._next_id += 1
            self._counts["tentative_created"] += 1
            labels[i] = t.id
            self._tentative[t.id] = t
            if self._ripe(t):
                self._confirm(t, family, out_pose, out_ids, out_rows)
        return labels

    def _surface(self, family: int, kinds: IntArray, ids: IntArray) -> FloatArray | None:
        """``(M, C)`` range offsets of point observations of ``kinds`` against candidates
        ``ids``: a spike is the nearest surface of a trunk, short of its centre (the
        landmark) by the radius its cylinder sightings measured (``SurfaceRadii``; the
        back-end's prior radius while it has too few); cylinders measure the centre.
        ``None`` for lines or no spikes.

        Without it a spike of a 0.27 m trunk (Victoria Park's median) is 5 sigma off the
        centre's prediction in range, and is taken for a new landmark."""
        if family != _POINT or self._radii is None:
            return None
        spike = np.asarray(kinds) == _SPIKE
        if not spike.any() or ids.size == 0:
            return None
        rad = self._radii.radii(ids)
        if not rad.any():
            return None
        return np.where(spike[:, None], rad[None, :], 0.0)

    def _ripe(self, t: _Tentative) -> bool:
        """Seen often enough to confirm, and (contested) not waiting for the map match."""
        if t.count < self.config.confirm_after:
            return False
        return not t.contested or self._scan - t.created >= self.config.contested_wait

    def _update_tentative(
        self,
        family: int,
        t: _Tentative,
        w: FloatArray,
        w_cov: FloatArray,
        w_rel: FloatArray,
    ) -> None:
        """Fuse a sighting into a tentative: ``w`` and ``w_cov`` are the sighting in the
        world and its covariance (``points_to_world`` / ``lines_to_world`` of its row),
        ``w_rel`` its covariance without the pose error."""
        d = w - t.state
        if family == _LINE:
            d[1] = float(wrap_angle(d[1]))
        gain = t.cov @ np.linalg.inv(t.cov + w_cov)
        t.cov = (np.eye(2) - gain) @ t.cov
        if t.rel_cov is not None:
            rel_gain = t.rel_cov @ np.linalg.inv(t.rel_cov + w_rel)
            t.rel_cov = (np.eye(2) - rel_gain) @ t.rel_cov
            t.anchor = self._anchor_now(t.rel_cov)
            if self._motion:
                # sightings a few keyframes apart share almost all of their pose error:
                # weigh them by their own noise, not by the (common) pose marginal
                gain = rel_gain
        t.state = t.state + gain @ d
        if family == _LINE:
            t.state[1] = float(wrap_angle(t.state[1]))
        t.count += 1
        t.last_scan = self._scan

    def _scan_candidates(self, family: int) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
        """``_candidates`` of this scan's belief (computed once per family and scan)."""
        got = self._scan_cands.get(family)
        if got is None:
            assert self._belief is not None
            got = self._candidates(family, self._belief)
            self._scan_cands[family] = got
        return got

    def _coinciding(self, t: _Tentative) -> int | None:
        """The mapped landmark of the tentative's family that the tentative coincides
        with, if exactly one object does: their difference inside the gate of their
        joint covariance and, for points, as likely as a landmark not mapped yet (the
        sightings' ``new_point_density`` test). Mapped landmarks within ``DUPLICATE_M``
        of each other count as one object (the nearest is taken).

        A tentative like that is the landmark seen from a pose that was off when its
        sightings missed the landmark's gate: iSAM2 hands its estimate back every
        ``relinearize_skip`` updates, and in between the belief's pose is carried forward
        by the odometry while its covariance already holds the sightings since (office
        600 s seed 3: a heading 0.05 rad off with a marginal of 0.01 rad mapped three
        walls twice). After the back-end's correction (``_follow_correction``) the
        tentative lies on the landmark."""
        family = _family_of(t.kind)
        ids, state, lm_cov, _ = self._scan_candidates(family)
        if ids.size == 0:
            return None
        # the tentative relative to the robot (its fused sightings' own noise) and the
        # pose error they all share, taken as the current pose's: the fused world
        # covariance ``t.cov`` counts that shared error as if it averaged out
        x, y, _ = self._scan_pose
        g = np.zeros((2, 3))
        if family == _LINE:
            c, sn = math.cos(t.state[1]), math.sin(t.state[1])
            g[0] = [c, sn, -x * sn + y * c]
            g[1, 2] = 1.0
        else:
            g[0, 0] = g[1, 1] = 1.0
            g[0, 2], g[1, 2] = -(t.state[1] - y), t.state[0] - x
        rel = t.rel_cov if t.rel_cov is not None else t.cov
        s = (rel + g @ self._scan_pose_cov @ g.T)[None] + lm_cov
        nu = t.state[None] - state
        if family == _LINE:
            nu[:, 1] = wrap_angle(nu[:, 1])
            # the same line with the opposite normal (rho near zero)
            flip = np.stack([t.state[0] + state[:, 0], wrap_angle(nu[:, 1] + math.pi)], 1)
            d2 = np.minimum(_mahalanobis2(nu, s), _mahalanobis2(flip, s))
        else:
            d2 = _mahalanobis2(nu, s)
        ok = d2 < self._gate2
        lam = self.config.new_point_density
        if family == _POINT and lam > 0.0:
            dens = np.exp(-0.5 * d2) / (2.0 * math.pi * np.sqrt(np.maximum(_det2(s), 1e-300)))
            ok &= dens >= lam
        if not ok.any():
            return None
        best = int(np.flatnonzero(ok)[np.argmin(d2[ok])])
        if family == _POINT:
            rival = ok & (np.linalg.norm(state - state[best], axis=1) > DUPLICATE_M)
        else:
            # another wall it coincides with, not the same line as the best (within its gate)
            nu_b = state - state[best]
            nu_b[:, 1] = wrap_angle(nu_b[:, 1])
            rival = ok & (_mahalanobis2(nu_b, lm_cov + lm_cov[best]) >= self._gate2)
        return None if rival.any() else int(ids[best])

    def _give(
        self,
        tid: int,
        lid: int,
        family: int,
        rows: list[tuple[int, tuple[object, ...]]],
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> None:
        """Hand a tentative's buffered ``rows`` to the back-end as sightings of mapped
        landmark ``lid``: the tentative's label stands for ``lid`` from now on."""
        for pose_index, row in rows:
            out_pose[family].append(pose_index)
            out_ids[family].append(lid)
            out_rows[family].append(row)
        self._counts["associated"] += len(rows)
        self._merged[tid] = self._merged_now[tid] = lid
        if self._radii is not None:
            self._radii.merge(tid, lid)

    def _hold_absorbed(self, waiting: dict[int, _Tentative], released: dict[int, int]) -> None:
        """Keep the buffered rows of the tentatives a constellation match just took for
        mapped landmarks (``_absorbed``), less the one sighting it released: they are
        sightings of those landmarks from the poses before the match, given to the
        back-end once the landmark is associated again (``_release_held``), when the
        pose has followed the match. Handing them over with the match was a jump of
        metres through many factors that iSAM2's Gauss-Newton step can fail on."""
        for tid, t in waiting.items():
            lid = self._absorbed.get(tid)
            if lid is None or tid in self._tentative:
                continue
            rows = list(t.rows)
            if tid in released:  # its sighting of the newest keyframe went out already
                newest = max(p for p, _ in rows)
                rows.remove(next(r for r in rows if r[0] == newest))
            self._held.setdefault(lid, []).extend((tid, p, r) for p, r in rows)

    def _release_held(
        self,
        lid: int,
        family: int,
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> None:
        """A landmark a constellation match found was associated again: its held rows go
        to the back-end now."""
        held = self._held.pop(lid)
        for tid in dict.fromkeys(h[0] for h in held):
            self._give(
                tid,
                lid,
                family,
                [(p, r) for k, p, r in held if k == tid],
                out_pose,
                out_ids,
                out_rows,
            )
        self._counts["released_held"] += len(held)

    def _confirm(
        self,
        t: _Tentative,
        family: int,
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> None:
        """Make the tentative a landmark, or give its rows to the mapped landmark it
        coincides with (``_coinciding``)."""
        merge = self.config.merge_coinciding
        lid = (
            self._coinciding(t)
            if merge == "all" or (merge == "lines" and family == _LINE)
            else None
        )
        if lid is not None:
            self._give(t.id, lid, family, t.rows, out_pose, out_ids, out_rows)
            del self._tentative[t.id]
            self._counts["merged"] += 1
            return
        for pose_index, row in t.rows:
            out_pose[family].append(pose_index)
            out_ids[family].append(t.id)
            out_rows[family].append(row)
        self._confirmed[t.id] = (t.kind, t.state.copy(), t.cov.copy())
        self._recent_confirmed[t.id] = self._scan
        self._last_seen[t.id] = (self._scan_pose.copy(), self._scan_pose_cov.copy())
        if t.anchor >= 0:
            self._anchors.set_of(t.id, t.anchor)
        del self._tentative[t.id]
        self._counts["confirmed"] += 1

    def _settle(
        self,
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> None:
        """Prune tentative landmarks not confirmed in time; confirm contested ones that
        were seen often enough once their wait is over."""
        stale = []
        for i, t in list(self._tentative.items()):
            if self._ripe(t):
                self._confirm(t, _family_of(t.kind), out_pose, out_ids, out_rows)
            elif (
                t.contested
                and t.count >= self.config.confirm_after
                and (lid := self._coinciding(t)) is not None
            ):
                # a contested one waits for the map match, or until it coincides with a
                # mapped landmark (after the back-end's correction of the pose)
                self._give(t.id, lid, _family_of(t.kind), t.rows, out_pose, out_ids, out_rows)
                del self._tentative[t.id]
                self._counts["merged"] += 1
            elif self._scan - t.created >= self.config.prune_after and (
                not t.contested or t.count < self.config.confirm_after
            ):
                stale.append(i)
        for i in stale:
            del self._tentative[i]
        self._counts["pruned"] += len(stale)

    def _match_constellation(
        self,
        belief: Belief,
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> dict[int, int]:
        """Take a group of tentative points for mapped landmarks when one rigid correction
        fits them all, and no other correction fits as many (see ``constellation_min``).
        Returns tentative id -> landmark id of the one whose sighting was released.

        After drift of metres every mapped tree near the robot is inside the gate of every
        sighting, so scan by scan association can only guess. The tentative landmarks of
        the last scans are mapped relative to each other to centimetres; their mutual
        distances select the pairs of mapped landmarks they can be, each pair gives a
        correction (rotation and translation), and the correction's inliers decide. The
        correction must also be plausible for the pose uncertainty (the marginal plus the
        odometry bias since the matched landmarks were seen).
        """
        cfg = self.config
        tent = [
            t for t in self._tentative.values() if _family_of(t.kind) == _POINT and t.count >= 2
        ]
        if len(tent) < cfg.constellation_min or not any(t.contested for t in tent):
            return {}
        if self._scan % _CONSTELLATION_EVERY:
            return {}
        ids, state, _, _ = self._candidates(_POINT, belief)
        if ids.size < cfg.constellation_min:
            return {}
        pose = np.asarray(belief.pose, np.float64)
        p_cov = np.asarray(belief.pose_covariance, np.float64)
        # the newest tentatives, and the mapped landmarks the pose uncertainty can reach
        tent = sorted(tent, key=lambda t: -t.last_scan)[:_CONSTELLATION_MAX_TENTATIVES]
        pts = np.stack([t.state for t in tent])
        reach = float(np.max(np.linalg.norm(pts - pose[:2], axis=1))) + 3.0 * math.sqrt(
            float(np.linalg.eigvalsh(p_cov[:2, :2])[-1])
        )
        near_lm = np.flatnonzero(np.linalg.norm(state - pose[:2], axis=1) <= reach + 1.0)
        if near_lm.size < cfg.constellation_min:
            return {}
        ids, state = ids[near_lm], state[near_lm]
        # nearest landmark of every mapped tentative by KD-tree: a dense (pairs, tentatives,
        # landmarks) distance array grew with the cube of the landmarks in reach (Victoria
        # Park: RSS swings to 3.3 GB, association 20.2 s of a 300 s run; 10.7 s with this)
        tree = cKDTree(state)
        tol = cfg.constellation_tolerance
        d_t = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        d_l = np.linalg.norm(state[:, None] - state[None], axis=2)
        best: dict[bytes, tuple[int, float, float, FloatArray, IntArray]] = {}
        n = len(tent)
        for i in range(n):
            for j in range(i + 1, n):
                if d_t[i, j] < 2.0 * tol:
                    continue
                ab = np.argwhere(np.abs(d_l - d_t[i, j]) < tol)
                if ab.size == 0:
                    continue
                a, b = ab[:, 0], ab[:, 1]
                vt = pts[j] - pts[i]
                vl = state[b] - state[a]
                theta = wrap_angle(np.arctan2(vl[:, 1], vl[:, 0]) - math.atan2(vt[1], vt[0]))
                c, s = np.cos(theta), np.sin(theta)
                rot = np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], 1)  # (K, 2, 2)
                trans = state[a] - np.einsum("kij,j->ki", rot, pts[i])
                mapped = np.einsum("kij,nj->kni", rot, pts) + trans[:, None, :]
                near_d, near = tree.query(mapped.reshape(-1, 2))
                near_d = near_d.reshape(mapped.shape[:2])
                near = near.reshape(mapped.shape[:2])
                inl = near_d < tol
                count = inl.sum(axis=1)
                keep = np.flatnonzero(count >= cfg.constellation_min)
                if keep.size == 0:
                    continue
                pairing = np.where(inl[keep], near[keep], -1)
                rss = np.where(inl[keep], near_d[keep] ** 2, 0.0).sum(axis=1)
                for q, k in enumerate(keep.tolist()):
                    row = pairing[q]
                    used = row[row >= 0]
                    n_fit = int(np.unique(used).size)
                    one_each = self._follow and self._one_object_each(row, d_t, 2.0 * tol)
                    if n_fit != used.size and not one_each:
                        continue  # two tentatives on one landmark: no rigid fit
                    if n_fit < cfg.constellation_min:
                        continue
                    key = row.tobytes()
                    if key not in best or rss[q] < best[key][1]:
                        best[key] = (n_fit, float(rss[q]), float(theta[k]), trans[k], row)
        if not best:
            return {}
        # plausible: the correction of the robot pose a pairing implies, under the pose
        # marginal plus the heading bias since its landmarks' most recent sighting. Judged
        # in rank order (most tentatives fitted, then the smaller residual): the first
        # plausible pairing is the match unless a second one fits as many, so the test
        # stops at the first plausible pairing that fits fewer
        gate3 = chi2_quantile(self.config.gate_probability, 3)
        plausible: list[
            tuple[tuple[int, float, float, FloatArray, IntArray], list[tuple[int, int]]]
        ]
        plausible = []
        for hyp in sorted(best.values(), key=lambda h: (-h[0], h[1])):
            if plausible and hyp[0] < plausible[0][0][0]:
                break
            pairs = [(q, int(lm)) for q, lm in enumerate(hyp[4].tolist()) if lm >= 0]
            if self._plausible_correction(pose, p_cov, hyp[2], hyp[3], ids, pairs) <= gate3:
                plausible.append((hyp, pairs))
                if len(plausible) > 1:
                    break
        if not plausible:
            self._counts["constellation_implausible"] += 1
            return {}
        pairs = plausible[0][1]
        # unique: every other plausible pairing fits fewer tentatives
        if len(plausible) > 1:
            self._counts["constellation_ambiguous"] += 1
            return {}
        self._counts["constellation_matches"] += 1
        newest = max(p for t in tent for p, _ in t.rows)
        theta_c, trans_c = plausible[0][0][2], plausible[0][0][3]
        rot_c = np.array(
            [[math.cos(theta_c), -math.sin(theta_c)], [math.sin(theta_c), math.cos(theta_c)]]
        )
        # the back-end gets one sighting now: the best-fitting one of this keyframe. All the
        # buffered rows at once are a jump of metres and degrees through many factors that
        # iSAM2's Gauss-Newton step can fail on (indeterminate system); one range-bearing
        # factor moves the pose part of the way, and the next keyframes re-observe the
        # landmarks (now inside tight gates) from there
        release: tuple[float, int, int, tuple[object, ...]] | None = None
        for q, lm in pairs:
            t, lid = tent[q], int(ids[lm])
            res = float(np.linalg.norm(rot_c @ t.state + trans_c - state[lm]))
            for pose_index, row in t.rows:
                if pose_index == newest and (release is None or res < release[0]):
                    release = (res, t.id, lid, row)
            self._absorbed[t.id] = lid
            del self._tentative[t.id]
        absorbed: dict[int, int] = {}
        if release is not None:
            _, tid, lid, row = release
            out_pose[_POINT].append(newest)
            out_ids[_POINT].append(lid)
            out_rows[_POINT].append(row)
            self._counts["associated"] += 1
            absorbed[tid] = lid
        return absorbed

    @staticmethod
    def _one_object_each(row: IntArray, d_t: FloatArray, within: float) -> bool:
        """Whether the tentatives a pairing puts on the same mapped landmark are one object
        mapped twice (all within ``within`` of each other): a tree whose sighting missed
        its tentative's tight gate after a pose correction starts a second one next to it;
        both are that landmark, and they count once (one rigid fit per object)."""
        for lm in np.unique(row[row >= 0]).tolist():
            same = np.flatnonzero(row == lm)
            if same.size > 1 and float(d_t[np.ix_(same, same)].max()) >= within:
                return False
        return True

    def _plausible_correction(
        self,
        pose: FloatArray,
        p_cov: FloatArray,
        theta: float,
        trans: FloatArray,
        ids: IntArray,
        pairs: list[tuple[int, int]],
    ) -> float:
        """Squared Mahalanobis distance of the pose correction ``(theta, trans)`` (a
        rotation about the map origin, then a translation) under the pose marginal plus
        the heading bias accumulated since the most recent sighting of the landmarks."""
        ct, st = math.cos(theta), math.sin(theta)
        moved = np.array([[ct, -st], [st, ct]]) @ pose[:2] + trans
        delta = np.array([moved[0] - pose[0], moved[1] - pose[1], float(wrap_angle(theta))])
        cov = p_cov.copy()
        if self._motion:
            anchors = self._anchors.of(np.array([int(ids[lm]) for _, lm in pairs], np.int64))
            has, _, jb, step, _ = self._relative(anchors, float(pose[2]))
            if has.any():
                k = int(np.argmax(np.where(has, step, -1)))
                cov += self.noise.odom_heading_bias_sigma**2 * np.outer(jb[k], jb[k])
        try:
            return float(delta @ np.linalg.solve(cov, delta))
        except np.linalg.LinAlgError:
            return math.inf

    def _assign(
        self, prob: _Problem, compatible: np.ndarray, likelihood: FloatArray | None = None
    ) -> tuple[IntArray, np.ndarray]:
        """Per observation the candidate index or -1: NN where unambiguous, JCBB on the
        connected sets of observations that compete for overlapping gates. With
        ``likelihood`` (innovation densities), a lone observation inside several gates
        goes to the best only when its posterior against the others and a new landmark
        is at least ``min_association_probability``; the second array marks those that
        were not (ambiguous: they start a contested tentative landmark)."""
        m = compatible.shape[0]
        out = np.full(m, -1, np.int64)
        ambiguous = np.zeros(m, bool)
        # connected components of the bipartite observation-candidate compatibility graph.
        # Most are one observation in the gate of one candidate that no other observation
        # is in: taken at once (the components are independent, so their order is free)
        comp = np.full(m, -1, np.int64)
        if compatible.size:
            nearest = np.argmax(compatible, axis=1)
            lone = (compatible.sum(axis=1) == 1) & (compatible.sum(axis=0)[nearest] == 1)
            out[lone] = nearest[lone]
            comp[lone] = -2
        n_comp = 0
        for start in range(m):
            if comp[start] != -1 or not compatible[start].any():
                continue
            stack = [start]
            comp[start] = n_comp
            while stack:
                i = stack.pop()
                cands = compatible[i]
                for k in np.flatnonzero(compatible[:, cands].any(axis=1)):
                    if comp[k] == -1:
                        comp[k] = n_comp
                        stack.append(int(k))
            n_comp += 1
        for g in range(n_comp):
            obs = np.flatnonzero(comp == g)
            cands = np.flatnonzero(compatible[obs].any(axis=0))
            if obs.size == 1 and cands.size == 1:
                out[obs[0]] = cands[0]
                continue
            if obs.size == 1 and likelihood is not None:
                lik = likelihood[obs[0], cands]
                best = int(np.argmax(lik))
                # rivals within DUPLICATE_M of the best are one object mapped twice (after
                # drift), not an alternative: they do not make the sighting ambiguous
                rival = np.linalg.norm(prob.state[cands] - prob.state[cands[best]], axis=1)
                rival = np.where(rival > DUPLICATE_M, lik, 0.0)
                post = lik[best] / (self.config.new_point_density + lik[best] + rival.sum())
                if post < self.config.min_association_probability:
                    ambiguous[obs[0]] = True
                    self._counts["ambiguous"] += 1
                    continue
                out[obs[0]] = cands[best]
                continue
            if obs.size > JCBB_MAX_OBSERVATIONS:
                self._greedy(prob, compatible, obs, out)
                continue
            self._counts["jcbb_sets"] += 1
            for i, j in self._jcbb(prob, compatible, obs):
                out[i] = j
        return out, ambiguous

    def _greedy(self, prob: _Problem, compatible: np.ndarray, obs: IntArray, out: IntArray) -> None:
        pairs = [
            (float(prob.d2[i, j]), int(i), int(j))
            for i in obs
            for j in np.flatnonzero(compatible[i])
        ]
        used: set[int] = set()
        for _, i, j in sorted(pairs):
            if out[i] < 0 and j not in used:
                out[i] = j
                used.add(j)

    def _joint_cov_relative(self, prob: _Problem, obs: IntArray, cand: IntArray) -> FloatArray:
        """Joint innovation covariance under the relative model. Two sightings share the
        pose error accumulated since the later of their landmarks' last sightings (the
        increments before it are independent of one of them) and the common heading bias;
        landmarks are independent. Falls back to independent blocks if the mix with
        marginal-model candidates is not positive definite."""
        assert prob.use_rel is not None and prob.q_rw is not None
        assert prob.jb is not None and prob.step is not None
        k = obs.size
        b2 = self.noise.odom_heading_bias_sigma**2
        hx = prob.h_pose[cand]
        s = np.zeros((2 * k, 2 * k))
        for a in range(k):
            s[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = prob.s[obs[a], cand[a]]
        diag = s.copy()
        for a in range(k):
            for b in range(a + 1, k):
                ca, cb = int(cand[a]), int(cand[b])
                ra, rb = bool(prob.use_rel[ca]), bool(prob.use_rel[cb])
                if ra and rb:
                    later = ca if prob.step[ca] >= prob.step[cb] else cb
                    m = prob.q_rw[later] + b2 * np.outer(prob.jb[ca], prob.jb[cb])
                elif not ra and not rb:
                    m = prob.pose_cov
                else:
                    c = ca if ra else cb
                    m = prob.q_rw[c] + b2 * np.outer(prob.jb[c], prob.jb[c])
                blk = hx[a] @ m @ hx[b].T
                s[2 * a : 2 * a + 2, 2 * b : 2 * b + 2] = blk
                s[2 * b : 2 * b + 2, 2 * a : 2 * a + 2] = blk.T
        try:
            np.linalg.cholesky(s)
        except np.linalg.LinAlgError:
            return diag
        return s

    def _joint_d2(self, prob: _Problem, pairs: list[tuple[int, int]]) -> float:
        k = len(pairs)
        obs = np.array([p[0] for p in pairs])
        cand = np.array([p[1] for p in pairs])
        nu = prob.nu[obs, cand].reshape(2 * k)
        if prob.use_rel is not None:
            try:
                return float(nu @ np.linalg.solve(self._joint_cov_relative(prob, obs, cand), nu))
            except np.linalg.LinAlgError:
                return math.inf
        hx = prob.h_pose[cand]  # (k, 2, 3)
        hl = prob.h_lm[cand]
        hx_all = hx.reshape(2 * k, 3)
        s = hx_all @ prob.pose_cov @ hx_all.T
        # pose-landmark cross terms: Hx_a C_b Hl_b^T (and transpose); landmark-landmark
        # cross-covariances are not in the belief and are taken as zero
        cross_hl = (prob.cross[cand] @ hl.transpose(0, 2, 1)).transpose(1, 0, 2).reshape(3, 2 * k)
        t = hx_all @ cross_hl
        s += t + t.T
        for a in range(k):
            blk = slice(2 * a, 2 * a + 2)
            s[blk, blk] += hl[a] @ prob.lm_cov[cand[a]] @ hl[a].T + prob.r_cov[obs[a]]
        try:
            return float(nu @ np.linalg.solve(s, nu))
        except np.linalg.LinAlgError:
            return math.inf

    def _jcbb(self, prob: _Problem, compatible: np.ndarray, obs: IntArray) -> list[tuple[int, int]]:
        p = self.config.gate_probability
        options: list[list[int]] = []
        for i in obs:
            cand = np.flatnonzero(compatible[i])
            options.append([int(j) for j in cand[np.argsort(prob.d2[i, cand], kind="stable")]])
        best: list[tuple[int, int]] = []
        best_d2 = math.inf
        nodes = 0

        def recurse(level: int, pairs: list[tuple[int, int]], d2: float) -> None:
            nonlocal best, best_d2, nodes
            nodes += 1
            if nodes > JCBB_MAX_NODES:
                return
            if level == len(obs):
                if len(pairs) > len(best) or (len(pairs) == len(best) and d2 < best_d2):
                    best, best_d2 = list(pairs), d2
                return
            if len(pairs) + (len(obs) - level) < len(best):
                return
            used = {j for _, j in pairs}
            for j in options[level]:
                if j in used:
                    continue
                trial = [*pairs, (int(obs[level]), j)]
                jd2 = self._joint_d2(prob, trial)
                if jd2 < chi2_quantile(p, 2 * len(trial)):
                    recurse(level + 1, trial, jd2)
            recurse(level + 1, pairs, d2)

        recurse(0, [], 0.0)
        self._counts["jcbb_nodes"] += nodes
        return best

    def _sightings(
        self,
        out_pose: dict[int, list[int]],
        out_ids: dict[int, list[int]],
        out_rows: dict[int, list[tuple[object, ...]]],
    ) -> Sightings:
        def order(family: int) -> IntArray:
            return np.argsort(np.asarray(out_pose[family], np.int64), kind="stable")

        po, lo = order(_POINT), order(_LINE)
        prow = [out_rows[_POINT][i] for i in po]
        lrow = [out_rows[_LINE][i] for i in lo]
        # the rows are records' rows (checked when those were made): the arrays below
        # have the fields' dtypes, so the records skip the constructors' checks
        if prow:
            points = PointObservations.trusted(
                np.array([r[0] for r in prow], np.int8),
                np.array([r[1] for r in prow], np.float64),
                np.array([r[2] for r in prow], np.float64),
                np.array([r[3] for r in prow], np.float64),
                np.array([r[4] for r in prow], np.float64),
            )
        else:
            points = PointObservations.empty()
        if lrow:
            lines = LineObservations.trusted(
                np.array([r[0] for r in lrow], np.float64),
                np.array([r[1] for r in lrow], np.float64),
                np.array([r[2] for r in lrow], np.float64),
                np.array([r[3] for r in lrow], np.float64),
            )
        else:
            lines = LineObservations.empty()
        return Sightings(
            np.asarray(out_pose[_POINT], np.int64)[po],
            np.asarray(out_ids[_POINT], np.int64)[po],
            points,
            np.asarray(out_pose[_LINE], np.int64)[lo],
            np.asarray(out_ids[_LINE], np.int64)[lo],
            lines,
        )
