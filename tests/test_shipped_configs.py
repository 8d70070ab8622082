"""Every configuration shipped in configs/ loads (no unknown or misspelt key) and sets
what its comments say it sets."""

from __future__ import annotations

from pathlib import Path

import pytest

from semslam.config import load_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


def test_configs_are_shipped() -> None:
    assert len(CONFIGS) >= 5


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_shipped_config_loads(path: Path) -> None:
    load_config(path)


def test_pose_graph_camera_turns_on_the_heading_only_loops() -> None:
    root = Path(__file__).resolve().parents[1] / "configs"
    cfg = load_config(root / "pose_graph_camera.toml")
    base = load_config(root / "pose_graph.toml")
    assert cfg.pipeline.loops.wide.camera_yaw_sigma == pytest.approx(0.03)
    assert base.pipeline.loops.wide.camera_yaw_sigma == 0.0
    assert not cfg.pipeline.lidar_landmarks and cfg.pipeline.loops.wide.enabled
    assert cfg.camera.loop.min_spread == pytest.approx(0.10)
    assert cfg.camera.loop.min_off_plane == 3
