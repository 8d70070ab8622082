"""Region polygons from layers."""

from __future__ import annotations

import numpy as np

from mapping.layers import regions_from_layers
from semslam.core.classes import class_code
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_YES, SemanticLayers


def _layers(terrain: np.ndarray, ground: np.ndarray) -> SemanticLayers:
    grid = GridSpec(0.1, 10.0, 20.0, *terrain.shape)
    z = np.zeros(terrain.shape, np.float32)
    return SemanticLayers(
        grid,
        z,
        np.ones(terrain.shape, bool),
        terrain,
        z,
        {"ground": ground},
        {"ground": z},
        np.zeros(terrain.shape, np.int16),
        ("terrain=t; ground=g",),
    )


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_regions_have_class_navigability_area_rule_and_holes() -> None:
    t = np.full((40, 60), class_code("grass"), np.uint8)
    g = np.full(t.shape, NAV_YES, np.int8)
    t[10:30, 20:40] = class_code("water")  # a pond inside the lawn
    g[10:30, 20:40] = NAV_NO
    regions = regions_from_layers(_layers(t, g), min_area=0.05)
    by = {r.terrain_name: r for r in regions}
    assert set(by) == {"grass", "water"}
    water, grass = by["water"], by["grass"]
    assert water.navigable == {"ground": NAV_NO} and grass.navigable == {"ground": NAV_YES}
    assert water.area == np.float64(400 * 0.01) and water.cells == 400
    assert grass.cells == 2400 - 400
    assert len(grass.holes) == 1 and len(water.holes) == 0
    assert _polygon_area(water.polygon) > 0 and _polygon_area(grass.holes[0]) < 0
    # polygon through boundary cell centres, in world coordinates
    assert np.isclose(water.polygon[:, 0].min(), 10.0 + 2.05)
    assert np.isclose(water.polygon[:, 1].max(), 20.0 + 2.95)
    assert water.rule == "terrain=t; ground=g"


def test_tiny_regions_merge_into_their_surroundings() -> None:
    t = np.full((30, 30), class_code("floor"), np.uint8)
    g = np.full(t.shape, NAV_YES, np.int8)
    t[5:7, 5:7] = class_code("sand")  # 0.04 m^2
    t[15:25, 15:25] = class_code("road")  # 1 m^2
    regions = regions_from_layers(_layers(t, g), min_area=0.5)
    assert sorted(r.terrain_name for r in regions) == ["floor", "road"]
    assert sum(r.cells for r in regions) == 900
    kept = regions_from_layers(_layers(t, g), min_area=0.0)
    assert sorted(r.terrain_name for r in kept) == ["floor", "road", "sand"]
