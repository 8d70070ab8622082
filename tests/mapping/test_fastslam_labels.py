"""FastSLAM's association labels (``FastSlam.sighting_labels``): the best particle's
landmark for every sighting, kept through resampling by a shared ancestry."""

from __future__ import annotations

import numpy as np

from mapping.config import BackendConfig
from mapping.fastslam import FastSlam
from mapping.fastslam_labels import SightingLabels
from mapping.models import point_from_range_bearing
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
)
from semslam.core.se2 import Pose2
from semslam.evaluation import association_scores
from tests.mapping.worlds import make_world, run_filter


def test_a_resampled_particle_reads_back_its_ancestors_labels():
    h = SightingLabels()
    h.record(0, 0, [1, 2, 3])
    h.resampled([2, 2, 0])  # new 0, 1 are old 2; new 2 is old 0
    h.record(1, 0, [5, 5, 5])
    h.record(1, 1, [7, 8, 9])
    h.resampled([1, 0, 0])
    h.resampled([1, 0, 0])  # nothing recorded in between: new 0 is old 0 (via 1)
    h.record(2, 0, [4, 5, 6])
    assert h.lineage(0) == {0: ([3], []), 1: ([5], [7]), 2: ([4], [])}
    assert h.lineage(1) == {0: ([3], []), 1: ([5], [8]), 2: ([5], [])}
    assert h.lineage(2) == {0: ([3], []), 1: ([5], [8]), 2: ([6], [])}


def _sighting(range_m: float, bearing: float) -> PointObservations:
    cov = np.diag([0.05**2, 0.01**2])[None]
    return PointObservations(
        np.array([int(LandmarkKind.CYLINDER)]),
        np.array([range_m]),
        np.array([bearing]),
        np.zeros(1),
        cov,
    )


def test_the_labels_follow_the_particle_that_survives_resampling():
    # two mapped trees 0.7 m apart ahead, particles spread 0.3 m sideways: the first
    # sighting (of tree 0) goes to either tree or to a new landmark depending on the
    # particle. A tree to the left, seen next, tells the particles apart: the labels must
    # be those of the particle that explains both, through its resampled ancestry
    fs = FastSlam(
        BackendConfig(name="fastslam", particles=300),
        initial_covariance=np.diag([1e-6, 0.3**2, 1e-8]),
        seed=3,
    )
    kinds = [int(LandmarkKind.CYLINDER)] * 3
    fs.set_prior_landmarks(
        [0, 1, 2], kinds, [[4.0, 0.0], [4.0, 0.7], [0.0, 3.0]], [np.eye(2) * 1e-6] * 3
    )
    fs.add_pose(0, None)
    fs.add_point_sightings(0, [-1], _sighting(4.0, 0.0))
    decided = {fs._labels.lineage(i)[0][0][0] for i in range(300)}
    assert {0, 1} <= decided and len(decided) == 3  # tree 0, tree 1 or a new landmark
    fs.update()
    fs.add_pose(1, RelativePoseMeasurement(0, 1, Pose2(), np.diag([1e-6, 1e-6, 1e-8])))
    fs.add_point_sightings(1, [-1], _sighting(3.0, np.pi / 2))
    fs.update()
    assert fs.estimate().stats["resamples"] >= 1
    labels = fs.sighting_labels()
    assert labels[0][0].tolist() == [0] and labels[1][0].tolist() == [2]
    # and every particle's history names landmarks that particle holds
    for i in range(fs.n_particles):
        first = fs._labels.lineage(i)[0][0][0]
        assert fs._valid[i, fs._id_col[first]]


def test_fastslam_labels_score_its_internal_association_and_match_its_map():
    world = make_world(1)
    fs = FastSlam(BackendConfig(name="fastslam", particles=40), seed=1)
    steps = 160
    run_filter(world, fs, identities=False, steps=steps)
    est = fs.estimate()
    assert est.stats["resamples"] > 0
    labels = fs.sighting_labels()
    assert sorted(labels) == list(range(steps + 1))
    points = np.concatenate([labels[k][0] for k in range(steps + 1)])
    lines = np.concatenate([labels[k][1] for k in range(steps + 1)])
    truth_p = np.concatenate([world.point_truth[k] for k in range(steps + 1)])
    truth_l = np.concatenate([world.line_truth[k] for k in range(steps + 1)])
    assert points.shape == truth_p.shape and lines.shape == truth_l.shape
    precision, recall = association_scores(
        np.concatenate([points, lines]), np.concatenate([truth_p, truth_l])
    )
    assert precision is not None and recall is not None
    assert precision >= 0.99 and recall >= 0.9, (precision, recall)
    # every label is a landmark of the best particle's map, and its sightings, placed
    # from that particle's path, lie on that landmark (the labels are its own history)
    lms = est.landmarks
    where = {
        int(i): s
        for i, s, kind in zip(lms.ids, lms.state, lms.kind, strict=True)
        if kind != int(LandmarkKind.LINE)
    }
    assert set(points[points >= 0].tolist()) <= set(where)
    for k in range(steps + 1):
        scan = world.scans[k].points
        for row, lab in enumerate(labels[k][0].tolist()):
            if lab >= 0:
                seen = point_from_range_bearing(
                    est.poses[k], np.array([scan.range[row], scan.bearing[row]])
                )
                assert np.linalg.norm(seen - where[lab]) < 0.4
    # spurious detections never become landmarks of the map
    assert np.all(points[truth_p < 0] == -1)


def test_a_wall_cut_by_a_door_stays_one_line_landmark():
    # every scan sees the wall x = 3 (rho 3, alpha 0 from the start) as two segments, and a
    # parallel wall 1.5 m behind it once: the two segments go to one landmark, the far
    # wall to another
    fs = FastSlam(BackendConfig(name="fastslam", particles=30), seed=2)
    rng = np.random.default_rng(2)
    cov = np.diag([0.03**2, 0.01**2])
    step = RelativePoseMeasurement(0, 1, Pose2(0.1, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-5]))
    for k in range(12):
        fs.add_pose(k, None if k == 0 else step)
        rho = 3.0 - 0.1 * k
        rows = np.array([rho, rho, rho + 1.5]) + rng.normal(0.0, 0.02, 3)
        alpha = rng.normal(0.0, 0.005, 3)
        ends = np.zeros((3, 2, 2))
        fs.add_line_sightings(
            k, [-1, -1, -1], LineObservations(rows, alpha, ends, np.stack([cov] * 3))
        )
        fs.update()
    labels = fs.sighting_labels()
    near = {int(labels[k][1][0]) for k in labels} | {int(labels[k][1][1]) for k in labels}
    far = {int(labels[k][1][2]) for k in labels}
    assert len(near) == 1 and len(far) == 1 and near != far and -1 not in near | far
    assert int(np.sum(fs.estimate().landmarks.kind == int(LandmarkKind.LINE))) == 2
