"""Scenario: the extractor on runs of the project's simulator (datasets_synthetic.simulate)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.lidar import extract_landmarks, match_scans
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import Pose2, wrap
from tests.perception.scoring import segment_point_distance

simulate = pytest.importorskip("datasets_synthetic.simulate").simulate

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("world", ["campus", "office"])
def test_detections_on_simulated_runs_lie_on_true_landmarks(world: str) -> None:
    run = simulate(world, "ground", duration_s=12.0, seed=3)
    assert run.lidar is not None and run.truth is not None
    lm = run.truth.landmarks
    cyl = lm.kind == int(LandmarkKind.CYLINDER)
    walls = lm.kind == int(LandmarkKind.LINE)
    poses = run.truth.trajectory.interpolate(run.lidar.stamps)
    n_cyl = on_cyl = n_line = on_wall = 0
    trans: list[float] = []
    for i in range(0, len(run.lidar), 2):
        scan = run.lidar.scan(i)
        world_from_robot = Pose2.from_array(poses[i])
        obs = extract_landmarks(scan)
        p = obs.points
        xy = world_from_robot.transform_points(p.xy()[p.kind == int(LandmarkKind.CYLINDER)])
        for q in xy:
            n_cyl += 1
            if cyl.any():
                d = np.hypot(*(lm.xy[cyl] - q).T)
                on_cyl += bool(d.min() < max(0.15, float(lm.radius[cyl][np.argmin(d)])))
        for e, alpha in zip(obs.lines.endpoints, obs.lines.alpha, strict=True):
            n_line += 1
            mid = world_from_robot.transform_points(e).mean(axis=0)
            a_w = alpha + world_from_robot.theta
            ok = False
            for a, b in zip(lm.xy[walls], lm.xy2[walls], strict=True):
                direction = math.atan2(b[1] - a[1], b[0] - a[0]) + math.pi / 2
                parallel = abs(math.sin(wrap(a_w - direction))) < math.sin(math.radians(5))
                ok |= parallel and segment_point_distance(mid, a, b) < 0.1
            on_wall += ok
        if i + 2 < len(run.lidar):
            truth = world_from_robot.between(Pose2.from_array(poses[i + 2]))
            m = match_scans(scan, run.lidar.scan(i + 2), Pose2(), None)
            if m.converged:
                err = truth.inverse() @ m.a_from_b
                trans.append(math.hypot(err.x, err.y))
    if n_cyl:
        assert on_cyl / n_cyl >= 0.9
    if n_line and walls.any():
        assert on_wall / n_line >= 0.9
    assert n_cyl + n_line > 0
    if trans:
        assert float(np.median(trans)) < 0.03
