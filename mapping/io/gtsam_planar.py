"""GTSAM's planar SLAM text format (``examples/Data/victoria_park.txt``).

Lines:

- ``ODOMETRY i j dx dy dtheta c11 c12 c13 c22 c23 c33``: pose ``j`` in pose ``i``'s frame
  and the upper triangle of its 3x3 covariance (x, y, theta);
- ``LANDMARK i j lx ly v1 v2 v3``: landmark ``j`` at ``(lx, ly)`` in pose ``i``'s frame
  (x forward, y left) and the upper triangle of its 2x2 covariance;
- ``BR i j bearing range bearing_sigma range_sigma``: the same as a bearing-range pair.

Poses and landmarks share one id space (a landmark id is never a pose id). Poses are
ordered by id; consecutive poses must be linked by an ODOMETRY line (``i -> j`` or
``j -> i``), other ODOMETRY lines become relative constraints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.errors import GraphFormatError
from mapping.io._text import check_pd, numbers, read_lines, symmetric
from semslam.core.checks import freeze_array_fields
from semslam.core.se2 import Pose2, integrate_increments, invert_poses, wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = ["PlanarSlamProblem", "load_gtsam_planar"]


@dataclass(frozen=True, slots=True)
class PlanarSlamProblem:
    """Odometry chain + landmark sightings with known identities.

    ``pose_ids`` (N,) file ids in order; ``initial_poses`` (N, 3) dead-reckoned;
    ``odometry`` (N-1, 3) ``k_from_k+1`` with ``odometry_covariance`` (N-1, 3, 3);
    extra relative constraints ``relative_edges`` (R, 2) pose indices with
    ``relative_measurements`` (R, 3) and ``relative_covariance`` (R, 3, 3);
    sightings: ``sighting_pose`` (S,) pose index, ``sighting_landmark`` (S,) landmark id,
    ``sighting_range_bearing`` (S, 2) with ``sighting_covariance`` (S, 2, 2) of
    ``(range, bearing)``, sorted by pose; ``landmark_ids`` (L,) in first-sighting order.
    """

    source: str
    pose_ids: IntArray
    initial_poses: FloatArray
    odometry: FloatArray
    odometry_covariance: FloatArray
    relative_edges: IntArray
    relative_measurements: FloatArray
    relative_covariance: FloatArray
    sighting_pose: IntArray
    sighting_landmark: IntArray
    sighting_range_bearing: FloatArray
    sighting_covariance: FloatArray
    landmark_ids: IntArray

    def __post_init__(self) -> None:
        freeze_array_fields(self)

    @property
    def n_poses(self) -> int:
        return int(self.pose_ids.shape[0])

    def sightings_xy(self) -> FloatArray:
        """``(S, 2)`` sightings in their pose's frame."""
        r, b = self.sighting_range_bearing[:, 0], self.sighting_range_bearing[:, 1]
        return np.stack([r * np.cos(b), r * np.sin(b)], axis=1)


