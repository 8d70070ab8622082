"""The map bundle: lossless round trips of every reader/writer pair, nav2 semantics checked
by an independent reader, schema migration, and one test per kind of bad input."""

from __future__ import annotations

import json
import math
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from semslam.core import bundle as B
from semslam.core.classes import OBJECT_CLASSES, class_code, object_code
from semslam.core.errors import MapFormatError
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
from semslam.core.observations import LandmarkKind
from semslam.core.records import Trajectory


def small_map(
    seed: int = 0,
    platforms: tuple[str, ...] = ("aerial", "ground"),
    landmarks: int = 12,
    descriptors: bool = True,
    trajectory: int = 30,
    shape: tuple[int, int] = (37, 53),
    resolution: float = 0.05,
) -> LabelledMap:
    rng = np.random.default_rng(seed)
    grid = GridSpec(resolution, rng.uniform(-20, 0), rng.uniform(-20, 0), *shape)
    observed = rng.random(shape) < 0.8
    occ = rng.random(shape).astype(np.float32)
    nav = {p: rng.integers(-1, 2, shape).astype(np.int8) for p in platforms}
    navc = {p: rng.random(shape).astype(np.float32) for p in platforms}
    layers = SemanticLayers(
        grid,
        occ,
        observed,
        rng.integers(0, 12, shape).astype(np.uint8),
        rng.random(shape).astype(np.float32),
        nav,
        navc,
        rng.integers(-1, 3, shape).astype(np.int16),
        ("a", "b", "c"),
    )
    n = landmarks
    kind = rng.choice(
        [int(LandmarkKind.CYLINDER), int(LandmarkKind.LINE), int(LandmarkKind.VISUAL)], n
    )
    xy = rng.uniform(-10, 10, (n, 2))
    xy2 = np.where((kind == LandmarkKind.LINE)[:, None], rng.uniform(-10, 10, (n, 2)), xy)
    a = rng.normal(size=(n, 2, 2)) * 0.01
    cov = a @ np.transpose(a, (0, 2, 1))
    has = (kind == LandmarkKind.VISUAL) & descriptors
    lms = MapLandmarks(
        rng.permutation(1000)[:n],
        kind,
        rng.integers(0, len(OBJECT_CLASSES), n),
        xy,
        xy2,
        rng.uniform(0, 0.5, n),
        cov,
        np.where(has[:, None], rng.integers(0, 256, (n, 32)), 0).astype(np.uint8),
        has,
    )
    stamps = np.cumsum(rng.integers(1, 10**9, trajectory)).astype(np.int64)
    poses = np.c_[rng.uniform(-5, 5, (trajectory, 2)), rng.uniform(-math.pi, math.pi, trajectory)]
    traj = Trajectory(stamps, poses)
    m = min(trajectory, 10)
    edges = (
        np.c_[rng.integers(0, max(m, 1), 2 * m), rng.integers(0, max(m, 1), 2 * m)]
        if m
        else np.zeros((0, 2))
    )
    e = edges.shape[0]
    info = np.tile(np.eye(3), (e, 1, 1)) * rng.uniform(1, 100, (e, 1, 1))
    info[:, 0, 1] = info[:, 1, 0] = 0.3
    pg = PoseGraph(poses[:m], edges, rng.normal(size=(e, 3)), info)
    prov = {
        "inputs": [{"robot": "r1", "run": "run-a", "platform": "ground"}],
        "note": [1, 2.5, "x"],
    }
    return LabelledMap(layers, lms, traj, pg, "map", prov)


