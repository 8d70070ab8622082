"""Property-based fuzzing of the readers: whatever bytes they are given, they either
load or raise the package's format error; never another exception."""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from semslam.core.errors import FormatError, SemslamError
from semslam.core.run import load_run
from semslam.logs.carmen import load_carmen
from semslam.logs.victoria_park import load_victoria_park
from tests.core.runs import small_run

FUZZ = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture(scope="module")
def good_run() -> Iterator[Path]:
    tmp = Path(tempfile.mkdtemp(prefix="fuzz-run-"))
    small_run(tmp / "src", 0).save(tmp / "run")
    yield tmp / "run"
    shutil.rmtree(tmp, ignore_errors=True)


MEMBERS = [
    "run.json",
    "encoders.npz",
    "velocities.npz",
    "lidar.npz",
    "odometry.npz",
    "truth.npz",
    "camera_front.npz",
    "camera_front/000000.png",
]


@FUZZ
@given(member=st.sampled_from(MEMBERS), cut=st.floats(0.0, 1.0), junk=st.binary(max_size=64))
def test_run_loader_survives_truncated_and_corrupted_members(
    good_run: Path, member: str, cut: float, junk: bytes
) -> None:
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        shutil.copytree(good_run, run)
        data = (run / member).read_bytes()
        (run / member).write_bytes(data[: int(len(data) * cut)] + junk)
        try:
            loaded = load_run(run)
        except FormatError:
            return
        # it loaded: then every camera frame must decode or fail cleanly too
        for cam in loaded.cameras.values():
            for i in range(len(cam)):
                try:
                    cam.frame(i)
                except SemslamError:
                    pass


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 5)
    | st.floats(allow_nan=True)
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=10,
)


@FUZZ
@given(
    key=st.sampled_from(["schema_version", "platform", "sensors", "truth", "seed", "info"]),
    value=json_values,
)
def test_run_loader_survives_any_json_value_in_run_json(
    good_run: Path, key: str, value: object
) -> None:
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        shutil.copytree(good_run, run)
        meta = json.loads((run / "run.json").read_text())
        meta[key] = value
        (run / "run.json").write_text(json.dumps(meta))
        try:
            load_run(run)
        except FormatError:
            pass


carmen_line = st.one_of(
    st.builds(
        lambda n, rest: f"FLASER {n} " + " ".join(rest),
        st.integers(-2, 6),
        st.lists(st.sampled_from(["1.0", "0", "-1", "nan", "inf", "x", "1e9", "3.5"]), max_size=16),
    ),
    st.builds(
        lambda rest: "ODOM " + " ".join(rest),
        st.lists(st.sampled_from(["1", "2.5", "q"]), max_size=9),
    ),
    st.builds(
        lambda a, b: f"PARAM {a} {b}", st.text("abc_", max_size=5), st.text("0123.", max_size=4)
    ),
    st.text(max_size=30),
)


@FUZZ
@given(lines=st.lists(carmen_line, max_size=12))
def test_carmen_loader_raises_only_format_errors(lines: list[str]) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.log"
        p.write_text("\n".join(lines))
        try:
            load_carmen(p)
        except FormatError:
            pass


@FUZZ
@given(laser=st.binary(max_size=200), drs=st.text("0123456789. \n-", max_size=60))
def test_victoria_park_loader_raises_only_format_errors(laser: bytes, drs: str) -> None:
    import zipfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "vp.zip"
        with zipfile.ZipFile(p, "w") as z:
            z.writestr("LASER.txt", laser)
            z.writestr("DRS.txt", drs)
            z.writestr("GPS.txt", drs)
        try:
            load_victoria_park(p)
        except FormatError:
            pass


# --- the other readers: map bundle, nav2, world, configuration, rules, graph files, ROS
# bags, EuRoC folders. Each either loads or raises the error the CLI turns into one line.


def _mangle(path: Path, cut: float, junk: bytes) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * cut)] + junk)


@pytest.fixture(scope="module")
def good_bundle() -> Iterator[Path]:
    from tests.core.test_bundle import small_map

    tmp = Path(tempfile.mkdtemp(prefix="fuzz-map-"))
    small_map(0, landmarks=6, trajectory=8, shape=(12, 15)).save(tmp / "map")
    yield tmp / "map"
    shutil.rmtree(tmp, ignore_errors=True)


