"""Enclosure of a place by the map's obstacles, and the pillar-or-tree rule built on it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mapping.layers.enclosure import enclosed, enclosed_fraction
from semslam.core.classes import CLASS_BY_NAME, OBJECT_CLASSES
from semslam.core.grid import GridSpec
from semslam.core.observations import LandmarkKind
from semslam.mapbuild import empty_layers, object_classes

RES = 0.1


def _grid(size: float = 40.0) -> GridSpec:
    n = int(size / RES)
    return GridSpec(RES, -size / 2, -size / 2, n, n)


def _room(grid: GridSpec, half: float, doors: int = 0) -> np.ndarray:
    """Walls of a square room of half-width ``half`` around the origin, one or two cells thick,
    with ``doors`` 1.5 m gaps in the south wall."""
    x, y = grid.cell_centres()
    on_x = np.abs(np.abs(x) - half) <= 0.51 * RES
    on_y = np.abs(np.abs(y) - half) <= 0.51 * RES
    walls = (on_x & (np.abs(y) <= half)) | (on_y & (np.abs(x) <= half))
    for k in range(doors):
        cx = -half + (k + 1) * 2 * half / (doors + 1)
        walls &= ~((y < 0) & on_y & (np.abs(x - cx) < 0.75))
    return walls


def _discs(grid: GridSpec, centres: np.ndarray, r: float) -> np.ndarray:
    x, y = grid.cell_centres()
    out = np.zeros(grid.shape, bool)
    for cx, cy in centres:
        out |= np.hypot(x - cx, y - cy) <= r
    return out


@pytest.mark.parametrize("half", [2.0, 4.0, 6.0])
def test_a_point_inside_a_closed_room_is_enclosed_in_every_direction(half: float) -> None:
    g = _grid()
    rng = np.random.default_rng(int(half))
    pts = rng.uniform(-0.3 * half, 0.3 * half, (5, 2))  # every wall within the reach
    f = enclosed_fraction(g, _room(g, half), pts)
    np.testing.assert_allclose(f, 1.0)


def test_a_room_with_doors_is_still_enclosed_and_a_room_beyond_reach_is_not() -> None:
    g = _grid(60.0)
    assert enclosed(g, _room(g, 8.0, doors=2), [[0.0, 0.0]]).all()
    # walls 20 m away: beyond the reach in every direction
    assert enclosed_fraction(g, _room(g, 20.0), [[0.0, 0.0]])[0] == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_a_tree_among_trees_in_the_open_is_not_enclosed(seed: int) -> None:
    g = _grid()
    rng = np.random.default_rng(seed)
    trees = rng.uniform(-15, 15, (30, 2))  # a dense park: 30 trunks on 900 m^2
    trees[0] = 0.0
    f = enclosed_fraction(g, _discs(g, trees, 0.3), trees[:1], skip=0.3)
    assert f[0] < 0.5


def test_the_objects_own_cells_do_not_count() -> None:
    g = _grid()
    trunk = _discs(g, np.array([[0.0, 0.0]]), 0.5)
    assert enclosed_fraction(g, trunk, [[0.0, 0.0]], skip=0.5)[0] == 0.0
    assert enclosed_fraction(g, trunk, [[0.0, 0.0]], skip=0.0)[0] == 1.0


def test_rays_leaving_the_grid_meet_nothing_and_bad_shapes_are_refused() -> None:
    g = _grid(10.0)
    occ = np.zeros(g.shape, bool)
    occ[0, 0] = True
    assert enclosed_fraction(g, occ, [[100.0, 100.0]])[0] == 0.0
    assert enclosed_fraction(g, occ, np.zeros((0, 2))).shape == (0,)
    with pytest.raises(ValueError, match="occupied"):
        enclosed_fraction(g, occ[:-1], [[0.0, 0.0]])


def test_cylinders_in_a_hall_are_pillars_in_the_open_trees_and_the_terrain_decides_first() -> None:
    g = _grid()
    xy = np.array([[0.0, 0.0], [1.0, 2.0]])
    kind = np.full(2, int(LandmarkKind.CYLINDER), np.int8)
    radius = np.array([0.25, 0.25])
    hall = _room(g, 7.0, doors=1) | _discs(g, xy, 0.25)
    open_park = _discs(g, xy, 0.25)
    names = lambda codes: [OBJECT_CLASSES[c] for c in codes]  # noqa: E731
    assert names(object_classes(kind, xy, radius, None, (g, hall))) == ["pillar", "pillar"]
    assert names(object_classes(kind, xy, radius, None, (g, open_park))) == ["tree", "tree"]
    assert names(object_classes(kind, xy, radius, None, None)) == ["tree", "tree"]
    # thin cylinders are posts wherever they stand
    thin = np.array([0.05, 0.05])
    assert names(object_classes(kind, xy, thin, None, (g, hall))) == ["post", "post"]
    # where a camera saw the terrain it decides: grass under the trunk -> a tree even in
    # an enclosed place (a courtyard), floor -> a pillar even in the open
    base = empty_layers(g)
    observed = np.ones(g.shape, bool)
    for terrain, occ, want in (("grass", hall, "tree"), ("floor", open_park, "pillar")):
        terr = np.full(g.shape, CLASS_BY_NAME[terrain].code, base.terrain.dtype)
        layers = replace(base, terrain=terr, observed=observed, occupancy=np.where(occ, 0.9, 0.1))
        assert names(object_classes(kind, xy, radius, layers)) == [want, want]
