"""Maps from pose-graph inputs: g2o files and GTSAM's planar-SLAM text.

A g2o graph is solved as a pose graph; a planar-SLAM problem is fed through the chosen
back-end, with the file's landmark identities (``association = "known"``) or with our
own data association (``"auto"``), in which case the agreement with the file's
identities is reported as association precision and recall.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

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
    and each sighting's label is kept beside the file's identity for the scores."""

    def __init__(self, associator: Associator) -> None:
        self.associator = associator
        self.labels: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []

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
            backend.add_point_sightings(p_idx, lm_ids, rows)
        self.labels.append(self.associator.last_point_labels)
        self.truth.append(file_ids)

    def scores(self) -> dict[str, float | None]:
        """Agreement with the file's identities; a sighting counts with the landmark its
        rows were finally given to (``Associator.final_id``)."""
        if not self.labels:
            return {"association_precision": None, "association_recall": None}
        lab = np.concatenate(self.labels)
        lab = np.array(
            [self.associator.final_id(v) if v >= 0 else -1 for v in lab.tolist()], np.int64
        )
        precision, recall = association_scores(lab, np.concatenate(self.truth))
        return {"association_precision": precision, "association_recall": recall}


def run_planar_auto(
    problem: PlanarSlamProblem, config: SemslamConfig, progress: ProgressFn
) -> tuple[Estimate, dict[str, float | None]]:
    """Feed the problem with the file's identities removed: our associator decides.

    The back-end gets the factors ``run_planar`` gives it with the file's identities (the
    file's own odometry noise model, no odometry-bias variables, its extra relative
    constraints), and the associator the file's odometry (``Associator.add_motion``), as
    the pipeline hands it wheel odometry: its gates then use the uncertainty of the robot
    relative to where each landmark was last seen. Returns the estimate and the agreement
    with the file's identities (``association_precision`` / ``association_recall``,
    ``semslam.evaluation``): a sighting counts with the landmark its rows were given to
    the back-end as (``Associator.final_id``), so a tentative's sightings handed to a
    mapped landmark count with that landmark, and sightings never given to the back-end
    as unassociated.
    """
    auto = _AutoAssociation(Associator.for_backend(config.association, config.backend))
    estimate = run_planar(problem, make_backend(config.backend), sightings=auto, progress=progress)
    return estimate, auto.scores()


__all__ = ["LandmarkEstimates", "map_from_graph_file", "run_planar_auto"]
