"""The one module that imports GTSAM.

Everything GTSAM-specific (keys, ``Values``, noise models, factor types, iSAM2 and
Levenberg–Marquardt) stays in here; the rest of ``mapping`` speaks ``[x, y, theta]``
numpy rows, pose indices and landmark ids.

Variables: keyframe poses are ``x<i>`` (``Pose2``); landmarks are ``l<id>`` stored as a
2-vector (``Point2``): world ``[x, y]`` for points, world Hesse ``[rho, alpha]`` for lines
(a line landmark is a plain 2-vector whose error function wraps the angle, so ``alpha`` may
leave ``[-pi, pi)`` while optimising; readers normalise it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from mapping.errors import MappingError
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray

__all__ = [
    "FactorBatch",
    "GraphSolution",
    "Isam2Solver",
    "Kernel",
    "LmOptions",
    "batch_solve",
    "landmark_key",
    "pose_graph_marginals",
    "pose_key",
    "sensor_key",
]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: robust kernel: ("none" | "huber" | "cauchy", threshold)
Kernel = tuple[str, float]


def pose_key(index: int) -> int:
    return int(gtsam.symbol("x", int(index)))


def landmark_key(landmark_id: int) -> int:
    return int(gtsam.symbol("l", int(landmark_id)))


def bias_key(segment: int) -> int:
    """The wheel-odometry heading bias of one segment of keyframes (``b<segment>``)."""
    return int(gtsam.symbol("b", int(segment)))


def scale_key(segment: int) -> int:
    """The wheel odometry's distance scale over one segment of keyframes (``d<segment>``,
    a double around 1: the distance driven is the measured one times it)."""
    return int(gtsam.symbol("d", int(segment)))


def gyro_key(segment: int) -> int:
    """A yaw-rate sensor's bias (rad/s, a double) over one segment of keyframes."""
    return int(gtsam.symbol("g", int(segment)))


def sensor_key(sensor_id: int) -> int:
    """A sensor's pose at one keyframe (``c<id>``): where bearing sightings are taken from."""
    return int(gtsam.symbol("c", int(sensor_id)))


_TWO_PI = 2.0 * math.pi


def fast_wrap(angle: float) -> float:
    """Scalar wrap to ``[-pi, pi)`` without numpy (hot loops)."""
    r = (angle + math.pi) % _TWO_PI - math.pi
    return r - _TWO_PI if r >= math.pi else r


#: noise models by covariance bytes: repeated covariances (odometry) build one model
_MODELS: dict[bytes, Any] = {}


def _gaussian(covariance: ArrayLike, what: str) -> Any:
    cov = np.asarray(covariance, dtype=np.float64)
    key = cov.tobytes()
    model = _MODELS.get(key)
    if model is not None:
        return model
    model = _make_gaussian(cov, what)
    if len(_MODELS) > 1024:
        _MODELS.clear()
    _MODELS[key] = model
    return model


def _make_gaussian(cov: FloatArray, what: str) -> Any:
    if cov.shape not in ((2, 2), (3, 3)):
        raise MappingError(f"{what}: covariance must be 2x2 or 3x3, got shape {cov.shape}")
    if not math.isfinite(float(cov.sum())):
        raise MappingError(f"{what}: covariance has NaN or inf: {cov.tolist()}")
    if cov.shape == (2, 2):
        a, b, c, d = (float(v) for v in cov.ravel())
        if not (a > 0 and d > 0 and a * d - b * c > 0 and abs(b - c) <= 1e-12 * (a + d)):
            raise MappingError(f"{what}: covariance is not positive definite: {cov.tolist()}")
        if b == 0.0:
            return gtsam.noiseModel.Diagonal.Variances(np.array([a, d]))
        return gtsam.noiseModel.Gaussian.Covariance(cov)
    if not _positive_definite_3x3(cov):
        raise MappingError(f"{what}: covariance is not positive definite: {cov.tolist()}")
    diagonal = np.diagonal(cov)
    if float(np.abs(cov).sum() - np.abs(diagonal).sum()) == 0.0:
        return gtsam.noiseModel.Diagonal.Variances(diagonal.copy())
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def _positive_definite_3x3(cov: FloatArray) -> bool:
    """Whether Cholesky succeeds on a finite 3x3 matrix's lower triangle (what
    ``numpy.linalg.cholesky`` reads), in scalar math: numpy's call costs 20 us of overhead,
    and every odometry edge brings a new covariance."""
    (a, _, _), (d, e, _), (g, h, i) = cov.tolist()
    if not a > 0:
        return False
    l00 = math.sqrt(a)
    l10, l20 = d / l00, g / l00
    m11 = e - l10 * l10
    if not m11 > 0:
        return False
    l21 = (h - l20 * l10) / math.sqrt(m11)
    return bool(i - l20 * l20 - l21 * l21 > 0)


def _information(information: ArrayLike, what: str) -> Any:
    info = np.asarray(information, dtype=np.float64)
    if not np.all(np.isfinite(info)):
        raise MappingError(f"{what}: information has NaN or inf")
    try:
        np.linalg.cholesky(info)
    except np.linalg.LinAlgError:
        raise MappingError(f"{what}: information is not positive definite") from None
    return gtsam.noiseModel.Gaussian.Information(info)


def _robust(model: Any, kernel: Kernel) -> Any:
    name, k = kernel
    if name == "none":
        return model
    if name == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), model)
    if name == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), model)
    raise MappingError(f"unknown robust kernel {name!r} (none, huber, cauchy)")


def _pose(row: ArrayLike) -> Any:
    if isinstance(row, np.ndarray) and row.shape == (3,):
        return gtsam.Pose2(float(row[0]), float(row[1]), float(row[2]))
    x, y, t = np.asarray(row, dtype=np.float64)
    return gtsam.Pose2(float(x), float(y), float(t))


def _line_error(measured: FloatArray, pose_k: int, line_k: int) -> Any:
    """CustomFactor error of a robot-frame Hesse-line sighting of a world line landmark.

    The prediction is :func:`mapping.models.line_in_robot` with the sign branch chosen to
    agree with the measurement (the normal within 90 degrees of the measured one), so the
    residual stays continuous when the robot passes close to the wall where ``rho``
    changes sign; the Jacobians are :func:`mapping.models.line_jacobians` in GTSAM's
    body-frame tangent. Written out in scalar math (no numpy temporaries, keys bound
    here): the callback runs once per linearisation of every line factor, and was the
    bulk of the final Levenberg–Marquardt pass on wall-rich runs.
    """
    z0, z1 = float(measured[0]), float(measured[1])
    half_pi = 0.5 * math.pi

    def error(this: Any, values: Any, jacobians: Any) -> FloatArray:
        pose = values.atPose2(pose_k)
        rho_w, a_w = values.atPoint2(line_k)
        x, y, th = pose.x(), pose.y(), pose.theta()
        c, s = math.cos(a_w), math.sin(a_w)
        d_alpha = fast_wrap(a_w - th - z1)
        sign = 1.0
        if abs(d_alpha) > half_pi:  # the opposite normal is the one measured
            sign = -1.0
            d_alpha = fast_wrap(d_alpha + math.pi)
        if jacobians is not None:
            # d(rho)/d(world x, y) = -(c, s), rotated into the body-frame tangent
            ca, sa = math.cos(a_w - th), math.sin(a_w - th)
            jacobians[0] = np.array([[-sign * ca, -sign * sa, 0.0], [0.0, 0.0, -1.0]])
            jacobians[1] = np.array([[sign, sign * (x * s - y * c)], [0.0, 1.0]])
        return np.array([sign * (rho_w - x * c - y * s) - z0, d_alpha])

    return error


