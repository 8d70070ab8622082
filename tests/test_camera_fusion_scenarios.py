"""Scenario: camera + lidar (the default sensors: camera loop candidates, terrain cues, and
visual bearing landmarks when ``pipeline.visual_landmarks`` is on) against lidar-only on
the same simulated runs. Short runs, one seed per world (plaza: few lidar landmarks)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from datasets_synthetic import simulate
from semslam.config import SemslamConfig
from semslam.evaluation import ate
from semslam.pipeline import Pipeline

DURATION_S = 45.0


def _ate_pair(world: str, seed: int) -> tuple[float, float]:
    """(lidar-only ATE, camera + lidar ATE) in metres on one simulated run."""
    run = simulate(world, "ground", DURATION_S, seed=seed)
    assert run.truth is not None and run.cameras
    fused = SemslamConfig()
    lidar_only = replace(fused, pipeline=replace(fused.pipeline, sensors="lidar,odometry"))
    out = []
    for cfg in (lidar_only, fused):
        result = Pipeline(cfg).run(run)
        assert ("camera" in result.stats["sensors"]) == (cfg is fused)
        out.append(ate(result.trajectory, run.truth.trajectory)[0])
    return out[0], out[1]


@pytest.mark.slow
@pytest.mark.parametrize(("world", "seed"), [("plaza", 0), ("office", 1), ("park", 2)])
def test_camera_and_lidar_is_not_worse_than_lidar_only(world: str, seed: int) -> None:
    lidar, fused = _ate_pair(world, seed)
    # a small allowance: the camera changes which loop candidates are tried
    assert fused <= 1.1 * lidar + 0.02, (lidar, fused)
