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
from mapping.models import line_in_robot, line_jacobians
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
]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: robust kernel: ("none" | "huber" | "cauchy", threshold)
Kernel = tuple[str, float]


def pose_key(index: int) -> int:
    return int(gtsam.symbol("x", int(index)))


def landmark_key(landmark_id: int) -> int:
    return int(gtsam.symbol("l", int(landmark_id)))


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
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise MappingError(f"{what}: covariance is not positive definite: {cov.tolist()}") from None
    diagonal = np.diagonal(cov)
    if float(np.abs(cov).sum() - np.abs(diagonal).sum()) == 0.0:
        return gtsam.noiseModel.Diagonal.Variances(diagonal.copy())
    return gtsam.noiseModel.Gaussian.Covariance(cov)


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


def _line_error(measured: FloatArray) -> Any:
    """CustomFactor error of a robot-frame Hesse-line sighting of a world line landmark.

    Prediction and Jacobians come from :mod:`mapping.models`; the sign branch of the
    prediction is chosen to agree with the measurement (the one whose angle is within
    90 degrees of the measured normal), so the residual stays continuous when the robot
    passes close to the wall where ``rho`` changes sign.
    """
    z = np.array(measured, dtype=np.float64)

    def error(this: Any, values: Any, jacobians: Any) -> FloatArray:
        keys = this.keys()
        pose = values.atPose2(keys[0])
        line = values.atPoint2(keys[1])
        p = np.array([pose.x(), pose.y(), pose.theta()])
        z_hat, _ = line_in_robot(p, line)
        flip = abs(fast_wrap(z_hat[1] - z[1])) > 0.5 * math.pi
        if flip:
            z_hat = np.array([-z_hat[0], z_hat[1] + math.pi])
        r = np.array([z_hat[0] - z[0], fast_wrap(z_hat[1] - z[1])])
        if jacobians is not None:
            h_pose, h_line = line_jacobians(p, line)
            if flip:
                h_pose[0] *= -1.0
                h_line[0] *= -1.0
            # world [x, y, theta] -> GTSAM's body-frame tangent (retract = pose * Expmap)
            c, s = math.cos(p[2]), math.sin(p[2])
            tangent = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            jacobians[0] = h_pose @ tangent
            jacobians[1] = h_line
        return r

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

    def bearing(
        self,
        pose: int,
        landmark_id: int,
        bearing: float,
        sigma: float,
        kernel: Kernel = ("none", 0.0),
    ) -> None:
        if not (sigma > 0 and math.isfinite(sigma)):
            raise MappingError(f"bearing sighting of landmark {landmark_id}: sigma must be > 0")
        model = _robust(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)), kernel)
        self.graph.add(
            gtsam.BearingFactor2D(
                pose_key(pose), landmark_key(landmark_id), gtsam.Rot2(float(bearing)), model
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
        self.graph.add(
            gtsam.CustomFactor(model, [pose_key(pose), landmark_key(landmark_id)], _line_error(z))
        )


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
    poses = np.empty((n_poses, 3))
    for i in range(n_poses):
        p = values.atPose2(pose_key(i))
        poses[i] = (p.x(), p.y(), p.theta())
    lms = np.empty((len(landmark_ids), 2))
    for k, lid in enumerate(landmark_ids):
        lms[k] = values.atPoint2(landmark_key(lid))
    return poses, lms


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
        self._all.values, self.iterations = _lm(self._all.graph, self._all.values, self.options)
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

    def pose_covariance(self, index: int) -> FloatArray:
        return _world_pose_cov(
            np.asarray(self._marg().marginalCovariance(pose_key(index))), self.pose(index)
        )

    def landmark_covariance(self, landmark_id: int) -> FloatArray:
        return np.asarray(self._marg().marginalCovariance(landmark_key(landmark_id)))

    def solution(self, n_poses: int, landmark_ids: Sequence[int]) -> GraphSolution:
        poses, lms = _extract(self._all.values, n_poses, landmark_ids)
        return GraphSolution(poses, np.asarray(landmark_ids, np.int64), lms, self.error())


def _world_pose_cov(cov_body: FloatArray, pose: FloatArray) -> FloatArray:
    """GTSAM's Pose2 covariance is in the body-frame tangent; rotate to world ``(x, y, theta)``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = r @ cov_body @ r.T
    return 0.5 * (out + out.T)


class Isam2Solver:
    """iSAM2: each ``add`` hands the solver only the new factors and values."""

    def __init__(self, relinearize_threshold: float = 0.1, relinearize_skip: int = 10) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(relinearize_threshold))
        params.relinearizeSkip = int(relinearize_skip)
        self._params = params
        self._isam = gtsam.ISAM2(params)
        self.updates = 0

    def add(self, batch: FactorBatch) -> None:
        try:
            self._isam.update(batch.graph, batch.values)
        except RuntimeError as err:
            raise MappingError(f"iSAM2 update failed: {err}") from err
        self.updates += 1

    def relinearise(self, iterations: int, tol: float = 1e-9) -> int:
        """Extra iSAM2 updates (forced relinearisation) until the error settles."""
        done = 0
        prev = self.error()
        for _ in range(iterations):
            params = gtsam.ISAM2UpdateParams()
            params.force_relinearize = True
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            done += 1
            err = self.error()
            if abs(prev - err) <= tol * max(1.0, prev):
                break
            prev = err
        return done

    def polish(self, max_iterations: int) -> int:
        """Final relinearisation of everything: Levenberg–Marquardt over iSAM2's own factors
        from iSAM2's estimate (iSAM2 never relinearises variables whose change stays below
        its threshold), then iSAM2 is re-seeded at the result so that later updates and
        marginals continue from it. Returns the LM iterations."""
        graph = self._isam.getFactorsUnsafe()
        if graph.size() == 0:
            return 0
        values, iterations = _lm(
            graph, self._isam.calculateEstimate(), LmOptions(max_iterations=max_iterations)
        )
        fresh = gtsam.ISAM2(self._params)
        try:
            fresh.update(graph, values)
        except RuntimeError as err:
            raise MappingError(f"iSAM2 re-seed failed: {err}") from err
        self._isam = fresh
        return iterations

    def pose(self, index: int) -> FloatArray:
        p = self._isam.calculateEstimatePose2(pose_key(index))
        return np.array([p.x(), p.y(), p.theta()])

    def landmark(self, landmark_id: int) -> FloatArray:
        return np.asarray(
            self._isam.calculateEstimatePoint2(landmark_key(landmark_id)), dtype=np.float64
        )

    def has_landmark(self, landmark_id: int) -> bool:
        return bool(self._isam.valueExists(landmark_key(landmark_id)))

    def error(self) -> float:
        return float(self._isam.getFactorsUnsafe().error(self._isam.calculateEstimate()))

    def size(self) -> int:
        return int(self._isam.getFactorsUnsafe().nrFactors())

    def pose_covariance(self, index: int) -> FloatArray:
        cov = np.asarray(self._isam.marginalCovariance(pose_key(index)))
        return _world_pose_cov(cov, self.pose(index))

    def landmark_covariance(self, landmark_id: int) -> FloatArray:
        return np.asarray(self._isam.marginalCovariance(landmark_key(landmark_id)))

    def solution(self, n_poses: int, landmark_ids: Sequence[int]) -> GraphSolution:
        values = self._isam.calculateEstimate()
        poses, lms = _extract(values, n_poses, landmark_ids)
        err = float(self._isam.getFactorsUnsafe().error(values))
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
