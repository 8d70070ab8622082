"""Run a planar-SLAM problem through any back-end: with the file's landmark identities, or
with a :class:`PlanarSightings` handler that decides them (our data association)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mapping.backend import Backend, Estimate
from mapping.io.gtsam_planar import PlanarSlamProblem
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

__all__ = ["PlanarSightings", "run_planar"]


class PlanarSightings(Protocol):
    """What gives a keyframe's sightings to the back-end when the file's identities are
    not to be used (``run_planar(..., sightings=...)``)."""

    def motion(self, odometry: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """The file's odometry from the previous pose to the next one (before its sightings)."""

    def sight(
        self,
        backend: Backend,
        pose: int,
        pose_id: int,
        points: PointObservations,
        file_ids: NDArray[np.integer[Any]],
    ) -> None:
        """Hand the sightings ``points`` of keyframe ``pose`` (the file's pose id
        ``pose_id``) to ``backend``; ``file_ids`` are the file's identities of the rows."""


def run_planar(
    problem: PlanarSlamProblem,
    backend: Backend,
    finish: bool = True,
    sightings: PlanarSightings | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Estimate:
    """Feed ``problem`` to ``backend`` in pose order (odometry, sightings, ``update()``),
    then ``finish()`` and return ``estimate()``. Stamps of the estimate are the file's
    pose ids (the format carries no time). Sightings go in with the file's landmark
    identities, or through ``sightings`` when given. Relative constraints (extra ODOMETRY
    lines) are added after the later of their two poses, without a robust kernel: file
    edges are trusted like odometry. The file's odometry noise model is taken as it is:
    the graph back-ends' odometry-bias and distance-scale variables are turned off (the ratio benchmarks
    against plain GTSAM compare the same factors). ``progress(done, total)`` is called
    after each pose."""
    for flag in ("model_odometry_bias", "model_odometry_scale"):
        if hasattr(backend, flag):  # the Backend interface does not declare them
            setattr(backend, flag, False)
    n = problem.n_poses
    starts = np.searchsorted(problem.sighting_pose, np.arange(n + 1), side="left")
    rel_at = np.maximum(problem.relative_edges[:, 0], problem.relative_edges[:, 1])
    rel_order = np.argsort(rel_at, kind="stable")
    rel_starts = np.searchsorted(rel_at[rel_order], np.arange(n + 1), side="left")
    kind = np.full(problem.sighting_pose.shape[0], int(LandmarkKind.CYLINDER), np.int8)
    zero = np.zeros(problem.sighting_pose.shape[0])
    ids = problem.pose_ids
    for k in range(n):
        odo = None
        if k > 0:
            odo = RelativePoseMeasurement(
                int(ids[k - 1]),
                int(ids[k]),
                Pose2.from_array(problem.odometry[k - 1]),
                problem.odometry_covariance[k - 1],
            )
            if sightings is not None:
                sightings.motion(problem.odometry[k - 1], problem.odometry_covariance[k - 1])
        pose = backend.add_pose(int(ids[k]), odo)
        a, b = int(starts[k]), int(starts[k + 1])
        if b > a:
            rb = problem.sighting_range_bearing[a:b]
            obs = PointObservations(
                kind[a:b], rb[:, 0], rb[:, 1], zero[a:b], problem.sighting_covariance[a:b]
            )
            file_ids = problem.sighting_landmark[a:b]
            if sightings is None:
                backend.add_point_sightings(pose, file_ids, obs)
            else:
                sightings.sight(backend, pose, int(ids[k]), obs, file_ids)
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
        if progress is not None:
            progress(k + 1, n)
    if finish:
        backend.finish()
    return backend.estimate()
