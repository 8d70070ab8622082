"""Evaluate a :class:`RuleSet` over a :class:`CellCues` stack.

Cells are processed in flat chunks (cache-sized), every condition once per chunk and
platform context; for each output the first matching rule in file order decides.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.regions.platforms import PlatformProfile
from perception.regions.rules import (
    NAV_VALUES,
    REGION_SIZE,
    TERRAIN,
    Condition,
    Rule,
    RuleSet,
    load_rules,
)
from semslam.core.checks import readonly
from semslam.core.classes import CLASS_BY_NAME, TERRAIN_CLASSES
from semslam.core.cues import CellCues, Classification
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES

_NAV_CODE = {"unknown": NAV_UNKNOWN, "no": NAV_NO, "yes": NAV_YES}
_CHUNK = 1 << 16
assert set(_NAV_CODE) == set(NAV_VALUES)


def _class_lut(classes: Sequence[str]) -> NDArray[np.bool_]:
    lut = np.zeros(256, bool)
    for c in classes:
        lut[CLASS_BY_NAME[c].code] = True
    return lut


class _Chunk:
    """Flat views of one chunk of cells and the masks computed on them."""

    def __init__(
        self,
        cues: CellCues,
        sl: slice,
        terrain: NDArray[np.uint8],
        nav: dict[str, NDArray[np.int8]],
        region_size: NDArray[np.float32] | None,
    ) -> None:
        self.cues = cues
        self.sl = sl
        self.terrain = terrain
        self.nav = nav
        self.region_size = region_size
        self.cache: dict[tuple[str, str], NDArray[np.bool_]] = {}
        self._flat: dict[str, NDArray[np.float32]] = {}
        self._argmax: tuple[NDArray[np.int16], NDArray[np.float32]] | None = None

    def argmax(self, tp: NDArray[np.float32]) -> tuple[NDArray[np.int16], NDArray[np.float32]]:
        """Most probable class of each cell of the chunk and its probability (first class
        on ties, as ``argmax``). One branch-free pass per class over contiguous rows:
        ``argmax`` along the short class axis of a ``(C, cells)`` array strides across
        rows and was 4-5x slower."""
        if self._argmax is None:
            sub = tp[:, self.sl]
            best = sub[0].copy()
            n = best.shape[0]
            idx = np.zeros(n, np.int16)
            step = np.empty(n, np.int16)
            gt = np.empty(n, bool)
            for k in range(1, sub.shape[0]):
                np.greater(sub[k], best, out=gt)
                np.maximum(best, sub[k], out=best)
                # idx += gt * (k - idx)
                np.subtract(np.int16(k), idx, out=step)
                step *= gt
                idx += step
            self._argmax = (idx, best)
        return self._argmax

    def cue(self, name: str) -> NDArray[np.float32]:
        v = self._flat.get(name)
        if v is None:
            if name == REGION_SIZE:
                assert self.region_size is not None
                v = self.region_size[self.sl]
            else:
                v = self.cues.cue(name).reshape(-1)[self.sl]
            self._flat[name] = v
        return v

    def mask(self, c: Condition, ctx: PlatformProfile | None) -> NDArray[np.bool_]:
        key = (c.key, ctx.name if (ctx is not None and (c.ref or c.kind == "nav")) else "")
        m = self.cache.get(key)
        if m is not None:
            return m
        if c.kind == "compare":
            v = self.cue(c.cue)
            thr = ctx.numeric(c.ref) if c.ref and ctx is not None else c.value
            with np.errstate(invalid="ignore"):
                if c.op == "<":
                    m = v < thr
                elif c.op == "<=":
                    m = v <= thr
                elif c.op == ">":
                    m = v > thr
                elif c.op == ">=":
                    m = v >= thr
                elif c.op == "==":
                    m = v == thr
                else:
                    m = ~np.isnan(v) & (v != thr)
        elif c.kind == "known":
            m = np.isnan(self.cue(c.cue))
            if c.negate:
                m = ~m
        elif c.kind == "class":
            classes = ctx.classes(c.ref) if c.ref and ctx is not None else c.classes
            lut = _class_lut(classes)
            if c.negate:
                lut = ~lut
            m = lut[self.terrain[self.sl]]
        else:  # nav
            m = self.nav[c.platform][self.sl] == _NAV_CODE[c.nav]
            if c.negate:
                m = ~m
        self.cache[key] = m
        return m


def _region_size(terrain: NDArray[np.uint8], cell_area: float) -> NDArray[np.float32]:
    """Per cell, the area (m^2) of its 4-connected region of equal terrain class."""
    from scipy import ndimage

    out = np.zeros(terrain.shape, np.float32)
    for code in np.unique(terrain):
        lab, n = ndimage.label(terrain == code)
        sizes = np.bincount(lab.ravel(), minlength=n + 1).astype(np.float32) * cell_area
        sel = lab > 0
        out[sel] = sizes[lab[sel]]
    return out.reshape(-1)


def _evaluate_output(
    output: str,
    rules: Sequence[tuple[int, Rule]],
    ruleset: RuleSet,
    ch: _Chunk,
    tp: NDArray[np.float32],
    values: NDArray[Any],
    conf: NDArray[np.float32],
    dec: NDArray[np.int16],
    terrain_conf: NDArray[np.float32],
) -> None:
    """Decide ``output`` on the cells of one chunk. Each rule only adds its position (1..)
    to the cells it decides (branch-free arithmetic; masked writes such as
    ``np.copyto(where=m)`` are ~20x slower on a scattered mask and dominated the time),
    then value, confidence and deciding rule come from small lookup tables."""
    sl = ch.sl
    n = sl.stop - sl.start
    undecided = np.ones(n, bool)
    ctx = ruleset.platforms.get(output)
    dep_terrain = output != TERRAIN and ruleset.depends_on_terrain(output)
    k = len(rules) + 1
    lut_dep = np.zeros(k, bool)
    if dep_terrain:
        lut_dep[1:] = ruleset.terrain_dependent(output)
    lut_val = np.zeros(k, np.int16)
    lut_conf = np.zeros(k, np.float32)
    lut_idx = np.full(k, -1, np.int16)
    lut_arg = np.zeros(k, bool)
    if output != TERRAIN:
        lut_val[0] = NAV_UNKNOWN
    pos = np.zeros(n, np.int16)
    tmp = np.empty(n, np.int16)
    for p, (idx, rule) in enumerate(rules, start=1):
        if output == TERRAIN:
            assert rule.terrain is not None
            if rule.terrain == "argmax":
                lut_arg[p] = True
            else:
                lut_val[p] = CLASS_BY_NAME[rule.terrain].code
        else:
            lut_val[p] = _NAV_CODE[rule.navigable[output]]
        lut_conf[p] = rule.confidence
        lut_idx[p] = idx
        m = undecided.copy()
        for c in rule.conditions:
            m &= ch.mask(c, ctx)
        if not m.any():
            continue
        np.multiply(m, np.int16(p), out=tmp)
        pos += tmp
        undecided &= ~m
        if not undecided.any():
            break
    pi = pos.astype(np.intp)
    v = lut_val[pi]
    c_val = lut_conf[pi]
    if output == TERRAIN and lut_arg.any():
        is_arg = lut_arg[pi]
        if is_arg.any():
            am, mx = ch.argmax(tp)
            # v += is_arg * (am - v); c *= mx * is_arg + (1 - is_arg) (exact: mx or 1)
            diff = am - v
            diff *= is_arg
            v += diff
            f = mx * is_arg
            f += ~is_arg
            c_val *= f
    elif dep_terrain:
        # only the decisions that rest on the class carry its confidence
        dep = lut_dep[pi]
        f = terrain_conf[sl] * dep
        f += ~dep
        c_val *= f
    values[sl] = v
    conf[sl] = c_val
    dec[sl] = lut_idx[pi]


def classify(
    cues: CellCues,
    rules: RuleSet | None = None,
    platforms: Sequence[PlatformProfile] | None = None,
) -> Classification:
    """Classify every cell: terrain class and per-platform navigability, with the rule
    that decided each output. ``rules`` defaults to the built-in rules; ``platforms``
    replaces (by name) or adds profiles of the rule set."""
    rs = rules if rules is not None else load_rules()
    if platforms:
        rs = rs.with_platforms(platforms)
    grid = cues.grid
    size = grid.rows * grid.cols
    tp = cues.terrain_probability.reshape(len(TERRAIN_CLASSES), size)
    terrain_v = np.zeros(size, np.uint8)
    nav_v: dict[str, NDArray[np.int8]] = {
        p: np.full(size, NAV_UNKNOWN, np.int8) for p in rs.platforms
    }
    conf: dict[str, NDArray[np.float32]] = {}
    dec: dict[str, NDArray[np.int16]] = {}
    for out in rs.order:
        conf[out] = np.zeros(size, np.float32)
        dec[out] = np.full(size, -1, np.int16)
    by_output = {
        out: [(i, r) for i, r in enumerate(rs.rules) if out in r.outputs()] for out in rs.order
    }
    stages: list[tuple[str, ...]] = [rs.order]
    if rs.uses_region_size():
        stages = [(TERRAIN,), tuple(o for o in rs.order if o != TERRAIN)]
    region: NDArray[np.float32] | None = None
    for stage in stages:
        if TERRAIN not in stage and rs.uses_region_size():
            region = _region_size(terrain_v.reshape(grid.shape), grid.resolution**2)
        for start in range(0, size, _CHUNK):
            sl = slice(start, min(size, start + _CHUNK))
            ch = _Chunk(cues, sl, terrain_v, nav_v, region)
            for out in stage:
                target: NDArray[Any] = terrain_v if out == TERRAIN else nav_v[out]
                _evaluate_output(
                    out, by_output[out], rs, ch, tp, target, conf[out], dec[out], conf[TERRAIN]
                )
    rule, rule_names = _combine(rs, dec, size)
    shape = grid.shape

    def handed(v: NDArray[Any]) -> NDArray[Any]:
        # handed over read-only: the Classification takes the arrays as they are, no copy
        return readonly(v.reshape(shape))

    return Classification(
        grid=grid,
        terrain=handed(terrain_v),
        terrain_confidence=handed(conf[TERRAIN]),
        navigable={p: handed(nav_v[p]) for p in rs.platforms},
        navigable_confidence={p: handed(conf[p]) for p in rs.platforms},
        rules=rs.rule_names,
        decided_by={o: handed(dec[o]) for o in rs.order},
        rule=handed(rule),
        rule_names=rule_names,
    )


def _combine(
    rs: RuleSet, dec: dict[str, NDArray[np.int16]], size: int
) -> tuple[NDArray[np.int16], tuple[str, ...]]:
    """One index per cell for the tuple of deciding rules ``(terrain, platforms...)``."""
    outs = [TERRAIN, *sorted(rs.platforms)]
    base = len(rs.rules) + 1
    # int32 keys while they fit (a few outputs of a few dozen rules): half the traffic
    dtype: type[np.signedinteger[Any]] = np.int32 if base ** len(outs) < 1 << 30 else np.int64
    key: NDArray[np.signedinteger[Any]] = np.zeros(size, dtype)
    mult = 1
    for o in outs:
        d: NDArray[np.signedinteger[Any]] = dec[o].astype(dtype)
        d += 1
        if mult > 1:
            d *= mult
        key += d
        mult *= base
    if mult <= 1 << 22:
        counts = np.bincount(key, minlength=mult)
        present = np.flatnonzero(counts)
        lut = np.full(mult, -1, np.int16 if present.size < 1 << 15 else np.int64)
        # the all-undecided combination (key 0) is "no rule" (-1)
        start = 1 if present.size and present[0] == 0 else 0
        lut[present[start:]] = np.arange(present.size - start)
        rule = lut[key].astype(np.int16, copy=False)
        names = _combination_names(rs, outs, base, present[start:].tolist())
        return rule, tuple(names)
    present, inverse = np.unique(key, return_inverse=True)
    names = _combination_names(rs, outs, base, present.tolist())
    rule = inverse.astype(np.int16)
    if present.size and present[0] == 0:
        rule = np.where(inverse == 0, -1, inverse - 1).astype(np.int16)
        names = names[1:]
    return rule, tuple(names)


def _combination_names(rs: RuleSet, outs: list[str], base: int, keys: list[int]) -> list[str]:
    names: list[str] = []
    for k in keys:
        parts = []
        for o in outs:
            d = k % base - 1
            k //= base
            parts.append(f"{o}={rs.rules[d].name if d >= 0 else '-'}")
        names.append("; ".join(parts))
    return names