def _pose2_log(ex: float, ey: float, et: float) -> tuple[float, float, float]:
    """GTSAM's ``Pose2.Logmap`` of the pose ``(ex, ey, et)`` in scalar math."""
    if abs(et) < 1e-10:
        return ex, ey, et
    c, s = math.cos(et), math.sin(et)
    c1 = c - 1.0
    k = et / (c1 * c1 + s * s)
    # the rotation by +90 degrees of (R^T t - t), scaled
    return -k * (-s * ex + c1 * ey), k * (c1 * ex + s * ey), et


def _pose2_log_derivative(v1: float, v2: float, a: float) -> tuple[float, ...]:
    """The first two rows of ``Pose2.LogmapDerivative`` at the tangent vector
    ``(v1, v2, a)`` (the third row is ``(0, 0, 1)``), row-major: GTSAM's formula, with
    ``a / 2 cot(a / 2)`` and ``1 / a - cot(a / 2) / 2`` as series below 0.01 rad (GTSAM's
    ``1 - cos(a)`` loses digits there: its third column is off by up to 0.02 at 1e-5 rad;
    an odometry residual's rotation is that small)."""
    if abs(a) < 1e-2:
        a2 = a * a
        ah = 1.0 - a2 / 12.0 - a2 * a2 / 720.0
        rest = a / 12.0 + a * a2 / 720.0
    else:
        h = 0.5 / math.tan(0.5 * a)
        ah = a * h
        rest = 1.0 / a - h
    return ah, -0.5 * a, v1 * rest + 0.5 * v2, 0.5 * a, ah, v2 * rest - 0.5 * v1


def _biased_odometry_error(
    a_from_b: FloatArray, ka: int, kb: int, k_bias: int | None, k_scale: int | None = None
) -> Any:
    """CustomFactor error of wheel odometry whose measured turn carries a bias:
    ``turn_measured = turn + beta[0] * distance + beta[1] * turn`` (a wheel-radius mismatch
    turns the robot as it drives; a wheel-base error scales its turns), ``beta`` a Point2
    variable (``k_bias``), and/or whose distance carries a scale: the increment driven is
    ``s`` times the measured one's translation (a wheel-radius error, tyre pressure,
    slip), ``s`` a double variable (``k_scale``). The variables present follow the two
    poses, in that order. The error is ``Logmap(corrected^-1 * (a^-1 * b))`` against the
    corrected increment, with its Jacobians (the Logmap's derivative included, see
    :func:`_pose2_log_derivative`).

    Written out in scalar math (no GTSAM temporaries or numpy products): the callback runs
    at every linearisation of every odometry edge, two per keyframe and all of them in
    each iteration of the final pass. Equal to the same composition of GTSAM's ``Pose2``
    operations (a test checks it) but for the digits GTSAM's Logmap derivative loses
    at small angles."""
    dx, dy, dth = (float(v) for v in a_from_b)
    dist = math.hypot(dx, dy)
    j_bias = 2 if k_bias is not None else -1
    j_scale = (3 if k_bias is not None else 2) if k_scale is not None else -1

    def error(this: Any, values: Any, jacobians: Any) -> FloatArray:
        pa = values.atPose2(ka)
        pb = values.atPose2(kb)
        b0, b1 = values.atPoint2(k_bias) if k_bias is not None else (0.0, 0.0)
        sc = values.atDouble(k_scale) if k_scale is not None else 1.0
        ta = pa.theta()
        ca, sa = math.cos(ta), math.sin(ta)
        qx, qy = pb.x() - pa.x(), pb.y() - pa.y()
        # h = a^-1 b
        hx, hy, ht = ca * qx + sa * qy, ca * qy - sa * qx, fast_wrap(pb.theta() - ta)
        # e = corrected^-1 h
        mt = dth - (b0 * dist + b1 * dth)
        cm, sm = math.cos(mt), math.sin(mt)
        ux, uy = hx - sc * dx, hy - sc * dy
        ex, ey, et = cm * ux + sm * uy, cm * uy - sm * ux, fast_wrap(ht - mt)
        v1, v2, w = _pose2_log(ex, ey, et)
        if jacobians is None:
            return np.array([v1, v2, w])
        j00, j01, j02, j10, j11, j12 = _pose2_log_derivative(v1, v2, w)
        # d/da: d_log @ -Ad(h^-1), with h^-1 = (R(-ht) (-h.t), -ht)
        ch, sh = math.cos(ht), math.sin(ht)
        tx, ty = -(ch * hx + sh * hy), -(ch * hy - sh * hx)
        jacobians[0] = np.array(
            [
                [-j00 * ch + j01 * sh, -j00 * sh - j01 * ch, -j00 * ty + j01 * tx - j02],
                [-j10 * ch + j11 * sh, -j10 * sh - j11 * ch, -j10 * ty + j11 * tx - j12],
                [0.0, 0.0, -1.0],
            ]
        )
        jacobians[1] = np.array([[j00, j01, j02], [j10, j11, j12], [0.0, 0.0, 1.0]])
        ce, se = math.cos(et), math.sin(et)
        if j_bias >= 0:
            # corrected^-1 h = Rot(delta) e0: a left rotation, Ad(e^-1) (0, 0, 1) on the right
            lx, ly = se * ex - ce * ey, ce * ex + se * ey
            g0, g1 = j00 * lx + j01 * ly + j02, j10 * lx + j11 * ly + j12
            jacobians[j_bias] = np.array(
                [[g0 * dist, g0 * dth], [g1 * dist, g1 * dth], [dist, dth]]
            )
        if j_scale >= 0:
            # e's translation moves by R(-mt) (-dx, -dy) per unit of scale: the right
            # perturbation R(-et) of that
            px, py = -(cm * dx + sm * dy), -(cm * dy - sm * dx)
            rx, ry = ce * px + se * py, ce * py - se * px
            jacobians[j_scale] = np.array([[j00 * rx + j01 * ry], [j10 * rx + j11 * ry], [0.0]])
        return np.array([v1, v2, w])

    return error


#: the yaw-rate factor's constant Jacobians (GTSAM copies what it is handed)
_GYRO_DA = np.array([[0.0, 0.0, -1.0]])
_GYRO_DB = np.array([[0.0, 0.0, 1.0]])


