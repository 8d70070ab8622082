"""Compiled inner loop of the occupancy ray casting (numba, ``nopython`` mode, cached on
disk).

Internal module. :func:`scan_window` is the loop form of the whole of ``cast_scan``'s
numpy code (a scan's log-odds change as a dense window), :func:`touched_tiles` and
:func:`add_clipped` that of ``TiledLogOdds.add_window``'s per-tile sums; each evaluates
the same expressions in the same order, so the grids are bit-identical.
:func:`mark_free` is the loop form of the numpy lattice it replaced in
:func:`mapping.layers.occupancy.cast_scan` (every beam sampled at ``i * step`` up to its
free length, the samples' cells from the same expressions in the same order), so the
cells it marks are the same; it visits only the samples before each beam's free length
instead of a ``(beams, longest beam)`` lattice of temporaries.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from semslam.core.types import FloatArray


@numba.njit(cache=True, nogil=True)
def mark_free(
    delta: np.ndarray,
    w: int,
    h: int,
    base_c: float,
    base_r: float,
    dir_c: FloatArray,
    dir_r: FloatArray,
    lim: FloatArray,
    step: float,
    value: float,
) -> None:
    """Set ``delta[row * w + col] = value`` at every sample ``t = i * step < lim[b]`` of
    each beam ``b``: column ``int(base_c + dir_c[b] * t)`` and row
    ``int(base_r + dir_r[b] * t)`` (truncated, then clipped to the ``h x w`` window)."""
    for b in range(lim.shape[0]):
        lb = lim[b]
        dc = dir_c[b]
        dr = dir_r[b]
        i = 0
        while True:
            t = i * step
            if t >= lb:
                break
            c = int(base_c + dc * t)
            r = int(base_r + dr * t)
            c = min(max(c, 0), w - 1)
            r = min(max(r, 0), h - 1)
            delta[r * w + c] = value
            i += 1


@numba.njit(cache=True, nogil=True)
def neighbour_min(values: FloatArray, k: int, wrap: bool) -> FloatArray:
    """Per index ``i``, the smallest of ``values[i - s]`` for ``s = +-1 .. +-k`` (indices
    taken modulo the length when ``wrap``, else those outside left out; ``inf`` when
    none): the loop form of the minimum over ``numpy.roll(values, s)``."""
    n = values.shape[0]
    out = np.full(n, np.inf)
    for i in range(n):
        best = np.inf
        for s in range(1, k + 1):
            for j in (i - s, i + s):
                if wrap:
                    j %= n
                elif j < 0 or j >= n:
                    continue
                if values[j] < best:
                    best = values[j]
        out[i] = best
    return out


@numba.njit(cache=True, nogil=True)
def scan_window(
    px: float,
    py: float,
    th: float,
    angles: FloatArray,
    r: FloatArray,
    range_min: float,
    range_max: float,
    res: float,
    step: float,
    clear_no_return: bool,
    dropout_neighbours: int,
    miss: float,
    hit: float,
) -> tuple[int, int, int, int, np.ndarray]:
    """One scan's log-odds change as a dense window: ``(row0, col0, h, w, delta)`` with
    ``delta`` the ``h * w`` float32 cells (``h = 0`` when the scan changes nothing). The
    loop form of :func:`mapping.layers.occupancy.cast_scan`'s numpy code (the same
    expressions in the same order, :func:`mark_free` for the free samples)."""
    n = r.shape[0]
    valid = np.empty(n, dtype=np.bool_)
    no_return = np.empty(n, dtype=np.bool_)
    rv = np.empty(n)
    any_valid = False
    for b in range(n):
        v = r[b]
        ok = math.isfinite(v) and v >= range_min and v < range_max and v > 0
        valid[b] = ok
        no_return[b] = (not math.isnan(v)) and (not ok) and (v >= range_max or math.isinf(v))
        rv[b] = v if ok else np.inf
        any_valid = any_valid or ok
    reach = np.empty(0)
    if clear_no_return:
        if n < 2 or dropout_neighbours <= 0:
            reach = np.full(n, range_max)
        else:
            full = abs(abs(angles[n - 1] - angles[0]) * n / (n - 1) - 2 * np.pi) < 1e-6
            nb = neighbour_min(rv, min(dropout_neighbours, n - 1), full)
            reach = np.empty(n)
            for b in range(n):
                if math.isfinite(nb[b]):
                    reach[b] = nb[b] if nb[b] < range_max else range_max
                else:
                    reach[b] = range_max
    lim = np.empty(n)
    any_lim = False
    half = 0.5 * res
    for b in range(n):
        free_len = r[b] if valid[b] else 0.0
        if clear_no_return and no_return[b]:
            free_len = reach[b]
        d = free_len - half
        lim[b] = d if d > 0.0 else 0.0
        any_lim = any_lim or lim[b] != 0.0
    if not (any_valid or any_lim):
        return 0, 0, 0, 0, np.zeros(0, np.float32)
    inv = 1.0 / res
    cos_a = np.empty(n)
    sin_a = np.empty(n)
    xmin = xmax = px
    ymin = ymax = py
    n_hit = 0
    hx = np.empty(n)
    hy = np.empty(n)
    for b in range(n):
        a = angles[b] + th
        c = math.cos(a)
        s = math.sin(a)
        cos_a[b] = c
        sin_a[b] = s
        ex = px + c * lim[b]
        ey = py + s * lim[b]
        xmin, xmax = min(xmin, ex), max(xmax, ex)
        ymin, ymax = min(ymin, ey), max(ymax, ey)
        if valid[b]:
            x = px + c * r[b]
            y = py + s * r[b]
            hx[n_hit] = x
            hy[n_hit] = y
            n_hit += 1
            xmin, xmax = min(xmin, x), max(xmax, x)
            ymin, ymax = min(ymin, y), max(ymax, y)
    c0 = math.floor(xmin * inv)
    c1 = math.floor(xmax * inv)
    r0 = math.floor(ymin * inv)
    r1 = math.floor(ymax * inv)
    h = r1 - r0 + 1
    w = c1 - c0 + 1
    delta = np.zeros(h * w, np.float32)
    dir_c = np.empty(n)
    dir_r = np.empty(n)
    for b in range(n):
        dir_c[b] = cos_a[b] * inv
        dir_r[b] = sin_a[b] * inv
    mark_free(delta, w, h, px * inv - c0, py * inv - r0, dir_c, dir_r, lim, step, miss)
    for k in range(n_hit):
        hc = math.floor(hx[k] * inv) - c0
        hr = math.floor(hy[k] * inv) - r0
        delta[hr * w + hc] = hit
    return r0, c0, h, w, delta


@numba.njit(cache=True, nogil=True)
def touched_tiles(delta: np.ndarray, row0: int, col0: int, tile: int) -> np.ndarray:
    """Which tiles (rows ``row0 // tile ..``, columns ``col0 // tile ..``) the window
    ``delta`` (h, w) has a non-zero cell in."""
    h, w = delta.shape
    tr0 = row0 // tile
    tc0 = col0 // tile
    out = np.zeros(((row0 + h - 1) // tile - tr0 + 1, (col0 + w - 1) // tile - tc0 + 1), np.bool_)
    for i in range(h):
        tr = (row0 + i) // tile - tr0
        for j in range(w):
            if delta[i, j] != 0:
                out[tr, (col0 + j) // tile - tc0] = True
    return out


@numba.njit(cache=True, nogil=True)
def add_clipped(
    tile_arr: np.ndarray,
    tile_row0: int,
    tile_col0: int,
    delta: np.ndarray,
    row0: int,
    col0: int,
    lo: float,
    hi: float,
) -> None:
    """Add the part of the window ``delta`` (cell (0, 0) at ``(row0, col0)``) that falls
    in the tile whose cell (0, 0) is ``(tile_row0, tile_col0)``, and clamp those cells
    to ``[lo, hi]`` (float32 sums, as ``view += part; np.clip(view, lo, hi)``)."""
    t_h, t_w = tile_arr.shape
    h, w = delta.shape
    r_lo = max(row0, tile_row0)
    r_hi = min(row0 + h, tile_row0 + t_h)
    c_lo = max(col0, tile_col0)
    c_hi = min(col0 + w, tile_col0 + t_w)
    lo32 = np.float32(lo)
    hi32 = np.float32(hi)
    for rr in range(r_lo, r_hi):
        for cc in range(c_lo, c_hi):
            v = tile_arr[rr - tile_row0, cc - tile_col0] + delta[rr - row0, cc - col0]
            if v < lo32:
                v = lo32
            elif v > hi32:
                v = hi32
            tile_arr[rr - tile_row0, cc - tile_col0] = v
