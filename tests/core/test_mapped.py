"""Arrays mapped in place from uncompressed ``.npz`` members (``load_run(path,
stream=True)``'s lidar ranges and velocities) and giving their pages back."""

from __future__ import annotations

import io
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from semslam.core.errors import RunFormatError
from semslam.core.mapped import is_mapped, npz_mapped, release_pages
from semslam.core.records import LidarScans, LidarSpec, VelocitySamples
from semslam.core.run import load_run
from tests.core.runs import small_run


def _arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "stamps": np.arange(1000, dtype=np.int64) * 7,
        "ranges": rng.uniform(0.1, 6.0, (1000, 37)).astype(np.float32),
        "flags": rng.integers(0, 2, 1000).astype(np.uint8),
    }


def test_mapped_members_equal_numpys_reading_and_are_read_only(tmp_path: Path) -> None:
    arrays = _arrays(np.random.default_rng(0))
    path = tmp_path / "a.npz"
    np.savez(path, **arrays)  # type: ignore[arg-type]
    got = npz_mapped(path, ("stamps", "ranges", "flags"))
    assert got is not None
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        assert np.array_equal(got[k], v)
        assert not got[k].flags.writeable
        assert is_mapped(got[k]) and is_mapped(got[k][2:9])
    assert is_mapped(got["ranges"][3])
    assert not is_mapped(np.asarray(got["ranges"][5], np.float64))
    assert not is_mapped(arrays["ranges"])


@pytest.mark.parametrize("case", ["compressed", "fortran", "object", "missing", "not-a-zip"])
def test_members_that_cannot_be_mapped_give_none(tmp_path: Path, case: str) -> None:
    arrays = _arrays(np.random.default_rng(1))
    path = tmp_path / "a.npz"
    if case == "compressed":
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    elif case == "fortran":
        np.savez(path, stamps=arrays["stamps"], ranges=np.asfortranarray(arrays["ranges"]))
    elif case == "object":
        np.savez(path, stamps=arrays["stamps"], ranges=np.array([1, "a"], dtype=object))
    elif case == "missing":
        np.savez(path, stamps=arrays["stamps"])
    else:
        path.write_bytes(b"not a zip file at all")
    assert npz_mapped(path, ("stamps", "ranges")) is None


def test_a_truncated_member_is_not_mapped(tmp_path: Path) -> None:
    buf = io.BytesIO()
    np.savez(buf, ranges=np.zeros((100, 10), np.float32))
    data = buf.getvalue()
    path = tmp_path / "a.npz"
    path.write_bytes(data[: len(data) // 2])
    assert npz_mapped(path, ("ranges",)) is None


def test_stored_member_with_a_wrong_size_is_not_mapped(tmp_path: Path) -> None:
    # a member whose .npy header promises more data than it holds
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (100, 10)}
    )
    member = header.getvalue()
    path = tmp_path / "a.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("ranges.npy", member + b"\x00" * 40)
    assert npz_mapped(path, ("ranges",)) is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps")
