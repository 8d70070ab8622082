"""Named and procedural worlds, world files and their loader's error paths, navigability."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from datasets_synthetic import (
    World,
    WorldFormatError,
    load_world,
    procedural_world,
    read_world,
    world_names,
)
from datasets_synthetic.builder import WorldBuilder
from datasets_synthetic.errors import SimulationError
from datasets_synthetic.navigability import (
    AERIAL_MIN_ALTITUDE,
    GROUND_NAVIGABLE_TERRAIN,
    GROUND_ROBOT_RADIUS,
    aerial_navigable,
    ground_navigable,
)
from datasets_synthetic.textures import orthophoto
from semslam.core.classes import class_code, object_code
from semslam.core.grid import GridSpec
from semslam.core.observations import LandmarkKind


def test_world_names_are_the_four_named_worlds() -> None:
    assert world_names() == ["office", "park", "campus", "plaza"]


@pytest.mark.parametrize(
    ("name", "size"),
    [("office", (40, 25)), ("park", (120, 120)), ("campus", (200, 150)), ("plaza", (60, 60))],
)
def test_named_worlds_have_their_size_and_a_fine_raster(name: str, size: tuple[int, int]) -> None:
    w = load_world(name)
    x0, y0, x1, y1 = w.bounds
    assert abs((x1 - x0) - size[0]) <= 2 and abs((y1 - y0) - size[1]) <= 2
    assert w.grid.resolution <= 0.05
    assert load_world(name) is w  # cached


def test_park_has_over_a_hundred_trees_a_pond_paths_and_benches() -> None:
    w = load_world("park")
    trees = w.cyl_cls == object_code("tree")
    assert trees.sum() >= 100
    assert 0.1 < w.cyl_radius[trees].min() and w.cyl_radius[trees].max() < 0.7
    assert np.ptp(w.cyl_radius[trees]) > 0.3  # varied
    for cls in ("water", "grass", "gravel", "pavement", "sand", "steep"):
        assert (w.terrain == class_code(cls)).any(), cls
    assert (w.wall_cls == object_code("bench")).sum() >= 8


def test_campus_has_buildings_roads_a_river_and_a_bridge() -> None:
    w = load_world("campus")
    assert len(w.bld_height) >= 6 and w.bld_height.max() > AERIAL_MIN_ALTITUDE
    for cls in ("road", "water", "building", "grass", "stairs"):
        assert (w.terrain == class_code(cls)).any(), cls
    # the east-west road crosses the river: the cells along y = 75 are road, not water
    xs = np.arange(90, 110, 0.5)
    on_bridge = w.terrain_at(np.stack([xs, np.full_like(xs, 75.0)], axis=1))
    assert np.all(on_bridge == class_code("road"))
    beside = w.terrain_at(np.stack([xs, np.full_like(xs, 90.0)], axis=1))
    assert (beside == class_code("water")).any()
    assert {object_code("post"), object_code("pole"), object_code("tree")} <= set(
        w.cyl_cls.tolist()
    )


def test_office_has_rooms_pillars_corners_and_textured_walls() -> None:
    w = load_world("office")
    assert w.n_walls >= 20
    assert (w.cyl_cls == object_code("pillar")).sum() >= 4
    assert w.corners.shape[0] >= 8
    assert len(set(w.wall_texture.tolist())) >= 3


def test_plaza_has_few_lidar_landmarks() -> None:
    w = load_world("plaza")
    assert w.n_walls + w.n_cylinders < 20
    assert load_world("park").n_cylinders > 10 * w.n_cylinders


def test_landmark_table_kinds_and_ids() -> None:
    w = load_world("office")
    t = w.landmark_table()
    assert len(t) == w.n_walls + w.n_cylinders + w.corners.shape[0]
    assert np.array_equal(t.ids, np.arange(len(t)))
    assert np.all(t.kind[: w.n_walls] == LandmarkKind.LINE)
    assert np.all(t.kind[w.n_walls : w.n_walls + w.n_cylinders] == LandmarkKind.CYLINDER)
    assert np.all(t.kind[w.n_walls + w.n_cylinders :] == LandmarkKind.SPIKE)
    assert np.all(t.cls[w.n_walls + w.n_cylinders :] == object_code("corner"))
    park = load_world("park").landmark_table()
    poles = park.cls == object_code("pole")
    assert poles.any() and np.all(park.kind[poles] == LandmarkKind.SPIKE)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_procedural_worlds_are_deterministic_and_differ_by_seed(seed: int) -> None:
    a = procedural_world(seed, 50.0, 0.5)
    b = load_world(f"procedural-{seed}-50-0.5")
    assert a.to_bytes() == b.to_bytes()
    c = procedural_world(seed + 10, 50.0, 0.5)
    assert not np.array_equal(
        a.cyl_xy[: min(a.n_cylinders, c.n_cylinders)], c.cyl_xy[: min(a.n_cylinders, c.n_cylinders)]
    )
    dense = procedural_world(seed, 50.0, 1.0)
    sparse = procedural_world(seed, 50.0, 0.1)
    assert dense.n_cylinders > 2 * sparse.n_cylinders


def test_unknown_world_name_is_an_error_listing_the_names() -> None:
    with pytest.raises(SimulationError, match="office"):
        load_world("atlantis")


@pytest.mark.parametrize("name", ["office", "plaza", "procedural-4-40-0.6"])
def test_world_save_load_round_trip(tmp_path: Path, name: str) -> None:
    w = load_world(name)
    path = w.save(tmp_path / f"{name}.npz")
    back = load_world(str(path))
    assert isinstance(back, World)
    assert back.to_bytes() == w.to_bytes()
    assert back.grid == w.grid and back.name == w.name
    assert np.array_equal(orthophoto(back), orthophoto(w))  # the texture is derived, same


def _members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _write(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


def test_world_loader_error_paths(tmp_path: Path) -> None:
    good = load_world("plaza").save(tmp_path / "good.npz")
    arrays = _members(good)
    with pytest.raises(WorldFormatError, match=r"missing\.npz"):
        read_world(tmp_path / "missing.npz")
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(WorldFormatError, match=r"trunc\.npz.*truncated"):
        read_world(tmp_path / "trunc.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(WorldFormatError, match=r"text\.npz"):
        read_world(tmp_path / "text.npz")
    for field in ("walls", "terrain", "cyl_radius", "meta"):
        bad = {k: v for k, v in arrays.items() if k != field}
        with pytest.raises(WorldFormatError, match=f"no_{field}.npz: missing field '{field}'"):
            read_world(_write(tmp_path / f"no_{field}.npz", bad))
    bad = dict(arrays, walls=np.zeros((3, 5)))
    with pytest.raises(WorldFormatError, match="'walls'"):
        read_world(_write(tmp_path / "shape.npz", bad))
    nan = arrays["cyl_radius"].copy()
    nan[0] = np.nan
    with pytest.raises(WorldFormatError, match=r"'cyl_radius'.*NaN"):
        read_world(_write(tmp_path / "nan.npz", dict(arrays, cyl_radius=nan)))
    bad = dict(arrays, cyl_height=arrays["cyl_height"][:-1])
    with pytest.raises(WorldFormatError, match="cyl_height"):
        read_world(_write(tmp_path / "len.npz", bad))
    meta = str(arrays["meta"]).replace('"schema_version": 1', '"schema_version": 99')
    with pytest.raises(WorldFormatError, match="schema_version"):
        read_world(_write(tmp_path / "ver.npz", dict(arrays, meta=np.array(meta))))
    with pytest.raises(WorldFormatError, match="meta"):
        read_world(_write(tmp_path / "meta.npz", dict(arrays, meta=np.array("{not json"))))
    assert zipfile.is_zipfile(good)


def test_world_raster_coarser_than_5cm_is_refused() -> None:
    b = WorldBuilder("coarse", 0, 0, 10, 10, resolution=0.1)
    b.wall(1, 1, 2, 2)
    with pytest.raises(Exception, match=r"0\.05"):
        b.build()


def _tiny_world() -> World:
    b = WorldBuilder("tiny", 0, 0, 20, 10, base="grass")
    b.box(0, 0, 5, 10, "water")
    b.box(5, 0, 8, 10, "stairs")
    b.cylinder(12.0, 5.0, 0.5, 15.0, "tree", canopy=2.0)
    b.cylinder(16.0, 5.0, 0.5, 5.0, "tree", canopy=2.0)
    b.wall(10.0, 1.0, 19.0, 1.0, 2.0)
    b.building([[14, 7], [18, 7], [18, 9], [14, 9]], 30.0)
    return b.build()


def test_ground_navigability_follows_terrain_and_clearance() -> None:
    w = _tiny_world()
    grid = GridSpec(0.1, 0.0, 0.0, 100, 200)
    nav = ground_navigable(w, grid)
    xs, ys = grid.cell_centres()
    terrain = w.terrain_at(np.stack([xs.ravel(), ys.ravel()], 1)).reshape(grid.shape)
    ok_terrain = np.isin(terrain, [class_code(c) for c in GROUND_NAVIGABLE_TERRAIN])
    assert not nav[~ok_terrain].any()  # water and stairs are never navigable
    d_tree = np.hypot(xs - 12.0, ys - 5.0) - 0.5
    d_wall = np.where(
        (xs >= 10) & (xs <= 19),
        np.abs(ys - 1.0),
        np.hypot(np.minimum(np.abs(xs - 10), np.abs(xs - 19)), ys - 1.0),
    )
    clear = (d_tree > GROUND_ROBOT_RADIUS + 0.01) & (d_wall > GROUND_ROBOT_RADIUS + 0.01)
    near = (d_tree < GROUND_ROBOT_RADIUS - 0.01) | (d_wall < GROUND_ROBOT_RADIUS - 0.01)
    assert not nav[near].any()
    region = (xs > 9) & (xs < 13.5) & (ys < 6.5) & ok_terrain
    assert np.all(nav[region & clear])


def test_aerial_navigability_blocks_only_tall_obstacles() -> None:
    w = _tiny_world()
    grid = GridSpec(0.1, 0.0, 0.0, 100, 200)
    nav = aerial_navigable(w, grid)
    cell = lambda x, y: nav[int(y / 0.1), int(x / 0.1)]  # noqa: E731
    assert cell(2.0, 5.0) == 1  # water: fine for aerial
    assert cell(12.0, 5.0) == 0 and cell(13.5, 5.0) == 0  # tall tree, inside its canopy
    assert cell(16.0, 5.0) == 1  # a 5 m tree is below the minimum altitude
    assert cell(16.0, 8.0) == 0  # 30 m building
    assert cell(12.0, 1.0) == 1  # 2 m wall
