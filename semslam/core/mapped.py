"""Arrays read in place from the uncompressed members of an ``.npz`` (memory-mapped,
read-only), and giving their pages back once they have been read.

A long run's lidar ranges (park's hour: 18,000 x 360 float32, 26 MB) and logged
velocities (720,000 samples, 17 MB) were read whole into memory and stayed there for
the whole pipeline, which reads each scan once, in time order, and the velocities once
at its start. Mapped instead, the data stay in the file (the system's page cache);
the pages a pass has read count in the process's resident memory until
:func:`release_pages` hands them back (``madvise(MADV_DONTNEED)`` on a read-only file
mapping: nothing is lost, a later read faults the page in again from the file).

Only what ``numpy.savez`` writes is mapped: members stored without compression, C
order, a plain numeric dtype. Anything else gives ``None`` and the caller reads the
member as before. Run folders are written atomically (a new file renamed over the old
one), so a mapped file is never rewritten under a running pipeline.
"""

from __future__ import annotations

import mmap
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

#: a pass over a mapped stream hands the pages read so far back every this many rows
#: (scans): the pipeline, the lidar odometry and the occupancy build
RELEASE_ROWS = 1024

#: the fixed part of a zip local file header (signature ... extra field length)
_LOCAL_HEADER = struct.Struct("<IHHHHHIIIHH")
_LOCAL_SIGNATURE = 0x04034B50


def npz_mapped(path: str | Path, fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """Read-only arrays over the members ``fields`` of the ``.npz`` at ``path``, mapped
    from the file (one mapping shared by them); ``None`` when one of them cannot be
    mapped (compressed, Fortran order, object or non-native dtype, missing) or the file
    is not a readable zip. The caller then reads the file as before (and reports its
    errors)."""
    try:
        with open(path, "rb") as fh:
            with zipfile.ZipFile(fh) as zf:
                infos = {i.filename: i for i in zf.infolist()}
                spans: dict[str, tuple[int, tuple[int, ...], np.dtype[Any]]] = {}
                for f in fields:
                    info = infos.get(f"{f}.npy")
                    if info is None or info.compress_type != zipfile.ZIP_STORED:
                        return None
                    if info.flag_bits & 0x1:  # encrypted
                        return None
                    span = _member_array(fh, info)
                    if span is None:
                        return None
                    spans[f] = span
            size = fh.seek(0, 2)
            if size == 0:
                return None
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, struct.error):
        return None
    out: dict[str, np.ndarray] = {}
    for f, (offset, shape, dtype) in spans.items():
        count = int(np.prod(shape, dtype=np.int64))
        if offset + count * dtype.itemsize > len(mm):
            return None
        out[f] = np.frombuffer(mm, dtype, count, offset).reshape(shape)
    return out


def npy_header(fh: Any) -> tuple[tuple[int, ...], np.dtype[Any]]:
    """Shape and dtype from the header of one ``.npy`` member, ``fh`` at its start.

    Raises ``ValueError`` for what cannot be read in pieces or mapped: other format
    versions, object arrays, Fortran order, scalars.
    """
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = fmt.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = fmt.read_array_header_2_0(fh)
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    dtype = np.dtype(dtype)
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed")
    if fortran and len(shape) > 1:
        raise ValueError("Fortran-ordered arrays cannot be read in pieces")
    if len(shape) == 0:
        raise ValueError("expected an array with one row per sample, got a scalar")
    return tuple(int(d) for d in shape), dtype


def _member_array(
    fh: Any, info: zipfile.ZipInfo
) -> tuple[int, tuple[int, ...], np.dtype[Any]] | None:
    """File offset, shape and dtype of the data of one stored ``.npy`` member."""
    fh.seek(info.header_offset)
    head = fh.read(_LOCAL_HEADER.size)
    if len(head) != _LOCAL_HEADER.size:
        return None
    fields = _LOCAL_HEADER.unpack(head)
    if fields[0] != _LOCAL_SIGNATURE:
        return None
    name_len, extra_len = fields[9], fields[10]
    start = info.header_offset + _LOCAL_HEADER.size + name_len + extra_len
    fh.seek(start)
    try:
        shape, dtype = npy_header(fh)
    except ValueError:
        return None
    if not dtype.isnative or dtype.kind not in "biuf":
        return None
    offset = int(fh.tell())
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if offset - start + nbytes != info.file_size:
        return None
    return offset, shape, dtype


def _mapping(array: np.ndarray) -> mmap.mmap | None:
    base: Any = array
    while base is not None:
        if isinstance(base, mmap.mmap):
            return base
        base = (
            getattr(base, "base", None)
            if isinstance(base, np.ndarray)
            else getattr(base, "obj", None)
        )
    return None


def is_mapped(array: Any) -> bool:
    """Whether ``array`` (a numpy array) reads a file mapping of :func:`npz_mapped`."""
    return isinstance(array, np.ndarray) and _mapping(array) is not None


def release_pages(*arrays: Any) -> None:
    """Hand the pages of the file mappings under ``arrays`` back to the system (their
    data stay in the file and are read again when next touched); arrays in memory are
    left as they are."""
    advise = getattr(mmap, "MADV_DONTNEED", None)
    done: set[int] = set()
    for a in arrays:
        mm = _mapping(a) if isinstance(a, np.ndarray) else None
        if mm is None or id(mm) in done or advise is None:
            continue
        done.add(id(mm))
        try:
            mm.madvise(advise)
        except (OSError, ValueError):
            pass


__all__ = ["RELEASE_ROWS", "is_mapped", "npy_header", "npz_mapped", "release_pages"]