@FUZZ
@given(cut=st.floats(0.0, 1.0), junk=st.binary(max_size=64), which=st.integers(0, 100))
def test_map_bundle_loader_raises_only_format_errors(
    good_bundle: Path, cut: float, junk: bytes, which: int
) -> None:
    from semslam.core.bundle import load_map

    members = sorted(p.name for p in good_bundle.iterdir() if p.is_file())
    with tempfile.TemporaryDirectory() as d:
        m = Path(d) / "map"
        shutil.copytree(good_bundle, m)
        _mangle(m / members[which % len(members)], cut, junk)
        try:
            load_map(m)
        except FormatError:
            pass


yaml_values = st.one_of(
    st.sampled_from(["0.05", "-1", "0", "nan", "inf", "[0, 0, 0]", "[1]", "x", "1e400", ""]),
    st.text("0123456789.,-[] abc", max_size=12),
)


@FUZZ
@given(
    key=st.sampled_from(
        ["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"]
    ),
    value=yaml_values,
    cut=st.floats(0.0, 1.0),
)
def test_nav2_reader_raises_only_format_errors(
    good_bundle: Path, key: str, value: str, cut: float
) -> None:
    from semslam.core.bundle import load_nav2_map

    with tempfile.TemporaryDirectory() as d:
        m = Path(d) / "map"
        shutil.copytree(good_bundle, m)
        yml = m / "map.yaml"
        lines = [
            f"{key}: {value}" if ln.split(":")[0].strip() == key else ln
            for ln in yml.read_text().splitlines()
        ]
        yml.write_text("\n".join(lines) + "\n")
        _mangle(m / "map.pgm", 0.5 + cut / 2, b"")
        try:
            load_nav2_map(yml)
        except FormatError:
            pass


@pytest.fixture(scope="module")
def good_world() -> Iterator[Path]:
    from datasets_synthetic import load_world

    tmp = Path(tempfile.mkdtemp(prefix="fuzz-world-"))
    path = load_world("plaza").save(tmp / "plaza.npz")
    yield path
    shutil.rmtree(tmp, ignore_errors=True)


@FUZZ
@given(cut=st.floats(0.0, 1.0), junk=st.binary(max_size=64))
def test_world_reader_raises_only_format_errors(good_world: Path, cut: float, junk: bytes) -> None:
    from datasets_synthetic import read_world

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / good_world.name
        shutil.copy(good_world, p)
        _mangle(p, cut, junk)
        try:
            read_world(p)
        except FormatError:
            pass


toml_values = st.sampled_from(
    ['"ekf"', '"nope"', "1", "-1", "0", "1e9", "nan", "inf", "true", "[1, 2]", '""', "{}"]
)


@FUZZ
@given(
    section=st.sampled_from(
        ["backend", "backend.graph", "lidar.ransac", "pipeline", "pipeline.loops", "layers", "x"]
    ),
    key=st.sampled_from(
        ["name", "consensus", "keyframe_distance", "enabled", "resolution", "trials", "zzz"]
    ),
    value=toml_values,
    junk=st.text(max_size=10),
)
def test_config_loader_raises_only_config_errors(
    section: str, key: str, value: str, junk: str
) -> None:
    from semslam.config import load_config
    from semslam.core.errors import ConfigError

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.toml"
        p.write_text(f"[{section}]\n{key} = {value}\n{junk}\n")
        try:
            load_config(p)
        except ConfigError:
            pass


@FUZZ
@given(
    line=st.integers(0, 400),
    replacement=st.sampled_from(
        [
            'when = ["p_occupied >="]',
            'when = ["nosuchcue > 1"]',
            'terrain = "lava"',
            'navigable = { submarine = "yes" }',
            "confidence = 7",
            'name = "unobserved"',
            "[[platform]]",
            "[[rule]]",
            "radius = -1",
            '"',
            "",
        ]
    ),
)
def test_rules_parser_raises_only_rules_errors(line: int, replacement: str) -> None:
    from perception.regions.rules import RulesError, default_rules_text, parse_rules

    lines = default_rules_text().splitlines()
    lines[line % len(lines)] = replacement
    try:
        parse_rules("\n".join(lines), "fuzzed.toml")
    except RulesError:
        pass


