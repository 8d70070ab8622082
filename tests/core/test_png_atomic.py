"""The kernel's PNG codec and atomic writes."""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from semslam.core.atomic import atomic_directory, atomic_write_bytes
from semslam.core.errors import FormatError
from semslam.core.png import _SIGNATURE, _chunk, decode_png, encode_png

shapes = st.tuples(st.integers(1, 12), st.integers(1, 12))


@settings(max_examples=40)
@given(shapes.flatmap(lambda s: arrays(np.uint8, s)))
def test_grey_png_round_trips(img: np.ndarray) -> None:
    assert np.array_equal(decode_png(encode_png(img)), img)


@settings(max_examples=40)
@given(shapes.flatmap(lambda s: arrays(np.uint8, (*s, 3))))
def test_rgb_png_round_trips(img: np.ndarray) -> None:
    assert np.array_equal(decode_png(encode_png(img)), img)


def _foreign_png(img: np.ndarray, filters: list[int]) -> bytes:
    """An RGB PNG encoded by hand with the given filter type for each row."""
    import struct

    h, w = img.shape[:2]
    rows = img.reshape(h, -1).astype(np.int64)
    out = []
    prev = np.zeros(rows.shape[1], np.int64)
    bpp = 3
    for r, filter_type in zip(rows, filters, strict=True):
        if filter_type == 0:
            f = r
        elif filter_type == 1:
            left = np.concatenate([np.zeros(bpp, np.int64), r[:-bpp]])
            f = r - left
        elif filter_type == 2:
            f = r - prev
        else:
            f = np.zeros_like(r)
            for i in range(r.size):
                a = r[i - bpp] if i >= bpp else 0
                b = prev[i]
                c = prev[i - bpp] if i >= bpp else 0
                if filter_type == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                f[i] = r[i] - pred
        out.append(bytes([filter_type]) + bytes((f % 256).astype(np.uint8)))
        prev = r
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        _SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(b"".join(out)))
        + _chunk(b"IEND", b"")
    )


@pytest.mark.parametrize("filter_type", [0, 1, 2, 3, 4])
def test_decoder_reads_every_filter_type(filter_type: int) -> None:
    rng = np.random.default_rng(filter_type)
    img = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(_foreign_png(img, [filter_type] * 5)), img)


@pytest.mark.parametrize("choices", [(0, 2), (0, 1, 2, 3, 4)], ids=["none-up", "all"])
def test_decoder_reads_rows_of_mixed_filters(choices: tuple[int, ...]) -> None:
    # the None/Up-only fast path restarts its running sum at every None row
    rng = np.random.default_rng(len(choices))
    img = rng.integers(0, 256, (40, 9, 3), dtype=np.uint8)
    filters = [int(f) for f in rng.choice(choices, 40)]
    assert np.array_equal(decode_png(_foreign_png(img, filters)), img)


def test_decoder_reads_opencv_pngs() -> None:
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(3)
    smooth = np.cumsum(rng.integers(0, 3, (60, 80, 3)), axis=1).astype(np.uint8)
    for img in (smooth, rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)):
        ok, data = cv2.imencode(".png", img[:, :, ::-1])  # cv2 writes BGR
        assert ok
        assert np.array_equal(decode_png(data.tobytes()), img)


def test_truncated_and_garbage_pngs_raise_format_errors() -> None:
    data = encode_png(np.zeros((10, 10), np.uint8))
    with pytest.raises(FormatError):
        decode_png(data[:40], "x.png")
    with pytest.raises(FormatError, match="not a PNG"):
        decode_png(b"GIF89a....", "x.png")


def test_atomic_write_replaces_and_leaves_no_temporaries(tmp_path: Path) -> None:
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"one")
    atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_interrupted_directory_write_keeps_the_previous_folder(tmp_path: Path) -> None:
    target = tmp_path / "bundle"
    with atomic_directory(target) as d:
        (d / "a.txt").write_text("old")
    with pytest.raises(RuntimeError), atomic_directory(target) as d:
        (d / "a.txt").write_text("new, half written")
        raise RuntimeError("interrupted")
    assert (target / "a.txt").read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["bundle"]


def test_atomic_outputs_get_ordinary_permissions(tmp_path: Path) -> None:
    mask = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "f.bin", b"x")
        with atomic_directory(tmp_path / "d") as d:
            (d / "a").write_text("a")
    finally:
        os.umask(mask)
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
