"""Evaluation against ground truth: ATE, RPE, landmark error, association quality.

Definitions (the JSON keys of ``semslam eval --json``):

- ``ate_rmse_m`` / ``ate_max_m``: absolute trajectory error of the estimated positions
  after the least-squares SE(2) alignment (2D Umeyama without scale) onto the true
  positions, taken at the estimate's stamps (truth interpolated);
- ``rpe_trans_pct`` / ``rpe_rot_deg_per_m``: relative pose error over every pair of
  poses ``delta`` metres of true path apart (default 10 m, shorter runs: a tenth of the
  path), as a percentage of the distance and in degrees per metre (as KITTI and evo);
- ``landmark_rmse_m``: RMS distance of the aligned estimated point landmarks (cylinders,
  spikes) to the nearest true point landmark, over the estimated landmarks that have a
  true one within 1 m (``landmarks_matched`` counts them);
- ``association_precision`` / ``association_recall``: from the run's sightings, see
  :func:`association_scores`;
- ``nees_mean``: mean normalised estimation error squared of the pose (EKF), computed
  online by the pipeline against the truth.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from semslam.core.errors import UsageError
from semslam.core.observations import LandmarkKind
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, fit_points, wrap_angle
from semslam.core.truth import LandmarkTable
from semslam.core.types import FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class Alignment:
    """``truth_from_estimate``: the SE(2) transform that best maps estimate onto truth."""

    truth_from_estimate: Pose2
    residuals: FloatArray


def align_se2(estimate_xy: ArrayLike, truth_xy: ArrayLike) -> Pose2:
    """Least-squares rigid 2D alignment (Umeyama, no scale): ``truth ~ R @ est + t``."""
    a = np.asarray(estimate_xy, dtype=np.float64)
    b = np.asarray(truth_xy, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 2:
        raise UsageError(f"align_se2: expected two (N, 2) arrays, got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        return Pose2.identity()
    return fit_points(a, b)[0]


def _aligned(estimate: Trajectory, truth: Trajectory) -> tuple[FloatArray, FloatArray, Pose2]:
    if len(estimate) == 0:
        raise UsageError("evaluation: the estimated trajectory is empty")
    true_at = truth.interpolate(estimate.stamps)
    t_from_e = align_se2(estimate.poses[:, :2], true_at[:, :2])
    est = estimate.poses.copy()
    est[:, :2] = t_from_e.transform_points(est[:, :2])
    est[:, 2] = wrap_angle(est[:, 2] + t_from_e.theta)
    return est, true_at, t_from_e


def ate(estimate: Trajectory, truth: Trajectory) -> tuple[float, float, Pose2]:
    """``(rmse, max, truth_from_estimate)`` of the position error after alignment."""
    est, true_at, t_from_e = _aligned(estimate, truth)
    err = np.linalg.norm(est[:, :2] - true_at[:, :2], axis=1)
    return float(np.sqrt(np.mean(err**2))), float(err.max()), t_from_e


def rpe(
    estimate: Trajectory, truth: Trajectory, delta_m: float | None = None
) -> tuple[float | None, float | None]:
    """``(trans_pct, rot_deg_per_m)`` over pose pairs ``delta_m`` of true path apart."""
    true_at = truth.interpolate(estimate.stamps)
    steps = np.hypot(*np.diff(true_at[:, :2], axis=0).T) if len(estimate) > 1 else np.zeros(0)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    if dist[-1] <= 0:
        return None, None
    delta = delta_m if delta_m is not None else min(10.0, dist[-1] / 10.0)
    j = np.searchsorted(dist, dist + delta)
    i = np.flatnonzero(j < len(dist))
    if i.size == 0:
        return None, None
    j = j[i]
    from semslam.core.se2 import between_poses

    rel_est = between_poses(estimate.poses[i], estimate.poses[j])
    rel_true = between_poses(true_at[i], true_at[j])
    err = between_poses(rel_true, rel_est)
    length = dist[j] - dist[i]
    trans = np.hypot(err[:, 0], err[:, 1]) / length
    rot = np.abs(err[:, 2]) / length
    return float(100.0 * trans.mean()), float(np.degrees(rot.mean()))


def landmark_rmse(
    est_xy: ArrayLike,
    est_kind: ArrayLike,
    truth: LandmarkTable,
    truth_from_estimate: Pose2,
    gate_m: float = 1.0,
) -> tuple[float | None, int]:
    """RMS error of aligned point landmarks (cylinders, spikes) to the nearest true point
    landmark, over those within ``gate_m``."""
    xy = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    kind = np.asarray(est_kind).reshape(-1)
    point_kinds = [int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)]
    errors: list[float] = []
    mine = truth_from_estimate.transform_points(xy[np.isin(kind, point_kinds)]) if xy.size else xy
    theirs = truth.xy[np.isin(truth.kind, point_kinds)]
    if mine.size and theirs.size:
        # a thin pole may be mapped as a spike or as a small cylinder: match any point kind
        d = np.linalg.norm(mine[:, None, :] - theirs[None, :, :], axis=2).min(axis=1)
        errors = d[d <= gate_m].tolist()
    if not errors:
        return None, 0
    return float(np.sqrt(np.mean(np.square(errors)))), len(errors)


def association_scores(
    assigned: ArrayLike, true_ids: ArrayLike
) -> tuple[float | None, float | None]:
    """Precision and recall of data association over sightings.

    ``assigned[k]``: landmark id the pipeline gave sighting ``k`` (-1: not associated,
    e.g. still tentative or rejected); ``true_ids[k]``: the true landmark it saw (-1: a
    spurious detection). Each estimated landmark stands for the true landmark most of its
    sightings saw, and each true landmark is represented by the estimated landmark with
    most of its sightings.

    - precision: of the associated sightings, the fraction whose true landmark is the one
      their estimated landmark stands for (spurious sightings count as wrong);
    - recall: of the sightings of true landmarks, the fraction associated to the
      estimated landmark that represents their true landmark (missed and split sightings
      count as lost).
    """
    a = np.asarray(assigned, dtype=np.int64).reshape(-1)
    t = np.asarray(true_ids, dtype=np.int64).reshape(-1)
    if a.shape != t.shape:
        raise UsageError("association_scores: assigned and true_ids differ in length")
    assoc = a >= 0
    if not assoc.any():
        return None, None
    stands_for: dict[int, int] = {}
    for est_id, counter in _group(a[assoc], t[assoc]).items():
        stands_for[est_id] = counter.most_common(1)[0][0]
    correct = np.array([t[k] >= 0 and stands_for[int(a[k])] == t[k] for k in np.flatnonzero(assoc)])
    precision = float(correct.mean())
    real = t >= 0
    if not real.any():
        return precision, None
    represented: dict[int, int] = {}
    both = assoc & real
    for true_id, counter in _group(t[both], a[both]).items():
        represented[true_id] = counter.most_common(1)[0][0]
    hit = np.array([assoc[k] and represented.get(int(t[k])) == a[k] for k in np.flatnonzero(real)])
    return precision, float(hit.mean())


def _group(keys: IntArray, values: IntArray) -> dict[int, Counter[int]]:
    out: dict[int, Counter[int]] = {}
    for k, v in zip(keys.tolist(), values.tolist(), strict=True):
        out.setdefault(k, Counter())[v] += 1
    return out


def nees(error: ArrayLike, covariance: ArrayLike) -> float:
    """``e^T P^-1 e`` for a pose error ``[dx, dy, dtheta]`` (angle wrapped)."""
    e = np.asarray(error, dtype=np.float64).copy()
    e[2] = float(wrap_angle(e[2]))
    p = np.asarray(covariance, dtype=np.float64)
    return float(e @ np.linalg.solve(p, e))


def trajectory_report(
    estimate: Trajectory,
    truth: Trajectory,
    est_landmarks_xy: ArrayLike | None = None,
    est_landmarks_kind: ArrayLike | None = None,
    truth_landmarks: LandmarkTable | None = None,
    online: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The evaluation JSON object (null where a figure does not apply)."""
    rmse, worst, t_from_e = ate(estimate, truth)
    trans, rot = rpe(estimate, truth)
    lm_rmse: float | None = None
    matched = 0
    n_lm = (
        0 if est_landmarks_xy is None else int(np.asarray(est_landmarks_xy).reshape(-1, 2).shape[0])
    )
    if (
        est_landmarks_xy is not None
        and est_landmarks_kind is not None
        and truth_landmarks is not None
    ):
        lm_rmse, matched = landmark_rmse(
            est_landmarks_xy, est_landmarks_kind, truth_landmarks, t_from_e
        )
    online = online or {}
    return {
        "ate_rmse_m": rmse,
        "ate_max_m": worst,
        "rpe_trans_pct": trans,
        "rpe_rot_deg_per_m": rot,
        "landmark_rmse_m": lm_rmse,
        "landmarks_matched": matched,
        "association_precision": online.get("association_precision"),
        "association_recall": online.get("association_recall"),
        "nees_mean": online.get("nees_mean"),
        "poses": len(estimate),
        "landmarks": n_lm,
        "path_length_m": truth.path_length(),
        "truth_from_estimate": [t_from_e.x, t_from_e.y, t_from_e.theta],
    }


