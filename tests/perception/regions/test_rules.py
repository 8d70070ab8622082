"""Rule engine: default rules reproduce the truth, ordering, explanations, bad files."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.layers import assemble_layers, cues_from_truth
from perception.regions import (
    GROUND,
    PlatformProfile,
    RulesError,
    classify,
    load_rules,
    parse_rules,
)
from semslam.core.classes import class_code
from semslam.core.cues import CellCues
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES
from tests.mapping.layers import toyworld as tw

PLATFORMS = """
[[platform]]
name = "ground"
kind = "ground"
radius = 0.3
allowed_classes = ["floor", "grass"]

[[platform]]
name = "aerial"
kind = "aerial"
altitude_min = 10.0
"""


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_default_rules_reproduce_truth_navigability_exactly_on_truth_cues(seed: int) -> None:
    w = tw.make_world(seed)
    cues = cues_from_truth(w.grid, w.terrain, w.distance, w.height)
    c = classify(cues)
    assert np.array_equal(c.navigable["ground"] == NAV_YES, w.nav_ground == 1)
    assert np.array_equal(c.navigable["aerial"] == NAV_YES, w.nav_aerial == 1)
    assert not np.any(c.navigable["ground"] == NAV_UNKNOWN)
    assert np.array_equal(c.terrain, w.terrain)
    assert (c.rule >= 0).all()


def _cues(shape: tuple[int, int] = (4, 5), **scalars: np.ndarray) -> CellCues:
    grid = GridSpec(0.1, 0.0, 0.0, *shape)
    prob = np.zeros((12, *shape), np.float32)
    prob[class_code("grass")] = 1.0
    base = {
        "p_occupied": np.zeros(shape, np.float32),
        "observed": np.ones(shape, np.float32),
        "distance_to_obstacle": np.full(shape, 5.0, np.float32),
        "terrain_evidence": np.ones(shape, np.float32),
    }
    base.update({k: np.asarray(v, np.float32) for k, v in scalars.items()})
    return CellCues(grid, prob, base)


def test_the_first_matching_rule_decides_and_each_cell_names_it() -> None:
    text = (
        PLATFORMS
        + """
[[rule]]
name = "near"
when = ["distance_to_obstacle <= platform.radius"]
navigable = { ground = "no" }

[[rule]]
name = "terrain"
terrain = "argmax"

[[rule]]
name = "fine"
navigable = "yes"
"""
    )
    rs = parse_rules(text)
    d = np.full((4, 5), 5.0)
    d[1, 2] = 0.2
    c = classify(_cues(distance_to_obstacle=d), rs)
    assert c.navigable["ground"][1, 2] == NAV_NO
    assert (c.navigable["ground"] == NAV_YES).sum() == 19
    assert (c.navigable["aerial"] == NAV_YES).all()
    assert c.rules[c.decided_by["ground"][1, 2]] == "near"
    assert c.rules[c.decided_by["ground"][0, 0]] == "fine"
    assert c.rule_names[c.rule[1, 2]] == "terrain=terrain; aerial=fine; ground=near"
    layers = assemble_layers(_cues(distance_to_obstacle=d), c)
    assert layers.rule_names[layers.rule[0, 0]] == "terrain=terrain; aerial=fine; ground=fine"


def test_a_wider_platform_profile_replaces_the_default_one() -> None:
    d = np.linspace(0.0, 1.0, 20).reshape(4, 5)
    cues = _cues(distance_to_obstacle=d)
    narrow = classify(cues)
    wide = classify(
        cues,
        platforms=[
            PlatformProfile("ground", "ground", 0.6, allowed_classes=GROUND.allowed_classes)
        ],
    )
    assert (narrow.navigable["ground"] == NAV_YES).sum() == (d > 0.3).sum()
    assert (wide.navigable["ground"] == NAV_YES).sum() == (d > 0.6).sum()


def test_unknown_cue_values_fail_comparisons_and_match_is_unknown() -> None:
    h = np.full((4, 5), np.nan)
    h[0, :] = 20.0
    h[1, :] = 0.0
    cues = _cues(obstacle_height=h)
    prob = cues.terrain_probability.copy()
    prob[:] = 0
    prob[class_code("building")] = 1.0
    cues = CellCues(cues.grid, prob, dict(cues.scalars))
    c = classify(cues)
    rules = c.rules
    aerial = c.navigable["aerial"]
    assert (aerial[0] == NAV_NO).all() and {rules[i] for i in c.decided_by["aerial"][0]} == {
        "tall_obstacle"
    }
    assert (aerial[1] == NAV_YES).all()
    assert (aerial[2:] == NAV_NO).all()
    assert {rules[i] for i in c.decided_by["aerial"][2:].ravel()} == {"building_of_unknown_height"}


def test_region_size_and_nav_conditions_follow_their_dependencies() -> None:
    text = (
        PLATFORMS
        + """
