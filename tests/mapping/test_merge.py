"""merge_maps / align_maps on synthetic ground + aerial park maps with known transforms."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from mapping.errors import MappingError
from mapping.merge import MergeConfig, align_maps, merge_maps
from mapping.merge.merge import (
    _fuse_layers,
    _vote,
    fit_with_outlines,
    transform_landmarks,
    wall_corners,
)
from mapping.merge.synthetic import ParkWorld, park_world, random_pose, robot_map, truth_transform
from mapping.merge.synthetic import map_pair as _map_pair
from semslam.core.classes import OBJECT_CLASSES, class_code, object_code
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import (
    NAV_NO,
    NAV_UNKNOWN,
    NAV_YES,
    LabelledMap,
    MapLandmarks,
    PoseGraph,
    SemanticLayers,
)
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2


@functools.lru_cache(maxsize=32)
def map_pair(
    seed: int, overlap: float = 0.2, platforms: tuple[str, str] = ("ground", "aerial")
) -> tuple[ParkWorld, LabelledMap, LabelledMap]:
    return _map_pair(seed, overlap, platforms, resolution=0.2)


def pose_error(truth: Pose2, estimate: Pose2) -> tuple[float, float]:
    """Error (m, deg) of ``estimate`` as ``a_from_b``, measured at b's points (translation at
    the origin of b's frame) and in heading."""
    d = truth.inverse().compose(estimate)
    return math.hypot(d.x, d.y), math.degrees(abs(d.theta))


