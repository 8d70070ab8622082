"""The model noise the pipeline adds to each keyframe's lidar observations: the same
rows, the covariances summed, the records read-only (built without a second check and
copy)."""

from __future__ import annotations

import numpy as np

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from perception import extract_landmarks
from semslam.config import SemslamConfig
from semslam.pipeline import with_model_noise


def test_the_model_noise_is_added_to_every_sighting_covariance() -> None:
    run = simulate("office", "ground", 4.0, 1, SimulationConfig(camera=False))
    cfg = SemslamConfig()
    assert run.lidar is not None
    obs = [extract_landmarks(run.lidar.scan(k), cfg.lidar) for k in range(0, 20, 2)]
    assert sum(len(o.points) + len(o.lines) for o in obs) > 0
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
