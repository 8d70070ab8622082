"""Cue fusion: image cues, landmarks, distances."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import LayersConfig
from mapping.layers import OccupancyGrid, build_cues, fuse_image_cues, obstacle_distance
from semslam.core.classes import TERRAIN_CLASSES, class_code, object_code
from semslam.core.cues import CellCues, ImageCues
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import MapLandmarks
from semslam.core.observations import LandmarkKind


def test_image_cues_are_fused_per_cell_and_uniform_where_none_fell() -> None:
    grid = GridSpec(0.5, 0.0, 0.0, 2, 2)
    rng = np.random.default_rng(0)
    n = 40
    xy = np.column_stack([rng.uniform(0, 0.5, n), rng.uniform(0, 0.5, n)])  # cell (0, 0)
    lik = np.full((n, 12), 0.05, np.float32)
    lik[: n // 2 + 5, class_code("grass")] = 0.6
    lik[n // 2 + 5 :, class_code("sand")] = 0.6
    prob, ev = fuse_image_cues(grid, [ImageCues(xy, lik)])
    assert prob[:, 0, 0].argmax() == class_code("grass")
    assert ev[0, 0] == n and ev[1, 1] == 0
    assert np.allclose(prob[:, 1, 1], 1 / 12)
    assert np.allclose(prob.sum(axis=0), 1.0, atol=1e-5)


def test_colour_features_map_each_class_colour_to_its_class_at_rendered_brightness() -> None:
    rgb = np.array([c.colour for c in TERRAIN_CLASSES[1:]], np.float64)
    for shade in (0.7, 0.8):
        ic = ImageCues.from_colour(np.zeros((len(rgb), 2)), rgb * shade)
        assert np.array_equal(ic.likelihood.argmax(axis=1), np.arange(1, 12))
    grass = np.array(TERRAIN_CLASSES[class_code("grass")].colour, np.float64)
    ic = ImageCues.from_colour(np.zeros((3, 2)), np.stack([grass * 0.5, grass * 0.8, grass * 1.1]))
    assert (ic.likelihood.argmax(axis=1) == class_code("grass")).all()


def test_image_points_hidden_behind_lidar_obstacles_are_dropped() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 10, 40)
    occ_raster = np.full(grid.shape, -2.0, np.float32)
    occ_raster[:, 20] = 2.0  # a wall at x = 2.0..2.1
    occ = OccupancyGrid(grid, occ_raster, np.ones(grid.shape, bool))
    lik = np.full((2, 12), 0.01, np.float32)
    lik[:, class_code("sand")] = 1.0
    xy = np.array([[1.55, 0.55], [3.05, 0.55]])  # in front of and behind the wall
    seen = ImageCues(xy, lik, np.ones(2), origin=[[0.25, 0.55]])
    cues = build_cues(occ, LayersConfig(terrain_fill_distance=0), [seen])
    ev = cues.cue("terrain_evidence")
    assert ev[5, 15] > 0 and ev[5, 30] == 0
    blind = ImageCues(xy, lik, np.ones(2))  # without origins nothing is dropped
    assert (
        build_cues(occ, LayersConfig(terrain_fill_distance=0), [blind]).cue("terrain_evidence")[
            5, 30
        ]
        > 0
    )


def test_image_evidence_within_the_lidars_reach_needs_a_cell_the_lidar_touched() -> None:
    # the lidar touched columns 0..19 only; a point at x = 3 m (column 30) and the far
    # side of a footprint straddling column 20 lie where the lidar never reached
    grid = GridSpec(0.1, 0.0, 0.0, 10, 40)
    touched = np.zeros(grid.shape, bool)
    touched[:, :20] = True
    occ = OccupancyGrid(grid, np.where(touched, -2.0, 0.0).astype(np.float32), touched)
    lik = np.full((2, 12), 0.01, np.float32)
    lik[:, class_code("sand")] = 1.0
    xy = np.array([[1.95, 0.55], [3.05, 0.55]])
    cues_in = [ImageCues(xy, lik, np.ones(2), radius=[0.25, 0.05])]
    cfg = LayersConfig(terrain_fill_distance=0)
    plain = build_cues(occ, cfg, cues_in)
    assert plain.cue("terrain_evidence")[5, 30] > 0 and plain.cue("observed")[5, 30] == 1
    assert plain.cue("terrain_evidence")[5, 21] > 0
    hidden = build_cues(occ, cfg, cues_in, image_within_lidar=True)
    ev = hidden.cue("terrain_evidence")
    assert ev[5, 19] > 0 and ev[5, 17] > 0  # the footprint on touched cells stays
    assert (ev[:, 20:] == 0).all() and (hidden.cue("observed")[:, 20:] == 0).all()
    assert hidden.terrain_probability[:, 5, 19].argmax() == class_code("sand")


def test_observed_cells_without_image_evidence_take_the_nearest_terrain_within_reach() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 5, 60)
    occ = OccupancyGrid(grid, np.full(grid.shape, -2.0, np.float32), np.ones(grid.shape, bool))
    lik = np.full((1, 12), 0.01, np.float32)
    lik[0, class_code("grass")] = 1.0
    cues = build_cues(
        occ,
        LayersConfig(terrain_fill_distance=1.0, terrain_smoothing=0),
        [ImageCues([[0.05, 0.25]], lik)],
    )
    ev = cues.cue("terrain_evidence")
    p = cues.cue("p_grass")
    assert ev[2, 0] == 1.0 and ev[2, 9] == pytest.approx(0.1) and ev[2, 11] == 0
    assert p[2, 9] == p[2, 0] > 0.5


def test_image_cues_reject_wrong_shapes_and_negative_likelihoods() -> None:
    with pytest.raises(ShapeError, match="likelihood"):
        ImageCues(np.zeros((3, 2)), np.ones((3, 5)))
    with pytest.raises(ShapeError, match="non-negative"):
        ImageCues(np.zeros((1, 2)), -np.ones((1, 12)))
    grid = GridSpec(0.1, 0, 0, 2, 2)
    with pytest.raises(ShapeError, match="unknown cue"):
        CellCues(
            grid,
            np.full((12, 2, 2), 1 / 12),
            {"p_occupied": np.zeros((2, 2)), "wetness": np.zeros((2, 2))},
        )


def test_obstacle_distance_is_exact_for_circles_and_segments() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 40, 40)
    d, inside = obstacle_distance(grid, [[2.0, 2.0, 0.5]], [[0.0, 3.55, 4.0, 3.55]], 0.1, reach=10)
    X, Y = grid.cell_centres()
    expect = np.minimum(
        np.maximum(np.hypot(X - 2, Y - 2) - 0.5, 0), np.maximum(np.abs(Y - 3.55) - 0.05, 0)
    )
    assert np.allclose(d, expect, atol=1e-5)
    assert inside[20, 20] and not inside[0, 0]


def test_landmarks_become_obstacles_with_exact_clearance_and_their_heights() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 40, 40)
    occ = OccupancyGrid(grid, np.full(grid.shape, -2.0, np.float32), np.ones(grid.shape, bool))
    lm = MapLandmarks(
        ids=[0, 1],
        kind=[LandmarkKind.CYLINDER, LandmarkKind.LINE],
        cls=[object_code("pillar"), object_code("wall")],
        xy=[[2.0, 2.0], [0.5, 3.52]],
        xy2=[[2.0, 2.0], [3.5, 3.52]],
        radius=[0.3, 0.0],
        covariance=np.zeros((2, 2, 2)),
        descriptor=np.zeros((2, 32), np.uint8),
        has_descriptor=[False, False],
    )
    cues = build_cues(occ, LayersConfig(), landmarks=lm, landmark_heights=[12.0, 2.5])
    X, Y = grid.cell_centres()
    near = (np.hypot(X - 2, Y - 2) < 0.9) & (Y < 2.6)
    exact = np.maximum(np.hypot(X - 2, Y - 2) - 0.3, 0)
    assert np.allclose(cues.cue("distance_to_obstacle")[near], exact[near], atol=1e-5)
    assert cues.cue("p_occupied")[20, 20] >= 0.95
    assert cues.cue("obstacle_height")[20, 20] == 12.0
    assert cues.cue("obstacle_height")[35, 20] == 2.5
    assert cues.cue("obstacle_height")[5, 5] == 0.0


def test_tree_canopies_carry_the_tree_height_or_unknown_around_the_trunk() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 100, 100)
    occ = OccupancyGrid(grid, np.full(grid.shape, -2.0, np.float32), np.ones(grid.shape, bool))

    def tree(height: float) -> np.ndarray:
        lm = MapLandmarks(
            ids=[0],
            kind=[LandmarkKind.CYLINDER],
            cls=[object_code("tree")],
            xy=[[5.0, 5.0]],
            xy2=[[5.0, 5.0]],
            radius=[0.3],
            covariance=np.zeros((1, 2, 2)),
            descriptor=np.zeros((1, 32), np.uint8),
            has_descriptor=[False],
        )
        cues = build_cues(
            occ, LayersConfig(canopy_margin=2.0), landmarks=lm, landmark_heights=[height]
        )
        return np.asarray(cues.cue("obstacle_height"))

    tall, unknown = tree(15.0), tree(np.nan)
    # cell (50, 70) is 2.05 m from the centre: under the canopy; (50, 75) is not
    assert tall[50, 70] == 15.0 and tall[50, 75] == 0.0
    assert np.isnan(unknown[50, 70]) and unknown[50, 75] == 0.0


@pytest.mark.parametrize("r", [0.0, 0.12, 0.25])
def test_a_point_with_a_footprint_counts_in_every_cell_within_its_radius(r: float) -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 11, 11)
    lik = np.full((1, 12), 0.05, np.float32)
    lik[0, class_code("gravel")] = 0.6
    ic = ImageCues(np.array([[0.55, 0.55]]), lik, np.array([0.5]), radius=np.array([r]))
    prob, ev = fuse_image_cues(grid, [ic])
    rr, cc = np.mgrid[0:11, 0:11]
    inside = np.hypot(rr - 5, cc - 5) * 0.1 <= r + 1e-9
    assert np.array_equal(ev > 0, inside)
    # the point's weight, diluted over a footprint larger than FOOTPRINT_REFERENCE
    assert np.allclose(ev[inside], 0.5 * min(1.0, (0.05 / max(r, 1e-9)) ** 2))
    assert (prob[:, inside].argmax(axis=0) == class_code("gravel")).all()
    with pytest.raises(ShapeError, match="radius"):
        ImageCues(np.zeros((2, 2)), np.ones((2, 12), np.float32), radius=np.ones(3))


def test_pooling_removes_a_speckle_cell_and_keeps_a_wide_patch() -> None:
    from mapping.layers.evidence import pool_terrain

    prob = np.full((12, 30, 30), 0.01, np.float32)
    prob[class_code("grass")] = 0.89
    prob[:, 5, 5] = 0.01
    prob[class_code("floor"), 5, 5] = 0.89  # one wrong cell
    prob[:, 15:, :] = 0.01
    prob[class_code("sand"), 15:, :] = 0.89  # a real 1.5 m band of sand
    ev = np.ones((30, 30), np.float32)
    out = pool_terrain(prob, ev, 0.1, 0.4).argmax(axis=0)
    assert out[5, 5] == class_code("grass")
    assert (out[20:, :] == class_code("sand")).all() and (out[:12, :] == class_code("grass")).all()
    assert np.allclose(pool_terrain(prob, ev, 0.1, 0.4).sum(axis=0), 1.0, atol=1e-5)
    assert pool_terrain(prob, ev, 0.1, 0.0) is prob


def _wall(y: float, x1: float = 0.0, x2: float = 4.0) -> MapLandmarks:
    return MapLandmarks(
        ids=[0],
        kind=[LandmarkKind.LINE],
        cls=[object_code("wall")],
        xy=[[x1, y]],
        xy2=[[x2, y]],
        radius=[0.0],
        covariance=np.zeros((1, 2, 2)),
        descriptor=np.zeros((1, 32), np.uint8),
        has_descriptor=[False],
    )


def test_clearance_to_a_wall_is_the_distance_to_its_measured_line() -> None:
    # the lidar's returns off a wall at y = 2.02 are occupied cells of row 20; the
    # clearance of the cells in front is the exact distance to the wall line, not the
    # centre-to-centre distance to the hit cells minus a margin
    grid = GridSpec(0.1, 0.0, 0.0, 40, 40)
    lo = np.full(grid.shape, -2.0, np.float32)
    lo[20, :] = 3.0
    occ = OccupancyGrid(grid, lo, np.ones(grid.shape, bool))
    cues = build_cues(occ, LayersConfig(), landmarks=_wall(2.02))
    _, Y = grid.cell_centres()
    d = cues.cue("distance_to_obstacle")
    assert np.allclose(d[7:19, 5:35], np.abs(Y[7:19, 5:35] - 2.02), atol=1e-5)
    # without the landmark: the conservative centre-to-centre figure
    d0 = build_cues(occ, LayersConfig()).cue("distance_to_obstacle")
    assert d0[16, 20] == pytest.approx(0.4 - LayersConfig().obstacle_distance_margin, abs=1e-5)


def test_a_wall_footprint_counts_as_observed_only_near_what_the_lidar_saw() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 40, 200)
    seen = np.zeros(grid.shape, bool)
    seen[:20, :30] = True  # the lidar saw the first 3 m in front of a 20 m wall
    occ = OccupancyGrid(grid, np.where(seen, -2.0, 0.0).astype(np.float32), seen)
    cues = build_cues(occ, LayersConfig(), landmarks=_wall(2.05, 0.0, 20.0))
    assert cues.observed[20, 10] and not cues.observed[20, 150]
    # the unseen part is still an obstacle
    assert (
        cues.cue("p_occupied")[20, 150] >= 0.95 and cues.cue("distance_to_obstacle")[20, 150] == 0
    )


def test_image_footprints_do_not_spread_behind_an_occupied_cell() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 20, 20)
    occupied = np.zeros(grid.shape, bool)
    occupied[10, :] = True  # a wall along row 10
    lik = np.full((1, 12), 0.01, np.float32)
    lik[0, class_code("floor")] = 1.0
    ic = ImageCues(
        np.array([[1.05, 0.95]]), lik, np.ones(1), np.array([[1.05, 0.0]]), np.array([0.3])
    )
    _, ev = fuse_image_cues(grid, [ic], occupied=occupied)
    assert ev[9, 10] > 0 and ev[7, 10] > 0
    assert ev[11:, :].sum() == 0 and ev[10, :].sum() == 0


def test_a_small_misread_patch_takes_the_class_around_it() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 40, 40)
    occ = OccupancyGrid(grid, np.full(grid.shape, -2.0, np.float32), np.ones(grid.shape, bool))
    X, Y = grid.cell_centres()
    xy = np.column_stack([X.ravel(), Y.ravel()])
    lik = np.full((xy.shape[0], 12), 0.01, np.float32)
    lik[:, class_code("grass")] = 1.0
    lik[: 20 * 40, class_code("grass")] = 0.01  # the south half is sand
    lik[: 20 * 40, class_code("sand")] = 1.0
    speck = (np.abs(X - 3.0) < 0.4) & (np.abs(Y - 3.0) < 0.4)  # 0.64 m^2 of water
    lik[speck.ravel()] = 0.01
    lik[speck.ravel(), class_code("water")] = 1.0
    cues = build_cues(occ, LayersConfig(), [ImageCues(xy, lik)])
    am = cues.terrain_probability.argmax(axis=0)
    assert (am[speck] == class_code("grass")).all()
    assert (am[:20] == class_code("sand")).all() and (
        am[20:][~speck[20:]] == class_code("grass")
    ).all()
    kept = build_cues(occ, LayersConfig(), [ImageCues(xy, lik)], terrain_min_region=0.0)
    assert (kept.terrain_probability.argmax(axis=0)[speck] == class_code("water")).mean() > 0.5


def test_a_near_patch_outweighs_a_far_one_covering_many_cells() -> None:
    grid = GridSpec(0.1, 0.0, 0.0, 20, 20)
    lik = np.full((2, 12), 0.01, np.float32)
    lik[0, class_code("grass")] = 1.0  # near: a 5 cm footprint
    lik[1, class_code("sand")] = 1.0  # far: a 30 cm footprint over the same cell
    xy = np.array([[1.05, 1.05], [1.05, 1.05]])
    ic = ImageCues(xy, lik, np.ones(2), radius=np.array([0.05, 0.3]))
    prob, _ = fuse_image_cues(grid, [ic])
    assert prob[:, 10, 10].argmax() == class_code("grass")
    flat, _ = fuse_image_cues(grid, [ic], footprint_weighting=False)
    assert flat[class_code("grass"), 10, 10] == pytest.approx(flat[class_code("sand"), 10, 10])


def _seen_strip_and_fill(stripe_m: float) -> CellCues:
    """A 12 x 3 m free ground, every cell observed by the lidar, of stripes ``stripe_m``
    wide (grass, sand, gravel in turn along x); a camera saw the bottom 1 m only."""
    grid = GridSpec(0.1, 0.0, 0.0, 30, 120)
    occ = OccupancyGrid(grid, np.full(grid.shape, -2.0, np.float32), np.ones(grid.shape, bool))
    X, Y = grid.cell_centres()
    sel = Y < 1.0
    xy = np.column_stack([X[sel], Y[sel]])
    stripe = np.floor(xy[:, 0] / stripe_m).astype(int) % 3
    codes = np.array([class_code("grass"), class_code("sand"), class_code("gravel")])
    lik = np.full((xy.shape[0], 12), 0.01, np.float32)
    lik[np.arange(xy.shape[0]), codes[stripe]] = 1.0
    cfg = LayersConfig(terrain_fill_distance=2.5, terrain_smoothing=0)
    return build_cues(occ, cfg, [ImageCues(xy, lik)], terrain_min_region=0)


def test_filled_terrain_keeps_the_neighbours_class_at_the_maps_own_continuity() -> None:
    p = _seen_strip_and_fill(1.0).terrain_probability
    top, conf = p.argmax(axis=0), p.max(axis=0)
    # the camera's strip is certain; every filled cell keeps the class of the strip below
    assert conf[:10].min() > 0.95
    assert np.array_equal(top[10:], np.repeat(top[9:10], 20, axis=0))
    # 1 m stripes of 3 classes: the classes the camera saw change within 1 m across the
    # stripes, so a cell 2 m from what it saw is a guess, at chance, and its confidence
    # says so
    column = conf[10:, 15]
    assert column[0] > 0.9 and column[-1] == pytest.approx(1 / 3, abs=0.01)
    assert np.all(np.diff(column) <= 1e-6)
    # one class everywhere: a filled cell is as certain as the seen ones
    one_class = _seen_strip_and_fill(100.0).terrain_probability
    assert one_class.max(axis=0)[10:].min() > 0.95
