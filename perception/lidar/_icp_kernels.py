"""Compiled inner loops of the scan matcher (numba, ``nopython`` mode, cached on disk).

Internal module of :mod:`perception.lidar.icp`. Each kernel is the loop form of the numpy
code it replaced, with the same formulas evaluated in the same order (element by element;
no reductions over more than two terms), so the matcher's results are bit-identical to
the numpy version's: the sums over all pairs (``J^T J``, ``J^T e``, the residual sum of
squares) stay in numpy. Why compiled: a match is a few iterations over a few hundred
readings, and the numpy version spent most of its 0.7 ms in ~40 calls per iteration on
such short arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from semslam.core.types import BoolArray, FloatArray, IntArray

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

#: the rows of no grid (``_iterate`` with ``nx == 0``)
_NO_ROWS = np.zeros(0, np.int64)


@_jit
def chain_links(
    pts: FloatArray,
    ranges: FloatArray,
    angles: FloatArray,
    circular: bool,
    max_gap: float,
    lam: float,
    noise: float,
) -> BoolArray:
    """Whether each reading and the next (cyclically) lie on one surface: the loop form of
    ``icp._links`` (``noise`` is its ``3 * sigma``)."""
    m = pts.shape[0]
    link = np.empty(m, dtype=np.bool_)
    half = 0.5 * lam
    two_pi = 2.0 * math.pi
    for i in range(m):
        k = i + 1 if i + 1 < m else 0
        dx = pts[k, 0] - pts[i, 0]
        dy = pts[k, 1] - pts[i, 1]
        gap = math.sqrt(dx * dx + dy * dy)
        dphi = abs(angles[k] - angles[i])
        other = two_pi - dphi
        if other < dphi:
            dphi = other
        near = ranges[k] if ranges[k] < ranges[i] else ranges[i]
        phi = half if half < dphi else dphi
        adaptive = near * math.sin(phi) / math.sin(lam - phi) + noise
        if dphi < half:
            limit = max_gap if max_gap < adaptive else adaptive
        else:
            limit = max_gap
        link[i] = gap < limit
    if not circular and m > 0:
        link[m - 1] = False
    return link


@_jit
def chain_normals(
    pts: FloatArray, link: BoolArray, half_window: int
) -> tuple[BoolArray, FloatArray]:
    """Per reading, whether its chained neighbours give a reliable normal, and that unit
    normal ``(m, 2)``: the loop form of ``icp._normals`` after the links (the same sums,
    step by step in the same order: upwards 1..``half_window``, then downwards)."""
    m = pts.shape[0]
    ok = np.empty(m, dtype=np.bool_)
    normals = np.empty((m, 2))
    for i in range(m):
        cnt = 1.0
        sx = 0.0
        sy = 0.0
        sxx = 0.0
        sxy = 0.0
        syy = 0.0
        for sign in (1, -1):
            chained = True
            for step in range(1, half_window + 1):
                j = (i + sign * step) % m
                if sign > 0:
                    chained = chained and link[(j - 1) % m]
                else:
                    chained = chained and link[j]
                qx = pts[j, 0] - pts[i, 0]
                qy = pts[j, 1] - pts[i, 1]
                f = 1.0 if chained else 0.0
                cnt += f
                sx += f * qx
                sy += f * qy
                sxx += f * (qx * qx)
                sxy += f * qx * qy
                syy += f * (qy * qy)
        c = 1.0 if cnt < 1.0 else cnt
        mx = sx / c
        my = sy / c
        cxx = sxx / c - mx * mx
        cyy = syy / c - my * my
        cxy = sxy / c - mx * my
        theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
        tr = cxx + cyy
        det = cxx * cyy - cxy * cxy
        v = 0.25 * tr * tr - det
        disc = math.sqrt(0.0 if v < 0.0 else v)
        small = 0.5 * tr - disc
        large = 0.5 * tr + disc
        big = 1e-18 if large < 1e-18 else large
        ok[i] = (cnt >= 3) and (large > 0) and (small < 0.1 * big)
        normals[i, 0] = -math.sin(theta)
        normals[i, 1] = math.cos(theta)
    return ok, normals


@_jit
def transform(src: FloatArray, c: float, s: float, x: float, y: float) -> FloatArray:
    """``src`` (N, 2) rotated by (c, s) and moved by (x, y)."""
    n = src.shape[0]
    q = np.empty((n, 2))
    for i in range(n):
        q[i, 0] = c * src[i, 0] - s * src[i, 1] + x
        q[i, 1] = s * src[i, 0] + c * src[i, 1] + y
    return q


@_jit
def _pairs(
    q: FloatArray, dist: FloatArray, j: IntArray, ref: FloatArray, normals: FloatArray
) -> tuple[IntArray, IntArray]:
    """The rows of ``q`` with a correspondence (finite distance) and their reference rows."""
    n = q.shape[0]
    rows = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if math.isfinite(dist[i]):
            rows[m] = i
            m += 1
    rows = rows[:m]
    jj = np.empty(m, dtype=np.int64)
    for k in range(m):
        jj[k] = j[rows[k]]
    return rows, jj


@_jit
def _residuals(
    q: FloatArray,
    rows: IntArray,
    jj: IntArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
) -> tuple[FloatArray, FloatArray]:
    """Point-to-line residuals of the pairs and their Jacobian rows ``(m, 3)``."""
    m = rows.shape[0]
    e = np.empty(m)
    jac = np.empty((m, 3))
    for k in range(m):
        i = rows[k]
        r = jj[k]
        n0 = normals[r, 0]
        n1 = normals[r, 1]
        q0 = q[i, 0]
        q1 = q[i, 1]
        e[k] = n0 * (q0 - ref[r, 0]) + n1 * (q1 - ref[r, 1])
        d0 = -(q1 - y)
        d1 = q0 - x
        jac[k, 0] = n0
        jac[k, 1] = n1
        jac[k, 2] = n0 * d0 + n1 * d1
    return e, jac


@_jit
def icp_terms(
    q: FloatArray,
    dist: FloatArray,
    j: IntArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
    huber: float,
    floor_spread: float,
    trim_scale: float,
    trim_min: float,
) -> tuple[int, FloatArray, FloatArray, FloatArray]:
    """One ICP iteration's pairs: their count, residuals ``e``, Jacobian ``J`` (m, 3) and
    Huber-weighted, trimmed ``J * w`` (a pair further off its line than ``trim_min``, or
    than ``trim_scale`` x the median absolute residual when more than half are beyond
    ``floor_spread``, weighs 0)."""
    rows, jj = _pairs(q, dist, j, ref, normals)
    e, jac = _residuals(q, rows, jj, ref, normals, x, y)
    m = e.shape[0]
    ae = np.abs(e)
    beyond = 0
    for k in range(m):
        if ae[k] > floor_spread:
            beyond += 1
    cut = trim_min
    if 2 * beyond > m:
        cut = trim_scale * np.median(ae)
    jw = np.empty((m, 3))
    for k in range(m):
        a = ae[k]
        if a > cut:
            w = 0.0
        elif a <= huber:
            w = 1.0
        else:
            w = huber / (1e-12 if a < 1e-12 else a)
        jw[k, 0] = jac[k, 0] * w
        jw[k, 1] = jac[k, 1] * w
        jw[k, 2] = jac[k, 2] * w
    return m, e, jac, jw


@_jit
def final_terms(
    q: FloatArray,
    dist: FloatArray,
    j: IntArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
    inlier_distance: float,
) -> tuple[FloatArray, FloatArray, IntArray]:
    """The converged match's inliers (within ``inlier_distance`` of their line and 4 x that
    of their reading): residuals, Jacobian rows ``(m, 3)`` and reference rows."""
    rows, jj = _pairs(q, dist, j, ref, normals)
    e, jac = _residuals(q, rows, jj, ref, normals, x, y)
    m = e.shape[0]
    far = inlier_distance * 4.0
    keep = np.empty(m, dtype=np.int64)
    n_in = 0
    for k in range(m):
        if abs(e[k]) < inlier_distance and dist[rows[k]] < far:
            keep[n_in] = k
            n_in += 1
    keep = keep[:n_in]
    return e[keep], jac[keep], jj[keep]


@_jit
def nearest(q: FloatArray, ref: FloatArray, bound: float) -> tuple[FloatArray, IntArray]:
    """Each row of ``q``'s nearest row of ``ref`` by brute force, as
    ``cKDTree(ref).query(q, distance_upper_bound=bound)`` returns it: the distance
    (``inf`` beyond ``bound``) and the row (``len(ref)`` beyond it). The squared distance
    is summed over the coordinates in order, as the KD-tree does."""
    n = q.shape[0]
    m = ref.shape[0]
    dist = np.full(n, np.inf)
    idx = np.full(n, m, dtype=np.int64)
    for i in range(n):
        best = np.inf
        arg = m
        q0 = q[i, 0]
        q1 = q[i, 1]
        for k in range(m):
            d0 = q0 - ref[k, 0]
            d1 = q1 - ref[k, 1]
            d2 = d0 * d0 + d1 * d1
            if d2 < best:
                best = d2
                arg = k
        if arg < m:
            d = math.sqrt(best)
            if d < bound:
                dist[i] = d
                idx[i] = arg
    return dist, idx


@_jit
def icp_iterate(
    src: FloatArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
    th: float,
    iterations: int,
    bound: float,
    huber: float,
    floor_spread: float,
    trim_scale: float,
    trim_min: float,
    min_pairs: int,
    tolerance: float,
) -> tuple[bool, float, float, float, bool]:
    """The Gauss-Newton iterations of :func:`perception.lidar.icp.match_to_reference`
    with :func:`nearest` for the pairs (small scans, where a KD-tree's per-call cost
    dominates): ``(ok, x, y, theta, converged)``, ``ok`` false when a step failed (too
    few pairs, a singular or non-finite step). The same steps as the numpy loop, whose
    3 x 3 products and solve go through the same BLAS and LAPACK calls."""
    return _iterate(
        src, ref, normals, x, y, th, iterations, bound, huber, floor_spread, trim_scale,
        trim_min, min_pairs, tolerance, _NO_ROWS, _NO_ROWS, 0.0, 0.0, 0.0, 0, 0,
    )  # fmt: skip


@_jit
def icp_iterate_grid(
    src: FloatArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
    th: float,
    iterations: int,
    bound: float,
    huber: float,
    floor_spread: float,
    trim_scale: float,
    trim_min: float,
    min_pairs: int,
    tolerance: float,
    order: IntArray,
    start: IntArray,
    x0: float,
    y0: float,
    cell: float,
    nx: int,
    ny: int,
) -> tuple[bool, float, float, float, bool]:
    """:func:`icp_iterate` with its pairs from the reference's grid (:func:`grid_build`
    with cells wider than ``bound``, ``nx > 0``): the same pairs, so the same steps."""
    return _iterate(
        src, ref, normals, x, y, th, iterations, bound, huber, floor_spread, trim_scale,
        trim_min, min_pairs, tolerance, order, start, x0, y0, cell, nx, ny,
    )  # fmt: skip


@_jit
def _iterate(
    src: FloatArray,
    ref: FloatArray,
    normals: FloatArray,
    x: float,
    y: float,
    th: float,
    iterations: int,
    bound: float,
    huber: float,
    floor_spread: float,
    trim_scale: float,
    trim_min: float,
    min_pairs: int,
    tolerance: float,
    order: IntArray,
    start: IntArray,
    x0: float,
    y0: float,
    cell: float,
    nx: int,
    ny: int,
) -> tuple[bool, float, float, float, bool]:
    """The iterations of :func:`icp_iterate` (pairs from :func:`nearest`, ``nx == 0``)
    and :func:`icp_iterate_grid` (from :func:`grid_nearest`)."""
    converged = False
    p0 = np.inf
    p1 = np.inf
    p2 = np.inf
    eye = np.eye(3)
    for _ in range(iterations):
        q = transform(src, math.cos(th), math.sin(th), x, y)
        if nx == 0:
            dist, j = nearest(q, ref, bound)
        else:
            dist, j = grid_nearest(q, ref, order, start, x0, y0, cell, nx, ny, bound)
        n_pairs, e, jac, jw = icp_terms(
            q, dist, j, ref, normals, x, y, huber, floor_spread, trim_scale, trim_min
        )
        if n_pairs < min_pairs:
            return False, x, y, th, False
        h = jw.T @ jac
        g = jw.T @ e
        try:
            step = -np.linalg.solve(h + 1e-12 * np.trace(h) * eye, g)
        except Exception:  # numba raises LinAlgError on a singular system
            return False, x, y, th, False
        s0 = step[0]
        s1 = step[1]
        s2 = step[2]
        if not (math.isfinite(s0) and math.isfinite(s1) and math.isfinite(s2)):
            return False, x, y, th, False
        flip = abs(s0 + p0) + abs(s1 + p1) + abs(s2 + p2)
        if flip < 0.1 * (abs(s0) + abs(s1) + abs(s2)):
            # correspondences flip back and forth (a 2-cycle): settle in the middle
            s0 = 0.5 * s0
            s1 = 0.5 * s1
            s2 = 0.5 * s2
            converged = True
        x, y, th = x + s0, y + s1, th + s2
        p0, p1, p2 = s0, s1, s2
        if converged or (abs(s0) + abs(s1) < tolerance and abs(s2) < tolerance):
            converged = True
            break
    return True, x, y, th, converged


@_jit
def grid_build(
    ref: FloatArray, cell: float, max_cells: int
) -> tuple[IntArray, IntArray, float, float, int, int]:
    """A grid of square cells of side ``cell`` over the rows of ``ref`` for
    :func:`grid_nearest`: the rows by cell (counting sort, increasing row order within a
    cell), each cell's start in that order, the grid's corner and size. ``nx = 0`` when
    the grid would have more than ``max_cells`` cells (or ``ref`` is empty, or ``cell``
    not positive): the caller searches some other way."""
    m = ref.shape[0]
    order = np.zeros(m, np.int64)
    start = np.zeros(1, np.int64)
    if m == 0 or not cell > 0.0:
        return order, start, 0.0, 0.0, 0, 0
    x0 = ref[0, 0]
    x1 = x0
    y0 = ref[0, 1]
    y1 = y0
    for k in range(m):
        x0 = min(x0, ref[k, 0])
        x1 = max(x1, ref[k, 0])
        y0 = min(y0, ref[k, 1])
        y1 = max(y1, ref[k, 1])
    fx = (x1 - x0) / cell
    fy = (y1 - y0) / cell
    if not (fx < max_cells and fy < max_cells):  # (also NaN)
        return order, start, 0.0, 0.0, 0, 0
    nx = int(fx) + 1
    ny = int(fy) + 1
    if nx * ny > max_cells:
        return order, start, 0.0, 0.0, 0, 0
    cx = np.empty(m, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for k in range(m):
        c = min(int((ref[k, 1] - y0) / cell), ny - 1) * nx + min(
            int((ref[k, 0] - x0) / cell), nx - 1
        )
        cx[k] = c
        start[c + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    for k in range(m):
        order[fill[cx[k]]] = k
        fill[cx[k]] += 1
    return order, start, x0, y0, nx, ny


@_jit
def grid_nearest(
    q: FloatArray,
    ref: FloatArray,
    order: IntArray,
    start: IntArray,
    x0: float,
    y0: float,
    cell: float,
    nx: int,
    ny: int,
    bound: float,
) -> tuple[FloatArray, IntArray]:
    """:func:`nearest`'s answer (the least squared distance, the first row among equals,
    kept when its distance is below ``bound``) from the rows of the 3 x 3 cells around
    each query. The cells (:func:`grid_build`) are wider than ``bound`` by more than the
    round-off of a distance, so a row outside them is farther than ``bound``: when it is
    the nearest, every row is, and neither search keeps a pair."""
    n = q.shape[0]
    m = ref.shape[0]
    dist = np.full(n, np.inf)
    idx = np.full(n, m, dtype=np.int64)
    for i in range(n):
        q0 = q[i, 0]
        q1 = q[i, 1]
        gx = (q0 - x0) / cell
        gy = (q1 - y0) / cell
        if not (gx > -2.0 and gx < nx + 1.0 and gy > -2.0 and gy < ny + 1.0):
            continue  # (also NaN)
        ix = math.floor(gx)
        iy = math.floor(gy)
        best = np.inf
        arg = m
        for by in range(max(iy - 1, 0), min(iy + 1, ny - 1) + 1):
            for bx in range(max(ix - 1, 0), min(ix + 1, nx - 1) + 1):
                c = by * nx + bx
                for p in range(start[c], start[c + 1]):
                    k = order[p]
                    d0 = q0 - ref[k, 0]
                    d1 = q1 - ref[k, 1]
                    d2 = d0 * d0 + d1 * d1
                    if d2 < best or (d2 == best and k < arg):
                        best = d2
                        arg = k
        if arg < m:
            d = math.sqrt(best)
            if d < bound:
                dist[i] = d
                idx[i] = arg
    return dist, idx
