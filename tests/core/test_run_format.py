"""Run folder: lossless round trip, determinism, and one clear error per kind of bad input."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from semslam.core.errors import RunFormatError
from semslam.core.records import Trajectory
from semslam.core.run import load_run
from tests.core.runs import small_run


def _equal_runs(a, b) -> None:  # type: ignore[no-untyped-def]
    assert (
        a.platform == b.platform and a.robot == b.robot and a.seed == b.seed and a.world == b.world
    )
    for name in ("stamps", "left", "right"):
        assert np.array_equal(getattr(a.encoders, name), getattr(b.encoders, name))
    assert a.encoders.metres_per_tick == b.encoders.metres_per_tick
    assert np.array_equal(a.velocities.linear, b.velocities.linear)
    assert np.array_equal(a.lidar.ranges, b.lidar.ranges)
    assert a.lidar.spec == b.lidar.spec
    assert np.array_equal(a.odometry.poses, b.odometry.poses)
    assert np.array_equal(a.altimeter.altitude, b.altimeter.altitude)
    for name in a.cameras:
        ca, cb = a.cameras[name], b.cameras[name]
        assert np.array_equal(ca.stamps, cb.stamps)
        assert np.allclose(ca.model.K, cb.model.K)
        for i in range(len(ca)):
            assert np.array_equal(ca.frame(i).image, cb.frame(i).image)
    ta, tb = a.truth, b.truth
    assert np.array_equal(ta.trajectory.poses, tb.trajectory.poses)
    assert np.array_equal(ta.landmarks.xy2, tb.landmarks.xy2)
    assert np.array_equal(ta.terrain, tb.terrain)
    assert ta.grid == tb.grid
    assert set(ta.navigable) == set(tb.navigable)
    assert np.array_equal(ta.beam_hits, tb.beam_hits)
    assert dict(a.info) == dict(b.info)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_run_round_trips_losslessly(tmp_path: Path, seed: int) -> None:
    run = small_run(tmp_path, seed)
    run.save(tmp_path / "run")
    _equal_runs(run, load_run(tmp_path / "run"))
    # and the loaded run saves to the same bytes again
    load_run(tmp_path / "run").save(tmp_path / "again")
    for f in (tmp_path / "run").rglob("*"):
        if f.is_file():
            assert (
                f.read_bytes()
                == (tmp_path / "again" / f.relative_to(tmp_path / "run")).read_bytes()
            ), f


def test_same_run_gives_byte_identical_files(tmp_path: Path) -> None:
    small_run(tmp_path / "a", 5).save(tmp_path / "ra")
    small_run(tmp_path / "b", 5).save(tmp_path / "rb")
    files = sorted(
        p.relative_to(tmp_path / "ra") for p in (tmp_path / "ra").rglob("*") if p.is_file()
    )
    assert files
    for rel in files:
        assert (tmp_path / "ra" / rel).read_bytes() == (tmp_path / "rb" / rel).read_bytes()


def test_saving_over_an_existing_run_replaces_it_whole(tmp_path: Path) -> None:
    small_run(tmp_path, 1).save(tmp_path / "run")
    run2 = small_run(tmp_path, 2, frames=1)
    run2.save(tmp_path / "run")
    assert len(list((tmp_path / "run" / "camera_front").iterdir())) == 1
    assert load_run(tmp_path / "run").seed == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run.")]


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    small_run(tmp_path, 0).save(tmp_path / "run")
    return tmp_path / "run"


def _edit_json(run: Path, fn) -> None:  # type: ignore[no-untyped-def]
    meta = json.loads((run / "run.json").read_text())
    fn(meta)
    (run / "run.json").write_text(json.dumps(meta))


def _rewrite_npz(path: Path, **changes: np.ndarray) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del arrays[k]
    np.savez(path, **arrays)


def test_loader_raises_on_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(RunFormatError, match="no such run folder"):
        load_run(tmp_path / "nope")


def test_loader_raises_on_missing_run_json(saved: Path) -> None:
    (saved / "run.json").unlink()
    with pytest.raises(RunFormatError, match=r"run\.json: missing"):
        load_run(saved)


def test_loader_raises_on_garbage_run_json(saved: Path) -> None:
    (saved / "run.json").write_text("{not json")
    with pytest.raises(RunFormatError, match="not valid JSON"):
        load_run(saved)


@pytest.mark.parametrize("version", [0, 2, "1", None])
def test_loader_raises_on_unknown_schema_version(saved: Path, version: object) -> None:
    _edit_json(saved, lambda m: m.__setitem__("schema_version", version))
    with pytest.raises(RunFormatError, match=f"unsupported schema_version {version!r}"):
        load_run(saved)


def test_loader_raises_on_missing_stream_file(saved: Path) -> None:
    (saved / "lidar.npz").unlink()
    with pytest.raises(RunFormatError, match=r"lidar\.npz: missing stream file"):
        load_run(saved)


def test_loader_raises_on_truncated_npz(saved: Path) -> None:
    data = (saved / "encoders.npz").read_bytes()
    (saved / "encoders.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(RunFormatError, match=r"encoders\.npz: truncated or not an \.npz"):
        load_run(saved)


def test_loader_raises_on_garbage_npz(saved: Path) -> None:
    (saved / "velocities.npz").write_bytes(b"hello world" * 10)
    with pytest.raises(RunFormatError, match=r"velocities\.npz"):
        load_run(saved)


def test_loader_raises_on_missing_field(saved: Path) -> None:
    _rewrite_npz(saved / "encoders.npz", left=None)  # type: ignore[arg-type]
    with pytest.raises(RunFormatError, match=r"encoders\.npz: missing field 'left'"):
        load_run(saved)


def test_loader_raises_on_nan_in_a_stream(saved: Path) -> None:
    with np.load(saved / "velocities.npz") as z:
        linear = z["linear"].copy()
    linear[3] = np.nan
    _rewrite_npz(saved / "velocities.npz", linear=linear)
    with pytest.raises(RunFormatError, match=r"velocities\.npz.*NaN or inf"):
        load_run(saved)


def test_loader_raises_on_inf_in_poses(saved: Path) -> None:
    with np.load(saved / "odometry.npz") as z:
        poses = z["poses"].copy()
    poses[1, 0] = np.inf
    _rewrite_npz(saved / "odometry.npz", poses=poses)
    with pytest.raises(RunFormatError, match=r"odometry\.npz.*NaN or inf"):
        load_run(saved)


def test_loader_raises_on_wrong_shape(saved: Path) -> None:
    with np.load(saved / "lidar.npz") as z:
        ranges = z["ranges"][:, :100].copy()
    _rewrite_npz(saved / "lidar.npz", ranges=ranges)
    with pytest.raises(
        RunFormatError, match=r"lidar\.npz.*expected shape \(4, 360\), got \(4, 100\)"
    ):
        load_run(saved)


def test_loader_raises_on_wrong_dtype(saved: Path) -> None:
    _rewrite_npz(saved / "lidar.npz", ranges=np.zeros((4, 360), dtype="U3"))
    with pytest.raises(RunFormatError, match=r"lidar\.npz.*floating point"):
        load_run(saved)


def test_loader_raises_on_out_of_order_stamps(saved: Path) -> None:
    with np.load(saved / "encoders.npz") as z:
        stamps = z["stamps"].copy()
    stamps[10], stamps[11] = stamps[11], stamps[10]
    _rewrite_npz(saved / "encoders.npz", stamps=stamps)
    with pytest.raises(RunFormatError, match=r"encoders\.npz.*not increasing at index 11"):
        load_run(saved)


def test_loader_raises_on_missing_camera_frame(saved: Path) -> None:
    (saved / "camera_front" / "000001.png").unlink()
    with pytest.raises(RunFormatError, match=r"000001\.png: missing camera frame"):
        load_run(saved)


def test_loader_raises_on_bad_platform(saved: Path) -> None:
    _edit_json(saved, lambda m: m.__setitem__("platform", "boat"))
    with pytest.raises(RunFormatError, match="platform must be one of"):
        load_run(saved)


def test_loader_raises_on_wrongly_typed_sensor_field(saved: Path) -> None:
    _edit_json(saved, lambda m: m["sensors"]["lidar"].__setitem__("beams", "many"))
    with pytest.raises(RunFormatError, match="field 'beams' has the wrong type"):
        load_run(saved)


def test_loader_raises_on_truth_beam_hits_shape_mismatch(saved: Path) -> None:
    _rewrite_npz(saved / "truth.npz", beam_hits=np.zeros((2, 360), np.int32))
    with pytest.raises(RunFormatError, match="beam_hits"):
        load_run(saved)


def test_npz_files_are_real_zip_members(saved: Path) -> None:
    # other tools read the streams with plain numpy / zipfile
    with zipfile.ZipFile(saved / "lidar.npz") as z:
        assert sorted(z.namelist()) == ["ranges.npy", "stamps.npy"]


def test_streamed_run_holds_the_same_data_without_the_high_rate_streams(tmp_path: Path) -> None:
    import dataclasses

    run = small_run(tmp_path, 0)
    assert run.odometry is not None
    # odometry at a tenth of the truth's rate, as the simulator's lidar and camera are
    odom = Trajectory(run.odometry.stamps[::10], run.odometry.poses[::10])
    saved = dataclasses.replace(run, odometry=odom).save(tmp_path / "run")
    whole = load_run(saved)
    streamed = load_run(saved, stream=True)
    assert streamed.encoders is None and streamed.encoder_stream is not None
    enc = streamed.encoder_stream.load()
    for name in ("stamps", "left", "right"):
        assert np.array_equal(getattr(enc, name), getattr(whole.encoders, name))
    assert streamed.duration_ns() == whole.duration_ns()
    assert streamed.sensors() == whole.sensors()
    # the truth keeps fewer rows, but gives the same poses at the other sensors' stamps
    assert whole.truth is not None and streamed.truth is not None and whole.lidar is not None
    assert len(streamed.truth.trajectory) < len(whole.truth.trajectory)
    at = np.concatenate([whole.lidar.stamps, whole.cameras["front"].stamps])
    assert np.array_equal(
        streamed.truth.trajectory.interpolate(at), whole.truth.trajectory.interpolate(at)
    )
    assert streamed.truth.beam_hits is None
    assert np.array_equal(streamed.truth.terrain, whole.truth.terrain)


def test_encoder_stream_reads_in_pieces_and_saves_back_losslessly(
    saved: Path, tmp_path: Path
) -> None:
    streamed = load_run(saved, stream=True)
    assert streamed.encoder_stream is not None
    pieces = list(streamed.encoder_stream.chunks(7))
    assert [len(p) for p in pieces] == [7] * 7 + [1]
    streamed.save(tmp_path / "again")
    assert (tmp_path / "again" / "encoders.npz").read_bytes() == (
        saved / "encoders.npz"
    ).read_bytes()


def test_stream_loader_raises_on_out_of_order_stamps_naming_the_whole_stream_index(
    saved: Path,
) -> None:
    from semslam.core.run import encoder_stream

    with np.load(saved / "encoders.npz") as z:
        stamps = z["stamps"].copy()
    stamps[21] = stamps[20]
    _rewrite_npz(saved / "encoders.npz", stamps=stamps)
    with pytest.raises(RunFormatError, match=r"encoders\.npz.*not increasing at index 21"):
        load_run(saved, stream=True)
    # read in pieces of 7, row 21 starts a piece: the index is still the stream's
    with pytest.raises(RunFormatError, match=r"encoders\.npz.*not increasing at index 21"):
        encoder_stream(saved / "encoders.npz", 1e-4, 0.4, validate_rows=7)


@pytest.mark.parametrize(
    ("member", "fault"),
    [
        ("encoders.npz", "truncated"),
        ("encoders.npz", "missing-field"),
        ("truth.npz", "nan-pose"),
        ("truth.npz", "beam-hits-shape"),
    ],
)
def test_stream_loader_raises_one_clear_error_per_bad_input(
    saved: Path, member: str, fault: str
) -> None:
    path = saved / member
    if fault == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        pattern = r"encoders\.npz: truncated or not an \.npz"
    elif fault == "missing-field":
        _rewrite_npz(path, right=None)  # type: ignore[arg-type]
        pattern = r"encoders\.npz: missing field 'right'"
    elif fault == "nan-pose":
        with np.load(path) as z:
            poses = z["poses"].copy()
        poses[17, 1] = np.nan
        _rewrite_npz(path, poses=poses)
        pattern = r"truth\.npz.*NaN or inf"
    else:
        _rewrite_npz(path, beam_hits=np.zeros((2, 360), np.int32))
        pattern = r"truth\.npz: field 'beam_hits' has shape \(2, 360\)"
    with pytest.raises(RunFormatError, match=pattern):
        load_run(saved, stream=True)
