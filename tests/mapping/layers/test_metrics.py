"""Label metrics against truth on other grids."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mapping.layers import (
    assemble_layers,
    class_iou,
    cues_from_truth,
    false_navigable_rate,
    navigable_accuracy,
    navigable_coverage,
    resample_to,
    terrain_confusion,
    terrain_miou,
)
from perception.regions import classify
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES, SemanticLayers
from tests.mapping.layers import toyworld as tw


def _truth_layers(seed: int) -> tuple[tw.ToyWorld, SemanticLayers]:
    w = tw.make_world(seed)
    cues = cues_from_truth(w.grid, w.terrain, w.distance, w.height)
    return w, assemble_layers(cues, classify(cues))


def test_resampling_a_finer_truth_takes_the_cell_under_each_centre() -> None:
    fine = GridSpec(0.05, 0.0, 0.0, 4, 4)
    coarse = GridSpec(0.1, 0.0, 0.0, 3, 3)
    r = np.arange(16).reshape(4, 4)
    out, inside = resample_to(coarse, fine, r)
    assert out[0, 0] == r[1, 1] and out[1, 1] == r[3, 3]
    assert inside[:2, :2].all() and not inside[2].any() and not inside[:, 2].any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_perfect_layers_score_perfectly_even_against_a_finer_truth_grid(seed: int) -> None:
    w, layers = _truth_layers(seed)
    assert navigable_accuracy(layers, w.grid, w.truth_nav) == {"aerial": 1.0, "ground": 1.0}
    assert false_navigable_rate(layers, w.grid, w.truth_nav) == {"aerial": 0.0, "ground": 0.0}
    assert terrain_miou(layers, w.grid, w.terrain) == 1.0
    # truth at twice the resolution: nearest-neighbour resampling loses nothing here
    fine = GridSpec(
        w.grid.resolution / 2, w.grid.origin_x, w.grid.origin_y, w.grid.rows * 2, w.grid.cols * 2
    )
    up = {k: np.repeat(np.repeat(v, 2, 0), 2, 1) for k, v in w.truth_nav.items()}
    assert navigable_accuracy(layers, fine, up) == {"aerial": 1.0, "ground": 1.0}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flipped_cells_lower_accuracy_by_their_fraction(seed: int) -> None:
    w, layers = _truth_layers(seed)
    rng = np.random.default_rng(seed)
    nav = np.array(layers.navigable["ground"])
    flip = np.flatnonzero((nav == 0).ravel())
    flip = rng.choice(flip, 500, replace=False)
    nav.ravel()[flip] = 1
    bad = SemanticLayers(
        layers.grid,
        layers.occupancy,
        layers.observed,
        layers.terrain,
        layers.terrain_confidence,
        {"ground": nav, "aerial": layers.navigable["aerial"]},
        dict(layers.navigable_confidence),
        layers.rule,
        layers.rule_names,
    )
    n = layers.observed.sum()
    assert navigable_accuracy(bad, w.grid, w.truth_nav)["ground"] == pytest.approx(1 - 500 / n)
    assert false_navigable_rate(bad, w.grid, w.truth_nav)["ground"] == pytest.approx(500 / n)


def test_miou_over_truth_classes_ignores_spurious_classes_but_not_their_cells() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 10, 10)
    truth = np.full(grid.shape, 4, np.uint8)  # grass
    pred = truth.copy()
    pred[0, :5] = 7  # 5 cells of water where there is none
    z = np.zeros(grid.shape, np.float32)
    layers = SemanticLayers(
        grid, z, np.ones(grid.shape, bool), pred, z, {}, {}, np.zeros(grid.shape, np.int16), ("r",)
    )
    assert terrain_miou(layers, grid, truth) == pytest.approx((95 / 100 + 0.0) / 2)
    assert terrain_miou(layers, grid, truth, over="truth") == pytest.approx(95 / 100)


def test_a_boundary_void_leaves_out_the_cells_astride_truth_boundaries_only() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 10, 10)
    truth = np.full(grid.shape, 4, np.uint8)  # grass
    truth[:, 6:] = 6  # sand in columns 6..9
    truth[9, 0] = 7  # one cell of water in a corner
    pred = np.full(grid.shape, 4, np.uint8)
    pred[:, 7:] = 6  # the sand boundary one column late
    pred[2, 2] = 6  # one misread cell inside the grass
    z = np.zeros(grid.shape, np.float32)
    layers = SemanticLayers(
        grid, z, np.ones(grid.shape, bool), pred, z, {}, {}, np.zeros(grid.shape, np.int16), ("r",)
    )
    strict = class_iou(terrain_confusion(layers, grid, truth))
    assert strict[7] == 0.0 and len(strict) == 3
    void = class_iou(terrain_confusion(layers, grid, truth, boundary_void=1))
    # columns 5-6 and the water cell with its 3 neighbours are left out (the late
    # boundary with them); the misread cell stays: 45 of 46 grass cells right, and one
    # false sand cell beside the 30 right ones
    assert sorted(void) == [4, 6]
    assert void[4] == pytest.approx(45 / 46) and void[6] == pytest.approx(30 / 31)
    assert terrain_miou(layers, grid, truth, boundary_void=1) == pytest.approx(
        (void[4] + void[6]) / 2
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_map_in_its_own_frame_scores_through_the_trajectory_alignment(seed: int) -> None:
    w, layers = _truth_layers(seed)
    rng = np.random.default_rng(seed)
    # the same labels in a map frame turned by a right angle and shifted: map cell
    # (i, j) holds truth cell (R - 1 - j, i), so x_t = y_m + ox - gy, y_t = -x_m + oy + R res + gx
    res = w.grid.resolution
    gx, gy = rng.uniform(-3, 3, 2).round(1)
    grid = GridSpec(res, float(gx), float(gy), w.grid.cols, w.grid.rows)

    def turn(a: np.ndarray) -> np.ndarray:
        return np.rot90(a, k=-1).copy()

    moved = SemanticLayers(
        grid,
        turn(layers.occupancy),
        turn(layers.observed),
        turn(layers.terrain),
        turn(layers.terrain_confidence),
        {k: turn(v) for k, v in layers.navigable.items()},
        {k: turn(v) for k, v in layers.navigable_confidence.items()},
        turn(layers.rule),
        layers.rule_names,
    )
    ox, oy, rows = w.grid.origin_x, w.grid.origin_y, w.grid.rows
    tf = (float(ox - gy), float(oy + rows * res + gx), -np.pi / 2)
    acc = navigable_accuracy(moved, w.grid, w.truth_nav, tf)
    assert acc == pytest.approx({"aerial": 1.0, "ground": 1.0}, abs=2e-3)
    assert terrain_miou(moved, w.grid, w.terrain, truth_from_map=tf) == pytest.approx(1.0, abs=5e-3)
    # without the alignment the same map scores like noise
    assert navigable_accuracy(moved, w.grid, w.truth_nav)["ground"] < 0.9


def test_coverage_separates_abstaining_from_being_wrong() -> None:
    w, layers = _truth_layers(0)
    nav = dict(layers.navigable)
    g = nav["ground"].copy()
    g[: g.shape[0] // 2] = NAV_UNKNOWN  # the lower half abstains
    nav["ground"] = g
    half = SemanticLayers(
        layers.grid,
        layers.occupancy,
        layers.observed,
        layers.terrain,
        layers.terrain_confidence,
        nav,
        layers.navigable_confidence,
        layers.rule,
        layers.rule_names,
    )
    cov = navigable_coverage(half, w.grid, w.truth_nav)
    acc = navigable_accuracy(half, w.grid, w.truth_nav)
    n_obs = half.observed.sum()
    decided = (half.observed & (g != NAV_UNKNOWN)).sum() / n_obs
    assert cov["ground"]["decided"] == pytest.approx(decided)
    assert cov["ground"]["accuracy_decided"] == 1.0
    assert cov["aerial"]["decided"] == 1.0 and cov["aerial"]["accuracy_decided"] == 1.0
    assert cov["aerial"]["unknown"] == 0.0 and cov["aerial"]["false_navigable_low_confidence"] == 0
    # unknown cells count as wrong in the accuracy, so it falls with the coverage
    assert acc["ground"] < 1.0 and acc["ground"] >= decided - 1e-9


def test_coverage_scores_the_confident_cells_apart() -> None:
    """Half the aerial cells turned to "no" at confidence 0.5 (an airspace never seen):
    the accuracy over every observed cell counts the truly navigable ones as wrong, the
    confident figures score only the cells the map vouches for, and say how many."""
    w, layers = _truth_layers(0)
    nav = dict(layers.navigable)
    conf = dict(layers.navigable_confidence)
    a = nav["aerial"].copy()
    c = conf["aerial"].copy()
    a[: a.shape[0] // 2] = NAV_NO
    c[: c.shape[0] // 2] = 0.5
    nav["aerial"], conf["aerial"] = a, c
    unsure = replace(layers, navigable=dict(nav), navigable_confidence=dict(conf))
    cov = navigable_coverage(unsure, w.grid, w.truth_nav)["aerial"]
    acc = navigable_accuracy(unsure, w.grid, w.truth_nav)["aerial"]
    obs = unsure.observed
    sure = (obs & (c >= 0.75)).sum() / obs.sum()
    assert cov["confident"] == pytest.approx(sure) and 0.3 < sure < 0.7
    assert cov["accuracy_confident"] == 1.0 and cov["false_navigable_confident"] == 0.0
    assert acc < 1.0
    # a falsely navigable confident cell shows in the confident false-navigable rate
    a2, c2 = a.copy(), c.copy()
    blocked = (w.truth_nav["aerial"] == 0) & obs
    assert blocked.any()
    a2[blocked] = NAV_YES
    c2[blocked] = 1.0
    nav["aerial"], conf["aerial"] = a2, c2
    wrong = replace(layers, navigable=dict(nav), navigable_confidence=dict(conf))
    cov2 = navigable_coverage(wrong, w.grid, w.truth_nav)["aerial"]
    n_sure = (obs & (c2 >= 0.75)).sum()
    assert cov2["false_navigable_confident"] == pytest.approx(blocked.sum() / n_sure)
    assert cov2["accuracy_confident"] == pytest.approx(1.0 - blocked.sum() / n_sure)


def test_terrain_is_not_scored_on_occupied_cells_unless_asked() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 10, 10)
    truth = np.full(grid.shape, 4, np.uint8)  # grass under everything, a wall included
    pred = truth.copy()
    pred[5, :] = 11  # the wall's returns: "obstacle"
    occ = np.zeros(grid.shape, np.float32)
    occ[5, :] = 0.9
    z = np.zeros(grid.shape, np.float32)
    layers = SemanticLayers(
        grid,
        occ,
        np.ones(grid.shape, bool),
        pred,
        z,
        {},
        {},
        np.zeros(grid.shape, np.int16),
        ("r",),
    )
    assert terrain_miou(layers, grid, truth) == 1.0
    assert terrain_miou(layers, grid, truth, include_occupied=True) == pytest.approx(0.9 / 2)
    conf = terrain_confusion(layers, grid, truth, include_occupied=True)
    assert conf[4, 11] == 10 and conf[4, 4] == 90 and conf.sum() == 100
    assert class_iou(conf) == {4: pytest.approx(0.9), 11: 0.0}


def test_the_confident_terrain_score_counts_only_the_classes_the_map_vouches_for() -> None:
    from mapping.layers.metrics import terrain_scored_fraction

    grid = GridSpec(0.1, 0.0, 0.0, 10, 10)
    truth = np.full(grid.shape, 4, np.uint8)  # grass
    pred = truth.copy()
    pred[:, 6:] = 6  # 40 cells of sand, all wrong ...
    confidence = np.full(grid.shape, 0.95, np.float32)
    confidence[:, 6:] = 0.4  # ... and the map says they are a guess
    z = np.zeros(grid.shape, np.float32)
    layers = SemanticLayers(
        grid,
        z,
        np.ones(grid.shape, bool),
        pred,
        confidence,
        {},
        {},
        np.zeros(grid.shape, np.int16),
        ("r",),
    )
    assert terrain_miou(layers, grid, truth) == pytest.approx(0.6 / 2)
    assert terrain_miou(layers, grid, truth, min_confidence=0.75) == 1.0
    assert terrain_scored_fraction(layers, grid, truth, 0.75) == pytest.approx(0.6)
    assert terrain_scored_fraction(layers, grid, truth, 0.3) == 1.0
