"""Scenario: the forward camera's ground-plane odometry in the pipeline
(``[camera.ground_vo] enabled``) measures the distance the wheels get wrong.

One short simulated plaza run (few lidar landmarks), the same configuration with and
without the ground odometry; the figure is the error of the estimated path's length
(the wheels' distance-scale error, 0.1-0.2 % on the simulator, is most of it)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from datasets_synthetic import simulate
from semslam.config import SemslamConfig
from semslam.core.run import Run
from semslam.core.se2 import between_poses
from semslam.pipeline import Pipeline

DURATION_S = 40.0


def _length_error(run: Run, config: SemslamConfig) -> tuple[float, dict[str, Any]]:
    """(estimated path length / true path length - 1, the run's stats)."""
    assert run.truth is not None
    result = Pipeline(config).run(run)
    est = result.trajectory.poses
    true = run.truth.trajectory.interpolate(result.trajectory.stamps)
    de, dt = between_poses(est[:-1], est[1:]), between_poses(true[:-1], true[1:])
    ratio = np.hypot(de[:, 0], de[:, 1]).sum() / np.hypot(dt[:, 0], dt[:, 1]).sum()
    return float(ratio - 1.0), result.stats


@pytest.fixture(scope="module")
def plaza() -> Run:
    return simulate("plaza", "ground", DURATION_S, seed=1)


@pytest.mark.parametrize("seeded", [False, True])
def test_ground_odometry_lowers_the_distance_error(plaza: Run, seeded: bool) -> None:
    """Path length +0.19 % without, +0.003 % with (26 m; about 17 s of CPU in all);
    with the wheels' motion as the seed (``seeded``) as well."""
    base = SemslamConfig()
    without = base
    cam = base.camera
    vo = replace(cam.ground_vo, enabled=True, seeded=seeded)
    with_vo = replace(base, camera=replace(cam, ground_vo=vo))
    err_without, stats_without = _length_error(plaza, without)
    err_with, stats = _length_error(plaza, with_vo)
    assert "ground_vo_factors" not in stats_without
    keyframes = int(stats["keyframes"])
    assert int(stats["ground_vo_factors"]) >= 0.9 * (keyframes - 1)
    assert abs(err_with) < 0.5 * abs(err_without), (err_with, err_without)
    assert abs(err_with) < 0.0005, err_with
    if seeded:  # every keypoint tracked from the wheels' guess: no pair failed here
        assert int(stats["ground_vo_failures"]) == 0, stats
