"""The pipeline on a run loaded with ``stream=True`` (encoders on disk, lidar ranges and
velocities mapped from their files and their pages handed back as it goes) gives the
same map as on the run loaded whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datasets_synthetic import simulate
from datasets_synthetic.config import SimulationConfig
from mapping.layers import occupancy
from semslam import pipeline
from semslam.config import SemslamConfig
from semslam.core.mapped import is_mapped
from semslam.core.run import load_run
from semslam.facade import map_from_run


def test_streamed_and_whole_runs_give_the_same_map(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    run = simulate("office", "ground", 30.0, 3, SimulationConfig(camera=False))
    saved = run.save(tmp_path / "run")
    # release the mapped pages every few keyframes, so that scans are read back after it
    monkeypatch.setattr(pipeline, "RELEASE_ROWS", 3)
    monkeypatch.setattr(occupancy, "RELEASE_ROWS", 3)
    cfg = SemslamConfig()
    streamed = load_run(saved, stream=True)
    assert streamed.lidar is not None and is_mapped(streamed.lidar.ranges)
    a = map_from_run(streamed, cfg).map
    b = map_from_run(load_run(saved), cfg).map
    assert len(a.trajectory) > 20
    np.testing.assert_array_equal(a.trajectory.poses, b.trajectory.poses)
    np.testing.assert_array_equal(a.landmarks.xy, b.landmarks.xy)
    np.testing.assert_array_equal(a.layers.occupancy, b.layers.occupancy)
    np.testing.assert_array_equal(a.layers.terrain, b.layers.terrain)
    assert a.provenance["stats"] == b.provenance["stats"]