def _gyro_error(turn: float, duration: float, ka: int, kb: int, kg: int) -> Any:
    """CustomFactor error of an integrated yaw rate: ``theta_b - theta_a`` is the measured
    ``turn`` minus ``bias * duration``."""
    d_bias = np.array([[duration]])

    def error(this: Any, values: Any, jacobians: Any) -> FloatArray:
        d = values.atPose2(kb).theta() - values.atPose2(ka).theta()
        r = fast_wrap(d - (turn - values.atDouble(kg) * duration))
        if jacobians is not None:
            jacobians[0] = _GYRO_DA
            jacobians[1] = _GYRO_DB
            jacobians[2] = d_bias
        return np.array([r])

    return error


def _xy_error(measured: FloatArray) -> Any:
    """A landmark's position in the pose frame (g2o EDGE_SE2_XY)."""
    z = np.array(measured, dtype=np.float64)

    def error(this: Any, values: Any, jacobians: Any) -> FloatArray:
        keys = this.keys()
        pose = values.atPose2(keys[0])
        lm = values.atPoint2(keys[1])
        c, s = math.cos(pose.theta()), math.sin(pose.theta())
        rt = np.array([[c, s], [-s, c]])
        d = lm - np.array([pose.x(), pose.y()])
        local = rt @ d
        if jacobians is not None:
            jp = np.zeros((2, 3))
            jp[:, 0:2] = -np.eye(2)
            jp[:, 2] = np.array([local[1], -local[0]])
            jacobians[0] = jp
            jacobians[1] = rt
        return np.asarray(local - z)

    return error


class FactorBatch:
    """New factors and new initial values, built from numpy, handed to a solver at once."""

    __slots__ = ("graph", "landmark_ids", "values")

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        #: landmarks given initial values in this batch
        self.landmark_ids: set[int] = set()

    def __len__(self) -> int:
        return int(self.graph.size())

    def clear(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.landmark_ids = set()

    # --- values --------------------------------------------------------------------
    def insert_pose(self, index: int, pose: ArrayLike) -> None:
        self.values.insert(pose_key(index), _pose(pose))

    def insert_landmark(self, landmark_id: int, state: ArrayLike) -> None:
        self.values.insert(landmark_key(landmark_id), np.asarray(state, dtype=np.float64).copy())
        self.landmark_ids.add(int(landmark_id))

    def insert_sensor(self, sensor_id: int, pose: ArrayLike) -> None:
        self.values.insert(sensor_key(sensor_id), _pose(pose))

    def has_pose(self, index: int) -> bool:
        return bool(self.values.exists(pose_key(index)))

    def pose(self, index: int) -> FloatArray:
        p = self.values.atPose2(pose_key(index))
        return np.array([p.x(), p.y(), p.theta()])

    def has_landmark(self, landmark_id: int) -> bool:
        return landmark_id in self.landmark_ids

    def landmark(self, landmark_id: int) -> FloatArray:
        return np.array(self.values.atPoint2(landmark_key(landmark_id)), dtype=np.float64)

    # --- factors -------------------------------------------------------------------
    def prior_landmark(self, landmark_id: int, state: ArrayLike, sigma: float) -> None:
        """A weak isotropic prior on a point landmark (keeps bearing-only ones determinate)."""
        self.graph.add(
            gtsam.PriorFactorPoint2(
                landmark_key(landmark_id),
                np.asarray(state, dtype=np.float64),
                gtsam.noiseModel.Isotropic.Sigma(2, float(sigma)),
            )
        )

    def prior_pose(self, index: int, pose: ArrayLike, covariance: ArrayLike) -> None:
        self.graph.add(
            gtsam.PriorFactorPose2(pose_key(index), _pose(pose), _gaussian(covariance, "prior"))
        )

    def between(
        self,
        a: int,
        b: int,
        a_from_b: ArrayLike,
        covariance: ArrayLike | None = None,
        information: ArrayLike | None = None,
        kernel: Kernel = ("none", 0.0),
    ) -> None:
        what = f"relative pose {a} -> {b}"
        if information is not None:
            model = _information(information, what)
        else:
            model = _gaussian(covariance if covariance is not None else np.eye(3), what)
        self.graph.add(
            gtsam.BetweenFactorPose2(
                pose_key(a), pose_key(b), _pose(a_from_b), _robust(model, kernel)
            )
        )

    def biased_between(
        self,
        a: int,
        b: int,
        a_from_b: ArrayLike,
        covariance: ArrayLike,
        segment: int | None,
        scale_segment: int | None = None,
    ) -> None:
        """Wheel odometry ``a -> b`` corrected by the heading bias of ``segment`` and/or
        the distance scale of ``scale_segment`` (``None``: that correction is not made)."""
        if segment is None and scale_segment is None:
            raise MappingError(f"relative pose {a} -> {b}: neither a bias nor a scale")
        model = _gaussian(covariance, f"relative pose {a} -> {b}")
        ka, kb = pose_key(a), pose_key(b)
        kc = bias_key(segment) if segment is not None else None
        ks = scale_key(scale_segment) if scale_segment is not None else None
        keys = [ka, kb] + [k for k in (kc, ks) if k is not None]
        meas = np.asarray(a_from_b, dtype=np.float64)
        self.graph.add(
            gtsam.CustomFactor(model, keys, _biased_odometry_error(meas, ka, kb, kc, ks))
        )

    def insert_bias(self, segment: int, value: ArrayLike) -> None:
        self.values.insert(bias_key(segment), np.asarray(value, dtype=np.float64).copy())

    def prior_bias(self, segment: int, sigmas: ArrayLike) -> None:
        """Zero-mean prior on a segment's odometry bias."""
        self.graph.add(
            gtsam.PriorFactorPoint2(
                bias_key(segment),
                np.zeros(2),
                gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64)),
            )
        )

    def bias_walk(self, segment_a: int, segment_b: int, sigmas: ArrayLike) -> None:
        """The bias of consecutive segments differs by a random walk step."""
        self.graph.add(
            gtsam.BetweenFactorPoint2(
                bias_key(segment_a),
                bias_key(segment_b),
                np.zeros(2),
                gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64)),
            )
        )

    def insert_scale(self, segment: int, value: float) -> None:
        self.values.insert(scale_key(segment), float(value))

    def prior_scale(self, segment: int, sigma: float) -> None:
        """A prior around 1 on a segment's odometry distance scale."""
        self.graph.add(
            gtsam.PriorFactorDouble(
                scale_key(segment), 1.0, gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
            )
        )

    def scale_walk(self, segment_a: int, segment_b: int, sigma: float) -> None:
        """The distance scale of consecutive segments differs by a random walk step."""
        self.graph.add(
            gtsam.BetweenFactorDouble(
                scale_key(segment_a),
                scale_key(segment_b),
                0.0,
                gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)),
            )
        )

    def gyro(
        self, a: int, b: int, turn: float, duration: float, sigma: float, segment: int
    ) -> None:
        """Integrated yaw rate ``a -> b`` with the bias variable of ``segment``."""
        if not (sigma > 0 and math.isfinite(sigma) and math.isfinite(turn) and duration >= 0):
            raise MappingError(f"yaw rate {a} -> {b}: turn, duration and sigma > 0 must be finite")
        ka, kb, kg = pose_key(a), pose_key(b), gyro_key(segment)
        model = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
        self.graph.add(
            gtsam.CustomFactor(model, [ka, kb, kg], _gyro_error(turn, duration, ka, kb, kg))
        )

    def insert_gyro_bias(self, segment: int, value: float) -> None:
        self.values.insert(gyro_key(segment), float(value))

    def gyro_bias_prior(self, segment: int, sigma: float) -> None:
        self.graph.add(
            gtsam.PriorFactorDouble(
                gyro_key(segment), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
            )
        )

    def gyro_bias_walk(self, segment_a: int, segment_b: int, sigma: float) -> None:
        self.graph.add(
            gtsam.BetweenFactorDouble(
                gyro_key(segment_a),
                gyro_key(segment_b),
                0.0,
                gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)),
            )
        )

    def has_bias(self, segment: int) -> bool:
        return bool(self.values.exists(bias_key(segment)))

    def bias(self, segment: int) -> FloatArray:
        return np.array(self.values.atPoint2(bias_key(segment)), dtype=np.float64)

    def has_scale(self, segment: int) -> bool:
        return bool(self.values.exists(scale_key(segment)))

    def scale(self, segment: int) -> float:
        return float(self.values.atDouble(scale_key(segment)))

    def pose_to_xy(
        self, pose: int, landmark_id: int, xy: ArrayLike, information: ArrayLike
    ) -> None:
        model = _information(information, f"landmark {landmark_id} from pose {pose}")
        z = np.asarray(xy, dtype=np.float64)
        self.graph.add(
            gtsam.CustomFactor(model, [pose_key(pose), landmark_key(landmark_id)], _xy_error(z))
        )

    def range_bearing(
        self,
        pose: int,
        landmark_id: int,
        rng: float,
        bearing: float,
        covariance_rb: ArrayLike,
        kernel: Kernel = ("none", 0.0),
    ) -> None:
        """``covariance_rb``: 2x2 covariance of ``(range, bearing)`` (GTSAM orders bearing first)."""
        cov_br = np.ascontiguousarray(np.asarray(covariance_rb, dtype=np.float64)[::-1, ::-1])
        model = _robust(_gaussian(cov_br, f"sighting of landmark {landmark_id}"), kernel)
        self.graph.add(
            gtsam.BearingRangeFactor2D(
                pose_key(pose),
                landmark_key(landmark_id),
                gtsam.Rot2(float(bearing)),
                float(rng),
                model,
            )
        )

    def sensor_on_pose(
        self, pose: int, sensor_id: int, robot_from_sensor: ArrayLike, covariance: ArrayLike
    ) -> None:
        """Ties sensor pose ``c<sensor_id>`` to ``x<pose> * robot_from_sensor``. GTSAM's 2-D
        bearing factor has no body-to-sensor pose, so a sensor ahead of the robot origin is
        its own variable; this keeps the bearing factors native (a Python CustomFactor costs
        about 20x more per linearisation)."""
        model = _gaussian(covariance, f"sensor {sensor_id} on pose {pose}")
        self.graph.add(
            gtsam.BetweenFactorPose2(
                pose_key(pose), sensor_key(sensor_id), _pose(robot_from_sensor), model
            )
        )

    def bearing(
        self,
        pose: int,
        landmark_id: int,
        bearing: float,
        sigma: float,
        kernel: Kernel = ("none", 0.0),
        sensor: int | None = None,
    ) -> None:
        """A bearing from keyframe ``pose``, or from sensor pose ``sensor`` when given."""
        if not (sigma > 0 and math.isfinite(sigma)):
            raise MappingError(f"bearing sighting of landmark {landmark_id}: sigma must be > 0")
        model = _robust(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)), kernel)
        origin = pose_key(pose) if sensor is None else sensor_key(sensor)
        self.graph.add(
            gtsam.BearingFactor2D(
                origin, landmark_key(landmark_id), gtsam.Rot2(float(bearing)), model
            )
        )

    def line(
        self,
        pose: int,
        landmark_id: int,
        rho: float,
        alpha: float,
        covariance: ArrayLike,
        kernel: Kernel = ("none", 0.0),
    ) -> None:
        model = _robust(_gaussian(covariance, f"line sighting of landmark {landmark_id}"), kernel)
        z = np.array([float(rho), float(alpha)])
        pk, lk = pose_key(pose), landmark_key(landmark_id)
        self.graph.add(gtsam.CustomFactor(model, [pk, lk], _line_error(z, pk, lk)))


