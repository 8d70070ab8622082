"""Compiled inner loop of the occupancy ray casting (numba, ``nopython`` mode, cached on
disk).

Internal module. :func:`mark_free` is the loop form of the numpy lattice it replaced in
:func:`mapping.layers.occupancy.cast_scan` (every beam sampled at ``i * step`` up to its
free length, the samples' cells from the same expressions in the same order), so the
cells it marks are the same; it visits only the samples before each beam's free length
instead of a ``(beams, longest beam)`` lattice of temporaries.
"""

from __future__ import annotations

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