graph_token = st.sampled_from(["0", "1", "2", "-1", "0.5", "nan", "inf", "1e999", "x", "99"])
g2o_line = st.builds(
    lambda tag, toks: " ".join([tag, *toks]),
    st.sampled_from(["VERTEX_SE2", "EDGE_SE2", "EDGE_SE2_XY", "VERTEX_XY", "FIX", "BOGUS"]),
    st.lists(graph_token, max_size=13),
)
planar_line = st.builds(
    lambda tag, toks: " ".join([tag, *toks]),
    st.sampled_from(["ODOMETRY", "LANDMARK", "BOGUS"]),
    st.lists(graph_token, max_size=10),
)


@FUZZ
@given(lines=st.lists(g2o_line, max_size=10), planar=st.lists(planar_line, max_size=10))
def test_graph_file_loaders_raise_only_their_errors(lines: list[str], planar: list[str]) -> None:
    from mapping.errors import MappingError
    from mapping.io.g2o import load_g2o
    from mapping.io.gtsam_planar import load_gtsam_planar

    with tempfile.TemporaryDirectory() as d:
        g = Path(d) / "x.g2o"
        g.write_text("\n".join(lines))
        t = Path(d) / "x.txt"
        t.write_text("\n".join(planar))
        for load, path in ((load_g2o, g), (load_gtsam_planar, t)):
            try:
                load(path)
            except (FormatError, MappingError):
                pass


@pytest.fixture(scope="module")
def real_bag() -> Path:
    from tests.conftest import shared_data

    return shared_data("rosbag", "laser_scan_matcher_demo.bag")


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cut=st.floats(0.0, 1.0), junk=st.binary(max_size=64), at=st.floats(0.0, 1.0))
def test_rosbag_loader_raises_only_format_errors(
    real_bag: Path, cut: float, junk: bytes, at: float
) -> None:
    from semslam.logs.rosbag import load_rosbag

    data = bytearray(real_bag.read_bytes())
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.bag"
        # a truncated bag, or one with a burst of garbage somewhere inside
        if cut < 0.5:
            p.write_bytes(bytes(data[: int(len(data) * cut * 2)]) + junk)
        else:
            i = int(at * (len(data) - len(junk)))
            data[i : i + len(junk)] = junk
            p.write_bytes(bytes(data))
        try:
            load_rosbag(p)
        except FormatError:
            pass


@pytest.fixture(scope="module")
def small_euroc() -> Iterator[Path]:
    from tests.conftest import shared_data

    src = shared_data("euroc_v1_01_easy")
    tmp = Path(tempfile.mkdtemp(prefix="fuzz-euroc-"))
    for cam in ("cam0", "cam1"):
        (tmp / "euroc" / cam / "data").mkdir(parents=True)
        shutil.copy(src / cam / "sensor.yaml", tmp / "euroc" / cam / "sensor.yaml")
        for f in sorted((src / cam / "data").glob("*.png"))[:3]:
            shutil.copy(f, tmp / "euroc" / cam / "data" / f.name)
    shutil.copy(src / "frames_groundtruth.csv", tmp / "euroc" / "frames_groundtruth.csv")
    yield tmp / "euroc"
    shutil.rmtree(tmp, ignore_errors=True)


@FUZZ
@given(
    member=st.sampled_from(["cam0/sensor.yaml", "frames_groundtruth.csv", "cam1/data/png"]),
    cut=st.floats(0.0, 1.0),
    junk=st.binary(max_size=64),
)
def test_euroc_loader_raises_only_format_errors(
    small_euroc: Path, member: str, cut: float, junk: bytes
) -> None:
    from semslam.logs.euroc import load_euroc

    with tempfile.TemporaryDirectory() as d:
        e = Path(d) / "euroc"
        shutil.copytree(small_euroc, e)
        target = (
            sorted((e / "cam1" / "data").glob("*.png"))[0] if member.endswith("png") else e / member
        )
        _mangle(target, cut, junk)
        try:
            run = load_euroc(e)
            for cam in run.cameras.values():
                for i in range(len(cam)):
                    cam.frame(i)
        except SemslamError:
            pass