@dataclass(frozen=True, slots=True)
class GraphSolution:
    """Poses (by index), landmark states (by id) and the graph error at a solution."""

    poses: FloatArray
    landmark_ids: np.ndarray
    landmarks: FloatArray
    error: float


def _extract(
    values: Any, n_poses: int, landmark_ids: Sequence[int]
) -> tuple[FloatArray, FloatArray]:
    return _pose_rows(values, n_poses), _landmark_rows(values, landmark_ids)


def _pose_rows(values: Any, n_poses: int) -> FloatArray:
    """Keyframe poses ``x0 .. x<n-1>`` as ``(n, 3)``, in one C++ call when ``values`` holds
    exactly those keyframes (a Python loop over ``atPose2`` costs ~5 us a pose, and the
    pipeline asks for every pose after each loop closure)."""
    if n_poses == 0:
        return np.zeros((0, 3))
    rows = np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64)
    # Pose2 values come sorted by key: other Pose2 symbols (sensor poses 'c') sort before
    # 'x'; the two ends are checked, so any other layout takes the key-by-key path
    if rows.shape[0] >= n_poses:
        out = rows[rows.shape[0] - n_poses :]
        if _is_pose(out[0], values, 0) and _is_pose(out[-1], values, n_poses - 1):
            return np.array(out)
    poses = np.empty((n_poses, 3))
    for i in range(n_poses):
        p = values.atPose2(pose_key(i))
        poses[i] = (p.x(), p.y(), p.theta())
    return poses


def _is_pose(row: FloatArray, values: Any, index: int) -> bool:
    key = pose_key(index)
    if not values.exists(key):
        return False
    p = values.atPose2(key)
    return bool(row[0] == p.x() and row[1] == p.y() and row[2] == p.theta())