def test_released_pages_leave_the_process_and_read_back_the_same(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    ranges = rng.uniform(0.1, 6.0, (4096, 360)).astype(np.float32)  # 5.9 MB
    path = tmp_path / "lidar.npz"
    np.savez(path, ranges=ranges)
    got = npz_mapped(path, ("ranges",))
    assert got is not None
    r = got["ranges"]
    assert float(r.sum(dtype=np.float64)) == float(ranges.sum(dtype=np.float64))
    assert _resident_kib(path) > 5000
    release_pages(r)
    assert _resident_kib(path) < 100
    assert np.array_equal(r, ranges)  # faulted in again from the file
    release_pages(ranges)  # arrays in memory: nothing to do


def _resident_kib(path: Path) -> int:
    """Resident KiB of this process's mappings of ``path``."""
    total, inside = 0, False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            parts = line.split()
            if not parts[0].endswith(":"):
                inside = len(parts) > 5 and parts[5] == str(path)
            elif inside and parts[0] == "Rss:":
                total += int(parts[1])
    return total


def test_records_keep_mapped_arrays_in_place_and_still_check_them(tmp_path: Path) -> None:
    spec = LidarSpec(-np.pi, np.deg2rad(1.0), 37, 0.05, 6.0, 5.0)
    arrays = _arrays(np.random.default_rng(3))
    np.savez(tmp_path / "a.npz", **arrays)  # type: ignore[arg-type]
    got = npz_mapped(tmp_path / "a.npz", ("stamps", "ranges"))
    assert got is not None
    scans = LidarScans(spec, got["stamps"], got["ranges"])
    assert scans.ranges is got["ranges"]
    assert np.array_equal(scans.scan(5).ranges, arrays["ranges"][5].astype(np.float64))
    with pytest.raises(Exception, match=r"lidar\.ranges: expected shape \(1000, 36\)"):
        LidarScans(
            LidarSpec(-np.pi, np.deg2rad(1.0), 36, 0.05, 6.0, 5.0), got["stamps"], got["ranges"]
        )
    n = 500
    linear = np.linspace(0.0, 1.0, n)
    angular = np.linspace(-0.5, 0.5, n)
    stamps = np.arange(n, dtype=np.int64) * 5_000_000
    np.savez(tmp_path / "v.npz", stamps=stamps, linear=linear, angular=angular)
    v = npz_mapped(tmp_path / "v.npz", ("stamps", "linear", "angular"))
    assert v is not None
    samples = VelocitySamples(v["stamps"], v["linear"], v["angular"])
    assert samples.stamps is v["stamps"] and samples.linear is v["linear"]
    bad = linear.copy()
    bad[7] = np.nan
    np.savez(tmp_path / "v.npz", stamps=stamps, linear=bad, angular=angular)
    v = npz_mapped(tmp_path / "v.npz", ("stamps", "linear", "angular"))
    assert v is not None
    with pytest.raises(Exception, match=r"velocities\.linear: contains NaN or inf"):
        VelocitySamples(v["stamps"], v["linear"], v["angular"])
    back = stamps.copy()
    back[9] = back[8]
    np.savez(tmp_path / "v.npz", stamps=back, linear=linear, angular=angular)
    v = npz_mapped(tmp_path / "v.npz", ("stamps", "linear", "angular"))
    assert v is not None
    with pytest.raises(Exception, match=r"velocities\.stamps"):
        VelocitySamples(v["stamps"], v["linear"], v["angular"])


def test_streamed_run_maps_lidar_and_velocities_with_the_same_values(tmp_path: Path) -> None:
    saved = small_run(tmp_path, 0).save(tmp_path / "run")
    whole = load_run(saved)
    streamed = load_run(saved, stream=True)
    assert whole.lidar is not None and streamed.lidar is not None
    assert whole.velocities is not None and streamed.velocities is not None
    assert is_mapped(streamed.lidar.ranges) and not is_mapped(whole.lidar.ranges)
    assert np.array_equal(streamed.lidar.ranges, whole.lidar.ranges, equal_nan=True)
    assert np.array_equal(streamed.lidar.stamps, whole.lidar.stamps)
    for name in ("stamps", "linear", "angular"):
        assert is_mapped(getattr(streamed.velocities, name))
        assert np.array_equal(getattr(streamed.velocities, name), getattr(whole.velocities, name))
    # written back, byte for byte the same files
    streamed.save(tmp_path / "again")
    for name in ("lidar.npz", "velocities.npz"):
        assert (tmp_path / "again" / name).read_bytes() == (saved / name).read_bytes()


@pytest.mark.parametrize("member", ["lidar.npz", "velocities.npz"])
def test_streamed_run_with_a_compressed_stream_reads_it_as_before(
    tmp_path: Path, member: str
) -> None:
    saved = small_run(tmp_path, 0).save(tmp_path / "run")
    with np.load(saved / member) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(saved / member, **arrays)
    run = load_run(saved, stream=True)
    got = run.lidar.ranges if member == "lidar.npz" else run.velocities.linear  # type: ignore[union-attr]
    want = arrays["ranges"] if member == "lidar.npz" else arrays["linear"]
    assert not is_mapped(got)
    assert np.array_equal(got, want, equal_nan=True)


@pytest.mark.parametrize(
    ("member", "change", "pattern"),
    [
        ("lidar.npz", "truncated", r"lidar\.npz: truncated or not an \.npz"),
        ("lidar.npz", "short", r"lidar\.npz: lidar\.ranges: expected shape"),
        ("velocities.npz", "nan", r"velocities\.npz: velocities\.angular: contains NaN"),
        ("velocities.npz", "missing", r"velocities\.npz: missing field 'linear'"),
    ],
)
def test_streamed_loader_raises_one_clear_error_on_bad_mapped_streams(
    tmp_path: Path, member: str, change: str, pattern: str
) -> None:
    saved = small_run(tmp_path, 0).save(tmp_path / "run")
    path = saved / member
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if change == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        if change == "short":
            arrays["ranges"] = arrays["ranges"][:, :100]
        elif change == "nan":
            arrays["angular"] = arrays["angular"].copy()
            arrays["angular"][3] = np.inf
        else:
            del arrays["linear"]
        np.savez(path, **arrays)
    with pytest.raises(RunFormatError, match=pattern):
        load_run(saved, stream=True)