def assert_maps_equal(a: LabelledMap, b: LabelledMap) -> None:
    assert a.grid == b.grid
    assert a.frame == b.frame
    assert a.provenance == b.provenance
    la, lb = a.layers, b.layers
    for k in ("occupancy", "observed", "terrain", "terrain_confidence", "rule"):
        x, y = getattr(la, k), getattr(lb, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert la.rule_names == lb.rule_names
    assert la.platforms == lb.platforms
    for p in la.platforms:
        assert np.array_equal(la.navigable[p], lb.navigable[p])
        assert np.array_equal(la.navigable_confidence[p], lb.navigable_confidence[p])
    for k in (
        "ids",
        "kind",
        "cls",
        "xy",
        "xy2",
        "radius",
        "covariance",
        "descriptor",
        "has_descriptor",
    ):
        assert np.array_equal(getattr(a.landmarks, k), getattr(b.landmarks, k)), k
    assert np.array_equal(a.trajectory.stamps, b.trajectory.stamps)
    assert np.array_equal(a.trajectory.poses, b.trajectory.poses)
    for k in ("poses", "edges", "measurements", "information"):
        assert np.array_equal(getattr(a.pose_graph, k), getattr(b.pose_graph, k)), k


# --- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"platforms": ()},
        {"platforms": ("ground",), "descriptors": False},
        {"landmarks": 0, "trajectory": 0},
        {"shape": (1, 1), "resolution": 0.5},
    ],
)
def test_save_load_round_trip_is_lossless(
    tmp_path: Path, seed: int, options: dict[str, Any]
) -> None:
    m = small_map(seed, **options)
    out = m.save(tmp_path / "bundle")
    assert out == tmp_path / "bundle"
    assert_maps_equal(m, B.load_map(out))
    assert_maps_equal(m, B.load_map(out / "manifest.json"))


