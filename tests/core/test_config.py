"""Configuration: TOML round trip, unknown keys and bad values named precisely."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from semslam.config import SemslamConfig, dump_config, load_config
from semslam.core.config import from_mapping
from semslam.core.errors import ConfigError


def test_default_dump_loads_back_unchanged(tmp_path: Path) -> None:
    text = dump_config(SemslamConfig())
    (tmp_path / "c.toml").write_text(text)
    assert load_config(tmp_path / "c.toml") == SemslamConfig()


def test_partial_file_overrides_only_what_it_names(tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text("[lidar.ransac]\nconsensus = 9\n\n[backend]\nname = 'ekf'\n")
    cfg = load_config(tmp_path / "c.toml")
    assert cfg.lidar.ransac.consensus == 9
    assert cfg.backend.name == "ekf"
    assert cfg.lidar.ransac.trials == SemslamConfig().lidar.ransac.trials
    # and the override survives a dump/load cycle
    (tmp_path / "d.toml").write_text(dump_config(cfg))
    assert load_config(tmp_path / "d.toml") == cfg


def test_unknown_key_names_the_key_and_its_section(tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text("[lidar.ransac]\nconsensuss = 9\n")
    with pytest.raises(ConfigError, match=r"unknown key 'consensuss' in section \[lidar\.ransac\]"):
        load_config(tmp_path / "c.toml")


def test_unknown_section_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text("[lidarr]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"unknown key 'lidarr' in section \[top level\]"):
        load_config(tmp_path / "c.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[lidar.ransac]\ntrials = 'many'\n", r"lidar\.ransac\.trials: expected an integer"),
        ("[lidar.ransac]\ntrials = 2.5\n", r"lidar\.ransac\.trials: expected an integer"),
        ("[lidar]\nrange_sigma = 'x'\n", r"lidar\.range_sigma: expected a number"),
        ("[lidar]\nrange_sigma = nan\n", r"lidar\.range_sigma: must be finite"),
        ("[camera]\nmutual = 1\n", r"camera\.mutual: expected true or false"),
        ("[backend]\nname = 'magic'\n", r"backend\.name: must be one of"),
        ("lidar = 3\n", r"\[lidar\]: expected a table"),
    ],
)
def test_bad_values_name_the_option(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(tmp_path / "c.toml")


def test_missing_file_and_invalid_toml_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[lidar\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(tmp_path / "bad.toml")


def test_dump_is_valid_toml_with_every_section() -> None:
    data = tomllib.loads(dump_config(SemslamConfig()))
    assert {"lidar", "camera", "backend", "association", "layers", "simulation", "pipeline"} <= set(
        data
    )
    assert from_mapping(SemslamConfig, data) == SemslamConfig()
