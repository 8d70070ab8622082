"""Against the simulator's truth (datasets_synthetic): the default rules reproduce its
navigability exactly on truth cues of every named world, and a simulated ground run
gives layers within bounds."""

from __future__ import annotations

import numpy as np
import pytest

from datasets_synthetic.geometry import mark_in_polygon
from datasets_synthetic.navigability import WALL_HALF_THICKNESS, navigable_rasters, terrain_on_grid
from datasets_synthetic.simulate import simulate, truth_grid
from datasets_synthetic.world import World
from datasets_synthetic.worlds import load_world, world_names
from mapping.layers import (
    cues_from_truth,
    false_navigable_rate,
    navigable_accuracy,
    obstacle_distance,
    terrain_miou,
)
from perception.regions import classify
from semslam.core.cues import CellCues
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_YES
from semslam.layers_stage import layers_from_true_poses

SMALL_WORLDS = [
    "office",
    "plaza",
    "procedural-1-40-0.5",
    "procedural-2-40-0.8",
    "procedural-3-30-1",
]
BIG_WORLDS = sorted(set(world_names()) - set(SMALL_WORLDS))


def world_truth_cues(w: World, grid: GridSpec) -> CellCues:
    """Noise-free cues of a simulator world, computed here from its geometry (walls,
    cylinders, canopies, building footprints and heights), not from its truth rasters."""
    circles = np.column_stack([w.cyl_xy, w.cyl_radius])
    dist, _ = obstacle_distance(grid, circles, w.walls, 0.0, reach=1.0)
    height = np.zeros(grid.shape, np.float32)
    for seg, h in zip(w.walls, w.wall_height, strict=True):
        _, inside = obstacle_distance(grid, (), [seg], 2 * WALL_HALF_THICKNESS, reach=0.0)
        height[inside] = np.maximum(height[inside], h)
    tops = np.maximum(w.cyl_radius, w.cyl_canopy)
    for (cx, cy), r, h in zip(w.cyl_xy, tops, w.cyl_height, strict=True):
        _, inside = obstacle_distance(grid, [[cx, cy, r]], (), 0.0, reach=0.0)
        height[inside] = np.maximum(height[inside], h)
    for poly, h in w.buildings():
        m = np.zeros(grid.shape, bool)
        mark_in_polygon(m, grid, poly)
        height[m] = np.maximum(height[m], h)
        dist[m] = 0.0
    return cues_from_truth(grid, terrain_on_grid(w, grid), dist, height)


def _check_exact(name: str) -> None:
    w = load_world(name)
    grid = truth_grid(w, 0.1)
    truth = navigable_rasters(w, grid)
    c = classify(world_truth_cues(w, grid))
    for platform in ("ground", "aerial"):
        wrong = int(((c.navigable[platform] == NAV_YES) != (truth[platform] == 1)).sum())
        assert wrong == 0, f"{name}: {wrong} {platform} cells differ from the truth"


@pytest.mark.parametrize("name", SMALL_WORLDS)
def test_default_rules_reproduce_the_simulator_truth_exactly(name: str) -> None:
    _check_exact(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", BIG_WORLDS)
def test_default_rules_reproduce_the_simulator_truth_exactly_on_the_big_worlds(name: str) -> None:
    _check_exact(name)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_simulated_office_run_gives_layers_within_bounds(seed: int) -> None:
    run = simulate("office", "ground", duration_s=30.0, seed=seed)
    assert run.truth is not None
    truth = run.truth
    layers, _ = layers_from_true_poses(run)
    acc = navigable_accuracy(layers, truth.grid, truth.navigable)
    fnr = false_navigable_rate(layers, truth.grid, truth.navigable)
    miou = terrain_miou(layers, truth.grid, truth.terrain)
    # measured (bench/bench_layer_quality.py, seeds 0-2): aerial 0.979-0.986 / 0; ground
    # 0.951-0.964 / 0.3-1.1 %; mIoU 0.24-0.50 (mean colour: 0.11-0.17). Below the issue's
    # ground bounds: see docs/layers.md section 7
    assert acc["aerial"] >= 0.96 and fnr["aerial"] <= 0.005
    assert acc["ground"] >= 0.93 and fnr["ground"] <= 0.02
    assert miou >= 0.2


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_pipeline_map_of_an_office_run_labels_navigability_within_bounds(seed: int) -> None:
    """What ``semslam run`` gives (estimated poses, the pipeline's own camera cues), not
    the layers of true poses. About 5 s CPU per seed. Measured 17 Dec, 30 s runs, seeds
    0-2: ground 0.986-0.991 with 0.04-0.32 % false-navigable, aerial 0.94-0.96; before
    the pipeline's cues carried their camera origin and were cut at the lidar's reach:
    ground 0.88-0.96 with 3.1-3.5 % false-navigable, aerial 0.60-0.80."""
    from semslam.facade import map_from_run
    from semslam.layers_stage import label_scores

    run = simulate("office", "ground", duration_s=30.0, seed=seed)
    scores = label_scores(map_from_run(run).map, run)
    acc = scores["navigable_accuracy"]
    fnr = scores["false_navigable_rate_by_platform"]
    assert acc["ground"] >= 0.97 and fnr["ground"] <= 0.005, (acc, fnr)
    assert acc["aerial"] >= 0.93 and fnr["aerial"] <= 0.005, (acc, fnr)


def test_image_cues_beyond_the_lidars_reach_are_dropped() -> None:
    from semslam.core.classes import TERRAIN_CLASSES
    from semslam.core.cues import ImageCues
    from semslam.layers_stage import within_lidar_reach

    xy = np.array([[1.0, 0.0], [5.9, 0.0], [6.1, 0.0], [0.0, -9.0]])
    lik = np.ones((4, len(TERRAIN_CLASSES)), np.float32)
    seen = ImageCues(xy, lik, origin=np.array([[0.0, 0.0]]), radius=np.full(4, 0.1))
    (near,) = within_lidar_reach([seen], 6.0)
    np.testing.assert_array_equal(near.xy, xy[:2])
    assert near.radius.shape == (2,) and near.origin.shape == (2, 2)
    # cues without a camera origin (aerial imagery) are not the ground camera's: kept
    aerial = ImageCues(xy, lik)
    assert within_lidar_reach([aerial], 6.0) == [aerial]
    far = ImageCues(xy[2:], lik[2:], origin=np.zeros((1, 2)))
    assert within_lidar_reach([far], 6.0) == []
