"""What a pipeline run keeps for its result: every keyframe's lidar observations only on
request (an hour's held 65 MB through the layers stage), the same estimate either way."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from semslam.config import SemslamConfig
from semslam.pipeline import Pipeline, with_model_noise


def test_observations_are_kept_on_request_only_and_change_nothing_else() -> None:
    run = simulate("office", "ground", 12.0, 3, SimulationConfig(camera=False))
    cfg = SemslamConfig()
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, sensors="lidar,odometry"))
    lean = Pipeline(cfg).run(run)
    kept = Pipeline(cfg, keep_observations=True).run(run)
    assert lean.observations == []
    assert len(kept.observations) == kept.keyframes.scan_index.shape[0] > 10
    assert sum(len(o.points) + len(o.lines) for o in kept.observations) > 0
    np.testing.assert_array_equal(lean.estimate.poses, kept.estimate.poses)
    np.testing.assert_array_equal(lean.estimate.landmarks.state, kept.estimate.landmarks.state)


def test_the_model_noise_is_added_to_every_sighting_covariance() -> None:
    run = simulate("office", "ground", 4.0, 1, SimulationConfig(camera=False))
    cfg = SemslamConfig()
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, sensors="lidar,odometry"))
    obs = Pipeline(cfg, keep_observations=True).run(run).observations
    noise = cfg.backend.noise
    for o in obs:
        again = with_model_noise(o, noise)
        assert again.stamp == o.stamp
        np.testing.assert_array_equal(again.points.bearing, o.points.bearing)
        np.testing.assert_array_equal(again.lines.endpoints, o.lines.endpoints)
        np.testing.assert_allclose(
            again.points.covariance - o.points.covariance,
            np.broadcast_to(
                np.diag([noise.range_sigma**2, noise.bearing_sigma**2]), o.points.covariance.shape
            ),
            atol=1e-15,
        )
        np.testing.assert_allclose(
            again.lines.covariance - o.lines.covariance,
            np.broadcast_to(
                np.diag([noise.line_rho_sigma**2, noise.line_alpha_sigma**2]),
                o.lines.covariance.shape,
            ),
            atol=1e-15,
        )
        assert not again.points.covariance.flags.writeable
