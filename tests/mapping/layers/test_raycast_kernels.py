"""The compiled occupancy insertion gives the numpy version's cells bit for bit: the numpy
code it replaced is kept here as the reference (every beam kind: returns, no returns,
dropouts among returns, NaN, out of limits)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.config import LayersConfig
from mapping.errors import MappingError
from mapping.layers import TiledLogOdds, cast_scan
from mapping.layers._raycast import mark_free, neighbour_min
from mapping.layers.occupancy import DROPOUT_NEIGHBOURS


def _reference_add_window(st: TiledLogOdds, row0: int, col0: int, delta: np.ndarray) -> None:
    t = st.tile
    h, w = delta.shape
    for tr in range(row0 // t, (row0 + h - 1) // t + 1):
        r_lo, r_hi = max(row0, tr * t), min(row0 + h, (tr + 1) * t)
        for tc in range(col0 // t, (col0 + w - 1) // t + 1):
            c_lo, c_hi = max(col0, tc * t), min(col0 + w, (tc + 1) * t)
            part = delta[r_lo - row0 : r_hi - row0, c_lo - col0 : c_hi - col0]
            if not part.any():
                continue
            tile_arr = st.tiles.setdefault((tr, tc), np.zeros((t, t), np.float32))
            view = tile_arr[r_lo - tr * t : r_hi - tr * t, c_lo - tc * t : c_hi - tc * t]
            view += part
            np.clip(view, st.lo_min, st.lo_max, out=view)


def _reference_cast(
    st: TiledLogOdds,
    pose: tuple[float, float, float],
    angles: np.ndarray,
    ranges: np.ndarray,
    range_min: float,
    range_max: float,
    config: LayersConfig,
) -> None:
    px, py, th = pose
    r = np.asarray(ranges, np.float64)
    res = st.resolution
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r >= range_min) & (r < range_max) & (r > 0)
        no_return = ~np.isnan(r) & ~valid & ((r >= range_max) | np.isinf(r))
    free_len = np.where(valid, r, 0.0)
    if config.clear_no_return:
        n = r.shape[0]
        rv = np.where(valid, r, np.inf)
        full = abs(abs(angles[-1] - angles[0]) * n / (n - 1) - 2 * np.pi) < 1e-6
        nb = neighbour_min(rv, min(DROPOUT_NEIGHBOURS, n - 1), bool(full))
        reach = np.where(np.isfinite(nb), np.minimum(nb, range_max), range_max)
        free_len = np.where(no_return, reach, free_len)
    lim = np.maximum(free_len - 0.5 * res, 0.0)
    if not (valid.any() or lim.any()):
        return
    step = res * config.ray_step
    a = angles + th
    cos_a, sin_a = np.cos(a), np.sin(a)
    inv = 1.0 / res
    hx, hy = px + cos_a[valid] * r[valid], py + sin_a[valid] * r[valid]
    ex, ey = px + cos_a * lim, py + sin_a * lim
    xs = np.concatenate([hx, ex, [px]])
    ys = np.concatenate([hy, ey, [py]])
    c0, c1 = int(np.floor(xs.min() * inv)), int(np.floor(xs.max() * inv))
    r0, r1 = int(np.floor(ys.min() * inv)), int(np.floor(ys.max() * inv))
    h, w = r1 - r0 + 1, c1 - c0 + 1
    delta = np.zeros(h * w, np.float32)
    mark_free(
        delta, w, h, px * inv - c0, py * inv - r0, cos_a * inv, sin_a * inv, lim, step,
        config.log_odds_miss,
    )  # fmt: skip
    hc = np.floor(hx * inv).astype(np.int64) - c0
    hr = np.floor(hy * inv).astype(np.int64) - r0
    delta[hr * w + hc] = config.log_odds_hit
    _reference_add_window(st, r0, c0, delta.reshape(h, w))


def _same(a: TiledLogOdds, b: TiledLogOdds) -> bool:
    return a.tiles.keys() == b.tiles.keys() and all(
        np.array_equal(a.tiles[k], b.tiles[k]) for k in a.tiles
    )


@pytest.mark.parametrize("clear", [True, False])
def test_compiled_cast_gives_the_numpy_cells(clear: bool) -> None:
    rng = np.random.default_rng(3)
    cfg = LayersConfig(clear_no_return=clear)
    for beams, span in [(360, 2 * math.pi), (181, math.pi), (2, 0.1)]:
        angles = np.linspace(-0.5 * span, 0.5 * span, beams, endpoint=span < 2 * math.pi)
        new, ref = TiledLogOdds(0.05), TiledLogOdds(0.05)
        for _ in range(15):
            ranges = rng.uniform(0.02, 7.0, beams)
            kinds = rng.uniform(size=beams)
            ranges[kinds < 0.1] = np.inf
            ranges[(kinds >= 0.1) & (kinds < 0.15)] = np.nan
            ranges[(kinds >= 0.15) & (kinds < 0.2)] = 6.0  # at the maximum range
            ranges[(kinds >= 0.2) & (kinds < 0.22)] = 0.0
            pose = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi))
            cast_scan(new, pose, angles, ranges.astype(np.float32), 0.05, 6.0, cfg)
            _reference_cast(ref, pose, angles, ranges.astype(np.float32), 0.05, 6.0, cfg)
        assert ref.tiles
        assert _same(new, ref)


def test_add_window_allocates_and_clamps_as_numpy() -> None:
    rng = np.random.default_rng(4)
    new = TiledLogOdds(0.1, tile=16, lo_min=-1.0, lo_max=1.3)
    ref = TiledLogOdds(0.1, tile=16, lo_min=-1.0, lo_max=1.3)
    for _ in range(30):
        h, w = rng.integers(1, 50, 2)
        delta = np.where(rng.uniform(size=(h, w)) < 0.2, rng.normal(0, 0.8, (h, w)), 0.0)
        row0, col0 = (int(v) for v in rng.integers(-60, 60, 2))
        new.add_window(row0, col0, delta.astype(np.float32))
        _reference_add_window(ref, row0, col0, delta.astype(np.float32))
    assert _same(new, ref)
    assert max(float(t.max()) for t in new.tiles.values()) == np.float32(1.3)


def test_mismatched_angles_and_ranges_are_an_error() -> None:
    with pytest.raises(MappingError, match="ranges but"):
        cast_scan(TiledLogOdds(0.1), (0, 0, 0), np.zeros(3), np.ones(4), 0.05, 6.0, LayersConfig())
