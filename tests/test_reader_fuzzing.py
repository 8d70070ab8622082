"""Property-based fuzzing of the readers: whatever bytes they are given, they either
load or raise the package's format error; never another exception."""

from __future__ import annotations

import json
import shutil
import tempfile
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
def good_run() -> Path:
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
