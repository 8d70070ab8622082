"""A navigability decision carries the terrain class's confidence only when it rests on
the class: a lidar return or a clear airspace does not become unsure because the
camera's class there is."""

from __future__ import annotations

import numpy as np

from perception.regions import classify, load_rules, parse_rules
from semslam.core.classes import class_code
from semslam.core.cues import CellCues
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_YES

SHAPE = (2, 3)


def _flat_terrain_cues(**scalars: float) -> CellCues:
    """Grass at probability 0.4 (the rest spread thinly), every cell observed."""
    grid = GridSpec(0.1, 0.0, 0.0, *SHAPE)
    prob = np.full((12, *SHAPE), 0.6 / 11, np.float32)
    prob[class_code("grass")] = 0.4
    base = {
        "p_occupied": np.full(SHAPE, 0.2, np.float32),
        "observed": np.ones(SHAPE, np.float32),
        "distance_to_obstacle": np.full(SHAPE, 5.0, np.float32),
        "terrain_evidence": np.ones(SHAPE, np.float32),
        "obstacle_height": np.zeros(SHAPE, np.float32),
    }
    base.update({k: np.full(SHAPE, v, np.float32) for k, v in scalars.items()})
    return CellCues(grid, prob, base)


def test_a_clear_airspace_keeps_its_confidence_whatever_the_class_confidence() -> None:
    c = classify(_flat_terrain_cues())
    assert (c.terrain == class_code("grass")).all()
    assert np.allclose(c.terrain_confidence, 0.4)
    assert (c.navigable["aerial"] == NAV_YES).all()
    assert np.allclose(c.navigable_confidence["aerial"], 1.0)
    # the ground robot's "yes" rests on grass being drivable: the class's confidence
    assert (c.navigable["ground"] == NAV_YES).all()
    assert np.allclose(c.navigable_confidence["ground"], 0.4)


def test_a_lidar_return_is_not_made_unsure_by_the_class() -> None:
    c = classify(_flat_terrain_cues(p_occupied=0.9))
    assert (c.navigable["ground"] == NAV_NO).all()
    assert np.allclose(c.navigable_confidence["ground"], 1.0)


def test_an_unseen_height_of_a_building_carries_the_class_confidence() -> None:
    cues = _flat_terrain_cues(obstacle_height=float("nan"))
    c = classify(cues)
    assert (c.navigable["aerial"] == NAV_NO).all()
    # overhead_of_unknown_height (0.5) decides after building_of_unknown_height, which
    # tests the class: whether the cell is a roof decided which of the two took it
    assert np.allclose(c.navigable_confidence["aerial"], 0.5 * 0.4)


def test_a_rule_after_a_class_rule_covered_by_a_class_free_one_does_not_depend() -> None:
    text = """
[[platform]]
name = "aerial"
kind = "aerial"
altitude_min = 10.0
no_fly_classes = ["water"]

[[rule]]
name = "wet_and_tall"
when = ["class in [water]", "obstacle_height > 5"]
navigable = "no"

[[rule]]
name = "tall"
when = ["obstacle_height > 5"]
navigable = "no"

[[rule]]
name = "no_fly"
when = ["class in platform.no_fly_classes"]
navigable = "no"

[[rule]]
name = "clear"
navigable = "yes"
"""
    rs = parse_rules(text, "<test>")
    # "tall" takes every cell "wet_and_tall" could; "no_fly" tests the class again
    assert rs.terrain_dependent("aerial") == (True, True, True, True)
    no_water = parse_rules(text.replace('no_fly_classes = ["water"]', ""), "<test>")
    assert no_water.terrain_dependent("aerial") == (True, True, False, False)
    assert load_rules().terrain_dependent("aerial")[-1] is False
