"""Maps from pose-graph inputs: g2o files and GTSAM's planar-SLAM text.

A g2o graph is solved as a pose graph; a planar-SLAM problem is fed through the chosen
back-end, with the file's landmark identities (``association = "known"``) or with our
own data association (``"auto"``), in which case the agreement with the file's
identities is reported as association precision and recall.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mapping.association import Associator
from mapping.backend import Backend, Estimate, LandmarkEstimates
from mapping.graph import run_planar, solve_pose_graph
from mapping.io import load_g2o, load_gtsam_planar
from mapping.io.gtsam_planar import PlanarSlamProblem
from mapping.registry import make_backend
from semslam import __version__
from semslam.config import SemslamConfig
from semslam.core.config import to_mapping
from semslam.core.labelled_map import LabelledMap
from semslam.core.observations import (
    LineObservations,
    PointObservations,
    ScanObservations,
)
from semslam.core.progress import ProgressFn, no_progress
from semslam.core.records import Trajectory
from semslam.core.se2 import wrap_angle
from semslam.core.types import IntArray
from semslam.evaluation import association_scores
from semslam.mapbuild import empty_layers, labelled_map, map_landmarks


def map_from_graph_file(
    path: Path, kind: str, config: SemslamConfig, progress: ProgressFn | None = None
) -> LabelledMap:
    t0 = time.perf_counter()
    stats: dict[str, Any] = {}
    if kind == "g2o":
        problem = load_g2o(path)
        estimate = solve_pose_graph(problem, config.backend)
        stats["solver"] = "pose-graph"
    elif kind == "gtsam-planar":
        planar = load_gtsam_planar(path)
        backend = make_backend(config.backend)
        if config.association.mode == "known":
            estimate = run_planar(planar, backend)
        else:
            estimate, scores = run_planar_auto(planar, config, progress or no_progress)
            stats.update(scores)
        stats["solver"] = config.backend.name
        stats["association"] = config.association.mode
    else:
        raise ValueError(f"not a graph format: {kind}")
    stats.update(estimate.stats)
    from semslam.facade import grid_around

    pts = estimate.poses[:, :2]
    if len(estimate.landmarks):
        pts = np.concatenate([pts, estimate.landmarks.state])
    layers = empty_layers(grid_around(pts, max(config.layers.resolution, 0.25)))
    landmarks = map_landmarks(estimate, {}, {}, layers)
    provenance = {
        "semslam_version": __version__,
        "inputs": [
            {
                "robot": "unknown",
                "platform": "ground",
                "run": str(path),
                "format": kind,
                "merged_from_input": [0.0, 0.0, 0.0],
            }
        ],
        "duration_s": None,
        "wall_s": time.perf_counter() - t0,
        "stage_seconds": {"backend": time.perf_counter() - t0},
        "stats": stats,
        "config": to_mapping(config),
    }
    # the formats carry no time: the TUM time column is the pose id
    trajectory = Trajectory(estimate.stamps, estimate.poses)
    return labelled_map(estimate, trajectory, layers, landmarks, provenance)


class _AutoAssociation:
    """``PlanarSightings`` for a file with its identities removed: our associator decides,
    and each sighting's label is kept beside the file's identity."""

    def __init__(self, associator: Associator) -> None:
        self.associator = associator
        self.labels: list[np.ndarray] = []

    def motion(self, odometry: np.ndarray, covariance: np.ndarray) -> None:
        self.associator.add_motion(odometry, covariance)

    def sight(
        self,
        backend: Backend,
        pose: int,
        pose_id: int,
        points: PointObservations,
        file_ids: np.ndarray,
    ) -> None:
        obs = ScanObservations(pose_id, points, LineObservations.empty())
        sightings = self.associator.associate(backend.belief(), pose, obs)
        for p_idx, lm_ids, rows in sightings.point_groups():
            # rows of earlier keyframes (a constellation match's, released) cannot be
            # applied to the passes' filter: the map gets them from the labels
            if p_idx == pose:
                backend.add_point_sightings(p_idx, lm_ids, rows)
        self.labels.append(self.associator.last_point_labels)

    def sighting_ids(self) -> IntArray:
        """Per sighting (in the file's order), the landmark it belongs to: the one its rows
        were finally given to the back-end as (``Associator.final_id``), else the tentative
        it started or joined (a tentative never confirmed is a landmark too: a planar
        file's sightings are landmark sightings, not raw detections), -1 when the
        associator dropped it (inside the gates of several landmarks, none likely enough)."""
        if not self.labels:
            return np.zeros(0, np.int64)
        lab = np.concatenate(self.labels).tolist()
        final = [self.associator.final_id(v) if v >= 0 else -1 for v in lab]
        return np.array([f if f >= 0 else v for f, v in zip(final, lab, strict=True)], np.int64)

    def given(self) -> int:
        """How many sightings the associator gave to a confirmed landmark."""
        lab = np.concatenate(self.labels).tolist() if self.labels else []
        return sum(1 for v in lab if v >= 0 and self.associator.final_id(v) >= 0)


#: the association passes over a planar file run on this back-end, whatever solves the
#: map: its belief carries the pose-landmark cross-covariance, which the graph back-ends'
#: marginals leave out (docs/backends_graph.md, "The planar file with its identities
#: removed")
ASSOCIATION_BACKEND: Literal["ekf"] = "ekf"
#: at most this many association passes; another is run while the odometry drift of the
#: last pass's estimate differs from the drift that pass assumed by more than
#: ``SCALE_AGREEMENT`` times (either way)
ASSOCIATION_PASSES = 3
SCALE_AGREEMENT = 2.0


def odometry_drift_scale(problem: PlanarSlamProblem, poses: np.ndarray) -> float:
    """How much more an estimate's heading drifts from the file's odometry than the
    odometry's noise model allows, as a variance ratio (at least 1).

    Over windows of ``W`` consecutive poses (spaced ``W // 4``): the mean squared difference
    of the estimate's relative heading and the odometry's summed turn, over the mean
    summed heading variance of the model. ``W`` is the number of poses the robot needs to
    drive the sensor's reach (the longest range sighted, over the mean odometry step):
    over that a landmark stays in view, so that is the drift its gates must hold. A
    heading bias the model leaves out makes the ratio grow with ``W`` (Victoria Park,
    the known-association optimum: 6 / 18 / 51 at 10 / 30 / 100 poses)."""
    n = min(problem.n_poses, poses.shape[0])
    if n < 3 or problem.sighting_range_bearing.shape[0] == 0:
        return 1.0
    step = float(np.mean(np.hypot(problem.odometry[: n - 1, 0], problem.odometry[: n - 1, 1])))
    reach = float(problem.sighting_range_bearing[:, 0].max())
    window = round(reach / step) if step > 0 else n
    window = max(1, min(window, (n - 1) // 2))
    turn = np.concatenate([[0.0], np.cumsum(problem.odometry[: n - 1, 2])])
    var = np.concatenate([[0.0], np.cumsum(problem.odometry_covariance[: n - 1, 2, 2])])
    i = np.arange(0, n - window, max(1, window // 4))
    drift = wrap_angle((poses[i + window, 2] - poses[i, 2]) - (turn[i + window] - turn[i]))
    modelled = float(np.mean(var[i + window] - var[i]))
    if not modelled > 0:
        return 1.0
    ratio = float(np.mean(drift**2)) / modelled
    return max(ratio, 1.0) if math.isfinite(ratio) else 1.0


def _association_pass(
    problem: PlanarSlamProblem, config: SemslamConfig, scale: float, progress: ProgressFn
) -> tuple[_AutoAssociation, Estimate]:
    """One pass of our data association over ``problem`` against the belief of an
    ``ASSOCIATION_BACKEND`` whose odometry covariance is the file's times ``scale``.

    A tentative is confirmed at its first sighting (``confirm_after = 1``): the tentative
    track filters clutter, and a planar file's sightings are landmark sightings its maker
    already accepted. Waiting for three sightings (the default) left 180 of Victoria
    Park's sightings on tentatives never confirmed, mapped apart from their trees (recall
    0.953 against 0.986; precision 0.974 / 0.970)."""
    backend = dataclasses.replace(config.backend, name=ASSOCIATION_BACKEND)
    association = dataclasses.replace(config.association, confirm_after=1)
    auto = _AutoAssociation(Associator.for_backend(association, backend))
    widened = dataclasses.replace(problem, odometry_covariance=problem.odometry_covariance * scale)
    estimate = run_planar(widened, make_backend(backend), sightings=auto, progress=progress)
    return auto, estimate


def _relabelled(problem: PlanarSlamProblem, ids: IntArray) -> PlanarSlamProblem:
    """``problem`` with sighting ``k`` given to landmark ``ids[k]`` (left out when -1)."""
    keep = ids >= 0
    seen = ids[keep]
    _, first = np.unique(seen, return_index=True)
    return dataclasses.replace(
        problem,
        sighting_pose=problem.sighting_pose[keep],
        sighting_landmark=seen,
        sighting_range_bearing=problem.sighting_range_bearing[keep],
        sighting_covariance=problem.sighting_covariance[keep],
        landmark_ids=seen[np.sort(first)],
    )


def _mapped_labels(backend: Backend, solved: PlanarSlamProblem, ids: IntArray) -> IntArray:
    """Per sighting of the file, the landmark of the map it is in: ``ids``, or for a
    back-end that associates internally (FastSLAM) the landmark its best particle gave it
    (``Backend.sighting_labels``; -1 where not in its map, or where ``ids`` left it out)."""
    given = backend.sighting_labels()
    if given is None:
        return ids
    out = np.full(ids.shape, -1, np.int64)
    rows = np.flatnonzero(ids >= 0)  # the file's rows of solved's sightings, in order
    starts = np.searchsorted(solved.sighting_pose, np.arange(solved.n_poses + 1))
    for pose, (labels, _) in given.items():
        a, b = int(starts[pose]), int(starts[pose + 1])
        if labels.shape[0] == b - a:
            out[rows[a:b]] = labels
    return out


def run_planar_auto(
    problem: PlanarSlamProblem, config: SemslamConfig, progress: ProgressFn
) -> tuple[Estimate, dict[str, float | None]]:
    """Feed the problem with the file's identities removed: our associator decides.

    1. Association passes: the associator gets the file's odometry
       (``Associator.add_motion``, as the pipeline hands it wheel odometry) and the
       belief of an ``ASSOCIATION_BACKEND`` (the EKF: the graph back-ends' belief has no
       pose-landmark cross-covariance) fed with the file's odometry covariance times a
       scale: first 1 (the file's model), then the drift the previous pass's estimate
       shows (:func:`odometry_drift_scale`), until the two agree within
       ``SCALE_AGREEMENT`` (at most ``ASSOCIATION_PASSES`` passes). A planar file's
       odometry may be biased beyond its model (Victoria Park: the estimate drifts 31
       times the modelled variance over the sensor's reach), and gates that take the
       model at its word miss every revisit.
    2. The map: the configured back-end solves the file with the last pass's labels as
       identities (``run_planar``: the file's own odometry noise model, no odometry-bias
       variables, its extra relative constraints). A tentative never confirmed is a
       landmark of its own there (``_AutoAssociation.sighting_ids``). A back-end that
       associates internally (FastSLAM) takes the labels as known identities but may
       still prune or merge landmarks: the scores are of its best particle's map
       (``_mapped_labels``).

    Returns the estimate and, for the manifest, the agreement with the file's identities
    (``association_precision`` / ``association_recall``, ``semslam.evaluation``), the
    scale and the passes used (``association_odometry_scale``, ``association_passes``),
    and how many sightings went to landmarks the associator never confirmed
    (``association_unconfirmed_sightings``) or to none (``association_dropped_sightings``).
    """
    n = problem.n_poses
    total = (ASSOCIATION_PASSES + 1) * n

    def offset(start: int) -> ProgressFn:
        return lambda done, _total: progress(start + done, total)

    scale, passes = 1.0, 0
    while True:
        auto, estimate = _association_pass(problem, config, scale, offset(passes * n))
        passes += 1
        measured = odometry_drift_scale(problem, estimate.poses)
        if passes >= ASSOCIATION_PASSES or (
            scale / SCALE_AGREEMENT <= measured <= scale * SCALE_AGREEMENT
        ):
            break
        scale = measured
    ids = auto.sighting_ids()
    solved = _relabelled(problem, ids)
    backend = make_backend(config.backend)
    estimate = run_planar(solved, backend, progress=offset(ASSOCIATION_PASSES * n))
    progress(total, total)
    mapped = _mapped_labels(backend, solved, ids)
    precision, recall = (
        association_scores(mapped, problem.sighting_landmark) if ids.size else (None, None)
    )
    return estimate, {
        "association_precision": precision,
        "association_recall": recall,
        "association_odometry_scale": scale,
        "association_passes": float(passes),
        "association_unconfirmed_sightings": float(np.count_nonzero(ids >= 0) - auto.given()),
        "association_dropped_sightings": float(np.count_nonzero(ids < 0)),
    }


__all__ = ["LandmarkEstimates", "map_from_graph_file", "odometry_drift_scale", "run_planar_auto"]