[[rule]]
name = "aerial_follows_ground"
when = ["nav.ground == no"]
navigable = { aerial = "no" }

[[rule]]
name = "aerial_else"
navigable = { aerial = "yes" }

[[rule]]
name = "small_patch"
when = ["region_size < 0.05", "class in [floor]"]
navigable = { ground = "no" }

[[rule]]
name = "ground_else"
navigable = { ground = "yes" }

[[rule]]
name = "terrain"
terrain = "argmax"
"""
    )
    rs = parse_rules(text)
    assert rs.order.index("terrain") < rs.order.index("ground") < rs.order.index("aerial")
    cues = _cues((6, 6))
    prob = cues.terrain_probability.copy()
    prob[:] = 0
    prob[class_code("grass")] = 1
    prob[:, 0:2, 0:2] = 0
    prob[class_code("floor"), 0:2, 0:2] = 1  # 4 cells = 0.04 m^2: small
    prob[class_code("floor"), 4:6, 2:6] = 1  # 8 cells = 0.08 m^2: not small
    prob[class_code("grass"), 4:6, 2:6] = 0
    c = classify(CellCues(cues.grid, prob, dict(cues.scalars)), rs)
    g, a = c.navigable["ground"], c.navigable["aerial"]
    assert (g[0:2, 0:2] == NAV_NO).all() and (g == NAV_NO).sum() == 4
    assert np.array_equal(a == NAV_NO, g == NAV_NO)


def _bad(body: str) -> str:
    with pytest.raises(RulesError) as exc:
        parse_rules(PLATFORMS + body, "bad.toml")
    assert exc.value.exit_status == 1
    return str(exc.value)


def test_an_unknown_cue_is_an_error_naming_the_rule_and_line() -> None:
    msg = _bad('\n[[rule]]\nname = "r1"\nwhen = ["wetness > 0.5"]\nnavigable = "no"\n')
    assert "bad.toml:15" in msg and "'r1'" in msg and "wetness" in msg


def test_an_unknown_class_is_an_error_naming_the_rule_and_line() -> None:
    msg = _bad('\n[[rule]]\nname = "r2"\nwhen = ["class in [lava]"]\nnavigable = "no"\n')
    assert "bad.toml:15" in msg and "'r2'" in msg and "lava" in msg
    msg = _bad('\n[[rule]]\nname = "r3"\nterrain = "lava"\n')
    assert "bad.toml:15" in msg and "'r3'" in msg


def test_an_unknown_platform_is_an_error_naming_the_rule_and_line() -> None:
    msg = _bad('\n[[rule]]\nname = "r4"\nnavigable = { boat = "yes" }\n')
    assert "bad.toml:15" in msg and "'r4'" in msg and "boat" in msg
    msg = _bad(
        '\n[[rule]]\nname = "r5"\nwhen = ["nav.boat == yes"]\nnavigable = { ground = "yes" }\n'
    )
    assert "bad.toml:15" in msg and "boat" in msg


def test_a_cycle_between_outputs_is_an_error_naming_the_rule() -> None:
    msg = _bad(
        '\n[[rule]]\nname = "g"\nwhen = ["nav.aerial == yes"]\nnavigable = { ground = "yes" }\n'
        '\n[[rule]]\nname = "a"\nwhen = ["nav.ground == yes"]\nnavigable = { aerial = "yes" }\n'
    )
    assert "cycle" in msg and ("'a'" in msg or "'g'" in msg) and "bad.toml:" in msg
    msg = _bad('\n[[rule]]\nname = "self"\nwhen = ["class in [grass]"]\nterrain = "grass"\n')
    assert "cycle" in msg and "'self'" in msg and "bad.toml:13" in msg


def test_contradictions_are_errors_naming_the_rule_and_line() -> None:
    msg = _bad(
        '\n[[rule]]\nname = "never"\nwhen = ["p_occupied > 0.7",\n  "p_occupied < 0.3"]\nnavigable = "no"\n'
    )
    assert "contradiction" in msg and "'never'" in msg and "bad.toml:16" in msg
    msg = _bad(
        '\n[[rule]]\nname = "x"\nwhen = ["p_water > 0.5"]\nnavigable = { ground = "no" }\n'
        '\n[[rule]]\nname = "y"\nwhen = ["p_water  > 0.5"]\nnavigable = { ground = "yes" }\n'
    )
    assert "contradiction" in msg and "'y'" in msg and "'x'" in msg and "bad.toml:18" in msg
    msg = _bad(
        '\n[[rule]]\nname = "z"\nwhen = ["class in [water]", "class not in [water, sand]"]\nnavigable = "no"\n'
    )
    assert "contradiction" in msg and "'z'" in msg


def test_malformed_rules_files_are_errors() -> None:
    assert "not a number" in _bad(
        '\n[[rule]]\nname = "p"\nwhen = ["p_water >> 1"]\nnavigable = "no"\n'
    )
    assert "cannot parse" in _bad(
        '\n[[rule]]\nname = "p"\nwhen = ["p_water ~ 1"]\nnavigable = "no"\n'
    )
    assert "neither" in _bad('\n[[rule]]\nname = "q"\n')
    assert "duplicate" in _bad(
        '\n[[rule]]\nname = "d"\nterrain = "argmax"\n\n[[rule]]\nname = "d"\nterrain = "grass"\n'
    )
    assert "unknown key" in _bad('\n[[rule]]\nname = "k"\nterain = "grass"\n')
    assert "platform" in _bad(
        '\n[[rule]]\nname = "pr"\nwhen = ["distance_to_obstacle < platform.radius"]\nterrain = "grass"\n'
    )
    with pytest.raises(RulesError, match="invalid TOML"):
        parse_rules("[[rule]\n", "x.toml")
    with pytest.raises(RulesError, match="cannot read"):
        load_rules("/nonexistent/rules.toml")


def test_the_default_rules_load_and_name_every_platform() -> None:
    rs = load_rules()
    assert set(rs.platforms) == {"ground", "aerial"}
    assert rs.platforms["ground"].radius == 0.3
    assert rs.platforms["aerial"].altitude_min == 10.0
    assert rs.order[0] == "terrain"


def test_lidar_free_space_without_image_is_navigable_at_half_confidence() -> None:
    # a lidar-only map: free cells, no image evidence; a row near an obstacle, one
    # occupied, one with a known step too high, and the camera-seen rest
    ev = np.zeros((4, 5))
    ev[3] = 1.0
    d = np.full((4, 5), 5.0)
    d[0] = 0.1
    step = np.full((4, 5), np.nan)
    step[1] = 0.3
    occ = np.zeros((4, 5))
    occ[2, 0] = 0.9
    c = classify(_cues(terrain_evidence=ev, distance_to_obstacle=d, step=step, p_occupied=occ))
    g, conf = c.navigable["ground"], c.navigable_confidence["ground"]
    name = np.array(c.rules)[c.decided_by["ground"]]
    assert (g[0] == NAV_NO).all() and set(name[0]) == {"too_close_to_obstacle"}
    assert (g[1] == NAV_NO).all() and set(name[1]) == {"step_too_high"}
    assert g[2, 0] == NAV_NO and name[2, 0] == "lidar_occupied"
    assert (g[2, 1:] == NAV_YES).all() and set(name[2, 1:]) == {"lidar_free_terrain_unseen"}
    assert np.allclose(conf[2, 1:], 0.5)
    # seen by the camera (grass): decided by the terrain, at full confidence
    assert (g[3] == NAV_YES).all() and set(name[3]) == {"ground_clear"}
    assert (conf[3] > 0.9).all()
    # the terrain class of unseen free cells stays unknown
    assert (c.terrain[2, 1:] == 0).all()


def test_camera_seen_cells_the_lidar_never_touched_are_navigable_at_half_confidence() -> None:
    ev = np.ones((4, 5))
    occ = np.zeros((4, 5))
    occ[1:] = 0.5  # P(occupied) of a cell no ray touched
    c = classify(
        _cues(terrain_evidence=ev, distance_to_obstacle=np.full((4, 5), 5.0), p_occupied=occ)
    )
    g, conf = c.navigable["ground"], c.navigable_confidence["ground"]
    name = np.array(c.rules)[c.decided_by["ground"]]
    assert (g == NAV_YES).all()
    assert set(name[0]) == {"ground_clear"} and (conf[0] > 0.9).all()
    assert set(name[1:].ravel()) == {"camera_only_geometry_unseen"} and (conf[1:] <= 0.5).all()