def _landmark_rows(values: Any, landmark_ids: Sequence[int]) -> FloatArray:
    """Landmark states in the order of ``landmark_ids``; one C++ call when the ids are
    every landmark in ``values`` (then they are its last Point2 values, sorted by id)."""
    ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
    m = ids.shape[0]
    if m == 0:
        return np.zeros((0, 2))
    rows = np.asarray(gtsam.utilities.extractPoint2(values), dtype=np.float64)
    if rows.shape[0] >= m:
        order = np.argsort(ids, kind="stable")
        tail = rows[rows.shape[0] - m :]
        lo, hi = int(ids[order[0]]), int(ids[order[-1]])
        if (
            np.unique(ids).shape[0] == m
            and np.array_equal(tail[0], values.atPoint2(landmark_key(lo)))
            and np.array_equal(tail[-1], values.atPoint2(landmark_key(hi)))
            and hi - lo + 1 >= m
        ):
            out = np.empty((m, 2))
            out[order] = tail
            return out
    lms = np.empty((m, 2))
    for k, lid in enumerate(ids.tolist()):
        lms[k] = values.atPoint2(landmark_key(lid))
    return lms


def normalise_line(state: ArrayLike) -> FloatArray:
    """A Hesse line with ``rho >= 0`` and ``alpha`` in ``[-pi, pi)``."""
    rho, alpha = np.asarray(state, dtype=np.float64)
    if rho < 0:
        rho, alpha = -rho, alpha + math.pi
    return np.array([rho, float(wrap_angle(alpha))])


@dataclass(frozen=True, slots=True)
class LmOptions:
    max_iterations: int = 100
    relative_error_tol: float = 1e-7
    absolute_error_tol: float = 1e-9


class _Graph:
    """Everything added so far, as one GTSAM graph + the current values (batch solving)."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()

    def absorb(self, batch: FactorBatch) -> None:
        self.graph.push_back(batch.graph)
        self.values.insert(batch.values)


def _lm(graph: Any, values: Any, options: LmOptions) -> tuple[Any, int]:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(options.absolute_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    try:
        result = optimizer.optimize()
    except RuntimeError as err:
        raise MappingError(f"Levenberg-Marquardt failed: {err}") from err
    return result, int(optimizer.iterations())


def _gauss_newton(
    graph: Any, values: Any, max_iterations: int, relative_tol: float = 1e-7
) -> tuple[Any, int]:
    """Gauss–Newton from a good start; a step that raises the error is halved (up to ten
    times) and the iteration stops when the error no longer drops by ``relative_tol``."""
    try:
        err = float(graph.error(values))
        done = 0
        for _ in range(max_iterations):
            delta = graph.linearize(values).optimize()
            step, new, new_err = 1.0, values, err
            for _ in range(10):
                trial = values.retract(delta if step == 1.0 else delta.scale(step))
                trial_err = float(graph.error(trial))
                if trial_err <= err:
                    new, new_err = trial, trial_err
                    break
                step *= 0.5
            done += 1
            if new is values:  # no step lowers the error: at the optimum (numerically)
                break
            gain = err - new_err
            values, err = new, new_err
            if gain <= relative_tol * max(err, 1e-12):
                break
    except RuntimeError as err_:
        raise MappingError(f"Gauss-Newton failed: {err_}") from err_
    return values, done


class BatchSolver:
    """Levenberg–Marquardt over the whole graph (re-solved on demand)."""

    def __init__(self, options: LmOptions | None = None) -> None:
        self._all = _Graph()
        self.options = options or LmOptions()
        self.iterations = 0
        self._marginals: Any = None
        self._dirty = False

    def add(self, batch: FactorBatch) -> None:
        self._all.absorb(batch)
        self._marginals = None
        self._dirty = True

    def solve(self) -> None:
        if self._all.graph.size() == 0:
            return
        if not self._dirty:
            return
        values, self.iterations = _lm(self._all.graph, self._all.values, self.options)
        bad = _non_finite(values)
        if bad is not None:
            raise MappingError(f"Levenberg-Marquardt estimate diverged: {bad} is not finite")
        self._all.values = values
        self._marginals = None
        self._dirty = False

    def pose(self, index: int) -> FloatArray:
        p = self._all.values.atPose2(pose_key(index))
        return np.array([p.x(), p.y(), p.theta()])

    def landmark(self, landmark_id: int) -> FloatArray:
        return np.array(self._all.values.atPoint2(landmark_key(landmark_id)), dtype=np.float64)

    def has_landmark(self, landmark_id: int) -> bool:
        return bool(self._all.values.exists(landmark_key(landmark_id)))

    def error(self) -> float:
        return float(self._all.graph.error(self._all.values))

    def size(self) -> int:
        return int(self._all.graph.size())

    def _marg(self) -> Any:
        if self._marginals is None:
            try:
                self._marginals = gtsam.Marginals(self._all.graph, self._all.values)
            except RuntimeError as err:
                raise MappingError(f"marginals failed (under-constrained graph?): {err}") from err
        return self._marginals

    def linear_pose(self, index: int) -> FloatArray:
        """Keyframe ``index`` where its marginals are computed: the estimate."""
        return self.pose(index)

    def pose_covariance(self, index: int) -> FloatArray:
        return _world_pose_cov(
            np.asarray(self._marg().marginalCovariance(pose_key(index))), self.pose(index)
        )

    def landmark_covariance(self, landmark_id: int) -> FloatArray:
        return np.asarray(self._marg().marginalCovariance(landmark_key(landmark_id)))

    def poses(self, n_poses: int) -> FloatArray:
        return _pose_rows(self._all.values, n_poses)

    def bias(self, segment: int) -> FloatArray:
        return np.array(self._all.values.atPoint2(bias_key(segment)), dtype=np.float64)

    def scale(self, segment: int) -> float:
        return float(self._all.values.atDouble(scale_key(segment)))

    def pose_bias_covariance(self, index: int, segment: int) -> FloatArray:
        keys = [pose_key(index), bias_key(segment)]
        return _pose_bias_joint(self._marg().jointMarginalCovariance(keys), keys, self.pose(index))

    def landmark_states(self, landmark_ids: Sequence[int]) -> FloatArray:
        return _landmark_rows(self._all.values, landmark_ids)

    def solution(
        self, n_poses: int, landmark_ids: Sequence[int], with_error: bool = True
    ) -> GraphSolution:
        poses, lms = _extract(self._all.values, n_poses, landmark_ids)
        err = self.error() if with_error else math.nan
        return GraphSolution(poses, np.asarray(landmark_ids, np.int64), lms, err)


def _pose_bias_joint(joint: Any, keys: list[int], pose: FloatArray) -> FloatArray:
    """``(5, 5)`` joint covariance of a pose (world ``x, y, theta``) and a bias Point2."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.empty((5, 5))
    out[:3, :3] = r @ np.asarray(joint.at(keys[0], keys[0])) @ r.T
    out[:3, 3:] = r @ np.asarray(joint.at(keys[0], keys[1]))
    out[3:, :3] = out[:3, 3:].T
    out[3:, 3:] = np.asarray(joint.at(keys[1], keys[1]))
    return 0.5 * (out + out.T)


