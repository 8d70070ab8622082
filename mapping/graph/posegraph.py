"""Pose-graph problems (g2o files): objectives, chordal initialisation and the solve.

- :func:`chi2`: g2o's chi-square, ``sum e^T Omega e`` with ``e = t2v(Z_ij^-1 (X_i^-1 X_j))``;
- :func:`sesync_objective`: the SE-Sync objective of Rosen et al. (IJRR 2019)
  ``F = sum kappa 4 (1 - cos(th_j - th_i - dth_ij)) + tau ||t_j - t_i - R_i t_ij||^2`` with
  ``kappa = I33`` and ``tau = 2 / trace(inv(I_xy))`` (the isotropic noise model);
- :func:`chordal_initialisation`: rotations by the chordal relaxation (linear least squares
  on ``(cos, sin)``, then projection), translations by linear least squares given them;
- :func:`solve_pose_graph`: Levenberg–Marquardt (GTSAM) from the chordal initialisation,
  either on g2o's full information matrices (``noise="g2o"``) or on the isotropic model
  (``noise="isotropic"``: information ``diag(tau, tau, 2 kappa)``, whose squared residuals
  equal the terms of ``F`` to second order; ``F`` itself is evaluated exactly).
"""

from __future__ import annotations

import logging
import time
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mapping.backend import Estimate, LandmarkEstimates
from mapping.config import BackendConfig
from mapping.errors import MappingError
from mapping.graph.gtsam_adapter import FactorBatch, LmOptions, pose_graph_marginals
from mapping.io.g2o import PoseGraphProblem, relative_errors
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import compose_poses, transform_points_batch, wrap_angle
from semslam.core.types import FloatArray

__all__ = [
    "chi2",
    "chordal_initialisation",
    "isotropic_weights",
    "sesync_objective",
    "solve_pose_graph",
]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

NoiseModel = Literal["g2o", "isotropic"]


def _check_poses(problem: PoseGraphProblem, poses: FloatArray) -> FloatArray:
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (problem.n_poses, 3):
        raise MappingError(f"poses: expected shape ({problem.n_poses}, 3), got {p.shape}")
    return p


def isotropic_weights(problem: PoseGraphProblem) -> tuple[FloatArray, FloatArray]:
    """Per-edge ``(kappa, tau)``: ``kappa = I33``, ``tau = 2 / trace(inv(I_xy))``."""
    info = problem.information
    kappa = info[:, 2, 2].copy()
    tau = 2.0 / np.trace(np.linalg.inv(info[:, :2, :2]), axis1=1, axis2=2)
    return kappa, tau


def sesync_objective(problem: PoseGraphProblem, poses: FloatArray) -> float:
    """The SE-Sync objective ``F`` of ``poses`` (``(N, 3)``) as defined in the data README."""
    p = _check_poses(problem, poses)
    kappa, tau = isotropic_weights(problem)
    i, j = problem.edges[:, 0], problem.edges[:, 1]
    m = problem.measurements
    rot = kappa * 4.0 * (1.0 - np.cos(p[j, 2] - p[i, 2] - m[:, 2]))
    c, s = np.cos(p[i, 2]), np.sin(p[i, 2])
    rx = p[j, 0] - p[i, 0] - (c * m[:, 0] - s * m[:, 1])
    ry = p[j, 1] - p[i, 1] - (s * m[:, 0] + c * m[:, 1])
    return float(np.sum(rot) + np.sum(tau * (rx * rx + ry * ry)))


def chi2(
    problem: PoseGraphProblem, poses: FloatArray, landmarks: FloatArray | None = None
) -> float:
    """g2o's chi-square of ``poses`` (and ``landmarks``, ``(L, 2)``, for EDGE_SE2_XY)."""
    p = _check_poses(problem, poses)
    e = relative_errors(problem, p)
    total = float(np.einsum("ei,eij,ej->", e, problem.information, e))
    if problem.landmark_edges.shape[0]:
        lm = problem.landmark_initial if landmarks is None else np.asarray(landmarks, float)
        pi, li = problem.landmark_edges[:, 0], problem.landmark_edges[:, 1]
        c, s = np.cos(p[pi, 2]), np.sin(p[pi, 2])
        d = lm[li] - p[pi, :2]
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        r = local - problem.landmark_measurements
        total += float(np.einsum("ei,eij,ej->", r, problem.landmark_information, r))
    return total