def test_save_replaces_an_existing_bundle_and_leaves_no_temporary_folders(tmp_path: Path) -> None:
    B.save_map(small_map(0), tmp_path / "m")
    m1 = small_map(1)
    B.save_map(m1, tmp_path / "m")
    assert_maps_equal(m1, B.load_map(tmp_path / "m"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_failed_save_leaves_nothing_behind(tmp_path: Path) -> None:
    m = small_map(0)
    bad = LabelledMap(m.layers, m.landmarks, m.trajectory, m.pose_graph, "map", {"x": object()})
    with pytest.raises(MapFormatError, match=r"manifest\.json"):
        B.save_map(bad, tmp_path / "m")
    assert list(tmp_path.iterdir()) == []


def test_manifest_names_frames_grid_classes_and_provenance(tmp_path: Path) -> None:
    m = small_map(3)
    doc = json.loads((B.save_map(m, tmp_path / "m") / "manifest.json").read_text())
    assert doc["schema_version"] == B.BUNDLE_SCHEMA_VERSION
    assert doc["resolution"] == m.grid.resolution
    assert doc["origin"] == [m.grid.origin_x, m.grid.origin_y, 0.0]
    assert doc["frames"]["map"] == "map"
    assert [c["name"] for c in doc["terrain_classes"]][:3] == ["unknown", "floor", "pavement"]
    assert doc["object_classes"] == list(OBJECT_CLASSES)
    assert doc["provenance"]["inputs"][0]["robot"] == "r1"
    assert set(doc["keepout"]) == {"aerial", "ground"}


@pytest.mark.parametrize("with_stamps", [True, False])
@pytest.mark.parametrize("n", [0, 1, 25])
def test_tum_round_trip(tmp_path: Path, with_stamps: bool, n: int) -> None:
    rng = np.random.default_rng(n)
    poses = np.c_[rng.normal(size=(n, 2)) * 100, rng.uniform(-math.pi, math.pi, n)]
    stamps = np.cumsum(rng.integers(1, 10**10, n)).astype(np.int64) - 10**9
    B.write_tum(tmp_path / "t.tum", poses, stamps if with_stamps else None)
    st, p = B.read_tum(tmp_path / "t.tum")
    assert np.array_equal(st, stamps if with_stamps else np.arange(n) * 10**9)
    assert np.array_equal(p[:, :2], poses[:, :2])
    d = np.angle(np.exp(1j * (p[:, 2] - poses[:, 2])))
    assert np.all(np.abs(d) < 1e-12)


def test_tum_lines_are_what_evo_reads(tmp_path: Path) -> None:
    B.write_tum(tmp_path / "t.tum", [[1.0, 2.0, math.pi / 2]], [1_500_000_000])
    rows = [ln for ln in (tmp_path / "t.tum").read_text().splitlines() if not ln.startswith("#")]
    vals = [float(v) for v in rows[0].split()]
    assert len(vals) == 8
    assert vals[:4] == [1.5, 1.0, 2.0, 0.0]
    assert vals[4:7] == pytest.approx([0.0, 0.0, math.sqrt(0.5)])
    assert vals[7] == pytest.approx(math.sqrt(0.5))


@pytest.mark.parametrize("seed", [0, 1])
def test_g2o_round_trip(tmp_path: Path, seed: int) -> None:
    pg = small_map(seed).pose_graph
    B.write_g2o(tmp_path / "g.g2o", pg)
    back = B.read_g2o(tmp_path / "g.g2o")
    for k in ("poses", "edges", "measurements", "information"):
        assert np.array_equal(getattr(pg, k), getattr(back, k)), k
    text = (tmp_path / "g.g2o").read_text().splitlines()
    edge = next(ln for ln in text if ln.startswith("EDGE_SE2")).split()
    assert len(edge) == 12  # i j dx dy dth + 6 upper-triangle entries


@pytest.mark.parametrize("descriptors", [True, False])
def test_landmarks_geojson_round_trip(tmp_path: Path, descriptors: bool) -> None:
    lms = small_map(4, descriptors=descriptors, landmarks=30).landmarks
    B.write_landmarks_geojson(tmp_path / "l.geojson", lms)
    back = B.read_landmarks_geojson(tmp_path / "l.geojson")
    for k in (
        "ids",
        "kind",
        "cls",
        "xy",
        "xy2",
        "radius",
        "covariance",
        "descriptor",
        "has_descriptor",
    ):
        assert np.array_equal(getattr(lms, k), getattr(back, k)), k
    doc = json.loads((tmp_path / "l.geojson").read_text())
    types = {f["properties"]["kind"]: f["geometry"]["type"] for f in doc["features"]}
    assert types.get("line", "LineString") == "LineString"
    assert types.get("cylinder", "Point") == "Point"
    for f in doc["features"]:
        assert {"class", "covariance", "descriptor_ref", "radius"} <= set(f["properties"])


@pytest.mark.parametrize("holes", [0, 1])
def test_regions_geojson_round_trip(tmp_path: Path, holes: int) -> None:
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    regs = [
        B.Region(
            square + k,
            class_code("grass"),
            {"ground": NAV_YES, "aerial": NAV_UNKNOWN, "x": NAV_NO},
            "grass-is-fine",
            0.75,
            tuple(square * 0.25 + 1 + k for _ in range(holes)),
            k,
        )
        for k in range(3)
    ]
    B.write_regions_geojson(tmp_path / "r.geojson", regs)
    back = B.read_regions_geojson(tmp_path / "r.geojson")
    assert len(back) == 3
    for r, s in zip(regs, back, strict=True):
        assert np.array_equal(r.exterior, s.exterior)
        assert len(s.holes) == holes
        assert (r.terrain, dict(r.navigable), r.rule, r.confidence, r.id) == (
            s.terrain,
            dict(s.navigable),
            s.rule,
            s.confidence,
            s.id,
        )
    feat = json.loads((tmp_path / "r.geojson").read_text())["features"][0]
    assert feat["geometry"]["type"] == "Polygon"
    assert feat["properties"]["navigable"] == {"aerial": None, "ground": True, "x": False}
    assert feat["geometry"]["coordinates"][0][0] == feat["geometry"]["coordinates"][0][-1]


def test_save_map_writes_given_regions_as_dicts_or_records(tmp_path: Path) -> None:
    sq = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
    regs: list[Any] = [
        {"exterior": sq, "terrain": 4, "navigable": {"ground": 1}, "rule": "r"},
        B.Region(np.array(sq), 7, {"ground": 0}, "water"),
    ]
    out = B.save_map(small_map(0), tmp_path / "m", regions=regs)
    back = B.read_regions_geojson(out / "regions.geojson")
    assert [r.terrain for r in back] == [4, 7]
    with pytest.raises(MapFormatError, match="regions"):
        B.save_map(small_map(0), tmp_path / "n", regions=[{"terrain": 1}])


# --- nav2 -----------------------------------------------------------------------------------


def map_server_load(yaml_path: Path) -> tuple[dict[str, Any], np.ndarray]:
    """An independent reader of nav2 maps following map_server's loadMapFromFile: PyYAML for
    the yaml, its own PGM parser; returns the OccupancyGrid data (row 0 = bottom)."""
    meta = yaml.safe_load(yaml_path.read_text())
    raw = (yaml_path.parent / meta["image"]).read_bytes()
    parts = raw.split(maxsplit=4)  # b"P5", width, height, maxval, data (no comments here)
    header = [p for p in raw.split(b"\n", 4)[:4] if not p.startswith(b"#")]
    assert header[0] == b"P5"
    w, h = (int(v) for v in header[1].split())
    data = raw[-w * h :]
    assert int(header[2]) == 255
    img = np.frombuffer(data, np.uint8).reshape(h, w)
    del parts
    out = np.empty((h, w), np.int8)
    for y in range(h):
        for x in range(w):
            shade = float(img[y, x])
            occ = (shade if meta["negate"] else 255.0 - shade) / 255.0
            if occ > meta["occupied_thresh"]:
                v = 100
            elif occ < meta["free_thresh"]:
                v = 0
            else:
                v = -1
            out[h - y - 1, x] = v  # msg.data[width * (height - y - 1) + x]
    return meta, out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nav2_map_read_by_an_independent_map_server_reader_gives_the_same_cells(
    tmp_path: Path, seed: int
) -> None:
    m = small_map(seed, shape=(23, 31))
    out = B.save_map(m, tmp_path / "m")
    meta, cells = map_server_load(out / "map.yaml")
    assert meta["mode"] == "trinary"
    assert meta["resolution"] == m.grid.resolution
    assert meta["origin"] == [m.grid.origin_x, m.grid.origin_y, 0.0]
    assert (meta["occupied_thresh"], meta["free_thresh"]) == (0.65, 0.25)
    occ, seen = m.layers.occupancy, m.layers.observed
    expected = np.where(~seen, -1, np.where(occ > 0.65, 100, np.where(occ < 0.25, 0, -1)))
    assert np.array_equal(cells, expected)
    # a cell's world position: row r covers y in [oy + r res, oy + (r + 1) res)
    r, c = 5, 7
    xy = m.grid.cell_to_world(np.array([[r, c]]))[0]
    assert xy[0] == pytest.approx(meta["origin"][0] + (c + 0.5) * meta["resolution"])
    assert xy[1] == pytest.approx(meta["origin"][1] + (r + 0.5) * meta["resolution"])
    for p in m.layers.platforms:
        kmeta, kcells = map_server_load(out / f"keepout_{p}.yaml")
        nav = m.layers.navigable[p]
        assert np.array_equal(kcells, np.where(nav == NAV_NO, 100, np.where(nav == NAV_YES, 0, -1)))
        assert kmeta["resolution"] == meta["resolution"]


def _write_text_pgm(path: Path, img: np.ndarray, maxval: int = 255) -> None:
    body = "\n".join(" ".join(str(int(v)) for v in row) for row in img)
    path.write_text(f"P2\n# written by a test\n{img.shape[1]} {img.shape[0]}\n{maxval}\n{body}\n")


@pytest.mark.parametrize("negate", [0, 1])
@pytest.mark.parametrize("ascii_pgm", [True, False])
def test_load_nav2_map_imports_a_foreign_map_as_a_prior(
    tmp_path: Path, negate: int, ascii_pgm: bool
) -> None:
    img = np.array([[0, 254, 205, 128], [255, 10, 100, 240]], np.uint8)
    if ascii_pgm:
        _write_text_pgm(tmp_path / "f.pgm", img)
    else:
        (tmp_path / "f.pgm").write_bytes(b"P5\n# c\n4 2\n255\n" + img.tobytes())
    (tmp_path / "f.yaml").write_text(
        f"image: f.pgm\nresolution: 0.5  # m\norigin: [-1.0, 2, 0]\nnegate: {negate}\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    m = B.load_nav2_map(tmp_path / "f.yaml")
    assert m.grid == GridSpec(0.5, -1.0, 2.0, 2, 4)
    p = (img.astype(float) if negate else 255.0 - img) / 255.0
    exp = np.where(p > 0.65, 100, np.where(p < 0.196, 0, -1))[::-1]
    got = np.where(~m.layers.observed, -1, np.where(m.layers.occupancy > 0.5, 100, 0))
    assert np.array_equal(got, exp)


def test_write_nav2_and_read_nav2_agree_with_trinary_from_layers(tmp_path: Path) -> None:
    m = small_map(5)
    y, _ = B.write_nav2(tmp_path, m.layers, stem="occ")
    nav = B.read_nav2(y)
    assert nav.grid == m.grid
    assert np.array_equal(nav.cells, B.trinary_from_layers(m.layers))


# --- migration ------------------------------------------------------------------------------


def write_version0_bundle(root: Path, version: Any = 0) -> dict[str, np.ndarray]:
    """A schema-0 bundle as an older semslam wrote it (built by hand, not by save_map)."""
    root.mkdir()
    rng = np.random.default_rng(7)
    occ = rng.random((6, 9))
    occ[0, :3] = -1.0  # unseen
    arrays = {
        "occupancy": occ,
        "terrain": rng.integers(0, 12, (6, 9)).astype(np.uint8),
        "navigable_ground": rng.integers(-1, 2, (6, 9)).astype(np.int8),
        "landmarks_xy": rng.normal(size=(4, 2)),
        "landmarks_cls": np.array([2, 2, 1, 3], np.int16),
        "landmarks_kind": np.array([0, 0, 2, 0], np.int8),
        "landmarks_radius": np.array([0.2, 0.3, 0.0, 0.1]),
        "trajectory_stamps": np.array([1, 2, 3], np.int64),
        "trajectory_poses": rng.normal(size=(3, 3)),
    }
    np.savez(root / "layers.npz", **arrays)  # type: ignore[arg-type]
    (root / "manifest.json").write_text(
        json.dumps(
            {
                "version": version,
                "resolution": 0.2,
                "origin": [1.0, -2.0],
                "shape": [6, 9],
                "platforms": ["ground"],
                "provenance": {"robot": "old"},
            }
        )
    )
    return arrays


def test_version_0_bundle_is_migrated_on_load(tmp_path: Path) -> None:
    arrays = write_version0_bundle(tmp_path / "old")
    m = B.load_map(tmp_path / "old")
    assert m.grid == GridSpec(0.2, 1.0, -2.0, 6, 9)
    assert m.provenance["migrated_from_schema"] == 0
    assert not m.layers.observed[0, :3].any() and m.layers.observed[1:].all()
    assert np.allclose(m.layers.occupancy[1:], arrays["occupancy"][1:])
    assert np.array_equal(m.layers.navigable["ground"], arrays["navigable_ground"])
    assert np.array_equal(m.landmarks.xy, arrays["landmarks_xy"])
    assert len(m.trajectory) == 3
    # a migrated map saves as the current version and round-trips
    out = m.save(tmp_path / "new")
    assert (
        json.loads((out / "manifest.json").read_text())["schema_version"] == B.BUNDLE_SCHEMA_VERSION
    )
    assert_maps_equal(m, B.load_map(out))


def test_version_0_bundle_missing_a_field_fails_naming_the_version(tmp_path: Path) -> None:
    write_version0_bundle(tmp_path / "old")
    doc = json.loads((tmp_path / "old" / "manifest.json").read_text())
    del doc["shape"]
    (tmp_path / "old" / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(MapFormatError, match=r"manifest.json: schema version 0"):
        B.load_map(tmp_path / "old")


@pytest.mark.parametrize("version", [2, 99, -1, "1", None, True])
def test_unknown_schema_version_fails_naming_the_version(tmp_path: Path, version: Any) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    doc = json.loads((out / "manifest.json").read_text())
    doc["schema_version"] = version
    (out / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(
        MapFormatError, match=rf"manifest.json: unsupported schema version {version!r}"
    ):
        B.load_map(out)


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "member",
    [
        "manifest.json",
        "layers.npz",
        "map.yaml",
        "map.pgm",
        "keepout_ground.yaml",
        "keepout_aerial.pgm",
        "landmarks.geojson",
        "regions.geojson",
        "trajectory.tum",
        "pose_graph.g2o",
    ],
)
def test_bundle_with_a_missing_member_fails_naming_it(tmp_path: Path, member: str) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    (out / member).unlink()
    with pytest.raises(MapFormatError, match=member.replace(".", r"\.")):
        B.load_map(out)


def test_missing_folder_fails(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="no such map bundle"):
        B.load_map(tmp_path / "nope")


def _rewrite_npz(path: Path, **changes: Any) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"occupancy": np.full((37, 53), np.nan, np.float32)}, "NaN"),
        ({"occupancy": np.zeros((3, 3), np.float32)}, "occupancy: expected shape"),
        ({"occupancy": np.full((37, 53), 2.0, np.float32)}, r"outside \[0, 1\]"),
        ({"occupancy": np.zeros((37, 53), np.int32)}, "floating point"),
        ({"terrain_confidence": None}, "missing array 'terrain_confidence'"),
        ({"navigable_1": np.full((37, 53), 5, np.int8)}, "navigable 'ground'"),
        ({"landmarks_xy": np.zeros((3, 2))}, "landmarks.xy: expected shape"),
        ({"trajectory_stamps": np.arange(30)[::-1].copy()}, "not increasing"),
        ({"pose_graph_edges": np.full((20, 2), 99)}, "pose that does not exist"),
        ({"rule": np.full((37, 53), 9, np.int16)}, "rule_names"),
    ],
)
def test_corrupt_layer_fails_naming_layers_npz(
    tmp_path: Path, change: dict[str, Any], message: str
) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    _rewrite_npz(out / "layers.npz", **change)
    with pytest.raises(MapFormatError, match=rf"layers\.npz: .*{message}"):
        B.load_map(out)


