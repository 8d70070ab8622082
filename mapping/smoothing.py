"""A filter's keyframe trajectory re-estimated at the end of a run (Gauss-Newton).

A filter's pose at keyframe k knows only the past, and a particle's map was built along
its own, drifting, path. :func:`smooth_trajectory` solves every keyframe pose again from
what the whole run measured: the prior of the first pose, between factors (odometry, scan
matches, loop closures with a Huber kernel), integrated yaw rates, and every sighting
(Huber). The landmarks are either held at the filter's final estimate
(``free_landmarks=False``: each sighting's covariance widened by the landmark's marginal,
the EKF's use) or solved with the poses (``True``: a full-SLAM smoothing of the filter's
data association, FastSLAM's use); the yaw-rate bias is either a given constant or one
variable per segment of keyframes with a prior and a random walk (the graph back-ends'
model, :class:`GyroBiasModel`).

Each Gauss-Newton step solves the sparse normal equations with SuperLU (minimum degree
ordering of ``A^T + A``, diagonal pivots: the system is symmetric positive definite;
COLAMD's ordering cost 14x more on office 600 s, whose 171 loop closures break the
block-tridiagonal pose block): park / office 600 s, 1500 keyframes, 50-76 landmarks,
0.6-0.8 s CPU for the whole smoothing. The poses alone with every factor between
consecutive keyframes (the EKF's problem; any band within ``BANDED_MAX``) give
block-tridiagonal normal equations: summed into banded storage and solved by banded
Cholesky instead, O(N) per step. The landmark
marginals are their columns of the inverse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError, cho_solve_banded, cholesky_banded
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import SuperLU, splu

from mapping.errors import MappingError
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = [
    "GyroBiasModel",
    "SmoothingProblem",
    "SmoothingResult",
    "between",
    "sightings_batch",
    "smooth_trajectory",
]

#: at most this many Gauss-Newton iterations, and the Huber threshold (whitened) on sightings
SMOOTH_ITERATIONS = 10
SMOOTH_HUBER = 3.0
#: iterations stop when no variable moved more than this
SMOOTH_TOLERANCE = 1e-6
#: normal equations of the poses alone whose entries all lie this close to the diagonal
#: (every factor between consecutive keyframes: 5) are solved by banded Cholesky, not SuperLU
BANDED_MAX = 8


@dataclass(frozen=True, slots=True)
class GyroBiasModel:
    """A yaw-rate bias (rad/s) solved with the poses: one variable per ``segment``
    keyframes (``(max(a, b) - 1) // segment``, as the graph back-ends), prior ``sigma`` on
    the first, random walk ``walk`` between consecutive ones; ``segment <= 0``: one."""

    sigma: float
    walk: float
    segment: int


def _empty(shape: tuple[int, ...], dtype: type = float) -> np.ndarray:
    return np.zeros(shape, dtype)


@dataclass(frozen=True, slots=True)
class SmoothingProblem:
    """Everything :func:`smooth_trajectory` uses. Pose indices refer to rows of
    ``poses``; ``sight_landmark`` to rows of ``landmarks``."""

    #: ``(N, 3)`` the starting guess (the filter's poses)
    poses: FloatArray
    prior_pose: FloatArray
    prior_covariance: FloatArray
    #: ``(E, 2)`` pose pairs ``(a, b)``, ``(E, 3)`` measured ``a_from_b``, ``(E, 3, 3)`` information
    between_ab: IntArray = field(default_factory=lambda: _empty((0, 2), np.int64))
    between_z: FloatArray = field(default_factory=lambda: _empty((0, 3)))
    between_information: FloatArray = field(default_factory=lambda: _empty((0, 3, 3)))
    #: per between factor (or one for all), the Huber threshold on its whitened residual;
    #: inf: no kernel (loop closures carry one)
    between_huber: FloatArray | float = math.inf
    #: ``(Y, 2)`` pose pairs; turn ``theta_b - theta_a + b_g duration`` (rad), duration (s),
    #: standard deviation (rad)
    yaw_ab: IntArray = field(default_factory=lambda: _empty((0, 2), np.int64))
    yaw_turn: FloatArray = field(default_factory=lambda: _empty((0,)))
    yaw_duration: FloatArray = field(default_factory=lambda: _empty((0,)))
    yaw_sigma: FloatArray = field(default_factory=lambda: _empty((0,)))
    #: ``(S,)`` pose of each sighting, whether it is a line (else a range-bearing point),
    #: its landmark row; ``(S, 2)`` measurement, ``(S, 2, 2)`` covariance
    sight_pose: IntArray = field(default_factory=lambda: _empty((0,), np.int64))
    sight_line: np.ndarray = field(default_factory=lambda: _empty((0,), bool))
    sight_landmark: IntArray = field(default_factory=lambda: _empty((0,), np.int64))
    sight_z: FloatArray = field(default_factory=lambda: _empty((0, 2)))
    sight_covariance: FloatArray = field(default_factory=lambda: _empty((0, 2, 2)))
    #: ``(L, 2)`` world landmarks (points ``[x, y]``, lines Hesse ``[rho, alpha]``) and
    #: their ``(L, 2, 2)`` covariances (the marginals a fixed map widens sightings with)
    landmarks: FloatArray = field(default_factory=lambda: _empty((0, 2)))
    landmark_covariances: FloatArray = field(default_factory=lambda: _empty((0, 2, 2)))
    #: which landmark rows are lines (Hesse normalisation when they are solved)
    landmark_line: np.ndarray = field(default_factory=lambda: _empty((0,), bool))


@dataclass(frozen=True, slots=True)
class SmoothingResult:
    poses: FloatArray
    landmarks: FloatArray
    #: the landmarks' marginal covariances (the given ones when the map was held fixed)
    landmark_covariances: FloatArray
    #: the yaw-rate bias per segment (the given constant as one entry when it was fixed)
    gyro_bias: FloatArray
    iterations: int
    #: the cost (sum of the squared whitened residuals, Huber's where a kernel applies) at
    #: the last linearisation point: the chi-square of the solution
    cost: float = 0.0
    #: ``(2L, 2L)`` the solved landmarks' joint covariance (rows ``2 i, 2 i + 1`` landmark
    #: ``i``); ``(0, 0)`` when the map was held fixed
    landmark_joint_covariance: FloatArray = field(default_factory=lambda: _empty((0, 0)))


def smooth_trajectory(
    problem: SmoothingProblem,
    *,
    free_landmarks: bool = False,
    gyro_bias: float | GyroBiasModel = 0.0,
    iterations: int = SMOOTH_ITERATIONS,
    huber: float = SMOOTH_HUBER,
) -> SmoothingResult:
    """Gauss-Newton over the keyframe poses (and the landmarks with ``free_landmarks``,
    the yaw-rate biases with a :class:`GyroBiasModel`); see the module docstring."""
    pr = problem
    x = np.array(pr.poses, float).reshape(-1, 3)
    n_k = x.shape[0]
    if n_k == 0:
        raise MappingError("smoothing: no keyframes")
    ab = np.asarray(pr.between_ab, np.int64).reshape(-1, 2)
    yab = np.asarray(pr.yaw_ab, np.int64).reshape(-1, 2)
    for name, pairs in (("between factor", ab), ("yaw rate", yab)):
        if pairs.size and (
            np.any(pairs[:, 0] == pairs[:, 1]) or pairs.min() < 0 or pairs.max() >= n_k
        ):
            raise MappingError(
                f"smoothing: a {name} links a keyframe to itself or to one that does not exist"
            )
    b_huber = np.broadcast_to(np.asarray(pr.between_huber, float), (ab.shape[0],))
    lm = np.array(pr.landmarks, float).reshape(-1, 2)
    n_l = lm.shape[0] if free_landmarks else 0
    s_pose = np.asarray(pr.sight_pose, np.int64)
    s_lm = np.asarray(pr.sight_landmark, np.int64)
    s_line = np.asarray(pr.sight_line, bool)
    s_z = np.asarray(pr.sight_z, float).reshape(-1, 2)
    r_cov = np.asarray(pr.sight_covariance, float).reshape(-1, 2, 2)
    if s_pose.size and (s_pose.min() < 0 or s_pose.max() >= n_k):
        raise MappingError("smoothing: a sighting refers to a keyframe that does not exist")
    if s_lm.size and (s_lm.min() < 0 or s_lm.max() >= lm.shape[0]):
        raise MappingError("smoothing: a sighting refers to a landmark that does not exist")
    p_lm = np.asarray(pr.landmark_covariances, float).reshape(-1, 2, 2)
    # the yaw-rate bias: fixed, or variables after the landmarks
    if isinstance(gyro_bias, GyroBiasModel):
        seg_len = int(gyro_bias.segment)
        y_seg = (
            np.maximum((yab.max(axis=1) - 1) // seg_len, 0)
            if seg_len > 0
            else np.zeros(yab.shape[0], np.int64)
        )
        n_g = int(y_seg.max()) + 1 if y_seg.size else 0
        bias = np.zeros(n_g)
        w0 = 1.0 / max(float(gyro_bias.sigma), 1e-12) ** 2
        ww = 1.0 / max(float(gyro_bias.walk), 1e-12) ** 2
    else:
        y_seg = np.zeros(yab.shape[0], np.int64)
        n_g = 0
        bias = np.array([float(gyro_bias)])
        w0 = ww = 0.0
    n_p = 3 * n_k
    n_x = n_p + 2 * n_l + n_g
    pose_cols = 3 * np.arange(n_k)[:, None] + np.arange(3)[None, :]  # (N, 3)
    lm_cols = n_p + 2 * s_lm[:, None] + np.arange(2)[None, :]  # (S, 2)
    prior = np.asarray(pr.prior_pose, float).reshape(3)
    prior_w = np.linalg.inv(np.asarray(pr.prior_covariance, float) + np.eye(3) * 1e-12)
    z_b = np.asarray(pr.between_z, float).reshape(-1, 3)
    w_b = np.asarray(pr.between_information, float).reshape(-1, 3, 3)
    ya, yb = yab[:, 0], yab[:, 1]
    wy = 1.0 / np.asarray(pr.yaw_sigma, float) ** 2
    dur = np.asarray(pr.yaw_duration, float)
    turn = np.asarray(pr.yaw_turn, float)
    line_lm = np.asarray(pr.landmark_line, bool).reshape(-1)
    # poses alone: a factor between keyframes d apart lies 3 d + 2 off the diagonal
    pairs = np.concatenate([ab, yab])
    band = 3 * int(np.max(np.abs(pairs[:, 0] - pairs[:, 1]), initial=0)) + 2
    banded = band if n_l == 0 and n_g == 0 and band <= BANDED_MAX else None
    done = 0
    lu = None
    cost = 0.0
    for it in range(max(int(iterations), 1)):
        done = it + 1
        eq = _Normal(n_x, banded)
        e0 = x[0] - prior
        e0[2] = wrap_angle(e0[2])
        eq.add(pose_cols[:1], pose_cols[:1], prior_w[None], (prior_w @ e0)[None])
        cost = float(e0 @ prior_w @ e0)
        if ab.shape[0]:
            a, b = ab[:, 0], ab[:, 1]
            z_hat, h_a, h_b = between(x[a], x[b])
            e = z_hat - z_b
            e[:, 2] = wrap_angle(e[:, 2])
            w, c = _robust(e, w_b, b_huber)
            cost += c
            eq.factor2(pose_cols[a], h_a, pose_cols[b], h_b, w, e)
        if yab.shape[0]:
            # theta_b - theta_a - (turn - b_g duration): Jacobian -1, +1 (and +duration)
            b_g = bias[y_seg] if n_g else np.full(yab.shape[0], bias[0])
            ey = wrap_angle(x[yb, 2] - x[ya, 2] - (turn - b_g * dur))
            cost += float(np.sum(wy * ey**2))
            cols = np.stack([3 * ya + 2, 3 * yb + 2], axis=1)
            jac = np.stack([-np.ones_like(wy), np.ones_like(wy)], axis=1)
            if n_g:
                cols = np.concatenate([cols, (n_p + 2 * n_l + y_seg)[:, None]], axis=1)
                jac = np.concatenate([jac, dur[:, None]], axis=1)
            eq.add(
                cols,
                cols,
                wy[:, None, None] * jac[:, :, None] * jac[:, None, :],
                jac * (wy * ey)[:, None],
            )
        if n_g:
            c0 = n_p + 2 * n_l
            eq.add(
                np.array([[c0]]), np.array([[c0]]), np.array([[[w0]]]), np.array([[w0 * bias[0]]])
            )
            cost += w0 * float(bias[0]) ** 2 + ww * float(np.sum(np.diff(bias) ** 2))
            if n_g > 1:  # the random walk b_{s+1} - b_s
                k = c0 + np.arange(n_g - 1)
                cols = np.stack([k, k + 1], axis=1)
                jac = np.array([-1.0, 1.0])
                walk = np.broadcast_to(ww * np.outer(jac, jac), (n_g - 1, 2, 2))
                eq.add(cols, cols, walk, ww * np.diff(bias)[:, None] * jac[None, :])
        if s_pose.size:
            nu, hp, hl = sightings_batch(x[s_pose], lm[s_lm], s_line, s_z)
            cov = r_cov if free_landmarks else r_cov + hl @ p_lm[s_lm] @ hl.transpose(0, 2, 1)
            wgt, c = _robust(nu, np.linalg.inv(cov), np.full(nu.shape[0], huber))
            cost += c
            # the residual is h - z = -nu
            if free_landmarks:
                eq.factor2(pose_cols[s_pose], hp, lm_cols, hl, wgt, -nu)
            else:
                tp = hp.transpose(0, 2, 1)
                eq.add(
                    pose_cols[s_pose],
                    pose_cols[s_pose],
                    tp @ wgt @ hp,
                    -np.einsum("nij,nj->ni", tp @ wgt, nu),
                )
        lu = eq.factorise()
        step = lu.solve(-eq.g)
        x += step[:n_p].reshape(n_k, 3)
        x[:, 2] = wrap_angle(x[:, 2])
        if n_l:
            lm += step[n_p : n_p + 2 * n_l].reshape(n_l, 2)
            _normalise_lines(lm, line_lm)
        if n_g:
            bias = bias + step[n_p + 2 * n_l :]
        if float(np.max(np.abs(step))) < SMOOTH_TOLERANCE:
            break
    if n_l and lu is not None:
        # the landmarks' marginals: their columns of the inverse information matrix
        unit = np.zeros((n_x, 2 * n_l))
        unit[n_p + np.arange(2 * n_l), np.arange(2 * n_l)] = 1.0
        inv = lu.solve(unit)[n_p : n_p + 2 * n_l]
        joint = 0.5 * (inv + inv.T)
        cov_out = np.stack([joint[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(n_l)])
    else:
        cov_out = p_lm.copy()
        joint = _empty((0, 0))
    return SmoothingResult(x, lm, cov_out, bias, done, cost, joint)


class _Normal:
    """The normal equations ``A dx = -g`` of one Gauss-Newton step, gathered as
    triplets (duplicates summed) and factorised sparse (SuperLU, minimum degree on
    ``A^T + A``, diagonal pivots); with a ``band``, summed into LAPACK's banded storage
    (upper form) and factorised by banded Cholesky."""

    def __init__(self, n: int, band: int | None = None) -> None:
        self.n = n
        self.g = np.zeros(n)
        self._band = band
        self._ab = None if band is None else np.zeros((band + 1) * n)
        self._rows: list[IntArray] = []
        self._cols: list[IntArray] = []
        self._vals: list[FloatArray] = []

    def add(self, rows: IntArray, cols: IntArray, blocks: FloatArray, grad: FloatArray) -> None:
        """Blocks ``(K, p, q)`` of ``A`` at rows ``(K, p)`` and columns ``(K, q)``, and
        ``(K, p)`` of ``g`` at the rows."""
        shape = blocks.shape
        r = np.broadcast_to(rows[:, :, None], shape)
        c = np.broadcast_to(cols[:, None, :], shape)
        if self._ab is not None and self._band is not None:
            upper = r <= c
            at = (self._band + r[upper] - c[upper]) * self.n + c[upper]
            self._ab += np.bincount(at, np.asarray(blocks, float)[upper], self._ab.size)
        else:
            self._rows.append(r.ravel())
            self._cols.append(c.ravel())
            self._vals.append(np.asarray(blocks, float).ravel())
        self.g += np.bincount(rows.ravel(), np.asarray(grad, float).ravel(), self.n)

    def factor2(
        self,
        cols_a: IntArray,
        h_a: FloatArray,
        cols_b: IntArray,
        h_b: FloatArray,
        w: FloatArray,
        e: FloatArray,
    ) -> None:
        """Factors with residual ``e`` ``(K, r)``, weight ``w`` and Jacobians ``h_a``,
        ``h_b`` on two variable blocks ``cols_a``, ``cols_b``."""
        ta, tb = h_a.transpose(0, 2, 1), h_b.transpose(0, 2, 1)
        we = np.einsum("nij,nj->ni", w, e)
        wh_a, wh_b = w @ h_a, w @ h_b
        self.add(cols_a, cols_a, ta @ wh_a, np.einsum("nij,nj->ni", ta, we))
        self.add(cols_b, cols_b, tb @ wh_b, np.einsum("nij,nj->ni", tb, we))
        off = ta @ wh_b
        zero_a, zero_b = np.zeros(cols_a.shape), np.zeros(cols_b.shape)
        self.add(cols_a, cols_b, off, zero_a)
        self.add(cols_b, cols_a, off.transpose(0, 2, 1), zero_b)

    def factorise(self) -> SuperLU | _BandedCholesky:
        if self._ab is not None:
            return _BandedCholesky.of(self._ab.reshape(-1, self.n))
        a = coo_matrix(
            (np.concatenate(self._vals), (np.concatenate(self._rows), np.concatenate(self._cols))),
            shape=(self.n, self.n),
        ).tocsc()
        try:
            # a symmetric positive-definite system: symmetric ordering, diagonal pivots
            return splu(
                a,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as err:  # "Factor is exactly singular"
            raise MappingError(f"smoothing: the normal equations are singular ({err})") from err


class _BandedCholesky:
    """The Cholesky factor of a symmetric positive-definite band matrix (LAPACK's banded
    storage, upper form), with :meth:`solve` as :class:`SuperLU`'s."""

    __slots__ = ("_factor",)

    def __init__(self, factor: FloatArray) -> None:
        self._factor = factor

    @classmethod
    def of(cls, ab: FloatArray) -> _BandedCholesky:
        """Factorise the matrix in banded storage ``ab`` (``ab[band + i - j, j] = A[i, j]``,
        ``i <= j``)."""
        try:
            return cls(cholesky_banded(ab))
        except LinAlgError as err:  # "... leading minor ... not positive definite"
            raise MappingError(
                f"smoothing: the normal equations are not positive definite ({err})"
            ) from err

    def solve(self, rhs: FloatArray) -> FloatArray:
        return np.asarray(cho_solve_banded((self._factor, False), rhs), float)


def _robust(res: FloatArray, info: FloatArray, threshold: FloatArray) -> tuple[FloatArray, float]:
    """Huber-weighted information: ``info`` scaled by ``k / d`` where the whitened
    residual ``d`` exceeds the factor's threshold ``k`` (inf: no kernel); and the factors'
    cost, ``d^2`` inside the threshold, ``2 k d - k^2`` beyond."""
    d2 = np.maximum(np.einsum("ni,nij,nj->n", res, info, res), 1e-300)
    d = np.sqrt(d2)
    inside = d <= threshold
    scale = np.where(inside, 1.0, threshold / np.maximum(d, 1e-300))
    k = np.where(inside, 0.0, threshold)
    cost = float(np.sum(np.where(inside, d2, 2.0 * k * d - k * k)))
    return scale[:, None, None] * info, cost


def _normalise_lines(lm: FloatArray, line: np.ndarray) -> None:
    """Hesse lines with ``rho >= 0`` and ``alpha`` wrapped, in place."""
    if not line.any():
        return
    rows = np.flatnonzero(line)
    neg = rows[lm[rows, 0] < 0]
    lm[neg, 0] *= -1.0
    lm[neg, 1] += math.pi
    lm[rows, 1] = wrap_angle(lm[rows, 1])


def between(xa: FloatArray, xb: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Row-wise ``a_from_b`` of poses ``(N, 3)`` and its Jacobians w.r.t. ``a`` and ``b``."""
    ca, sa = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    dx, dy = xb[:, 0] - xa[:, 0], xb[:, 1] - xa[:, 1]
    z = np.stack([ca * dx + sa * dy, -sa * dx + ca * dy, wrap_angle(xb[:, 2] - xa[:, 2])], 1)
    n = xa.shape[0]
    h_a = np.zeros((n, 3, 3))
    h_a[:, 0, 0], h_a[:, 0, 1], h_a[:, 0, 2] = -ca, -sa, -sa * dx + ca * dy
    h_a[:, 1, 0], h_a[:, 1, 1], h_a[:, 1, 2] = sa, -ca, -ca * dx - sa * dy
    h_a[:, 2, 2] = -1.0
    h_b = np.zeros((n, 3, 3))
    h_b[:, 0, 0], h_b[:, 0, 1] = ca, sa
    h_b[:, 1, 0], h_b[:, 1, 1] = -sa, ca
    h_b[:, 2, 2] = 1.0
    return z, h_a, h_b


def sightings_batch(
    poses: FloatArray, lm: FloatArray, line: np.ndarray, z: FloatArray, jacobians: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Row-wise innovations ``z - h`` (angles wrapped) and Jacobians w.r.t. the pose
    ``(N, 2, 3)`` and the landmark ``(N, 2, 2)``: range-bearing for points, robot-frame Hesse
    lines where ``line`` (the models of :mod:`mapping.models`). Without ``jacobians`` the
    two Jacobians are empty ``(0, 2, 3)``, ``(0, 2, 2)``."""
    n = poses.shape[0]
    z_hat = np.empty((n, 2))
    nj = n if jacobians else 0
    hp = np.zeros((nj, 2, 3))
    hl = np.zeros((nj, 2, 2))
    n_line = int(np.count_nonzero(line))
    # one family only (the usual batch): plain slices, no masked copies
    every = slice(None)
    pt = every if n_line == 0 else ~line
    if n_line < n:
        x, y, th = poses[pt, 0], poses[pt, 1], poses[pt, 2]
        dx, dy = lm[pt, 0] - x, lm[pt, 1] - y
        q = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(q)
        z_hat[pt, 0], z_hat[pt, 1] = r, np.arctan2(dy, dx) - th
        if jacobians:
            hp[pt, 0, 0], hp[pt, 0, 1] = -dx / r, -dy / r
            hp[pt, 1, 0], hp[pt, 1, 1], hp[pt, 1, 2] = dy / q, -dx / q, -1.0
            hl[pt, 0, 0], hl[pt, 0, 1] = dx / r, dy / r
            hl[pt, 1, 0], hl[pt, 1, 1] = -dy / q, dx / q
    if n_line:
        ln = every if n_line == n else line
        c, s = np.cos(lm[ln, 1]), np.sin(lm[ln, 1])
        xl, yl = poses[ln, 0], poses[ln, 1]
        rho = lm[ln, 0] - (xl * c + yl * s)
        sign = np.where(rho < 0, -1.0, 1.0)
        z_hat[ln, 0] = sign * rho
        z_hat[ln, 1] = lm[ln, 1] - poses[ln, 2] + np.where(rho < 0, math.pi, 0.0)
        if jacobians:
            hp[ln, 0, 0], hp[ln, 0, 1] = -c * sign, -s * sign
            hp[ln, 1, 2] = -1.0
            hl[ln, 0, 0], hl[ln, 0, 1] = sign, sign * (xl * s - yl * c)
            hl[ln, 1, 1] = 1.0
    nu = z - z_hat
    nu[:, 1] = wrap_angle(nu[:, 1])
    return nu, hp, hl
