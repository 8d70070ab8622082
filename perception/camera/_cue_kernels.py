"""Compiled per-patch statistics of :func:`perception.camera.terrain_cues.ground_cues`
(numba, ``nopython``, cached on disk).

Internal module. One pass per usable patch computes the features that numpy computed
with some thirty whole-array reductions over ``(patches, p * p, channels)`` copies of
the image. The results are bit for bit numpy's: every float32 sum is summed in numpy's
order (:func:`_pairwise` is numpy's pairwise summation of a contiguous reduction, the
reductions over a strided axis are sequential, as numpy's iterator runs them), the
percentiles are numpy's linear interpolation of the exact order statistics, and the
elementwise operations are the same IEEE float32 operations (the hue's cosine and sine
and the saturation come as 256-entry tables computed by numpy, so no libm call differs).
``tests/perception/camera/test_cue_kernels.py`` checks the identity against the numpy
statistics, which it keeps as the reference.
"""

from __future__ import annotations

import numba
import numpy as np

#: numpy's pairwise summation block (``PW_BLOCKSIZE`` in its ``loops_utils.h``)
_BLOCK = 128


@numba.njit(cache=True, nogil=True)
def _block_sum(a: np.ndarray, start: int, n: int) -> np.float32:
    """numpy's pairwise sum of at most 128 values ``a[start : start + n]`` (float32):
    under 8 values in order from -0.0, else 8 interleaved accumulators combined as a
    tree, then the rest in order."""
    if n < 8:
        res = np.float32(-0.0)
        for i in range(n):
            res += a[start + i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        j = start + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise(a: np.ndarray, n: int) -> np.float32:
    """numpy's pairwise sum of ``a[:n]`` (float32): blocks of at most 128 values
    (:func:`_block_sum`), larger runs split in two at a multiple of 8 and the halves'
    sums added. Without recursion (numba cannot load a cached recursive function): the
    splits are walked depth-first on a small stack."""
    if n <= _BLOCK:
        return _block_sum(a, 0, n)
    half = n // 2
    half -= half % 8
    if n - half <= _BLOCK:  # two blocks (a 16 px patch's 256 values): no stack
        return _block_sum(a, 0, half) + _block_sum(a, half, n - half)
    # frames (start, length, phase); phase 0: left half next, 1: right half, 2: add
    starts = np.empty(64, np.int64)
    lengths = np.empty(64, np.int64)
    phases = np.empty(64, np.int64)
    values = np.empty(64, np.float32)
    top = 0
    nv = 0
    starts[0], lengths[0], phases[0] = 0, n, 0
    while top >= 0:
        s, m = starts[top], lengths[top]
        if m <= _BLOCK:
            values[nv] = _block_sum(a, s, m)
            nv += 1
            top -= 1
            continue
        half = m // 2
        half -= half % 8
        ph = phases[top]
        phases[top] = ph + 1
        if ph == 0:
            top += 1
            starts[top], lengths[top], phases[top] = s, half, 0
        elif ph == 1:
            top += 1
            starts[top], lengths[top], phases[top] = s + half, m - half, 0
        else:
            nv -= 1
            values[nv - 1] = values[nv - 1] + values[nv]
            top -= 1
    return values[0]


@numba.njit(cache=True, nogil=True, inline="always")
def _sum(a: np.ndarray, n: int) -> np.float32:
    """``a[:n].sum()`` as numpy reduces a contiguous axis: the identity plus the
    pairwise sum."""
    return np.float32(0.0) + _pairwise(a, n)


@numba.njit(cache=True, nogil=True)
def _order_stats(hist: np.ndarray, ranks: np.ndarray, out: np.ndarray) -> None:
    """``out[i]``: the ``ranks[i]``-th smallest (0-based) of the grey levels counted in
    ``hist``; one pass over the levels while the ranks do not decrease."""
    level = 0
    seen = hist[0]
    for i in range(ranks.shape[0]):
        k = ranks[i]
        if i > 0 and k < ranks[i - 1]:
            level = 0
            seen = hist[0]
        while seen <= k and level < 255:
            level += 1
            seen += hist[level]
        out[i] = np.float32(level)


@numba.njit(cache=True, nogil=True)
def _lerp(a: np.float32, b: np.float32, t: float) -> float:
    """numpy's linear-method percentile between the neighbours ``a <= b`` at ``t``
    (``_lerp``: the difference in float32, the rest in float64, from ``b`` for
    ``t >= 0.5``)."""
    diff = np.float64(b - a)
    if t >= 0.5:
        return np.float64(b) - diff * (1.0 - t)
    return np.float64(a) + diff * t


def percentile_ranks(n: int, percents: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The ranks either side of each percentile of ``n`` values and the weight of the
    upper one, as ``np.percentile``'s linear method computes them (``(k, 2)`` int64,
    ``(k,)`` float64)."""
    virtual = (n - 1) * (np.asarray(percents) / 100)
    below = np.floor(virtual)
    gamma = np.asarray(virtual - below, np.float64)
    ranks = np.stack([below, below + 1], axis=1).astype(np.int64)
    ranks[virtual >= n - 1] = n - 1  # numpy takes the largest value there
    ranks[virtual < 0] = 0
    return ranks, gamma


@numba.njit(cache=True, nogil=True)
def patch_features(
    rgb: np.ndarray,
    hsv: np.ndarray,
    grey: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    lap: np.ndarray,
    patch_rows: np.ndarray,
    patch_cols: np.ndarray,
    p: int,
    cos_table: np.ndarray,
    sin_table: np.ndarray,
    sat_table: np.ndarray,
    ranks: np.ndarray,
    gammas: np.ndarray,
    q: int,
) -> np.ndarray:
    """``(N, 15)`` float64 statistics of the ``p`` x ``p`` patches at
    (``patch_rows``, ``patch_cols``) (patch units) of the image rows given: ``rgb`` and
    ``hsv`` ``(R, W, 3)`` uint8, ``grey`` ``(R, W)`` uint8, the Sobel derivatives ``gx``,
    ``gy`` (already divided by 8) and the Laplacian ``lap`` ``(R, W)`` float32. The
    columns are the first 15 of ``terrain_cues.FEATURE_NAMES``. ``ranks`` ``(2, 2)`` are
    the order statistics either side of the 10th and 90th percentiles and ``gammas``
    their interpolation weights (numpy's, :func:`percentile_ranks`); ``q`` is the side
    of the coarse blocks (1: none)."""
    n = patch_rows.shape[0]
    m = p * p
    fm = np.float32(m)
    out = np.empty((n, 15), np.float64)
    sat = np.empty(m, np.float32)
    sat_cos = np.empty(m, np.float32)
    sat_sin = np.empty(m, np.float32)
    value = np.empty(m, np.float32)
    g = np.empty(m, np.float32)
    work = np.empty(m, np.float32)
    gxx = np.empty(m, np.float32)
    gyy = np.empty(m, np.float32)
    gxy = np.empty(m, np.float32)
    grad = np.empty(m, np.float32)
    alap = np.empty(m, np.float32)
    chrom = np.empty((m, 3), np.float32)
    hist = np.empty(256, np.int64)
    flat_ranks = ranks.ravel().copy()
    stats = np.empty(flat_ranks.shape[0], np.float32)
    nb = (p // q) * (p // q)
    coarse = np.empty(nb, np.float32)
    cwork = np.empty(nb, np.float32)
    qq = np.float32(q * q)
    fnb = np.float32(nb)
    f255 = np.float32(255.0)
    eps_sat = np.float32(1e-6)
    for k in range(n):
        y0 = patch_rows[k] * p
        x0 = patch_cols[k] * p
        # colour sums over the pixels in order (a strided axis: numpy sums it in order)
        cr = np.float32(0.0)
        cg = np.float32(0.0)
        cb = np.float32(0.0)
        hist[:] = 0
        t = 0
        for yy in range(p):
            y = y0 + yy
            for xx in range(p):
                x = x0 + xx
                r = np.float32(rgb[y, x, 0])
                gr = np.float32(rgb[y, x, 1])
                bl = np.float32(rgb[y, x, 2])
                cr += r
                cg += gr
                cb += bl
                h = hsv[y, x, 0]
                s = sat_table[hsv[y, x, 1]]
                sat[t] = s
                sat_cos[t] = s * cos_table[h]
                sat_sin[t] = s * sin_table[h]
                value[t] = np.float32(hsv[y, x, 2])
                lv = grey[y, x]
                hist[lv] += 1
                g[t] = np.float32(lv)
                dx = gx[y, x]
                dy = gy[y, x]
                xx2 = dx * dx
                yy2 = dy * dy
                gxx[t] = xx2
                gyy[t] = yy2
                gxy[t] = dx * dy
                grad[t] = np.sqrt(xx2 + yy2)
                alap[t] = np.abs(lap[y, x])
                total = np.float32(-0.0) + r + gr + bl
                total = np.float32(0.0) + total
                if not total >= np.float32(1.0):  # numpy's maximum: NaN stays NaN
                    total = np.float32(1.0)
                chrom[t, 0] = r / total
                chrom[t, 1] = gr / total
                chrom[t, 2] = bl / total
                t += 1
        wsum = _sum(sat, m)
        mean_sat = wsum / fm
        if not wsum >= eps_sat:
            wsum = eps_sat
        hue_cos = _sum(sat_cos, m) / wsum
        hue_sin = _sum(sat_sin, m) / wsum
        out[k, 0] = hue_cos * mean_sat
        out[k, 1] = hue_sin * mean_sat
        out[k, 2] = mean_sat
        out[k, 3] = (_sum(value, m) / fm) / f255
        out[k, 4] = cr / fm
        out[k, 5] = cg / fm
        out[k, 6] = cb / fm
        gmean = _sum(g, m) / fm
        for i in range(m):
            d = g[i] - gmean
            work[i] = d * d
        out[k, 7] = np.sqrt(_sum(work, m) / fm) / f255
        out[k, 8] = (_sum(grad, m) / fm) / f255
        # chromaticity spread: per channel mean and squared deviations, each summed in
        # order (a strided axis), the three channels interleaved (three chains, not one)
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        for i in range(m):
            a0 += chrom[i, 0]
            a1 += chrom[i, 1]
            a2 += chrom[i, 2]
        mu0 = a0 / fm
        mu1 = a1 / fm
        mu2 = a2 / fm
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        for i in range(m):
            d0 = chrom[i, 0] - mu0
            d1 = chrom[i, 1] - mu1
            d2 = chrom[i, 2] - mu2
            a0 += d0 * d0
            a1 += d1 * d1
            a2 += d2 * d2
        spread = np.float32(-0.0)
        spread += np.sqrt(a0 / fm)
        spread += np.sqrt(a1 / fm)
        spread += np.sqrt(a2 / fm)
        spread = np.float32(0.0) + spread
        out[k, 9] = (spread / np.float32(3.0)) * np.float32(10.0)
        if not gmean >= np.float32(1.0):
            gmean = np.float32(1.0)
        g64 = np.float64(gmean)
        _order_stats(hist, flat_ranks, stats)
        for j in range(2):
            out[k, 10 + j] = _lerp(stats[2 * j], stats[2 * j + 1], gammas[j]) / g64
        out[k, 12] = (_sum(alap, m) / fm) / f255
        mxx = _sum(gxx, m) / fm
        myy = _sum(gyy, m) / fm
        mxy = _sum(gxy, m) / fm
        diff = mxx - myy
        den = mxx + myy
        if not den >= np.float32(1e-3):
            den = np.float32(1e-3)
        out[k, 13] = np.sqrt(diff * diff + np.float32(4.0) * (mxy * mxy)) / den
        # coarse pattern: the means of q x q blocks (sums of integers: exact in any order)
        side = p // q
        for by in range(side):
            for bx in range(side):
                acc = np.float32(0.0)
                for iy in range(q):
                    for ix in range(q):
                        acc += g[(by * q + iy) * p + bx * q + ix]
                coarse[by * side + bx] = acc / qq
        cmean = _sum(coarse, nb) / fnb
        for i in range(nb):
            d = coarse[i] - cmean
            cwork[i] = d * d
        out[k, 14] = np.sqrt(_sum(cwork, nb) / fnb) / f255
    return out