@pytest.mark.parametrize("cut", [0, 100, -1000])
def test_truncated_layers_npz_fails(tmp_path: Path, cut: int) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    data = (out / "layers.npz").read_bytes()
    (out / "layers.npz").write_bytes(data[:cut])
    with pytest.raises(MapFormatError, match=r"layers\.npz: corrupt or truncated"):
        B.load_map(out)
    assert zipfile  # the format is a zip archive


def test_mismatched_resolution_in_map_yaml_fails_naming_it(tmp_path: Path) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    y = out / "map.yaml"
    y.write_text(y.read_text().replace("resolution: 0.05", "resolution: 0.1"))
    with pytest.raises(MapFormatError, match=r"map\.yaml: resolution 0.1 does not match"):
        B.load_map(out)


def test_manifest_resolution_disagreeing_with_grid_fails(tmp_path: Path) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    doc = json.loads((out / "manifest.json").read_text())
    doc["resolution"] = 0.1
    (out / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(MapFormatError, match=r"manifest\.json: resolution 0.1 disagrees"):
        B.load_map(out)


@pytest.mark.parametrize(
    ("member", "mangle", "message"),
    [
        ("manifest.json", lambda s: s[:-20], "not valid JSON"),
        ("map.pgm", lambda s: s[:-10], "truncated PGM data"),
        ("map.pgm", lambda s: "P6" + s[2:], "not a PGM"),
        ("map.yaml", lambda s: s.replace("origin", "orig"), "missing field 'origin'"),
        ("map.yaml", lambda s: s + "bad line\n", "expected 'key: value'"),
        ("map.yaml", lambda s: s.replace(", 0.0]", ", 0.5]"), "rotated maps"),
        ("keepout_ground.pgm", lambda s: s[:-1] + "\x00", "keepout mask disagrees"),
        ("landmarks.geojson", lambda s: '{"type": "Feature"}', "not a GeoJSON FeatureCollection"),
        ("regions.geojson", lambda s: s[:5], "not valid JSON"),
        ("trajectory.tum", lambda s: s + "1 2 3\n", "expected 8 columns"),
        ("trajectory.tum", lambda s: s + "0.1 0 0 0 0 0 0 1\n", "not increasing"),
        ("trajectory.tum", lambda s: s + "99 nan 0 0 0 0 0 1\n", "NaN"),
        ("pose_graph.g2o", lambda s: s + "EDGE_SE2 0 999 0 0 0 1 0 0 1 0 1\n", "missing vertex"),
        ("pose_graph.g2o", lambda s: s + "VERTEX_SE2 0 x 0 0\n", "line"),
    ],
)
def test_malformed_member_fails_naming_it(
    tmp_path: Path, member: str, mangle: Any, message: str
) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    p = out / member
    p.write_bytes(mangle(p.read_bytes().decode("latin-1")).encode("latin-1"))
    with pytest.raises(MapFormatError, match=rf"{member.replace('.', '[.]')}: .*{message}"):
        B.load_map(out)


def test_pgm_cells_disagreeing_with_layers_fail(tmp_path: Path) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    data = bytearray((out / "map.pgm").read_bytes())
    data[-1] = 0 if data[-1] != 0 else 254
    (out / "map.pgm").write_bytes(bytes(data))
    with pytest.raises(MapFormatError, match=r"map\.pgm: cells disagree"):
        B.load_map(out)


def test_bundle_with_a_renumbered_class_table_is_mapped_by_name(tmp_path: Path) -> None:
    m = small_map(0)
    out = B.save_map(m, tmp_path / "m")
    doc = json.loads((out / "manifest.json").read_text())
    # an older writer whose table had "grass" and "road" swapped, and objects reversed
    for row in doc["terrain_classes"]:
        if row["name"] == "grass":
            row["name"] = "road"
        elif row["name"] == "road":
            row["name"] = "grass"
    doc["object_classes"] = list(reversed(OBJECT_CLASSES))
    (out / "manifest.json").write_text(json.dumps(doc))
    back = B.load_map(out)
    g, r = class_code("grass"), class_code("road")
    assert np.array_equal(back.layers.terrain == g, m.layers.terrain == r)
    assert np.array_equal(back.landmarks.cls, len(OBJECT_CLASSES) - 1 - m.landmarks.cls)
    assert object_code("tree") == 2


def test_bundle_with_an_unknown_class_name_fails(tmp_path: Path) -> None:
    out = B.save_map(small_map(0), tmp_path / "m")
    doc = json.loads((out / "manifest.json").read_text())
    doc["terrain_classes"][4]["name"] = "lava"
    (out / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(MapFormatError, match=r"manifest\.json: terrain class 'lava'"):
        B.load_map(out)


def test_copy_of_a_bundle_loads_elsewhere(tmp_path: Path) -> None:
    m = small_map(2)
    out = B.save_map(m, tmp_path / "m")
    shutil.copytree(out, tmp_path / "copy")
    assert_maps_equal(m, B.load_map(tmp_path / "copy"))


def test_save_map_accepts_region_objects_with_polygon_attributes(tmp_path: Path) -> None:
    from types import SimpleNamespace

    ring = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    hole = ring * 0.25 + 0.5
    reg = SimpleNamespace(
        polygon=ring,
        holes=(hole,),
        terrain=5,
        navigable={"ground": NAV_NO},
        rule="gravel",
        area=4.0,
    )
    out = B.save_map(small_map(0), tmp_path / "m", regions=[reg])
    (back,) = B.read_regions_geojson(out / "regions.geojson")
    assert np.array_equal(back.exterior, ring) and np.array_equal(back.holes[0], hole)
    assert (back.terrain, dict(back.navigable), back.rule) == (5, {"ground": NAV_NO}, "gravel")
    with pytest.raises(MapFormatError, match=r"regions\[0\]"):
        B.save_map(small_map(0), tmp_path / "n", regions=[SimpleNamespace(terrain=1)])


@pytest.mark.parametrize("mode", ["scale", "raw", "bogus"])
def test_load_nav2_map_other_modes(tmp_path: Path, mode: str) -> None:
    img = np.array([[0, 100, 200, 254]], np.uint8)
    (tmp_path / "f.pgm").write_bytes(b"P5\n4 1\n255\n" + img.tobytes())
    (tmp_path / "f.yaml").write_text(
        f"image: f.pgm\nmode: {mode}\nresolution: 1.0\norigin: [0, 0, 0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.25\n"
    )
    if mode == "bogus":
        with pytest.raises(MapFormatError, match=r"f\.yaml: .*mode must be"):
            B.read_nav2(tmp_path / "f.yaml")
        return
    nav = B.read_nav2(tmp_path / "f.yaml")
    if mode == "scale":
        p = (255.0 - img[0]) / 255.0  # 1.0, 0.61, 0.22, 0.004
        assert nav.cells[0].tolist() == [100, round(99 * (p[1] - 0.25) / 0.4), 0, 0]
        m = B.load_nav2_map(tmp_path / "f.yaml")
        assert m.layers.occupancy[0, 1] == pytest.approx(p[1], abs=1e-6)
    else:
        assert nav.cells[0].tolist() == [0, 100, 100, 100]  # raw: the value, clipped to 100


def test_the_python_examples_in_docs_bundle_md_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import re

    doc = (Path(__file__).resolve().parents[2] / "docs" / "bundle.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, "docs/bundle.md", "exec"), {})
    assert (tmp_path / "ground" / "manifest.json").is_file()
