"""Compiled inner loops of the lidar extractors (numba, ``nopython`` mode, cached on disk).

Internal module. Each kernel is the loop form of the numpy code it replaced, with the
same formulas in the same order where it matters (thresholds are applied to the same
expressions), so the extractors' outputs agree with the numpy version to round-off. Plain
arrays in and out; no Python objects. Why compiled: a 360-beam scan needs ~1400 numpy calls
of 2-7 us each on arrays of tens of numbers, which alone is over the 2 ms budget.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from semslam.core.types import BoolArray, FloatArray, IntArray

#: division by zero gives inf / NaN as in numpy (the values are then rejected), not an exception
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def line_fit(
    x: FloatArray, y: FloatArray, w: FloatArray
) -> tuple[float, float, float, float, float, float, float]:
    """Weighted TLS line of the points ``(x, y)``: Hesse ``rho >= 0``, unit normal
    ``(nx, ny)``, the weighted centroid's position along the line, the weighted residual sum
    of squares, the weighted spread along the line and the weight sum."""
    m = x.shape[0]
    sw = 0.0
    sx = 0.0
    sy = 0.0
    for i in range(m):
        sw += w[i]
        sx += w[i] * x[i]
        sy += w[i] * y[i]
    cx = sx * (1.0 / sw)
    cy = sy * (1.0 / sw)
    vxx = 0.0
    vxy = 0.0
    vyy = 0.0
    for i in range(m):
        qx = x[i] - cx
        qy = y[i] - cy
        vxx += w[i] * qx * qx
        vxy += w[i] * qx * qy
        vyy += w[i] * qy * qy
    theta = 0.5 * math.atan2(2.0 * vxy, vxx - vyy)
    nx = -math.sin(theta)
    ny = math.cos(theta)
    rho = nx * cx + ny * cy
    if rho < 0:
        rho, nx, ny = -rho, -nx, -ny
    half = 0.5 * (vxx + vyy)
    disc = math.sqrt(max(0.25 * (vxx - vyy) ** 2 + vxy * vxy, 0.0))
    return rho, nx, ny, nx * cy - ny * cx, max(half - disc, 0.0), half + disc, sw


@_jit
def ransac_batch(
    px: FloatArray,
    py: FloatArray,
    pos: IntArray,
    ok: BoolArray,
    free_pos: IntArray,
    seeds: IntArray,
    cols: IntArray,
    distance: float,
    circular: bool,
    consensus: int,
    min_length: float,
    tried: BoolArray,
) -> tuple[BoolArray, IntArray, BoolArray]:
    """Score ``K`` RANSAC hypotheses (rows of ``pos``: the seed reading, then the samples,
    usable where ``ok``) against the free readings ``free_pos`` (seeds at columns ``cols``).

    Per hypothesis (its TLS line fitted relative to its seed): the inlier mask ``(K, F)`` (residual below ``distance``), the length of the unbroken
    scan-order run of inliers that holds the seed (continued across the end of a
    full-circle scan; 0 with fewer than 3 usable points) and whether it is a candidate
    (at least ``consensus`` readings and ``min_length`` long between its end readings).
    Readings of the weak runs and their seeds are marked in ``tried`` (in place).
    """
    k, p = pos.shape
    f = free_pos.shape[0]
    n_pts = px.shape[0]
    inl = np.empty((k, f), dtype=np.bool_)
    counts = np.zeros(k, dtype=np.int64)
    cand = np.zeros(k, dtype=np.bool_)
    for h in range(k):
        i0 = pos[h, 0] if pos[h, 0] >= 0 else pos[h, 0] + n_pts
        x0 = px[i0]
        y0 = py[i0]
        sw = 0.0
        sx = 0.0
        sy = 0.0
        sxx = 0.0
        sxy = 0.0
        syy = 0.0
        for s in range(p):
            if not ok[h, s]:
                continue
            i = pos[h, s] if pos[h, s] >= 0 else pos[h, s] + n_pts
            qx = px[i] - x0
            qy = py[i] - y0
            sw += 1.0
            sx += qx
            sy += qy
            sxx += qx * qx
            sxy += qx * qy
            syy += qy * qy
        mx = sx / sw
        my = sy / sw
        sxx -= sw * mx * mx
        sxy -= sw * mx * my
        syy -= sw * my * my
        theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        nx = -math.sin(theta)
        ny = math.cos(theta)
        r = nx * (x0 + mx) + ny * (y0 + my)
        n_out = 0
        first_out = f
        last_out = -1
        for j in range(f):
            q = free_pos[j]
            inside = abs(nx * px[q] + ny * py[q] - r) < distance
            inl[h, j] = inside
            if not inside:
                n_out += 1
                if first_out == f:
                    first_out = j
                last_out = j
        # the seed's run: from after the last outlier at or before it to the next outlier
        c = cols[h]
        if inl[h, c]:
            a = c
            while a > 0 and inl[h, a - 1]:
                a -= 1
        else:
            a = c + 1
        b = c + 1
        while b < f and inl[h, b]:
            b += 1
        c2 = 0
        d2 = 0
        if circular and f > 1 and inl[h, 0] and inl[h, f - 1] and n_out > 0:
            if a == 0:
                c2 = last_out + 1
                d2 = f
            elif b == f:
                d2 = first_out
        count = b - a + d2 - c2
        if sw < 3.0:
            count = 0
        counts[h] = count
        if count < consensus:
            # readings whose neighbourhood gave no line are not seeded again
            for j in range(a, b):
                tried[free_pos[j]] = True
            for j in range(c2, d2):
                tried[free_pos[j]] = True
            tried[seeds[h]] = True
            continue
        # long enough along its line: the run's ends along the line are its end readings
        wrapped = d2 > c2
        first = c2 if (wrapped and d2 == f) else a
        last = (d2 if (wrapped and c2 == 0) else b) - 1
        qf = free_pos[first]
        ql = free_pos[last]
        ex = px[ql] - px[qf]
        ey = py[ql] - py[qf]
        cand[h] = abs(ey * nx - ex * ny) >= min_length
    return inl, counts, cand


@_jit
def accept_wall(
    fx: FloatArray,
    fy: FloatArray,
    franges: FloatArray,
    alive: BoolArray,
    col: BoolArray,
    seed_col: int,
    distance: float,
    max_gap: float,
    min_length: float,
    min_cos: float,
    ox: float,
    oy: float,
    increment: float,
    consensus: int,
) -> tuple[bool, FloatArray, IntArray]:
    """Refit a RANSAC hypothesis on its consensus set ``col`` (a mask over the free
    readings ``(fx, fy)``): the TLS line, its alive members within ``distance``, the
    gap-free run of them along the line that holds ``seed_col`` (a gap is wider than
    ``max_gap`` and than 2.5 beam spacings there), then the incidence-weighted TLS of that
    run. Returns ``(ok, [rho, nx, ny, along, rss, spread, sw, t0, t1], run columns)``."""
    vals = np.zeros(9)
    nc = 0
    for j in range(col.shape[0]):
        if col[j]:
            nc += 1
    cx = np.empty(nc)
    cy = np.empty(nc)
    q = 0
    for j in range(col.shape[0]):
        if col[j]:
            cx[q] = fx[j]
            cy[q] = fy[j]
            q += 1
    rho, nx, ny, _, _, _, _ = line_fit(cx, cy, np.ones(nc))
    members = np.empty(fx.shape[0], dtype=np.int64)
    nm = 0
    for j in range(fx.shape[0]):
        if alive[j] and abs(fx[j] * nx + fy[j] * ny - rho) < distance:
            members[nm] = j
            nm += 1
    if nm < consensus:
        return False, vals, members[:0]
    members = members[:nm]
    # in order along the line
    t = np.empty(nm)
    for i in range(nm):
        t[i] = fx[members[i]] * -ny + fy[members[i]] * nx
    order = np.argsort(t, kind="mergesort")
    ordered = members[order]
    ts = t[order]
    # the sensor's distance to the line; range^2 / max(dist, 0.1 range) is range / cos(i)
    dist = abs(rho - nx * ox - ny * oy)
    spacing = np.zeros(nm)
    for i in range(nm):
        rr = franges[ordered[i]]
        den = max(0.1 * rr, dist)
        if dist > 0.0:
            spacing[i] = (increment * rr) * rr / den
        elif den > 0.0:
            # a line through the sensor: a reading at the sensor itself has no spacing
            spacing[i] = increment * rr * rr / den
    lo = 0
    hi = nm
    best_lo = 0
    best_len = -1
    found = False
    start = 0
    for i in range(nm):
        end_here = i == nm - 1
        if not end_here:
            allowed = max(max(spacing[i], spacing[i + 1]) * 2.5, max_gap)
            end_here = (ts[i + 1] - ts[i]) > allowed
        if end_here:
            # the run [start, i]: the seed's, else the longest (the first of equals)
            for s in range(start, i + 1):
                if ordered[s] == seed_col:
                    lo, hi, found = start, i + 1, True
                    break
            if i + 1 - start > best_len:
                best_len = i + 1 - start
                best_lo = start
            if found:
                break
            start = i + 1
    if not found:
        lo, hi = best_lo, best_lo + best_len
    run = ordered[lo:hi].copy()
    n = run.shape[0]
    if n < consensus:
        return False, vals, run
    # weights 1 / max(cos(incidence), cap)^2 with cos = dist / max(range, dist)
    cap = max(min_cos, 1e-3)
    sx = np.empty(n)
    sy = np.empty(n)
    wt = np.empty(n)
    for i in range(n):
        sx[i] = fx[run[i]]
        sy[i] = fy[run[i]]
        v = min(max(franges[run[i]], dist) * (1.0 / max(dist, 1e-300)), 1.0 / cap)
        wt[i] = v * v
    rho, nx, ny, along, rss, spread, sw = line_fit(sx, sy, wt)
    t0 = math.inf
    t1 = -math.inf
    for i in range(n):
        ti = sx[i] * -ny + sy[i] * nx
        t0 = min(t0, ti)
        t1 = max(t1, ti)
    vals[0] = rho
    vals[1] = nx
    vals[2] = ny
    vals[3] = along
    vals[4] = rss
    vals[5] = spread
    vals[6] = sw
    vals[7] = t0
    vals[8] = t1
    return t1 - t0 >= min_length, vals, run


@_jit
def mean_shift_labels(
    points: FloatArray, bandwidth: float, gaussian: bool, max_iterations: int
) -> tuple[IntArray, FloatArray]:
    """Mean-shift of every reading of ``(M, 2)`` points (flat or Gaussian kernel): each
    candidate moves to the kernel-weighted mean of the readings until it moves less than
    1% of the bandwidth; then each unlabelled candidate, in order, starts a mode and labels
    every unlabelled one within half a bandwidth. Labels and where each candidate ended."""
    m = points.shape[0]
    h2 = bandwidth * bandwidth
    tol2 = (1e-2 * bandwidth) ** 2
    pn = np.empty(m)
    for j in range(m):
        pn[j] = points[j, 0] * points[j, 0] + points[j, 1] * points[j, 1]
    x = points.copy()
    for i in range(m):
        xi = points[i, 0]
        yi = points[i, 1]
        for _ in range(max(max_iterations, 0)):
            xx = xi * xi + yi * yi
            sw = 0.0
            nx = 0.0
            ny = 0.0
            for j in range(m):
                d2 = xx + (pn[j] - 2.0 * (xi * points[j, 0] + yi * points[j, 1]))
                if gaussian:
                    wj = math.exp(-0.5 * max(d2, 0.0) / h2) if d2 < 9.0 * h2 else 0.0
                else:
                    wj = 1.0 if d2 < h2 else 0.0
                sw += wj
                nx += wj * points[j, 0]
                ny += wj * points[j, 1]
            if sw > 0:
                # a window holding no reading (a far-moved Gaussian candidate) stays put
                nx /= sw
                ny /= sw
            else:
                nx = xi
                ny = yi
            dx = nx - xi
            dy = ny - yi
            xi = nx
            yi = ny
            if dx * dx + dy * dy <= tol2:
                break
        x[i, 0] = xi
        x[i, 1] = yi
    xn = np.empty(m)
    for i in range(m):
        xn[i] = x[i, 0] * x[i, 0] + x[i, 1] * x[i, 1]
    labels = np.full(m, -1, dtype=np.int64)
    n_modes = 0
    for i in range(m):
        if labels[i] >= 0:
            continue
        # its own mode even when the bandwidth is 0 (nothing is nearer than 0.25 h^2 then)
        labels[i] = n_modes
        for j in range(i + 1, m):
            if labels[j] < 0:
                near = (xn[i] + xn[j]) - 2.0 * (x[i, 0] * x[j, 0] + x[i, 1] * x[j, 1])
                if near < 0.25 * h2:
                    labels[j] = n_modes
        n_modes += 1
    return labels, x


@_jit
def _solve3(a: FloatArray, b: FloatArray, ridge: float) -> FloatArray:
    """``(a + ridge I) x = b`` for a 3x3 ``a`` (LU with partial pivoting, as LAPACK's gesv)."""
    m = np.empty((3, 4))
    for i in range(3):
        for j in range(3):
            m[i, j] = a[i, j]
        m[i, i] += ridge
        m[i, 3] = b[i]
    for col in range(3):
        piv = col
        for i in range(col + 1, 3):
            if abs(m[i, col]) > abs(m[piv, col]):
                piv = i
        if piv != col:
            for j in range(4):
                m[col, j], m[piv, j] = m[piv, j], m[col, j]
        for i in range(col + 1, 3):
            fac = m[i, col] / m[col, col]
            for j in range(col, 4):
                m[i, j] -= fac * m[col, j]
    out = np.empty(3)
    for i in range(2, -1, -1):
        v = m[i, 3]
        for j in range(i + 1, 3):
            v -= m[i, j] * out[j]
        out[i] = v / m[i, i]
    return out


@_jit
def circle_normal_equations(
    p: FloatArray,
    starts: IntArray,
    sizes: IntArray,
    rays: FloatArray,
    weighted: bool,
    c: FloatArray,
    r: FloatArray,
    min_cos: float,
) -> tuple[FloatArray, FloatArray]:
    """Gauss-Newton system of circles ``(c, r)`` (one per cluster; cluster ``k``'s readings
    ``p[starts[k]:starts[k] + sizes[k]]``): ``[J^T W J | J^T W e]`` ``(K, 3, 4)`` and the
    readings' weights, ``1 / cos^2(incidence)`` to the beams ``rays`` (cos capped at
    ``min_cos``) when ``weighted``, else 1."""
    k = starts.shape[0]
    s = np.zeros((k, 3, 4))
    omega = np.ones(p.shape[0])
    cap2 = max(min_cos, 1e-3) ** 2
    ja = np.empty(4)
    for g in range(k):
        for i in range(starts[g], starts[g] + sizes[g]):
            dx = p[i, 0] - c[g, 0]
            dy = p[i, 1] - c[g, 1]
            dist = math.sqrt(max(dx * dx + dy * dy, 1e-18))
            ux = dx / dist
            uy = dy / dist
            if weighted:
                cos = rays[i, 0] * ux + rays[i, 1] * uy
                omega[i] = 1.0 / max(cos * cos, cap2)
            ja[0] = -ux
            ja[1] = -uy
            ja[2] = -1.0
            ja[3] = dist - r[g]
            for a in range(3):
                wa = ja[a] * omega[i]
                for b in range(4):
                    s[g, a, b] += wa * ja[b]
    return s, omega


@_jit
def fit_circles_flat(
    pts: FloatArray,
    starts: IntArray,
    sizes: IntArray,
    rays: FloatArray,
    weighted: bool,
    iterations: int,
    min_cos: float,
    max_radius: float,
    tolerance: float,
    converged_step: float,
    diverging_step: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """Kasa then Gauss-Newton circle fits of the clusters stored one after the other in
    ``pts`` (see ``cylinders._fit_flat`` for the stopping rules). Centres, radii, RMS
    residuals, ``J^T W J`` ``(K, 3, 3)`` and which fits converged."""
    k = starts.shape[0]
    n = pts.shape[0]
    # relative to each cluster's first reading: the sums stay well conditioned
    p = np.empty((n, 2))
    base = np.empty((k, 2))
    c = np.empty((k, 2))
    r = np.empty(k)
    sk = np.empty((3, 4))
    for g in range(k):
        base[g, 0] = pts[starts[g], 0]
        base[g, 1] = pts[starts[g], 1]
        sk[:] = 0.0
        for i in range(starts[g], starts[g] + sizes[g]):
            x = pts[i, 0] - base[g, 0]
            y = pts[i, 1] - base[g, 1]
            p[i, 0] = x
            p[i, 1] = y
            # Kasa: x^2 + y^2 + D x + E y + F = 0 in least squares
            row = (x, y, 1.0, -(x * x + y * y))
            for a in range(3):
                for b in range(4):
                    sk[a, b] += row[a] * row[b]
        sol = _solve3(sk[:, :3], sk[:, 3], 1e-12)
        c[g, 0] = -0.5 * sol[0]
        c[g, 1] = -0.5 * sol[1]
        r[g] = math.sqrt(max(c[g, 0] * c[g, 0] + c[g, 1] * c[g, 1] - sol[2], 1e-12))
    omega: FloatArray = np.ones(n)
    jtj: FloatArray = np.zeros((k, 3, 3))
    converged = np.full(k, iterations <= 0)
    last = np.zeros(k)
    for it in range(iterations):
        s, omega = circle_normal_equations(p, starts, sizes, rays, weighted, c, r, min_cos)
        jtj = s[:, :, :3].copy()
        for g in range(k):
            step = _solve3(s[g, :, :3], s[g, :, 3], 1e-9)
            c[g, 0] -= step[0]
            c[g, 1] -= step[1]
            r[g] -= step[2]
            last[g] = max(abs(step[0]), abs(step[1]), abs(step[2]))
            converged[g] = last[g] < converged_step
        if converged.all():
            break
        go_on = False
        for g in range(k):
            busy = last[g] >= tolerance and r[g] <= 1.25 * max_radius
            if busy and (last[g] <= diverging_step or it == 0):
                go_on = True
        if not go_on:
            break
    rms = np.empty(k)
    for g in range(k):
        acc = 0.0
        for i in range(starts[g], starts[g] + sizes[g]):
            dx = p[i, 0] - c[g, 0]
            dy = p[i, 1] - c[g, 1]
            e = math.sqrt(max(dx * dx + dy * dy, 1e-18)) - abs(r[g])
            acc += omega[i] * e * e
        rms[g] = math.sqrt(acc / float(sizes[g]))
        c[g, 0] += base[g, 0]
        c[g, 1] += base[g, 1]
    return c, np.abs(r), rms, jtj, converged


@_jit
def accept_batch(
    fx: FloatArray,
    fy: FloatArray,
    franges: FloatArray,
    free_pos: IntArray,
    inl: BoolArray,
    order: IntArray,
    cols: IntArray,
    seeds: IntArray,
    free: BoolArray,
    tried: BoolArray,
    distance: float,
    max_gap: float,
    min_length: float,
    min_cos: float,
    ox: float,
    oy: float,
    increment: float,
    consensus: int,
) -> tuple[FloatArray, IntArray]:
    """Refit a batch's candidate hypotheses (rows ``order`` of ``inl``, most inliers first)
    with :func:`accept_wall`, each on its inliers that no wall accepted before it in the
    batch took. A candidate whose seed went to such a wall is void; one that fails marks its
    readings and seed in ``tried``; an accepted one's readings leave ``free`` (both in place).
    Returns the accepted walls' values ``(A, 9)`` and reading counts ``(A,)``."""
    f = free_pos.shape[0]
    alive = np.ones(f, dtype=np.bool_)
    vals = np.empty((order.shape[0], 9))
    sizes = np.empty(order.shape[0], dtype=np.int64)
    n_acc = 0
    col = np.empty(f, dtype=np.bool_)
    for j in order:
        if not alive[cols[j]]:
            continue
        nc = 0
        for i in range(f):
            col[i] = inl[j, i] and alive[i]
            nc += col[i]
        if nc < consensus:
            continue
        ok, v, run = accept_wall(
            fx,
            fy,
            franges,
            alive,
            col,
            cols[j],
            distance,
            max_gap,
            min_length,
            min_cos,
            ox,
            oy,
            increment,
            consensus,
        )
        if not ok:
            # its readings need not seed the same failing hypothesis again
            for i in range(f):
                if col[i]:
                    tried[free_pos[i]] = True
            tried[seeds[j]] = True
            continue
        vals[n_acc] = v
        sizes[n_acc] = run.shape[0]
        n_acc += 1
        for i in run:
            alive[i] = False
            free[free_pos[i]] = False
    return vals[:n_acc], sizes[:n_acc]


@_jit
def silhouette_bounds(
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    ox: float,
    oy: float,
    rays: FloatArray,
    kind: IntArray,
    min_slope: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The radius changes ``[lo, hi]`` the silhouette rays allow and the centre's gain per
    unit of radius (see ``cylinders.silhouette_bounds``); NaN bounds propagate as in numpy's
    ``max`` / ``min``."""
    k = centres.shape[0]
    lo = np.full(k, -np.inf)
    hi = np.full(k, np.inf)
    gain = np.empty((k, 3))
    for g in range(k):
        var_r = max(cov3[g, 2, 2], 1e-12)
        for a in range(3):
            gain[g, a] = cov3[g, a, 2] / var_r
        vx = centres[g, 0] - ox
        vy = centres[g, 1] - oy
        for j in range(rays.shape[1]):
            if kind[g, j] == 0:
                continue
            ux = rays[g, j, 0]
            uy = rays[g, j, 1]
            qs = ux * vy - uy * vx
            sgn = -1.0 if qs < 0 else 1.0
            slope = sgn * (ux * gain[g, 1] - uy * gain[g, 0])
            kd = float(kind[g, j])
            c0 = kd * (abs(qs) - radii[g])
            c1 = kd * (slope - 1.0)
            bound = -c0 / c1
            if c1 > min_slope:
                if not math.isnan(lo[g]) and (math.isnan(bound) or bound > lo[g]):
                    lo[g] = bound
            elif c1 < -min_slope:
                if not math.isnan(hi[g]) and (math.isnan(bound) or bound < hi[g]):
                    hi[g] = bound
    return lo, hi, gain


@_jit
def silhouette_update(
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    ox: float,
    oy: float,
    rays: FloatArray,
    kind: IntArray,
    min_slope: float,
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Circle fits conditioned on their silhouettes: the radius as the mean of its normal
    truncated to ``[lo, hi]``, its variance the truncated variance, the centre and the
    covariance by Gaussian conditioning (see ``cylinders.silhouette_update``)."""
    k = centres.shape[0]
    lo, hi, gain = silhouette_bounds(centres, radii, cov3, ox, oy, rays, kind, min_slope)
    new_c = np.empty((k, 2))
    new_r = np.empty(k)
    cov = np.empty((k, 3, 3))
    ok = np.zeros(k, dtype=np.bool_)
    sqrt_2pi = math.sqrt(2.0 * math.pi)
    for g in range(k):
        var_r = max(cov3[g, 2, 2], 1e-12)
        sd = math.sqrt(var_r)
        # standardised bounds, clipped: beyond 30 sigma a bound is as good as infinite
        al = min(max(lo[g] / sd, -30.0), 30.0)
        be = min(max(hi[g] / sd, -30.0), 30.0)
        if math.isnan(lo[g] / sd):
            al = np.nan
        if math.isnan(hi[g] / sd):
            be = np.nan
        # the standard normal's distribution function, 0.5 erfc(-x / sqrt(2))
        mass = 0.5 * math.erfc(-be / math.sqrt(2.0)) - 0.5 * math.erfc(-al / math.sqrt(2.0))
        ok[g] = hi[g] >= lo[g] and mass > 1e-6
        r = radii[g]
        var = var_r
        if ok[g]:
            pa = math.exp(-0.5 * al * al) / sqrt_2pi
            pb = math.exp(-0.5 * be * be) / sqrt_2pi
            zm = max(mass, 1e-12)
            shift = (pa - pb) / zm
            ratio = min(max(1.0 + (al * pa - be * pb) / zm - shift * shift, 1e-6), 1.0)
            r = radii[g] + sd * shift
            var = var_r * ratio
        new_r[g] = r
        dr = r - radii[g]
        new_c[g, 0] = centres[g, 0] + gain[g, 0] * dr
        new_c[g, 1] = centres[g, 1] + gain[g, 1] * dr
        dv = var - var_r
        for a in range(3):
            for b in range(3):
                cov[g, a, b] = cov3[g, a, b] + gain[g, a] * gain[g, b] * dv
    return new_c, new_r, cov, ok


@_jit
def circle_posterior(
    rays: FloatArray,
    ranges: FloatArray,
    ox: float,
    oy: float,
    miss: FloatArray,
    mean0: FloatArray,
    cov0: FloatArray,
    sigma: float,
    z: FloatArray,
    rounds: int,
    r_lo: float,
    r_hi: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """The posterior of one circle ``(cx, cy, r)`` given its readings (unit beam ``rays``
    from ``(ox, oy)``, ``ranges`` with N(0, sigma^2) noise: each reads the distance along
    its ray to the circle, which the ray must meet), the unit ``miss`` rays (they pass the
    circle) and a flat prior on the radius over ``[r_lo, r_hi]``.

    Adaptive importance sampling: ``rounds`` passes, each drawing the fixed standard normal
    ``z`` ``(N, 3)`` from a Gaussian with the current mean and twice the current standard
    deviations (started at ``mean0``, ``cov0``), weighting by the exact posterior over the
    proposal density and re-estimating mean and covariance. Returns the last pass's
    samples, their normalised weights (all 0 when none is possible), the mean, the
    covariance and the effective sample size (0 when it failed)."""
    n_s = z.shape[0]
    n = ranges.shape[0]
    th = np.empty((n_s, 3))
    w = np.zeros(n_s)
    mean = mean0.copy()
    cov = cov0.copy()
    chol = np.zeros((3, 3))
    inv2 = 0.5 / (sigma * sigma)
    ess = 0.0
    for _ in range(rounds):
        # the proposal: Cholesky factor of 4 cov
        a00 = 4.0 * cov[0, 0] + 1e-10
        if not a00 > 0.0:
            return th, np.zeros(n_s), mean, cov, 0.0
        chol[0, 0] = math.sqrt(a00)
        chol[1, 0] = 4.0 * cov[1, 0] / chol[0, 0]
        a11 = 4.0 * cov[1, 1] + 1e-10 - chol[1, 0] * chol[1, 0]
        if not a11 > 0.0:
            return th, np.zeros(n_s), mean, cov, 0.0
        chol[1, 1] = math.sqrt(a11)
        chol[2, 0] = 4.0 * cov[2, 0] / chol[0, 0]
        chol[2, 1] = (4.0 * cov[2, 1] - chol[2, 0] * chol[1, 0]) / chol[1, 1]
        a22 = 4.0 * cov[2, 2] + 1e-10 - chol[2, 0] * chol[2, 0] - chol[2, 1] * chol[2, 1]
        if not a22 > 0.0:
            return th, np.zeros(n_s), mean, cov, 0.0
        chol[2, 2] = math.sqrt(a22)
        best = -math.inf
        for j in range(n_s):
            t0 = mean[0] + chol[0, 0] * z[j, 0]
            t1 = mean[1] + chol[1, 0] * z[j, 0] + chol[1, 1] * z[j, 1]
            t2 = mean[2] + chol[2, 0] * z[j, 0] + chol[2, 1] * z[j, 1] + chol[2, 2] * z[j, 2]
            th[j, 0] = t0
            th[j, 1] = t1
            th[j, 2] = t2
            w[j] = -math.inf
            if t2 < r_lo or t2 > r_hi:
                continue
            vx = t0 - ox
            vy = t1 - oy
            vv = vx * vx + vy * vy
            r2 = t2 * t2
            ok = True
            for s in range(miss.shape[0]):
                across = miss[s, 0] * vy - miss[s, 1] * vx
                if miss[s, 0] * vx + miss[s, 1] * vy > 0.0 and across * across < r2:
                    ok = False
                    break
            acc = 0.0
            for i in range(n):
                if not ok:
                    break
                b = rays[i, 0] * vx + rays[i, 1] * vy
                disc = r2 - (vv - b * b)
                if disc < 0.0:
                    ok = False
                else:
                    e = ranges[i] - (b - math.sqrt(disc))
                    acc += e * e
            if not ok:
                continue
            # log posterior minus log proposal (both up to constants)
            w[j] = 0.5 * (z[j, 0] * z[j, 0] + z[j, 1] * z[j, 1] + z[j, 2] * z[j, 2]) - inv2 * acc
            best = max(best, w[j])
        if best == -math.inf:
            return th, np.zeros(n_s), mean, cov, 0.0
        total = 0.0
        for j in range(n_s):
            w[j] = math.exp(w[j] - best) if w[j] > -math.inf else 0.0
            total += w[j]
        sq = 0.0
        mean = np.zeros(3)
        for j in range(n_s):
            w[j] /= total
            sq += w[j] * w[j]
            for a in range(3):
                mean[a] += w[j] * th[j, a]
        cov = np.zeros((3, 3))
        for j in range(n_s):
            if w[j] > 0.0:
                for a in range(3):
                    da = th[j, a] - mean[a]
                    for b2 in range(a, 3):
                        cov[a, b2] += w[j] * da * (th[j, b2] - mean[b2])
        for a in range(3):
            for b2 in range(a):
                cov[a, b2] = cov[b2, a]
        ess = 1.0 / sq
    return th, w, mean, cov, ess


@_jit
def silhouette_posterior(
    rays: FloatArray,
    ranges: FloatArray,
    starts: IntArray,
    sizes: IntArray,
    active: BoolArray,
    ox: float,
    oy: float,
    srays: FloatArray,
    kind: IntArray,
    centres: FloatArray,
    radii: FloatArray,
    cov3: FloatArray,
    sigma: FloatArray,
    z: FloatArray,
    rounds: int,
    r_lo: float,
    r_hi: float,
    min_ess: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`circle_posterior` of each ``active`` cluster (readings from ``starts``, its
    silhouette's miss rays: ``srays`` of ``kind`` +1), started at ``(centres, radii,
    cov3)``. Where the effective sample size reaches ``min_ess``, the posterior mean and
    covariance replace the start; elsewhere the start stands. Also the sample sizes."""
    k = starts.shape[0]
    new_c = centres.copy()
    new_r = radii.copy()
    new_cov = cov3.copy()
    ess = np.zeros(k)
    mean0 = np.empty(3)
    for g in range(k):
        if not active[g]:
            continue
        n_miss = 0
        for s in range(kind.shape[1]):
            n_miss += kind[g, s] == 1
        miss = np.empty((n_miss, 2))
        q = 0
        for s in range(kind.shape[1]):
            if kind[g, s] == 1:
                miss[q, 0] = srays[g, s, 0]
                miss[q, 1] = srays[g, s, 1]
                q += 1
        mean0[0] = centres[g, 0]
        mean0[1] = centres[g, 1]
        mean0[2] = radii[g]
        a, b = starts[g], starts[g] + sizes[g]
        _, _, mean, cov, e = circle_posterior(
            rays[a:b], ranges[a:b], ox, oy, miss, mean0, cov3[g], sigma[g], z, rounds, r_lo, r_hi
        )
        ess[g] = e
        if e >= min_ess:
            new_c[g, 0] = mean[0]
            new_c[g, 1] = mean[1]
            new_r[g] = mean[2]
            new_cov[g] = cov
    return new_c, new_r, new_cov, ess