def chordal_initialisation(problem: PoseGraphProblem) -> FloatArray:
    """Chordal-relaxation rotations and least-squares translations, pose 0 at the origin.

    Rotations: minimise ``sum kappa |z_j - w_ij z_i|^2`` over unit-free complex numbers
    ``z = cos + i sin`` with ``z_0 = 1`` (linear), then ``theta = arg z``. Translations:
    minimise ``sum tau ||t_j - t_i - R_i t_ij||^2`` with ``t_0 = 0`` (linear).
    """
    n = problem.n_poses
    if n == 1:
        return np.zeros((1, 3))
    kappa, tau = isotropic_weights(problem)
    i, j = problem.edges[:, 0], problem.edges[:, 1]
    m = problem.measurements
    e = i.shape[0]
    rows = np.arange(e)
    # rotation: real 2x2 blocks of z_j - w z_i = 0, unknowns (c_k, s_k) for k = 1..n-1
    wc, ws = np.cos(m[:, 2]), np.sin(m[:, 2])
    sq = np.sqrt(kappa)
    r_rows, r_cols, r_vals = [], [], []
    rhs = np.zeros(2 * e)

    def put(row: np.ndarray, var: np.ndarray, comp: int, val: np.ndarray) -> None:
        # var = pose index, comp 0 -> cos, 1 -> sin; pose 0 is fixed to (1, 0): move to rhs
        free = var > 0
        r_rows.append(row[free])
        r_cols.append(2 * (var[free] - 1) + comp)
        r_vals.append(val[free])
        fixed = ~free
        if comp == 0:
            np.subtract.at(rhs, row[fixed], val[fixed])

    # real part: c_j - (wc c_i - ws s_i); imaginary part: s_j - (ws c_i + wc s_i)
    put(2 * rows, j, 0, sq)
    put(2 * rows, i, 0, -sq * wc)
    put(2 * rows, i, 1, sq * ws)
    put(2 * rows + 1, j, 1, sq)
    put(2 * rows + 1, i, 0, -sq * ws)
    put(2 * rows + 1, i, 1, -sq * wc)
    a = sp.csr_matrix(
        (np.concatenate(r_vals), (np.concatenate(r_rows), np.concatenate(r_cols))),
        shape=(2 * e, 2 * (n - 1)),
    )
    z = spla.spsolve((a.T @ a).tocsc(), a.T @ rhs)
    theta = np.zeros(n)
    theta[1:] = np.arctan2(z[1::2], z[0::2])
    # translations: t_j - t_i = R_i t_ij, unknowns t_k for k = 1..n-1
    c, s = np.cos(theta[i]), np.sin(theta[i])
    d = np.stack([c * m[:, 0] - s * m[:, 1], s * m[:, 0] + c * m[:, 1]], axis=1)
    st = np.sqrt(tau)
    t_rows, t_cols, t_vals = [], [], []
    for var, sign in ((j, 1.0), (i, -1.0)):
        free = var > 0
        t_rows.append(rows[free])
        t_cols.append(var[free] - 1)
        t_vals.append(sign * st[free])
    b = sp.csr_matrix(
        (np.concatenate(t_vals), (np.concatenate(t_rows), np.concatenate(t_cols))),
        shape=(e, n - 1),
    )
    normal = (b.T @ b).tocsc()
    t = np.zeros((n, 2))
    for k in range(2):
        t[1:, k] = spla.spsolve(normal, b.T @ (st * d[:, k]))
    out = np.column_stack([t, wrap_angle(theta)])
    if not np.all(np.isfinite(out)):
        raise MappingError(f"{problem.source}: chordal initialisation failed (singular graph)")
    return out


