"""A small PNG codec (numpy + zlib) so the kernel can read and write camera frames.

Writes 8-bit grey or RGB with the "Up" filter (fast to encode and decode, and it
compresses textured images well). Reads any non-interlaced 8-bit grey, grey+alpha, RGB
or RGBA PNG; the sequential filters (Average, Paeth) of foreign files are decoded row
by row, which is slower but exact.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from semslam.core.errors import FormatError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png(image: NDArray[np.uint8], level: int = 3) -> bytes:
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(
            f"encode_png: expected uint8 (H, W) or (H, W, 3), got {img.dtype} {img.shape}"
        )
    h, w = img.shape[:2]
    colour_type = 0 if img.ndim == 2 else 2
    rows = img.reshape(h, -1)
    up = rows.copy()
    up[1:] = rows[1:] - rows[:-1]  # uint8 arithmetic wraps mod 256, as the filter wants
    filtered = np.empty((h, up.shape[1] + 1), dtype=np.uint8)
    filtered[:, 0] = 2
    filtered[0, 0] = 0
    filtered[0, 1:] = rows[0]
    filtered[1:, 1:] = up[1:]
    header = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    return (
        _SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(filtered.tobytes(), level))
        + _chunk(b"IEND", b"")
    )


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def decode_png(data: bytes, name: str = "image") -> NDArray[np.uint8]:
    """Decode to ``(H, W)`` grey or ``(H, W, 3)`` RGB (alpha is dropped)."""
    if not data.startswith(_SIGNATURE):
        raise FormatError(f"{name}: not a PNG file")
    pos, idat, header = 8, [], None
    try:
        while pos < len(data):
            (length,) = struct.unpack(">I", data[pos : pos + 4])
            kind = data[pos + 4 : pos + 8]
            body = data[pos + 8 : pos + 8 + length]
            if len(body) != length:
                raise FormatError(f"{name}: truncated PNG")
            if kind == b"IHDR":
                header = struct.unpack(">IIBBBBB", body)
            elif kind == b"IDAT":
                idat.append(body)
            elif kind == b"IEND":
                break
            pos += 12 + length
        if header is None:
            raise FormatError(f"{name}: PNG without header")
        w, h, depth, colour_type, _, _, interlace = header
        if depth != 8 or colour_type not in _CHANNELS or interlace:
            raise FormatError(
                f"{name}: unsupported PNG (depth {depth}, colour type {colour_type}, interlace {interlace})"
            )
        ch = _CHANNELS[colour_type]
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    except (struct.error, zlib.error) as err:
        raise FormatError(f"{name}: corrupt PNG ({err})") from err
    stride = w * ch
    if raw.size != h * (stride + 1):
        raise FormatError(f"{name}: truncated PNG data")
    rows = raw.reshape(h, stride + 1)
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.uint8)
    for y in range(h):
        f, line = int(rows[y, 0]), rows[y, 1:]
        if f == 0:
            cur = line.copy()
        elif f == 1:
            cur = np.zeros(stride, dtype=np.uint8)
            px = line.reshape(w, ch).astype(np.uint32)
            cur = (np.cumsum(px, axis=0) % 256).astype(np.uint8).reshape(-1)
        elif f == 2:
            cur = line + prev
        elif f in (3, 4):
            cur = np.zeros(stride, dtype=np.uint8)
            lv, pv = line.tolist(), prev.tolist()
            cv = [0] * stride
            for i in range(stride):
                a = cv[i - ch] if i >= ch else 0
                b = pv[i]
                if f == 3:
                    cv[i] = (lv[i] + ((a + b) >> 1)) & 0xFF
                else:
                    c = pv[i - ch] if i >= ch else 0
                    cv[i] = (lv[i] + _paeth(a, b, c)) & 0xFF
            cur = np.array(cv, dtype=np.uint8)
        else:
            raise FormatError(f"{name}: bad PNG filter type {f} in row {y}")
        out[y] = cur
        prev = cur
    img = out.reshape(h, w, ch)
    if ch == 1:
        return img[:, :, 0]
    if ch == 2:
        return img[:, :, 0]
    return np.ascontiguousarray(img[:, :, :3])


def read_png(path: str | Path) -> NDArray[np.uint8]:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise FormatError(f"{p}: cannot read ({err.strerror})") from err
    return decode_png(data, str(p))