def xy_to_range_bearing(xy: FloatArray, cov_xy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(S, 2)`` robot-frame points with ``(S, 2, 2)`` covariances -> range-bearing ones.

    First-order propagation ``J C J^T`` with ``J = d(range, bearing) / d(x, y)``.
    """
    x, y = xy[:, 0], xy[:, 1]
    r = np.hypot(x, y)
    b = np.arctan2(y, x)
    rs = np.maximum(r, 1e-9)
    j = np.empty((xy.shape[0], 2, 2))
    j[:, 0, 0], j[:, 0, 1] = x / rs, y / rs
    j[:, 1, 0], j[:, 1, 1] = -y / rs**2, x / rs**2
    cov = j @ cov_xy @ np.transpose(j, (0, 2, 1))
    cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    return np.stack([r, b], axis=1), cov


def load_gtsam_planar(path: str | Path) -> PlanarSlamProblem:
    """Read a GTSAM planar-SLAM text file; :class:`GraphFormatError` names file and line."""
    src = str(path)
    odo: list[tuple[int, int, int, FloatArray, FloatArray]] = []  # line, i, j, meas, cov
    sights: list[tuple[int, int, int, FloatArray, FloatArray]] = []  # line, i, lm, rb, cov
    for number, tokens in read_lines(path):
        tag = tokens[0]
        if tag == "ODOMETRY":
            (i, j), f = numbers(src, number, tokens, 2, 9)
            cov = symmetric(f[3:], 3)
            check_pd(src, number, cov, "odometry covariance")
            if i == j:
                raise GraphFormatError(f"{src}:{number}: ODOMETRY from pose {i} to itself")
            odo.append((number, i, j, f[:3].copy(), cov))
        elif tag == "LANDMARK":
            (i, j), f = numbers(src, number, tokens, 2, 5)
            cov = symmetric(f[2:], 2)
            check_pd(src, number, cov, "landmark covariance")
            if math.hypot(f[0], f[1]) < 1e-9:
                raise GraphFormatError(f"{src}:{number}: LANDMARK at the pose's origin")
            rb, c = xy_to_range_bearing(f[None, :2], cov[None])
            sights.append((number, i, j, rb[0], c[0]))
        elif tag == "BR":
            (i, j), f = numbers(src, number, tokens, 2, 4)
            if f[2] <= 0 or f[3] <= 0 or f[1] <= 0:
                raise GraphFormatError(f"{src}:{number}: BR needs positive range and sigmas")
            sights.append((number, i, j, np.array([f[1], f[0]]), np.diag([f[3] ** 2, f[2] ** 2])))
        else:
            raise GraphFormatError(f"{src}:{number}: unknown tag {tag!r}")
    if not odo:
        raise GraphFormatError(f"{src}: no ODOMETRY lines")
    pose_ids = np.unique(np.array([[i, j] for _, i, j, _, _ in odo]).reshape(-1))
    index = {int(pid): k for k, pid in enumerate(pose_ids)}
    n = pose_ids.shape[0]
    chain = np.full(n - 1, -1, np.int64)
    odometry = np.zeros((n - 1, 3))
    odometry_cov = np.zeros((n - 1, 3, 3))
    rel_e, rel_m, rel_c = [], [], []
    for number, i, j, meas, cov in odo:
        a, b = index[i], index[j]
        if b == a + 1 and chain[a] < 0:
            chain[a], odometry[a], odometry_cov[a] = number, meas, cov
        elif a == b + 1 and chain[b] < 0:
            # j -> i reversed: invert the measurement, first-order covariance J C J^T
            inv = invert_poses(meas)[0]
            x, y, th = meas
            co, si = math.cos(th), math.sin(th)
            jac = np.array(
                [[-co, -si, si * x - co * y], [si, -co, co * x + si * y], [0.0, 0.0, -1.0]]
            )
            cov = jac @ cov @ jac.T
            chain[b], odometry[b], odometry_cov[b] = number, inv, cov
        else:
            rel_e.append((a, b))
            rel_m.append(meas)
            rel_c.append(cov)
    missing = np.flatnonzero(chain < 0)
    if missing.size:
        k = int(missing[0])
        raise GraphFormatError(
            f"{src}: disconnected odometry: no ODOMETRY line links pose {pose_ids[k]} "
            f"to pose {pose_ids[k + 1]}"
        )
    s_pose, s_lm, s_rb, s_cov = [], [], [], []
    landmark_order: dict[int, None] = {}
    for number, i, j, rb, cov in sights:
        if i not in index:
            raise GraphFormatError(f"{src}:{number}: sighting from pose {i}, which does not exist")
        if j in index:
            raise GraphFormatError(f"{src}:{number}: landmark id {j} is also a pose id")
        s_pose.append(index[i])
        s_lm.append(j)
        s_rb.append(rb)
        s_cov.append(cov)
    order = np.argsort(np.array(s_pose, np.int64), kind="stable")
    sp = np.array(s_pose, np.int64)[order]
    sl = np.array(s_lm, np.int64)[order]
    for lm in sl:
        landmark_order.setdefault(int(lm), None)
    rb_arr = np.array(s_rb).reshape(-1, 2)[order]
    rb_arr[:, 1] = wrap_angle(rb_arr[:, 1])
    return PlanarSlamProblem(
        source=src,
        pose_ids=pose_ids.astype(np.int64),
        initial_poses=integrate_increments(Pose2.identity(), odometry),
        odometry=odometry,
        odometry_covariance=odometry_cov,
        relative_edges=np.array(rel_e, np.int64).reshape(-1, 2),
        relative_measurements=np.array(rel_m).reshape(-1, 3),
        relative_covariance=np.array(rel_c).reshape(-1, 3, 3),
        sighting_pose=sp,
        sighting_landmark=sl,
        sighting_range_bearing=rb_arr,
        sighting_covariance=np.array(s_cov).reshape(-1, 2, 2)[order],
        landmark_ids=np.array(list(landmark_order), np.int64),
    )