def _build(problem: PoseGraphProblem, initial: FloatArray, noise: NoiseModel) -> FactorBatch:
    batch = FactorBatch()
    for k in range(problem.n_poses):
        batch.insert_pose(k, initial[k])
    anchors = problem.fixed.tolist() if problem.fixed.size else [0]
    for k in anchors:
        batch.prior_pose(int(k), initial[k], np.diag([1e-12, 1e-12, 1e-12]))
    if noise == "isotropic":
        # Gaussian on the SE(2) between-error with information diag(tau, tau, 2 kappa): its
        # squared residual is tau ||R_i^T (t_j - t_i) - t_ij||^2 + 2 kappa e^2 up to the
        # difference of the SE(2) log from the chordal residuals, i.e. F to second order
        kappa, tau = isotropic_weights(problem)
        iso = np.zeros((problem.edges.shape[0], 3, 3))
        iso[:, 0, 0] = iso[:, 1, 1] = tau
        iso[:, 2, 2] = 2.0 * kappa
        for e, (a, b) in enumerate(problem.edges):
            batch.between(int(a), int(b), problem.measurements[e], information=iso[e])
    elif noise == "g2o":
        for e, (a, b) in enumerate(problem.edges):
            batch.between(
                int(a), int(b), problem.measurements[e], information=problem.information[e]
            )
    else:
        raise MappingError(f"unknown pose-graph noise model {noise!r} (g2o, isotropic)")
    if problem.landmark_ids.size:
        lm0 = problem.landmark_initial.copy()
        # re-anchor landmarks on the new initial poses (first sighting)
        seen = np.zeros(lm0.shape[0], bool)
        for k, (pi, li) in enumerate(problem.landmark_edges):
            if not seen[li]:
                lm0[li] = transform_points_batch(
                    initial[pi], problem.landmark_measurements[k][None]
                )[0]
                seen[li] = True
        for li, lid in enumerate(problem.landmark_ids):
            batch.insert_landmark(int(lid), lm0[li])
        for k, (pi, li) in enumerate(problem.landmark_edges):
            batch.pose_to_xy(
                int(pi),
                int(problem.landmark_ids[li]),
                problem.landmark_measurements[k],
                problem.landmark_information[k],
            )
    return batch


def solve_pose_graph(
    problem: PoseGraphProblem,
    config: BackendConfig | None = None,
    *,
    noise: NoiseModel | None = None,
    init: Literal["chordal", "file"] | None = None,
) -> Estimate:
    """Optimise a pose graph; ``noise`` and ``init`` default to ``config.graph``'s
    ``pose_graph_noise`` and ``pose_graph_init``. Stamps of the estimate are the vertex ids
    (g2o carries no time)."""
    cfg = config or BackendConfig()
    noise = noise or cfg.graph.pose_graph_noise
    init = init or cfg.graph.pose_graph_init
    t0 = time.perf_counter()
    if init == "chordal" and problem.edges.shape[0]:
        # the chordal solution has pose 0 at the origin: keep the file's anchor
        anchor = np.repeat(problem.initial_poses[:1], problem.n_poses, axis=0)
        initial = compose_poses(anchor, chordal_initialisation(problem))
    elif init in ("chordal", "file"):
        initial = np.array(problem.initial_poses)
    else:
        raise MappingError(f"unknown pose-graph initialisation {init!r} (chordal, file)")
    t_init = time.perf_counter() - t0
    batch = _build(problem, initial, noise)
    ids = problem.landmark_ids.tolist()
    sol, iterations, marg = pose_graph_marginals(
        batch, problem.n_poses, ids, LmOptions(max_iterations=cfg.graph.lm_max_iterations)
    )
    t_total = time.perf_counter() - t0
    last_cov, lm_cov = marg
    kinds = np.full(len(ids), int(LandmarkKind.CYLINDER), np.int8)
    return Estimate(
        stamps=problem.vertex_ids.copy(),
        poses=sol.poses,
        landmarks=LandmarkEstimates(problem.landmark_ids.copy(), kinds, sol.landmarks, lm_cov),
        edges=problem.edges.copy(),
        edge_measurements=problem.measurements.copy(),
        edge_information=problem.information.copy(),
        last_pose_covariance=last_cov,
        stats={
            "graph_error": sol.error,
            "chi2": chi2(problem, sol.poses, sol.landmarks if ids else None),
            "sesync_objective": sesync_objective(problem, sol.poses),
            "initial_sesync_objective": sesync_objective(problem, initial),
            "lm_iterations": float(iterations),
            "init_seconds": t_init,
            "solve_seconds": t_total,
            "isotropic": 1.0 if noise == "isotropic" else 0.0,
        },
    )
