"""End to end on the toy world: lidar + cameras -> cues -> default rules -> layers,
scored against the truth with the quality bounds of issue 7."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import LayersConfig
from mapping.layers import (
    assemble_layers,
    build_cues,
    build_occupancy,
    false_navigable_rate,
    navigable_accuracy,
    regions_from_layers,
    terrain_miou,
)
from perception.regions import classify
from semslam.core.labelled_map import NAV_YES
from tests.mapping.layers import toyworld as tw


def _run(seed: int):  # type: ignore[no-untyped-def]
    w = tw.make_world(seed)
    rng = np.random.default_rng(seed)
    spec = tw.lidar_spec()
    poses = tw.path(w)
    ranges = np.stack([tw.scan(w, p, spec, rng) for p in poses])
    occ = build_occupancy(poses, ranges, spec, LayersConfig(), grid=w.grid)
    return w, rng, poses, occ


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_robot_layers_meet_the_quality_bounds(seed: int) -> None:
    w, rng, poses, occ = _run(seed)
    cues = build_cues(occ, LayersConfig(), [tw.ground_camera_cues(w, poses, rng)])
    layers = assemble_layers(cues, classify(cues))
    acc = navigable_accuracy(layers, w.grid, w.truth_nav)
    fnr = false_navigable_rate(layers, w.grid, w.truth_nav)
    assert layers.observed.mean() > 0.9
    assert acc["ground"] >= 0.97
    assert fnr["ground"] <= 0.005
    assert terrain_miou(layers, w.grid, w.terrain) >= 0.85
    regions = regions_from_layers(layers)
    assert any(r.navigable["ground"] == NAV_YES for r in regions)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aerial_survey_layers_meet_the_quality_bounds(seed: int) -> None:
    w, rng, poses, occ = _run(seed)
    # the aerial survey sees every cell and, over buildings, their heights (a DSM)
    dsm = np.where(w.terrain == 10, w.height, np.nan)
    cues = build_cues(
        occ,
        LayersConfig(),
        [tw.ground_camera_cues(w, poses, rng), tw.aerial_cues(w, rng)],
        obstacle_height=np.where(np.isnan(dsm), build_cues(occ).cue("obstacle_height"), dsm),
    )
    layers = assemble_layers(cues, classify(cues))
    acc = navigable_accuracy(layers, w.grid, w.truth_nav)
    fnr = false_navigable_rate(layers, w.grid, w.truth_nav)
    assert acc["aerial"] >= 0.97 and acc["ground"] >= 0.97
    assert fnr["aerial"] <= 0.005 and fnr["ground"] <= 0.005
    assert terrain_miou(layers, w.grid, w.terrain) >= 0.90