def _world_pose_cov(cov_body: FloatArray, pose: FloatArray) -> FloatArray:
    """GTSAM's Pose2 covariance is in the body-frame tangent; rotate to world ``(x, y, theta)``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = r @ cov_body @ r.T
    return 0.5 * (out + out.T)


def _reason(err: BaseException) -> str:
    """The first sentence of a (multi-line) GTSAM exception message, on one line."""
    text = " ".join(str(err).split())
    return text.split(". ")[0].rstrip(".") or type(err).__name__


def _non_finite(values: Any) -> str | None:
    """Which kind of variable of ``values`` is not finite (``None`` when all are)."""
    if not np.all(np.isfinite(np.asarray(gtsam.utilities.extractPose2(values)))):
        return "a pose"
    if not np.all(np.isfinite(np.asarray(gtsam.utilities.extractPoint2(values)))):
        return "a landmark or bias"
    return None


#: the final Gauss-Newton pass stops once an iteration lowers the graph error by less than
#: this fraction. It converges linearly, about 5x per iteration; park 600 s seed 1 (the
#: pipeline's recorded back-end calls replayed): 7 iterations at 1e-6, 5 at 1e-5 (1.20 ->
#: 0.87 s CPU), poses within 0.12 mm and landmarks within 0.02 mm of the 1e-6 result
FINISH_RELATIVE_TOL = 1e-5


class Isam2Solver:
    """iSAM2: each ``add`` hands the solver only the new factors and values.

    **Recovery.** iSAM2 takes Gauss–Newton steps without damping, so a large correction
    can make an update throw (GTSAM's IndeterminateSystemException) or, worse, run away
    without throwing (park 600 s with spike ranges corrected: a turn-scale bias estimate
    of 9e8). Either way :meth:`recover` re-solves every factor handed over so far with
    Levenberg–Marquardt, starting from the last estimate that passed the back-end's
    divergence check (:meth:`keep`; the initial guesses for variables added since), and
    re-seeds a fresh iSAM2 at the result. ``recoveries`` counts them; after
    ``max_recoveries`` the run stops with a :class:`MappingError`. A non-finite value is
    never handed out: reading one recovers first, and raises when that does not help.

    **Python factors without copies.** GTSAM's Python binding hands a ``CustomFactor``'s
    error function the ``Values`` it is linearised at; a C++ ``Values`` that no Python
    object wraps is *copied* for the call (pybind11 passes a ``const`` reference by
    copy), and iSAM2 linearises at its own linearisation point. So every linearisation
    of a Python factor (the odometry-bias and yaw-rate edges: two per keyframe, more when
    relinearising) copied every variable: 2 ms per call at 9000 keyframes, which made
    each update cost grow with the run. pybind11 passes an object that a Python wrapper
    already holds as that wrapper, so the solver keeps iSAM2's linearisation point
    wrapped (``_theta``, from ``getLinearizationPoint()``) for as long as that iSAM2
    lives: a call then costs the same at any size (0.12 ms against 8.1 ms for an update
    with one Python factor at 20,000 variables).
    """

    def __init__(
        self,
        relinearize_threshold: float = 0.1,
        relinearize_skip: int = 10,
        snapshot_every: int = 100,
        max_recoveries: int = 10,
        recovery_iterations: int = 20,
    ) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(relinearize_threshold))
        params.relinearizeSkip = int(relinearize_skip)
        self._params = params
        self._isam: Any = None
        self._theta: Any = None
        self._reset()
        self.updates = 0
        #: whole-graph re-solves: after an update threw, or after a divergence
        self.recoveries = 0
        #: ... of which after a divergence (:meth:`recover` called by the back-end)
        self.divergences = 0
        self.max_recoveries = int(max_recoveries)
        #: Levenberg–Marquardt iterations of one whole-graph re-solve
        self.recovery_iterations = int(recovery_iterations)
        # every factor and initial value handed over, so that a failed update can be
        # redone from scratch (a failed iSAM2 update may leave the solver half-updated)
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        #: the last estimate that passed the back-end's check, and ``updates`` then
        self._good: Any = None
        self._good_at = 0
        self._snapshot_every = max(1, int(snapshot_every))

    def _reset(self) -> None:
        """An empty iSAM2 in place of the current one (released first: one instance at a
        time), its linearisation point wrapped (see the class docstring)."""
        self._release()
        self._isam = gtsam.ISAM2(self._params)
        self._theta = self._isam.getLinearizationPoint()
        #: cliques of the Bayes tree after the last update (what an update's fixed cost
        #: grows with, see :func:`mapping.graph.isam2.keyframe_group`)
        self.cliques = 0

    def _release(self) -> None:
        """Drop the current iSAM2 (its Bayes tree, linearised factors and values)."""
        self._isam = self._theta = None

    def _seed(self, graph: Any, values: Any) -> None:
        """A fresh iSAM2 holding ``graph`` linearised at ``values`` (raises GTSAM's
        ``RuntimeError`` when its elimination fails)."""
        self._reset()
        self.cliques = int(self._isam.update(graph, values).getCliques())

    def add(self, batch: FactorBatch) -> None:
        self._graph.push_back(batch.graph)
        self._initial.insert(batch.values)
        self.updates += 1
        try:
            self.cliques = int(self._isam.update(batch.graph, batch.values).getCliques())
        except RuntimeError as err:
            # from here on QR: slower than Cholesky but stable on the poorly conditioned
            # systems that made Cholesky fail (else the next update fails the same way)
            self._params.setFactorization("QR")
            self._resolve(f"iSAM2 update {self.updates} failed ({_reason(err)})", *self._current())

    def _current(self) -> tuple[Any, str]:
        """iSAM2's estimate when it can give a finite one, else the last good one."""
        try:
            values = self._isam.calculateEstimate()
        except RuntimeError:
            return self._last_good()  # a broken solver
        if _non_finite(values) is not None:
            return self._last_good()
        return values, "iSAM2's last estimate"

    def _last_good(self) -> tuple[Any, str]:
        if self._good is None:
            return None, "the initial guesses"
        return self._good, f"the estimate of update {self._good_at}"

    def snapshot_due(self) -> bool:
        """Whether the last good estimate is ``snapshot_every`` updates old (a copy costs
        a back-substitution of everything: 7 ms at 7000 keyframes)."""
        return self._good is None or self.updates - self._good_at >= self._snapshot_every

    def snapshot(self, n_poses: int) -> tuple[Any, FloatArray]:
        """The current estimate (opaque) and its keyframe poses, for the back-end to check
        before :meth:`keep` takes it."""
        values = self._isam.calculateEstimate()
        return values, _pose_rows(values, n_poses)

    def keep(self, snapshot: Any) -> None:
        """``snapshot`` passed the back-end's divergence check: the start of a later
        recovery."""
        self._good, self._good_at = snapshot, self.updates

    def recover(self, why: str) -> None:
        """The back-end found the estimate diverged (``why``): re-solve from the last good
        estimate."""
        self.divergences += 1
        self._resolve(why, *self._last_good())

    def _resolve(self, why: str, start: Any, since: str) -> None:
        """Levenberg–Marquardt over every factor, whose damping copes where iSAM2's
        Gauss–Newton steps did not, from ``start`` (the initial guesses where it has no
        value, or for everything when ``None``), then a fresh iSAM2 seeded at the
        result. Raises :class:`MappingError` when that fails, does not give a finite
        estimate, or ``max_recoveries`` were spent."""
        if self.recoveries >= self.max_recoveries:
            raise MappingError(f"{why}; giving up after {self.recoveries} whole-graph re-solves")
        values = gtsam.Values(self._initial)
        if start is not None:
            values.update(start)
        log.warning("%s; re-solving the whole graph from %s", why, since)
        try:
            result, _ = _lm(self._graph, values, LmOptions(max_iterations=self.recovery_iterations))
            bad = _non_finite(result)
            if bad is not None:
                raise MappingError(f"{bad} is not finite")
            self._seed(self._graph, result)
        except (RuntimeError, MappingError) as again:
            raise MappingError(
                f"{why}; re-solving the whole graph failed: {_reason(again)}"
            ) from again
        self.recoveries += 1
        self._good, self._good_at = result, self.updates

    def _estimate(self, what: str) -> Any:
        """iSAM2's estimate when finite; else recover and return the re-solved one (finite)."""
        values = self._isam.calculateEstimate()
        bad = _non_finite(values)
        if bad is None:
            return values
        self.recover(f"iSAM2 estimate diverged: {bad} is not finite ({what})")
        return self._isam.calculateEstimate()

    def relinearise(self, iterations: int, tol: float = 1e-9) -> int:
        """Extra iSAM2 updates (forced relinearisation) until the error settles."""
        done = 0
        prev = self.error()
        for _ in range(iterations):
            params = gtsam.ISAM2UpdateParams()
            params.force_relinearize = True
            try:
                self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            except RuntimeError as exc:
                self._params.setFactorization("QR")
                self._resolve(f"forced relinearisation failed ({_reason(exc)})", *self._current())
                return done + 1
            done += 1
            err = self.error()
            if abs(prev - err) <= tol * max(1.0, prev):
                break
            prev = err
        return done

    def polish(self, max_iterations: int) -> int:
        """Final relinearisation of everything: Gauss–Newton with step halving over every
        factor from iSAM2's estimate (iSAM2 never relinearises variables whose change
        stays below its threshold), then iSAM2 is re-seeded at the result so that later
        updates and marginals continue from it. Returns the iterations.

        Gauss–Newton rather than GTSAM's Levenberg–Marquardt: the start is near the
        optimum, and GTSAM's optimiser linearises the Python factors at its own
        ``Values``, which the binding copies for every call (see the class docstring);
        driven from here the values are Python's own. The old iSAM2 is released once its
        estimate is taken: one Bayes tree at a time (two were the peak memory of long
        runs)."""
        graph = self._graph
        if graph.size() == 0:
            return 0
        start = self._estimate("before the final pass")
        self._release()
        try:
            # iSAM2's estimate is near the optimum: a few iterations
            values, iterations = _gauss_newton(
                graph, start, min(max_iterations, 10), relative_tol=FINISH_RELATIVE_TOL
            )
        except MappingError as err:
            # a nearly singular linearisation (park 600 s seed 0 without the heading-bias
            # calibration: a landmark seen along one ray): Levenberg-Marquardt's damping
            # copes with it, from the same start
            log.warning(
                "final Gauss-Newton pass failed (%s); Levenberg-Marquardt instead",
                " ".join(str(err).split())[:160],
            )
            try:
                values, iterations = _lm(graph, start, LmOptions(max_iterations))
            except MappingError:
                self._reset()  # the run stops here; the solver stays answerable
                raise
        del start
        try:
            self._seed(graph, values)
        except RuntimeError as err:
            # Cholesky found the system indeterminate: QR, from the same values
            self._params.setFactorization("QR")
            why = f"iSAM2 re-seed after the final pass failed ({_reason(err)})"
            self._resolve(why, values, "the final pass")
        return iterations

    def pose(self, index: int) -> FloatArray:
        p = self._isam.calculateEstimatePose2(pose_key(index))
        row = np.array([p.x(), p.y(), p.theta()])
        if not np.all(np.isfinite(row)):
            self.recover(f"iSAM2 estimate diverged: pose {index} is not finite")
            return self.pose(index)
        return row

    def landmark(self, landmark_id: int) -> FloatArray:
        row = np.asarray(
            self._isam.calculateEstimatePoint2(landmark_key(landmark_id)), dtype=np.float64
        )
        if not np.all(np.isfinite(row)):
            self.recover(f"iSAM2 estimate diverged: landmark {landmark_id} is not finite")
            return self.landmark(landmark_id)
        return row

    def has_landmark(self, landmark_id: int) -> bool:
        return bool(self._isam.valueExists(landmark_key(landmark_id)))

    def error(self) -> float:
        return float(self._isam.getFactorsUnsafe().error(self._isam.calculateEstimate()))

    def size(self) -> int:
        return int(self._isam.getFactorsUnsafe().nrFactors())

    def _marginal(self, what: str, keys: list[int]) -> Any:
        """iSAM2's (joint) marginal covariance of ``keys``. When Cholesky finds the system
        indeterminate there (Victoria Park without spikes: a tree seen along one ray),
        re-solve with QR once and ask again; a second failure is a :class:`MappingError`."""
        for attempt in range(2):
            try:
                if len(keys) == 1:
                    return self._isam.marginalCovariance(keys[0])
                return self._isam.jointMarginalCovariance(keys)
            except RuntimeError as err:
                why = f"iSAM2 marginal covariance of {what} failed ({_reason(err)})"
                if attempt:
                    raise MappingError(why) from err
                self._params.setFactorization("QR")
                self._resolve(why, *self._current())
        raise AssertionError("unreachable")

    def linear_pose(self, index: int) -> FloatArray:
        """Keyframe ``index`` at iSAM2's linearisation point, where its marginals are
        computed: reading it needs no back-substitution (reading the estimate after an
        update does, over the cliques the update changed). It differs from the estimate
        by less than the relinearisation threshold."""
        p = self._theta.atPose2(pose_key(index))
        return np.array([p.x(), p.y(), p.theta()])

    def pose_covariance(self, index: int) -> FloatArray:
        """The marginal of keyframe ``index`` in world ``x, y, theta``: rotated from the
        body-frame tangent at the linearisation point, where the Bayes tree's Jacobians
        were taken."""
        cov = np.asarray(self._marginal(f"pose {index}", [pose_key(index)]))
        return _world_pose_cov(cov, self.linear_pose(index))

    def landmark_covariance(self, landmark_id: int) -> FloatArray:
        key = landmark_key(landmark_id)
        return np.asarray(self._marginal(f"landmark {landmark_id}", [key]))

    def poses(self, n_poses: int) -> FloatArray:
        """Every keyframe's estimate: one back-substitution and one pass over the poses
        (loop search asks after each closure); only the poses are checked for finiteness,
        as only they leave (checking every value too cost as much again: 15 against 8 ms
        at 9000 keyframes)."""
        rows = _pose_rows(self._isam.calculateEstimate(), n_poses)
        if rows.shape[0] and not np.all(np.isfinite(rows)):
            self.recover("iSAM2 estimate diverged: a pose is not finite (poses)")
            rows = _pose_rows(self._isam.calculateEstimate(), n_poses)
        return rows

    def bias(self, segment: int) -> FloatArray:
        row = np.asarray(self._isam.calculateEstimatePoint2(bias_key(segment)), dtype=np.float64)
        if not np.all(np.isfinite(row)):
            self.recover(f"iSAM2 estimate diverged: odometry bias {segment} is not finite")
            return self.bias(segment)
        return row

    def scale(self, segment: int) -> float:
        value = float(self._isam.calculateEstimateDouble(scale_key(segment)))
        if not math.isfinite(value):
            self.recover(f"iSAM2 estimate diverged: odometry scale {segment} is not finite")
            return self.scale(segment)
        return value

    def pose_bias_covariance(self, index: int, segment: int) -> FloatArray:
        keys = [pose_key(index), bias_key(segment)]
        joint = self._marginal(f"pose {index} and odometry bias {segment}", keys)
        return _pose_bias_joint(joint, keys, self.linear_pose(index))

    def landmark_states(self, landmark_ids: Sequence[int]) -> FloatArray:
        return _landmark_rows(self._estimate("landmarks"), landmark_ids)

    def solution(
        self, n_poses: int, landmark_ids: Sequence[int], with_error: bool = True
    ) -> GraphSolution:
        """Poses and landmarks; the graph error (one evaluation of every factor, Python
        line factors included) only ``with_error``."""
        values = self._estimate("solution")
        poses, lms = _extract(values, n_poses, landmark_ids)
        err = float(self._isam.getFactorsUnsafe().error(values)) if with_error else math.nan
        return GraphSolution(poses, np.asarray(landmark_ids, np.int64), lms, err)


def batch_solve(
    batch: FactorBatch, n_poses: int, landmark_ids: Sequence[int], options: LmOptions | None = None
) -> tuple[GraphSolution, int]:
    """LM over a self-contained batch (pose-graph files); returns the solution and iterations."""
    values, iters = _lm(batch.graph, batch.values, options or LmOptions())
    poses, lms = _extract(values, n_poses, landmark_ids)
    return (
        GraphSolution(
            poses, np.asarray(landmark_ids, np.int64), lms, float(batch.graph.error(values))
        ),
        iters,
    )


def pose_graph_marginals(
    batch: FactorBatch, n_poses: int, landmark_ids: Sequence[int], options: LmOptions
) -> tuple[GraphSolution, int, tuple[FloatArray, FloatArray]]:
    """LM over a self-contained batch, then the marginals of the last pose (world
    ``x, y, theta``) and of every landmark."""
    values, iters = _lm(batch.graph, batch.values, options)
    poses, lms = _extract(values, n_poses, landmark_ids)
    sol = GraphSolution(
        poses, np.asarray(landmark_ids, np.int64), lms, float(batch.graph.error(values))
    )
    try:
        marg = gtsam.Marginals(batch.graph, values)
        last = _world_pose_cov(
            np.asarray(marg.marginalCovariance(pose_key(n_poses - 1))), poses[-1]
        )
        lm_cov = np.array(
            [np.asarray(marg.marginalCovariance(landmark_key(lid))) for lid in landmark_ids]
        ).reshape(-1, 2, 2)
    except RuntimeError as err:
        log.warning("marginals failed (%s); covariances set to NaN", err)
        last = np.full((3, 3), np.nan)
        lm_cov = np.full((len(landmark_ids), 2, 2), np.nan)
    return sol, iters, (last, lm_cov)


def plain_isam2_planar(
    odometry: FloatArray,
    odometry_covariance: FloatArray,
    sighting_pose: np.ndarray,
    sighting_landmark: np.ndarray,
    sighting_range_bearing: FloatArray,
    sighting_covariance: FloatArray,
    initial_covariance: FloatArray,
    relinearize_threshold: float = 0.1,
    relinearize_skip: int = 10,
) -> tuple[np.ndarray, np.ndarray, float]:
    """The benchmark's reference: the same factors and the same initial-guess policy as
    ``Isam2Backend`` on a planar-SLAM problem, written directly against GTSAM as its
    examples do (no semslam records, no checks). Returns per-step wall and CPU seconds
    (``(N,)`` each: build the keyframe's factors + ``update``) and the final graph error
    (before any finish)."""
    import time

    def model(cov: FloatArray) -> Any:
        # the same model types as the back-end: diagonal covariances -> Diagonal
        d = np.diagonal(cov)
        if np.count_nonzero(cov - np.diag(d)) == 0:
            return gtsam.noiseModel.Diagonal.Variances(d.copy())
        return gtsam.noiseModel.Gaussian.Covariance(cov)

    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    isam = gtsam.ISAM2(params)
    n = odometry.shape[0] + 1
    starts = np.searchsorted(sighting_pose, np.arange(n + 1), side="left")
    seen: set[int] = set()
    steps = np.empty(n)
    cpu = np.empty(n)
    tip = gtsam.Pose2(0.0, 0.0, 0.0)
    x = gtsam.symbol_shorthand.X
    lsym = gtsam.symbol_shorthand.L
    for k in range(n):
        t0 = time.perf_counter()
        c0 = time.process_time()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            graph.add(gtsam.PriorFactorPose2(x(0), tip, model(initial_covariance)))
        else:
            o = odometry[k - 1]
            meas = gtsam.Pose2(o[0], o[1], o[2])
            graph.add(
                gtsam.BetweenFactorPose2(
                    x(k - 1),
                    x(k),
                    meas,
                    model(odometry_covariance[k - 1]),
                )
            )
            tip = tip.compose(meas)
        values.insert(x(k), tip)
        for s in range(int(starts[k]), int(starts[k + 1])):
            lid = int(sighting_landmark[s])
            r, b = sighting_range_bearing[s]
            c = sighting_covariance[s]
            cov_br = np.array([[c[1, 1], c[1, 0]], [c[0, 1], c[0, 0]]])
            if lid not in seen:
                seen.add(lid)
                values.insert(
                    lsym(lid), tip.transformFrom(np.array([r * math.cos(b), r * math.sin(b)]))
                )
            graph.add(gtsam.BearingRangeFactor2D(x(k), lsym(lid), gtsam.Rot2(b), r, model(cov_br)))
        isam.update(graph, values)
        if (k + 1) % max(1, relinearize_skip) == 0:
            tip = isam.calculateEstimatePose2(x(k))
        cpu[k] = time.process_time() - c0
        steps[k] = time.perf_counter() - t0
    error = float(isam.getFactorsUnsafe().error(isam.calculateEstimate()))
    return steps, cpu, error
