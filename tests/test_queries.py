"""Labelled queries (semslam.queries.MapQuery) on a synthetic park and small hand-made maps."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from semslam.core.classes import OBJECT_CLASSES, class_code
from semslam.core.errors import SemslamError, ShapeError
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES, LabelledMap, SemanticLayers
from semslam.core.observations import LandmarkKind
from semslam.queries import MapQuery, QueryError, synthetic_park


@pytest.fixture(scope="module")
def park() -> LabelledMap:
    return synthetic_park(resolution=0.25, seed=3)[0]


@pytest.fixture(scope="module")
def q(park: LabelledMap) -> MapQuery:
    return MapQuery(park)


def grid_map(
    nav: np.ndarray, resolution: float = 1.0, terrain: np.ndarray | None = None
) -> LabelledMap:
    """A map whose ground navigability is ``nav`` (row 0 = minimum y)."""
    grid = GridSpec(resolution, 0.0, 0.0, nav.shape[0], nav.shape[1])
    if terrain is None:
        terrain = np.where(nav == NAV_YES, class_code("grass"), class_code("water")).astype(
            np.uint8
        )
    conf = np.full(nav.shape, 0.8, np.float32)
    layers = SemanticLayers(
        grid,
        np.where(nav == NAV_YES, 0.05, 0.95).astype(np.float32),
        np.ones(nav.shape, bool),
        terrain,
        conf,
        {"ground": nav.astype(np.int8)},
        {"ground": conf},
        np.zeros(nav.shape, np.int16),
        ("rule0",),
    )
    return LabelledMap(layers)


# --- point queries --------------------------------------------------------------------------


def test_label_at_matches_a_per_cell_lookup_for_random_points(
    q: MapQuery, park: LabelledMap
) -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform([-5, -5], [65, 45], size=(5000, 2))
    ans = q.label_at(xy)
    cells = park.grid.world_to_cell(xy)
    inside = park.grid.contains(cells)
    expected = np.zeros(len(xy), np.uint8)
    expected[inside] = park.layers.terrain[cells[inside, 0], cells[inside, 1]]
    assert np.array_equal(ans.inside, inside)
    assert np.array_equal(ans.code, expected)
    assert np.all(ans.confidence[~inside] == 0)
    assert (~inside).any() and inside.any()


def test_label_at_names_known_places_and_unknown_outside_or_nan(q: MapQuery) -> None:
    pts = [[10.0, 5.0], [39.0, 24.0], [13.5, 25.0], [1e9, 3.0], [math.nan, 2.0], [2.0, math.inf]]
    assert q.label_at(pts).names.tolist() == [
        "pavement",
        "water",
        "building",
        "unknown",
        "unknown",
        "unknown",
    ]


def test_label_at_accepts_a_single_point_and_rejects_bad_shapes(q: MapQuery) -> None:
    assert q.label_at((10.0, 5.0)).names.tolist() == ["pavement"]
    with pytest.raises(ShapeError, match=r"expected shape \(2,\) or \(N, 2\)"):
        q.label_at(np.zeros((3, 3)))


def test_is_navigable_answers_state_and_confidence_per_platform(q: MapQuery) -> None:
    pts = [[10.0, 5.0], [39.0, 24.0], [59.0, 39.0], [-1.0, 0.0], [math.nan, math.nan]]
    ground = q.is_navigable(pts, "ground")
    assert ground.names.tolist() == ["yes", "no", "unknown", "unknown", "unknown"]
    assert ground.navigable.tolist() == [True, False, False, False, False]
    assert ground.confidence[0] > 0.5 and ground.confidence[1] > 0.5
    assert np.all(ground.confidence[2:] == 0)
    aerial = q.is_navigable(pts, "aerial")
    assert aerial.names.tolist()[:2] == ["yes", "yes"]  # aerial robots fly over the pond


def test_is_navigable_rejects_an_unknown_platform_naming_the_known_ones(q: MapQuery) -> None:
    with pytest.raises(QueryError, match=r"unknown platform 'boat'.*aerial, ground"):
        q.is_navigable([[0.0, 0.0]], "boat")


def test_rule_at_names_the_deciding_rule(q: MapQuery, park: LabelledMap) -> None:
    tree = park.landmarks.xy[park.landmarks.cls == OBJECT_CLASSES.index("tree")][0]
    names = q.rule_at([[39.0, 24.0], [10.0, 5.0], tree, [59.0, 39.0], [-3.0, -3.0]]).names
    assert names.tolist() == ["water", "traversable terrain", "occupied", "none", "unknown"]


def test_one_million_points_are_answered_in_one_call(q: MapQuery) -> None:
    xy = np.random.default_rng(1).uniform(-10, 70, size=(1_000_000, 2))
    a = q.is_navigable(xy)
    assert a.state.shape == (1_000_000,)
    assert set(np.unique(a.state).tolist()) == {NAV_UNKNOWN, NAV_NO, NAV_YES}


def test_describe_is_json_ready_and_answers_unknown_outside(q: MapQuery) -> None:
    d = q.describe((39.0, 24.0))
    assert d["label"] == "water" and d["navigable"]["ground"]["navigable"] == "no"
    out = q.describe((500.0, 500.0), platform="ground")
    assert out["inside"] is False and out["label"] == "unknown"
    assert out["navigable"] == {"ground": {"navigable": "unknown", "confidence": 0.0}}
    assert out["region"] == -1


# --- landmarks ------------------------------------------------------------------------------


def test_landmarks_within_radius_match_brute_force(q: MapQuery, park: LabelledMap) -> None:
    lm = park.landmarks
    rng = np.random.default_rng(2)
    for centre in rng.uniform([0, 0], [60, 40], size=(30, 2)):
        got = q.landmarks(cls="tree", near=centre, radius=5.0)
        d = np.hypot(*(lm.xy - centre).T)
        want = np.flatnonzero((lm.cls == OBJECT_CLASSES.index("tree")) & (d <= 5.0))
        assert sorted(got.index.tolist()) == sorted(want.tolist())
        assert np.all(np.diff(got.distance) >= 0)
        assert np.allclose(got.distance, d[got.index])


def test_landmarks_filter_by_kind_and_without_a_point(q: MapQuery, park: LabelledMap) -> None:
    spikes = q.landmarks(kind="spike")
    assert len(spikes) == int(np.sum(park.landmarks.kind == LandmarkKind.SPIKE)) > 0
    assert set(spikes.kind_names) == {"spike"}
    assert np.all(np.isnan(spikes.distance))
    assert len(q.landmarks()) == len(park.landmarks)


def test_walls_are_found_by_distance_to_the_segment(q: MapQuery, park: LabelledMap) -> None:
    lm = park.landmarks
    wall = int(np.flatnonzero(lm.kind == LandmarkKind.LINE)[0])
    mid = 0.5 * (lm.xy[wall] + lm.xy2[wall])
    seg = lm.xy2[wall] - lm.xy[wall]
    normal = np.array([-seg[1], seg[0]]) / np.hypot(*seg)
    probe = mid + 0.5 * normal  # 0.5 m from the wall, metres from both its ends
    got = q.landmarks(kind="line", near=probe, radius=1.0)
    assert wall in got.index.tolist()
    assert got.distance[got.index.tolist().index(wall)] == pytest.approx(0.5, abs=1e-9)
    assert got.records()[0]["kind"] == "line" and "x2" in got.records()[0]


def test_landmarks_reject_radius_without_a_point_and_unknown_classes(q: MapQuery) -> None:
    with pytest.raises(QueryError, match="radius needs a point"):
        q.landmarks(radius=3.0)
    with pytest.raises(QueryError, match="unknown landmark class 'oak'"):
        q.landmarks(cls="oak")
    with pytest.raises(QueryError, match="unknown landmark kind 'blob'"):
        q.landmarks(kind="blob")
    assert len(q.landmarks(near=(math.nan, 0.0), radius=5.0)) == 0


def test_nearest_landmark_matches_brute_force_and_skips_nan(q: MapQuery, park: LabelledMap) -> None:
    lm = park.landmarks
    pts = np.random.default_rng(4).uniform([0, 0], [60, 40], size=(200, 2))
    pts[7] = np.nan
    got = q.nearest_landmark(pts, cls="tree")
    trees = np.flatnonzero(lm.cls == OBJECT_CLASSES.index("tree"))
    d = np.hypot(*(pts[:, None, :] - lm.xy[trees][None]).transpose(2, 0, 1))
    ok = np.arange(200) != 7
    assert np.array_equal(got.index[ok], trees[np.argmin(d[ok], axis=1)])
    assert np.allclose(got.distance[ok], d[ok].min(axis=1))
    assert got.index[7] == -1 and got.ids[7] == -1 and math.isinf(got.distance[7])


def test_nearest_landmark_of_any_kind_includes_walls(q: MapQuery, park: LabelledMap) -> None:
    lm = park.landmarks
    wall = int(np.flatnonzero(lm.kind == LandmarkKind.LINE)[0])
    mid = 0.5 * (lm.xy[wall] + lm.xy2[wall])
    got = q.nearest_landmark(mid[None])
    assert got.index[0] == wall and got.distance[0] < 1e-9


# --- regions and areas ----------------------------------------------------------------------


def test_the_pond_is_one_region_whose_area_matches_area(q: MapQuery) -> None:
    ponds = q.regions(cls="water")
    assert len(ponds) == 1
    assert ponds[0].area == pytest.approx(q.area("water"))
    assert ponds[0].area == pytest.approx(math.pi * 7.2 * 6.0, rel=0.05)
    assert ponds[0].navigable == {"aerial": NAV_YES, "ground": NAV_NO}
    cx, cy = ponds[0].centroid
    assert cx == pytest.approx(39.0, abs=0.2) and cy == pytest.approx(24.0, abs=0.2)
    assert q.region_at([[39.0, 24.0]])[0] == ponds[0].id


def test_regions_partition_the_map_and_filter_by_navigability(
    q: MapQuery, park: LabelledMap
) -> None:
    every = q.regions()
    assert sum(r.cells for r in every) == park.grid.rows * park.grid.cols
    nav = q.regions(navigable_for="ground")
    assert nav and all(r.navigable["ground"] == NAV_YES for r in nav)
    assert "water" not in {r.name for r in nav}
    assert [r.cells for r in every] == sorted((r.cells for r in every), reverse=True)
    assert q.regions(cls="grass", min_area=1e9) == []


def test_regions_split_equal_classes_that_do_not_touch() -> None:
    nav = np.full((5, 9), NAV_YES, np.int8)
    nav[:, 4] = NAV_NO
    regions = MapQuery(grid_map(nav, 0.5)).regions(cls="grass")
    assert [r.cells for r in regions] == [20, 20]
    assert [r.area for r in regions] == [5.0, 5.0]


def test_area_counts_cells_and_rejects_unknown_classes(q: MapQuery, park: LabelledMap) -> None:
    n = int(np.sum(park.layers.terrain == class_code("pavement")))
    assert q.area("pavement") == pytest.approx(n * 0.25**2)
    assert q.area(class_code("pavement")) == q.area("pavement")
    with pytest.raises(QueryError, match="unknown terrain class 'lava'"):
        q.area("lava")


# --- paths ----------------------------------------------------------------------------------


def _on_navigable_cells(q: MapQuery, pts: np.ndarray, step: float = 0.05) -> bool:
    samples = []
    for a, b in itertools.pairwise(pts):
        n = max(2, int(np.hypot(*(b - a)) / step))
        samples.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    return bool(np.all(q.is_navigable(np.vstack(samples)).navigable))


def test_path_crosses_the_park_on_navigable_cells(q: MapQuery) -> None:
    start, goal = np.array([4.0, 5.0]), np.array([50.0, 34.0])
    r = q.path(start, goal)
    assert r.found, r.reason
    assert np.array_equal(r.points[0], start) and np.array_equal(r.points[-1], goal)
    assert r.length >= np.hypot(*(goal - start))
    assert r.length == pytest.approx(float(np.sum(np.hypot(*np.diff(r.points, axis=0).T))))
    assert _on_navigable_cells(q, r.points)
    assert r.cost >= r.length - 1e-9
    assert r.min_clearance > 0


def test_path_goes_around_the_pond(q: MapQuery) -> None:
    r = q.path((20.0, 24.0), (58.0, 24.0))
    assert r.found
    assert r.length > 38.0 + 2.0  # the pond (radius ~7 m) lies across the straight line
    assert _on_navigable_cells(q, r.points)


def test_astar_and_the_dijkstra_fallback_find_equal_cost_paths(park: LabelledMap) -> None:
    start, goal = (4.0, 5.0), (52.0, 30.0)
    a = MapQuery(park).path(start, goal)
    d = MapQuery(park, astar_budget=0).path(start, goal)
    assert a.method == "astar" and d.method == "dijkstra"
    assert a.cost == pytest.approx(d.cost, rel=1e-9)


def test_clearance_cost_keeps_the_path_away_from_obstacles() -> None:
    nav = np.full((21, 41), NAV_YES, np.int8)
    nav[9:12, 20] = NAV_NO  # a post in the middle of an open field
    m = grid_map(nav, 0.5)
    hug = MapQuery(m, clearance_weight=0.0).path((1.0, 5.25), (19.0, 5.25), smooth=False)
    wide = MapQuery(m, clearance=2.0, clearance_weight=5.0).path(
        (1.0, 5.25), (19.0, 5.25), smooth=False
    )
    assert hug.found and wide.found
    assert wide.min_clearance > hug.min_clearance
    assert wide.length > hug.length
    assert (
        wide.cost
        < MapQuery(m, clearance=2.0, clearance_weight=5.0).path((1.0, 5.25), (19.0, 5.25)).cost
        + 1e-9
    )  # smoothing leaves the grid cost as it was


@pytest.mark.parametrize(
    ("start", "goal", "reason"),
    [
        ((-5.0, 5.0), (10.0, 5.0), r"start \(-5, 5\) is outside the map"),
        (
            (10.0, 5.0),
            (39.0, 24.0),
            r"goal \(39, 24\) is not navigable for ground \(water, rule water\)",
        ),
        ((10.0, 5.0), (59.0, 39.0), "of unknown navigability"),
        ((math.nan, 5.0), (10.0, 5.0), "start is not a finite point"),
    ],
)
def test_path_explains_why_there_is_no_path(
    q: MapQuery, start: tuple[float, float], goal: tuple[float, float], reason: str
) -> None:
    r = q.path(start, goal)
    assert not r.found
    assert r.points.shape == (0, 2) and math.isnan(r.length)
    assert re.search(reason, r.reason), r.reason
    assert r.as_dict()["length_m"] is None


def test_path_between_disconnected_areas_is_not_found_without_searching() -> None:
    nav = np.full((10, 30), NAV_YES, np.int8)
    nav[:, 15] = NAV_NO
    r = MapQuery(grid_map(nav)).path((2.5, 5.5), (25.5, 5.5))
    assert not r.found and "different navigable areas" in r.reason and r.expanded == 0


def test_path_does_not_cut_corners_between_diagonal_obstacles() -> None:
    nav = np.full((4, 4), NAV_YES, np.int8)
    nav[1, 2] = NAV_NO
    nav[2, 1] = NAV_NO
    nav[0, 3] = nav[3, 0] = NAV_NO
    nav[0, 0] = nav[3, 3] = NAV_NO
    # (1,1) and (2,2) touch only diagonally between two blocked cells: no connection
    r = MapQuery(grid_map(nav)).path((1.5, 1.5), (2.5, 2.5))
    assert not r.found and "different navigable areas" in r.reason


def test_path_within_one_cell_is_the_straight_segment(q: MapQuery) -> None:
    r = q.path((10.01, 5.01), (10.02, 5.03))
    assert r.found and r.points.shape == (2, 2)
    assert r.length == pytest.approx(math.hypot(0.01, 0.02))


def test_query_errors_are_semslam_errors() -> None:
    assert issubclass(QueryError, SemslamError)
    with pytest.raises(QueryError):
        MapQuery(grid_map(np.ones((2, 2), np.int8)), clearance=0.0)


def test_a_map_without_landmarks_answers_empty_selections() -> None:
    q = MapQuery(grid_map(np.ones((4, 4), np.int8)))
    assert len(q.landmarks()) == 0
    assert len(q.landmarks(near=(1.0, 1.0), radius=10.0)) == 0
    n = q.nearest_landmark([[1.0, 1.0], [2.0, 2.0]])
    assert n.index.tolist() == [-1, -1] and np.all(np.isinf(n.distance))
    assert n.found.tolist() == [False, False]


def test_smoothing_shortens_the_path_without_leaving_navigable_cells(q: MapQuery) -> None:
    for start, goal in [((4.0, 5.0), (50.0, 34.0)), ((20.0, 24.0), (58.0, 24.0))]:
        raw = q.path(start, goal, smooth=False)
        smooth = q.path(start, goal)
        assert smooth.found and raw.found
        assert smooth.length <= raw.length + 1e-9
        assert len(smooth.points) <= len(raw.points)
        assert smooth.cost == raw.cost
        assert _on_navigable_cells(q, smooth.points)
        assert smooth.min_clearance >= min(raw.min_clearance, 1.5 * 0.25) - 1e-9
        assert np.array_equal(smooth.points[[0, -1]], raw.points[[0, -1]])


def test_smoothing_turns_a_diagonal_staircase_into_one_segment() -> None:
    nav = np.full((40, 40), NAV_YES, np.int8)
    r = MapQuery(grid_map(nav, 0.5)).path((1.0, 1.0), (18.0, 7.0))
    assert r.found and r.points.shape == (2, 2)
    assert r.length == pytest.approx(math.hypot(17.0, 6.0))
