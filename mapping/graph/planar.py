"""Run a planar-SLAM problem (known association) through any back-end."""

from __future__ import annotations

import numpy as np

from mapping.backend import Backend, Estimate
from mapping.io.gtsam_planar import PlanarSlamProblem
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

__all__ = ["run_planar"]


def run_planar(problem: PlanarSlamProblem, backend: Backend, finish: bool = True) -> Estimate:
    """Feed ``problem`` to ``backend`` in pose order (odometry, sightings, ``update()``),
    then ``finish()`` and return ``estimate()``. Stamps of the estimate are the file's
    pose ids (the format carries no time). Relative constraints (extra ODOMETRY lines) are
    added after the later of their two poses, without a robust kernel: file edges are
    trusted like odometry. The file's odometry noise model is taken as it is: the graph
    back-ends' odometry-bias variables are turned off (the ratio benchmarks against plain
    GTSAM compare the same factors)."""
    if hasattr(backend, "model_odometry_bias"):
        backend.model_odometry_bias = False  # the Backend interface does not declare it
    n = problem.n_poses
    starts = np.searchsorted(problem.sighting_pose, np.arange(n + 1), side="left")
    rel_at = np.maximum(problem.relative_edges[:, 0], problem.relative_edges[:, 1])
    rel_order = np.argsort(rel_at, kind="stable")
    rel_starts = np.searchsorted(rel_at[rel_order], np.arange(n + 1), side="left")
    kind = np.full(problem.sighting_pose.shape[0], int(LandmarkKind.CYLINDER), np.int8)
    zero = np.zeros(problem.sighting_pose.shape[0])
    ids = problem.pose_ids
    for k in range(n):
        if k == 0:
            backend.add_pose(int(ids[0]), None)
        else:
            odo = RelativePoseMeasurement(
                int(ids[k - 1]),
                int(ids[k]),
                Pose2.from_array(problem.odometry[k - 1]),
                problem.odometry_covariance[k - 1],
            )
            backend.add_pose(int(ids[k]), odo)
        a, b = int(starts[k]), int(starts[k + 1])
        if b > a:
            rb = problem.sighting_range_bearing[a:b]
            obs = PointObservations(
                kind[a:b], rb[:, 0], rb[:, 1], zero[a:b], problem.sighting_covariance[a:b]
            )
            backend.add_point_sightings(k, problem.sighting_landmark[a:b], obs)
        for r in rel_order[rel_starts[k] : rel_starts[k + 1]]:
            i, j = problem.relative_edges[r]
            meas = RelativePoseMeasurement(
                int(ids[i]),
                int(ids[j]),
                Pose2.from_array(problem.relative_measurements[r]),
                problem.relative_covariance[r],
            )
            backend.add_relative(int(i), int(j), meas, robust=False)
        backend.update()
    if finish:
        backend.finish()
    return backend.estimate()