def worst_point_error(truth: Pose2, estimate: Pose2, m: LabelledMap) -> float:
    """Largest displacement of any of ``m``'s landmarks between the two transforms."""
    return float(
        np.max(
            np.linalg.norm(
                truth.transform_points(m.landmarks.xy) - estimate.transform_points(m.landmarks.xy),
                axis=1,
            )
        )
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_alignment_of_ground_and_aerial_maps_at_20_percent_overlap_is_within_5cm_and_half_a_degree(
    seed: int,
) -> None:
    _, a, b = map_pair(seed, overlap=0.2, platforms=("ground", "aerial"))
    truth = truth_transform(a, b)
    al = align_maps(a.landmarks, b.landmarks)
    dt, dr = pose_error(truth, al.target_from_source)
    assert dt <= 0.05 and dr <= 0.5, (dt, dr)
    # every landmark of b lands within 5 cm of where the true transform puts it
    assert worst_point_error(truth, al.target_from_source, b) <= 0.05
    assert al.matches.shape[0] >= 10


@pytest.mark.parametrize("seed", [10, 11, 12])
def test_merge_records_each_inputs_transform_in_the_provenance(seed: int) -> None:
    _, a, b = map_pair(seed, overlap=0.3)
    m = merge_maps([a, b])
    inputs = m.provenance["inputs"]
    assert [e["robot"] for e in inputs] == ["r1", "r2"]
    assert inputs[0]["merged_from_input"] == [0.0, 0.0, 0.0]
    est = Pose2.from_array(inputs[1]["merged_from_input"])
    dt, dr = pose_error(truth_transform(a, b), est)
    assert dt <= 0.05 and dr <= 0.5
    assert inputs[1]["platform"] == "aerial" and inputs[1]["run"] == "synthetic-r2"


Lookup = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _truth_lookup(m: LabelledMap, world: ParkWorld, world_from_map: Pose2) -> Lookup:
    """World points of ``m``'s cell centres and the truth cells under them."""
    X, Y = m.grid.cell_centres()
    pts = world_from_map.transform_points(np.stack([X.ravel(), Y.ravel()], axis=1))
    cells = world.grid.world_to_cell(pts)
    ok = world.grid.contains(cells)
    r = np.clip(cells[:, 0], 0, world.grid.rows - 1)
    c = np.clip(cells[:, 1], 0, world.grid.cols - 1)
    return pts, r, c, ok


def _nav_accuracy(
    m: LabelledMap,
    world: ParkWorld,
    lookup: Lookup,
    platform: str,
    where: Callable[[np.ndarray], np.ndarray] | None = None,
) -> float:
    pts, r, c, ok = lookup
    truth = world.navigable[platform][r, c].astype(np.int64)
    nav = m.layers.navigable[platform].ravel().astype(np.int64)
    sel = ok & (nav != NAV_UNKNOWN)
    if where is not None:
        sel &= where(pts)
    return float(np.mean(nav[sel] == truth[sel]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_merged_navigability_is_at_least_as_accurate_as_the_better_input(seed: int) -> None:
    # at 10 cm: nearest-cell resampling of the rotated map costs less than the vote gains
    world, a, b = _map_pair(seed, overlap=0.2, resolution=0.1)
    m = merge_maps([a, b])
    wa = Pose2.from_array(a.provenance["truth_map_from_world"]).inverse()
    wb = Pose2.from_array(b.provenance["truth_map_from_world"]).inverse()
    la, lb, lm = (
        _truth_lookup(a, world, wa),
        _truth_lookup(b, world, wb),
        _truth_lookup(m, world, wa),
    )

    def overlap(p: np.ndarray) -> np.ndarray:  # the windows share x in [32, 40]
        return (p[:, 0] >= 32.5) & (p[:, 0] <= 39.5) & (p[:, 1] >= 0.5) & (p[:, 1] <= 39.5)

    for platform in ("ground", "aerial"):
        acc_a = _nav_accuracy(a, world, la, platform)
        acc_b = _nav_accuracy(b, world, lb, platform)
        assert _nav_accuracy(m, world, lm, platform) >= max(acc_a, acc_b)
        ov_a = _nav_accuracy(a, world, la, platform, overlap)
        ov_b = _nav_accuracy(b, world, lb, platform, overlap)
        ov_m = _nav_accuracy(m, world, lm, platform, overlap)
        assert ov_m >= max(ov_a, ov_b) + 0.03  # the vote fixes many single-map errors


@pytest.mark.parametrize("seed", [0, 1])
def test_three_robot_chain_merges_even_when_first_and_last_do_not_overlap(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = park_world(rng, width=104.0, trees=210, resolution=0.2)
    windows = [(0.0, 0.0, 40.0, 40.0), (32.0, 0.0, 72.0, 40.0), (64.0, 0.0, 104.0, 40.0)]
    platforms = ["ground", "aerial", "ground"]
    maps = [
        robot_map(world, rng, w, random_pose(rng), p, f"r{i}")
        for i, (w, p) in enumerate(zip(windows, platforms, strict=True))
    ]
    # the third map is given second: it cannot align to the first alone
    m = merge_maps([maps[0], maps[2], maps[1]])
    by_robot = {
        e["robot"]: Pose2.from_array(e["merged_from_input"]) for e in m.provenance["inputs"]
    }
    for k in (1, 2):
        dt, dr = pose_error(truth_transform(maps[0], maps[k]), by_robot[f"r{k}"])
        assert dt <= 0.05 and dr <= 0.5, (k, dt, dr)
    # landmarks seen twice are fused once: fewer than the sum, more than any single map
    assert (
        max(len(x.landmarks) for x in maps) < len(m.landmarks) < sum(len(x.landmarks) for x in maps)
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_maps_of_different_places_are_refused(seed: int) -> None:
    _, a, _ = map_pair(seed)
    _, _, b = map_pair(seed + 100)
    with pytest.raises(MappingError, match=r"ambiguous|no consistent|no class-consistent"):
        merge_maps([a, b])


def test_maps_without_enough_landmarks_are_refused() -> None:
    _, a, b = map_pair(0)
    keep = np.arange(2)
    lm = b.landmarks
    few = type(lm)(*(getattr(lm, k)[keep] for k in lm.__slots__))
    b2 = LabelledMap(b.layers, few, b.trajectory, b.pose_graph, b.frame, b.provenance)
    with pytest.raises(MappingError, match="cannot merge: map 1: cannot align"):
        merge_maps([a, b2])


def test_trees_never_match_walls_class_consistency_refuses_a_relabelled_map() -> None:
    _, a, b = map_pair(3)
    lm = b.landmarks
    cls = np.where(lm.cls == object_code("tree"), object_code("bench"), lm.cls)
    relabelled = type(lm)(
        lm.ids,
        lm.kind,
        cls,
        lm.xy,
        lm.xy2,
        lm.radius,
        lm.covariance,
        lm.descriptor,
        lm.has_descriptor,
    )
    b2 = LabelledMap(b.layers, relabelled, b.trajectory, b.pose_graph, b.frame, b.provenance)
    # only the building corners can still match: a refusal, or an alignment on them alone
    try:
        merged = merge_maps([a, b2])
    except MappingError:
        return
    entry = next(e for e in merged.provenance["inputs"] if e["input_index"] == 1)
    assert entry["matched_landmarks"] <= wall_corners(b2.landmarks).shape[0]
    est = Pose2.from_array(entry["merged_from_input"])
    d = truth_transform(a, b).inverse().compose(est)
    assert math.hypot(d.x, d.y) < 0.1 and abs(d.theta) < math.radians(0.5)


def test_an_input_with_a_different_class_table_is_mapped_by_name() -> None:
    _, a, b = map_pair(4)
    names = list(reversed(OBJECT_CLASSES))
    lm = b.landmarks
    lut = np.array([names.index(n) for n in OBJECT_CLASSES])
    theirs = type(lm)(
        lm.ids,
        lm.kind,
        lut[lm.cls],
        lm.xy,
        lm.xy2,
        lm.radius,
        lm.covariance,
        lm.descriptor,
        lm.has_descriptor,
    )
    b2 = LabelledMap(
        b.layers,
        theirs,
        b.trajectory,
        b.pose_graph,
        b.frame,
        {**b.provenance, "object_classes": names},
    )
    m = merge_maps([a, b2])
    dt, dr = pose_error(
        truth_transform(a, b), Pose2.from_array(m.provenance["inputs"][1]["merged_from_input"])
    )
    assert dt <= 0.05 and dr <= 0.5
    bad = LabelledMap(
        b.layers,
        lm,
        b.trajectory,
        b.pose_graph,
        b.frame,
        {**b.provenance, "object_classes": ["rock", *OBJECT_CLASSES]},
    )
    with pytest.raises(MappingError, match="object class 'rock'"):
        merge_maps([a, bad])


def test_merging_nothing_is_an_error_and_one_map_is_itself() -> None:
    with pytest.raises(MappingError, match="at least one"):
        merge_maps([])
    _, a, _ = map_pair(0)
    m = merge_maps([a])
    assert np.array_equal(m.landmarks.xy, a.landmarks.xy)
    assert m.provenance["inputs"][0]["merged_from_input"] == [0.0, 0.0, 0.0]


def test_vote_rule_higher_confidence_wins_ties_go_to_not_navigable_agreement_is_noisy_or() -> None:
    lab = np.array([[NAV_YES, NAV_YES, NAV_YES, NAV_NO], [NAV_NO, NAV_NO, NAV_YES, NAV_NO]])
    conf = np.array([[0.9, 0.5, 0.6, 0.3], [0.6, 0.5, 0.5, 0.0]])
    valid = np.array([[True, True, True, True], [True, True, True, False]])
    label, c, src = _vote(lab, conf, valid, NAV_NO)
    assert label.tolist() == [NAV_YES, NAV_NO, NAV_YES, NAV_NO]
    assert c[0] == pytest.approx(0.9 * 0.9 / 1.5)  # conflict: lowered
    assert c[2] == pytest.approx(1 - 0.4 * 0.5)  # agreement: noisy-OR
    assert c[3] == pytest.approx(0.3)  # one voter: its own confidence
    assert src.tolist() == [0, 1, 0, 0]


def _labelled(platform: str | None, ground: list[int], conf: float, rule: list[str]) -> LabelledMap:
    """A 1 x N map built by one robot of ``platform`` (None: not recorded): ground
    navigability per cell decided by the named rule (aerial: clear everywhere)."""
    grid = GridSpec(1.0, 0.0, 0.0, 1, len(ground))
    names = tuple(
        dict.fromkeys(f"terrain=image_terrain; aerial=airspace_clear; ground={r}" for r in rule)
    )
    shape = grid.shape
    layers = SemanticLayers(
        grid,
        np.zeros(shape, np.float32),
        np.ones(shape, bool),
        np.zeros(shape, np.uint8),
        np.ones(shape, np.float32),
        {"ground": np.array([ground], np.int8), "aerial": np.full(shape, NAV_YES, np.int8)},
        {"ground": np.full(shape, conf, np.float32), "aerial": np.full(shape, conf, np.float32)},
        np.array(
            [
                [
                    names.index(f"terrain=image_terrain; aerial=airspace_clear; ground={r}")
                    for r in rule
                ]
            ],
            np.int16,
        ),
        names,
    )
    return LabelledMap(
        layers,
        MapLandmarks.empty(),
        Trajectory(np.zeros(1, np.int64), np.zeros((1, 3))),
        PoseGraph.empty(),
        "map",
        {"inputs": [{"robot": "r", "run": None, **({"platform": platform} if platform else {})}]},
    )


def test_other_platforms_footprint_decisions_do_not_vote_where_the_platforms_own_map_decided() -> (
    None
):
    # cell 0: the ground robot's lidar saw free space, the aerial map's canopy footprint says
    # no (with more confidence): the ground robot's view decides. Cell 1: the aerial map's
    # "no" comes from the terrain (water seen from above): it votes and wins. Cell 2: the
    # ground robot saw nothing there, so the aerial footprint decides.
    rules = ["too_close_to_obstacle", "terrain_not_traversable", "too_close_to_obstacle"]
    free = [NAV_YES, NAV_YES, NAV_UNKNOWN]
    ground = _labelled("ground", free, 0.5, ["lidar_free_terrain_unseen"] * 3)
    aerial = _labelled("aerial", [NAV_NO, NAV_NO, NAV_NO], 0.9, rules)
    fused = _fuse_layers([ground, aerial], [Pose2.identity()] * 2, ground.grid)
    assert fused.navigable["ground"][0].tolist() == [NAV_YES, NAV_NO, NAV_NO]
    assert (fused.navigable["aerial"] == NAV_YES).all()
    # maps that do not say which kind of robot built them keep every vote
    ground = _labelled(None, free, 0.5, ["lidar_free_terrain_unseen"] * 3)
    aerial = _labelled(None, [NAV_NO, NAV_NO, NAV_NO], 0.9, rules)
    fused = _fuse_layers([ground, aerial], [Pose2.identity()] * 2, ground.grid)
    assert fused.navigable["ground"][0].tolist() == [NAV_NO, NAV_NO, NAV_NO]


def test_merge_is_deterministic_and_fast_enough_to_be_config_driven() -> None:
    _, a, b = map_pair(5)
    m1 = merge_maps([a, b], MergeConfig(seed=3))
    m2 = merge_maps([a, b], MergeConfig(seed=3))
    assert m1.provenance == m2.provenance
    assert np.array_equal(m1.layers.navigable["ground"], m2.layers.navigable["ground"])
    coarse = merge_maps([a, b], MergeConfig(resolution=0.25))
    assert coarse.grid.resolution == 0.25


@pytest.mark.parametrize("theta", [math.pi - 1e-4, -math.pi + 1e-4, math.pi / 2, 0.0])
def test_alignment_near_plus_minus_180_degrees_and_at_other_fixed_rotations(theta: float) -> None:
    rng = np.random.default_rng(21)
    world = park_world(rng, width=72.0, trees=150, resolution=0.25)
    a = robot_map(world, rng, (0.0, 0.0, 40.0, 40.0), Pose2(3.0, -4.0, 0.3), "ground", "r1")
    b = robot_map(world, rng, (32.0, 0.0, 72.0, 40.0), Pose2(-7.0, 2.0, theta), "aerial", "r2")
    al = align_maps(a.landmarks, b.landmarks)
    truth = truth_transform(a, b)
    assert worst_point_error(truth, al.target_from_source, b) <= 0.05
    assert pose_error(truth, al.target_from_source)[1] <= 0.5


def test_maps_of_different_resolutions_merge_onto_the_finer_grid() -> None:
    rng = np.random.default_rng(22)
    world = park_world(rng, width=72.0, trees=150, resolution=0.1)
    a = robot_map(
        world, rng, (0.0, 0.0, 40.0, 40.0), random_pose(rng), "ground", "r1", resolution=0.2
    )
    b = robot_map(
        world, rng, (32.0, 0.0, 72.0, 40.0), random_pose(rng), "aerial", "r2", resolution=0.25
    )
    m = merge_maps([a, b])
    assert m.grid.resolution == 0.2
    est = Pose2.from_array(m.provenance["inputs"][1]["merged_from_input"])
    assert worst_point_error(truth_transform(a, b), est, b) <= 0.05
    assert m.layers.observed.sum() * 0.04 > 0.9 * (2 * 1600 - 320)  # both windows covered


# --- few trees, buildings: the obstacle outlines decide ----------------------------------

_BOXES = np.array([[0.0, 0.0, 10.0, 8.0], [16.0, -2.0, 30.0, 12.0]])  # xmin, ymin, xmax, ymax
_SHARED = np.array([[12.5, -6.0], [13.5, 14.0], [11.0, 20.0]])
_LONE = np.array([[17.0, 22.0]])  # a tree the aerial map missed


def _strip_layers(
    grid: GridSpec, occupancy: np.ndarray, seen: np.ndarray, terrain: np.ndarray | None = None
) -> Any:
    """Layers of a synthetic strip map: occupancy and observed cells, one terrain class."""
    t = np.zeros(grid.shape, np.uint8) if terrain is None else terrain
    return SemanticLayers(
        grid, occupancy, seen, t, np.ones(grid.shape, np.float32), {}, {},
        np.full(grid.shape, -1, np.int16), (),
    )  # fmt: skip


def _noisy_trees(xy: np.ndarray, radius: float, rng: np.random.Generator) -> MapLandmarks:
    """Tree landmarks at ``xy`` estimated with 2 cm noise (the truth kept beside them)."""
    n = xy.shape[0]
    return MapLandmarks(
        np.arange(n), np.zeros(n, np.int64), np.full(n, object_code("tree")),
        xy + rng.normal(0, 0.02, xy.shape), xy, np.full(n, radius),
        np.tile(np.eye(2) * 4e-4, (n, 1, 1)), np.zeros((n, 32), np.uint8), np.zeros(n, bool),
    )  # fmt: skip


def _street_maps(
    aerial_from_world: Pose2,
    boxes: np.ndarray = _BOXES,
    shared: np.ndarray = _SHARED,
    scale: float = 1.0,
    inset: float = 0.0,
    cross_wall: bool = True,
    ground_only: np.ndarray | None = None,
) -> tuple[LabelledMap, LabelledMap]:
    """A ground robot's lidar map of a street between two buildings (walls as occupied
    cells, the ``shared`` trees) in the world frame, and an aerial map (building terrain,
    the shared trees and ten more) in ``aerial_from_world``, its lengths ``1 / scale``
    of the truth (so the merge's ``target = T(scale * aerial)``), its roof edges ``inset``
    m inside the walls. ``cross_wall``: the ground lidar also saw the second building's
    south face (a wall across the street's direction); ``ground_only``: trees the aerial
    map does not have."""
    rng = np.random.default_rng(7)
    g = GridSpec(0.1, 5.0, -10.0, 350, 150)  # x 5..20, y -10..25
    X, Y = g.cell_centres()
    occ = np.full(g.shape, 0.05, np.float32)
    wall = ((np.abs(X - 10.05) < 0.05) & (Y > 0) & (Y < 8)) | (
        (np.abs(X - 15.95) < 0.05) & (Y > -2) & (Y < 12)
    )
    if cross_wall:
        wall |= (np.abs(Y + 1.95) < 0.05) & (X > 16) & (X < 20)
    occ[wall] = 0.95
    street = (X > 8) & (X < 18) & ~((X < 10) & (Y > 0) & (Y < 8)) & ~((X > 16) & (Y > -2))

    ground = LabelledMap(
        _strip_layers(g, occ, street | wall),
        _noisy_trees(shared if ground_only is None else np.vstack([shared, ground_only]), 0.2, rng),
        provenance={"inputs": [{"robot": "g", "run": "street-g", "platform": "ground"}]},
    )
    # the aerial map: a 0.2 m grid in its own frame, building terrain in the boxes
    ga = GridSpec(0.2, -40.0, -40.0, 400, 400)
    XA, YA = ga.cell_centres()
    W = aerial_from_world.inverse()
    cells = scale * np.stack([XA.ravel(), YA.ravel()], 1)
    wx, wy = (W.transform_points(cells).T).reshape(2, *ga.shape)
    roof = np.zeros(ga.shape, bool)
    for x0, y0, x1, y1 in boxes + inset * np.array([1.0, 1.0, -1.0, -1.0]):
        roof |= (wx > x0) & (wx < x1) & (wy > y0) & (wy < y1)
    terrain = np.where(roof, class_code("building"), class_code("grass")).astype(np.uint8)
    more = np.c_[rng.uniform(35, 60, 10), rng.uniform(-10, 30, 10)]
    trees = transform_landmarks(
        _noisy_trees(np.vstack([shared, more]), 2.0, rng), aerial_from_world
    )
    aerial = LabelledMap(
        _strip_layers(ga, np.full(ga.shape, 0.05, np.float32), np.ones(ga.shape, bool), terrain),
        transform_landmarks(trees, Pose2.identity(), 1.0 / scale),
        provenance={"inputs": [{"robot": "a", "run": "street-a", "platform": "aerial"}]},
    )
    return ground, aerial


@pytest.mark.parametrize("seed", [0, 1])
def test_a_route_past_three_trees_merges_on_the_building_outlines(seed: int) -> None:
    """Three shared trees are too few for the landmarks alone; the walls the ground lidar
    saw along the aerial map's roof edges decide. Buildings that do not line up with the
    trees (another place with trees at the same spots) are refused."""
    truth = random_pose(np.random.default_rng(seed))
    ground, aerial = _street_maps(truth)
    with pytest.raises(MappingError, match=r"no consistent alignment|ambiguous"):
        merge_maps([ground, aerial], MergeConfig(use_structure=False))
    m = merge_maps([ground, aerial])
    e = m.provenance["inputs"][1]
    assert e["matched_landmarks"] == 3 and e["matched_structure_points"] >= 50
    dt, dr = pose_error(truth.inverse(), Pose2.from_array(e["merged_from_input"]))
    assert dt <= 0.05 and dr <= 0.5, (dt, dr)
    _, elsewhere = _street_maps(truth, _BOXES + np.array([3.0, 2.0, 3.0, 2.0]))
    with pytest.raises(MappingError, match=r"no consistent alignment|ambiguous"):
        merge_maps([ground, elsewhere])


_STREET = np.array([[12.5, -6.0], [13.5, 14.0], [11.0, 20.0], [10.0, 4.0], [16.0, 5.0]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_trees_and_the_outlines_fit_a_camera_maps_scale_and_the_roof_edges_offset(
    seed: int,
) -> None:
    """An aerial map 1.5 % short whose roof edges lie 0.15 m inside the walls, sharing
    three trees with a ground map of a street (walls of two directions): too few trees
    for a scale of their own, but with the outlines the scale is fitted and the roof
    edges' offset is estimated beside it instead of going into it. Without the scale the
    street's far end would be 30 cm off."""
    truth = random_pose(np.random.default_rng(seed))
    ground, aerial = _street_maps(truth, scale=1.015, inset=0.15)
    e = merge_maps([ground, aerial]).provenance["inputs"][1]
    assert e["matched_landmarks"] == 3 and e["matched_structure_points"] >= 50
    assert abs(e["scale"] - 1.015) <= 0.003 and "scale_note" not in e, e
    # the ground map's wall cells lie 5 cm out of the true faces, the roofs 15 cm in
    assert -0.25 <= e["outline_offset_m"] <= -0.15, e["outline_offset_m"]
    est = Pose2.from_array(e["merged_from_input"])
    # where the maps overlap: the street's trees and walls as the aerial map has them
    own = truth.transform_points(_STREET) / 1.015
    err = np.hypot(*(est.transform_points(e["scale"] * own) - _STREET).T)
    assert float(err.max()) <= 0.05, err


@pytest.mark.parametrize("seed", [0, 1])
def test_a_scale_the_evidence_does_not_tell_from_one_stays_one_with_the_reason(
    seed: int,
) -> None:
    """The same street with the aerial map at its true scale: the fitted scale (0.2 %
    from 1, 1.1 sigma, the trees' 2 cm noise) is not kept, and the provenance says why."""
    truth = random_pose(np.random.default_rng(seed))
    ground, aerial = _street_maps(truth, inset=0.15)
    e = merge_maps([ground, aerial]).provenance["inputs"][1]
    assert e["matched_landmarks"] == 3 and e["scale"] == 1.0
    assert "scale kept at 1" in e["scale_note"] and "sigma of 1" in e["scale_note"], e
    est = Pose2.from_array(e["merged_from_input"])
    err = np.hypot(*(est.transform_points(truth.transform_points(_STREET)) - _STREET).T)
    assert float(err.max()) <= 0.05, err


def test_fit_with_outlines_recovers_a_known_similarity_and_offset() -> None:
    """The estimator alone: two points and outline points on three facades of a block,
    each 1 cm off, in a frame turned, moved and scaled by 0.98, the outline 0.2 m out."""
    rng = np.random.default_rng(3)
    T, k, d = Pose2(4.0, -2.0, 0.7), 0.98, 0.2
    pts = np.array([[0.0, 0.0], [18.0, 6.0]])
    ys = np.linspace(0, 12, 40)
    xs = np.linspace(2, 14, 40)
    face = [np.c_[np.full(40, 2.0), ys], np.c_[np.full(40, 14.0), ys], np.c_[xs, np.full(40, 12.0)]]
    out = [np.array([-1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    q = np.concatenate(face)  # target outline and its outward normals
    n = np.concatenate([np.tile(v, (40, 1)) for v in out])
    # the source sees each outline point d further out, in its own (scaled) frame
    src = T.inverse().transform_points(q + d * n) / k + rng.normal(0, 0.01, q.shape)
    lm_src = T.inverse().transform_points(pts) / k + rng.normal(0, 0.01, pts.shape)
    fit = fit_with_outlines(
        lm_src, pts, np.full(2, 1e4), src, q, n, 1e3, (Pose2(3.0, -1.0, 0.6), 1.0), True
    )
    assert abs(fit.scale - k) <= 0.002 and abs(fit.offset - d) <= 0.02, fit
    dt, dr = pose_error(T, fit.target_from_source)
    assert dt <= 0.03 and dr <= 0.1, (dt, dr)
    assert fit.scale_sigma < 0.004 and fit.scale_note == ""
    # two points 3 m apart (2 cm off) and two parallel facades: the facades' distance is
    # the scale or the offset, the points' 3 m too short a base: not determined, kept at 1
    two = np.concatenate(face[:2])
    n2 = n[:80]
    src2 = T.inverse().transform_points(two + d * n2) / k
    near = np.array([[6.0, 2.0], [6.0, 5.0]])
    lm2 = T.inverse().transform_points(near) / k + rng.normal(0, 0.02, near.shape)
    fit2 = fit_with_outlines(lm2, near, np.full(2, 2500.0), src2, two, n2, 1e3, (T, 1.0), True)
    assert fit2.scale == 1.0 and fit2.scale_sigma > 0.004, fit2
    assert "determine it to" in fit2.scale_note, fit2.scale_note


# --- few trees, no buildings: the ground lidar's free space decides -----------------------


def _sparse_maps(
    aerial_from_world: Pose2, seed: int, shared: int = 3
) -> tuple[LabelledMap, LabelledMap, np.ndarray]:
    """A ground robot's lidar map of a 24 m x 12 m strip of a park (free space seen all
    around, the trunks of the ``shared`` trees in it occupied), and an aerial survey of
    the park (every tree: those in the strip and 120 more around it, 2.5 m apart at
    least) in ``aerial_from_world``. Returns the maps and the park's trees (world)."""
    rng = np.random.default_rng(seed)
    inside = np.c_[rng.uniform(2, 22, shared), rng.uniform(-4, 4, shared)]
    trees = [p for p in inside]
    while len(trees) < shared + 120:
        p = np.array([rng.uniform(-20, 44), rng.uniform(-26, 26)])
        strip = -1.0 < p[0] < 25.0 and -7.0 < p[1] < 7.0
        if not strip and min(np.hypot(*(p - q)) for q in trees) >= 2.5:
            trees.append(p)
    world = np.array(trees)
    g = GridSpec(0.1, 0.0, -6.0, 120, 240)  # x 0..24, y -6..6
    X, Y = g.cell_centres()
    occ = np.full(g.shape, 0.05, np.float32)
    seen = np.ones(g.shape, bool)
    for x, y in inside:
        d = np.hypot(X - x, Y - y)
        occ[(d >= 0.15) & (d <= 0.3)] = 0.95
        seen[d < 0.15] = False  # inside the trunk: never seen

    ground = LabelledMap(
        _strip_layers(g, occ, seen),
        _noisy_trees(inside, 0.2, rng),
        provenance={"inputs": [{"robot": "g", "run": "strip-g", "platform": "ground"}]},
    )
    ga = GridSpec(0.2, -60.0, -60.0, 600, 600)
    aerial = LabelledMap(
        _strip_layers(ga, np.full(ga.shape, 0.05, np.float32), np.ones(ga.shape, bool)),
        transform_landmarks(_noisy_trees(world, 2.0, rng), aerial_from_world),
        provenance={"inputs": [{"robot": "a", "run": "strip-a", "platform": "aerial"}]},
    )
    return ground, aerial, world


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_route_past_three_trees_and_no_building_merges_on_the_lidars_free_space(
    seed: int,
) -> None:
    """Three shared trees and no outline: the aerial map's other trees must all stand
    where the ground lidar saw nothing but free space; at the true transform none does,
    at every other one with two or more matched trees some do (park seed 1's case)."""
    truth = random_pose(np.random.default_rng(seed))
    ground, aerial, _ = _sparse_maps(truth, seed)
    with pytest.raises(MappingError, match="no consistent alignment"):
        merge_maps([ground, aerial], MergeConfig(use_free_space=False))
    m = merge_maps([ground, aerial])
    e = m.provenance["inputs"][1]
    assert e["matched_landmarks"] == 3 and e["aligned_on_free_space"]
    est = Pose2.from_array(e["merged_from_input"])
    _, dr = pose_error(truth.inverse(), est)
    # where the maps overlap (the strip's trees, as the aerial map has them): 3 trees
    # 2 cm off each leave a tenth of a degree, which moves a far origin by more
    strip = truth.transform_points(ground.landmarks.xy)
    dt = float(
        np.max(np.hypot(*(est.transform_points(strip) - truth.inverse().transform_points(strip)).T))
    )
    assert dt <= 0.05 and dr <= 0.5, (dt, dr)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_trees_in_another_place_or_a_second_clean_fit_are_refused(seed: int) -> None:
    """The same ground strip against a survey of another park is refused; so is a survey
    where the three trees' triangle also stands elsewhere with nothing on the strip's
    free space around it (two places explain the ground map equally)."""
    truth = random_pose(np.random.default_rng(seed))
    ground, _, _ = _sparse_maps(truth, seed)
    _, other, _ = _sparse_maps(truth, seed + 100)
    with pytest.raises(MappingError, match=r"no consistent alignment|ambiguous"):
        merge_maps([ground, other])
    # a copy of the strip's trees far away, the survey around it left empty
    _, aerial, _ = _sparse_maps(Pose2.identity(), seed)
    copy = ground.landmarks.xy + np.array([0.0, 200.0])
    lm = aerial.landmarks
    twin = MapLandmarks(
        np.arange(len(lm) + 3), np.zeros(len(lm) + 3, np.int64),
        np.full(len(lm) + 3, object_code("tree")), np.vstack([lm.xy, copy]),
        np.vstack([lm.xy2, copy]), np.full(len(lm) + 3, 2.0),
        np.tile(np.eye(2) * 4e-4, (len(lm) + 3, 1, 1)), np.zeros((len(lm) + 3, 32), np.uint8),
        np.zeros(len(lm) + 3, bool),
    )  # fmt: skip
    doubled = LabelledMap(
        aerial.layers, transform_landmarks(twin, truth), provenance=aerial.provenance
    )
    with pytest.raises(MappingError, match="ambiguous"):
        merge_maps([ground, doubled])


def _world_trajectory(m: LabelledMap) -> Trajectory:
    """A synthetic map's trajectory in the world frame (its exact truth)."""
    from semslam.core.se2 import compose_poses

    world_from_map = Pose2.from_array(m.provenance["truth_map_from_world"]).inverse()
    return Trajectory(
        m.trajectory.stamps, compose_poses(world_from_map.as_array(), m.trajectory.poses)
    )


def test_the_true_correspondences_give_the_true_transform_and_score_an_offset_by_its_size() -> None:
    from mapping.merge.evaluate import transform_errors, true_match_estimates

    world, a, b = map_pair(3)
    truths = [_world_trajectory(a), _world_trajectory(b)]
    best = true_match_estimates([a, b], truths, [world.tree_xy, world.tree_xy], [False, False])
    est, scale, pairs = best[1]
    truth = truth_transform(a, b)
    dt, dr = pose_error(truth, est)
    # the landmarks carry 1 cm of noise; some 20 % of each window is shared
    assert pairs >= 10 and scale == 1.0
    assert dt <= 0.02 and dr <= 0.1, (dt, dr)
    (err,) = transform_errors({1: (est, 1.0)}, [a, b], truths)
    assert err.translation_m <= 0.02
    # an estimate 0.3 m off along x of b's frame is scored 0.3 m off at b's origin
    off = est.compose(Pose2(0.3, 0.0, 0.0))
    (moved,) = transform_errors({1: (off, 1.0)}, [a, b], truths)
    assert abs(moved.translation_m - 0.3) <= 0.02
    # with a similarity: 3 or more pairs give a scale of ~1
    sim = true_match_estimates([a, b], truths, [world.tree_xy, world.tree_xy], [False, True])
    assert abs(sim[1][1] - 1.0) <= 0.002


@pytest.mark.parametrize("seed", [10, 11])
def test_the_reference_maps_cells_are_read_back_unshifted_where_only_it_observed(
    seed: int,
) -> None:
    """The merged grid lies on the reference map's cell lattice: where no other input
    observed, each of the reference's cells is one merged cell with its labels (a
    grid offset by a fraction of a cell moved the labels at every boundary)."""
    _, a, b = map_pair(seed)
    merged = merge_maps([a, b])
    rows, cols = np.nonzero(a.layers.observed)
    xy = a.grid.cell_to_world(np.stack([rows, cols], axis=1))
    # the cells of a that b did not observe (b's frame through the true transform)
    in_b = b.grid.world_to_cell(truth_transform(a, b).inverse().transform_points(xy))
    seen_b = np.zeros(xy.shape[0], bool)
    ok = b.grid.contains(in_b)
    seen_b[ok] = b.layers.observed[in_b[ok, 0], in_b[ok, 1]]
    only = ~seen_b
    rc = merged.grid.world_to_cell(xy[only])
    assert only.sum() > 1000
    for p in a.layers.platforms:
        got = merged.layers.navigable[p][rc[:, 0], rc[:, 1]]
        assert np.mean(got == a.layers.navigable[p][rows[only], cols[only]]) >= 0.999, p
    assert np.array_equal(
        merged.layers.terrain[rc[:, 0], rc[:, 1]], a.layers.terrain[rows[only], cols[only]]
    )