def pose_graph_errors(
    poses: ArrayLike, edges: ArrayLike, measurements: ArrayLike, information: ArrayLike
) -> dict[str, float]:
    """g2o's chi-square and the SE-Sync objective of a pose-graph solution.

    chi2 = sum over edges of e^T I e with e = (z^-1 (x_i^-1 x_j)) as (x, y, theta);
    F (Rosen et al., IJRR 2019) = sum of kappa * 4 (1 - cos(theta_j - theta_i - dtheta))
    + tau * ||t_j - t_i - R_i t_ij||^2, kappa = I33, tau = 2 / trace(inv(I_xy)).
    """
    from semslam.core.se2 import between_poses

    x = np.asarray(poses, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    z = np.asarray(measurements, dtype=np.float64).reshape(-1, 3)
    info = np.asarray(information, dtype=np.float64).reshape(-1, 3, 3)
    if e.shape[0] == 0:
        return {"chi2": 0.0, "sesync_objective": 0.0}
    xi, xj = x[e[:, 0]], x[e[:, 1]]
    rel = between_poses(xi, xj)
    err = between_poses(z, rel)
    chi2 = float(np.einsum("ni,nij,nj->", err, info, err))
    kappa = info[:, 2, 2]
    tau = 2.0 / np.trace(np.linalg.inv(info[:, :2, :2]), axis1=1, axis2=2)
    c, s = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    rt = np.stack([c * z[:, 0] - s * z[:, 1], s * z[:, 0] + c * z[:, 1]], axis=1)
    dt = xj[:, :2] - xi[:, :2] - rt
    rot = 4.0 * kappa * (1.0 - np.cos(xj[:, 2] - xi[:, 2] - z[:, 2]))
    f = float(np.sum(rot + tau * np.sum(dt**2, axis=1)))
    return {"chi2": chi2, "sesync_objective": f}


def reference_report(
    estimate: Trajectory, fixes_stamps: ArrayLike, fixes_xy: ArrayLike
) -> dict[str, Any]:
    """ATE of the estimated positions against position-only reference fixes (GPS).

    The estimate is interpolated at the fixes' stamps that fall within its time span, and
    aligned onto them by the same SE(2) least squares as :func:`ate`.
    """
    stamps = np.asarray(fixes_stamps, dtype=np.int64)
    xy = np.asarray(fixes_xy, dtype=np.float64).reshape(-1, 2)
    if len(estimate) < 2:
        raise UsageError("evaluation: the estimated trajectory has fewer than two poses")
    inside = (stamps >= estimate.stamps[0]) & (stamps <= estimate.stamps[-1])
    if int(inside.sum()) < 3:
        raise UsageError(
            "evaluation: fewer than three reference fixes overlap the estimate in time"
        )
    est = estimate.interpolate(stamps[inside])[:, :2]
    t_from_e = align_se2(est, xy[inside])
    err = np.linalg.norm(t_from_e.transform_points(est) - xy[inside], axis=1)
    return {
        "ate_rmse_m": float(np.sqrt(np.mean(err**2))),
        "ate_max_m": float(err.max()),
        "reference_fixes": int(inside.sum()),
        "reference": "position fixes",
        "truth_from_estimate": [t_from_e.x, t_from_e.y, t_from_e.theta],
        "poses": len(estimate),
    }
