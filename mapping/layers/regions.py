"""Region polygons: connected cells of equal terrain class and navigability.

The only module of ``mapping`` that imports ``cv2`` (contours and connected components).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mapping.errors import MappingError
from semslam.core.checks import as_array
from semslam.core.classes import CLASS_BY_CODE
from semslam.core.labelled_map import NAV_UNKNOWN, SemanticLayers
from semslam.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class Region:
    """One region. ``polygon`` ``(K, 2)`` world xy, counter-clockwise, through the centres
    of the region's boundary cells; ``holes`` clockwise likewise. ``navigable`` maps each
    platform to a NAV_* code; ``area`` (m^2) counts the region's cells; ``rule`` names the
    rule combination that decided most of its cells."""

    polygon: FloatArray
    holes: tuple[FloatArray, ...]
    terrain: int
    terrain_name: str
    navigable: Mapping[str, int]
    area: float
    rule: str
    cells: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygon", as_array(self.polygon, (None, 2), "region.polygon"))
        object.__setattr__(
            self,
            "holes",
            tuple(as_array(h, (None, 2), "region.hole") for h in self.holes),
        )
        object.__setattr__(self, "navigable", dict(self.navigable))


def _signed_area(p: FloatArray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _region_keys(layers: SemanticLayers, observed_only: bool) -> NDArray[np.int64]:
    key = layers.terrain.astype(np.int64)
    mult = 256
    for p in layers.platforms:
        key = key + (layers.navigable[p].astype(np.int64) - NAV_UNKNOWN) * mult
        mult *= 3
    if observed_only:
        key = np.where(layers.observed, key, -1)
    return key


def _merge_small(key: NDArray[np.int64], min_cells: int, passes: int = 3) -> NDArray[np.int64]:
    """Reassign 8-connected components smaller than ``min_cells`` to the most common
    neighbouring key (unobserved ``-1`` cells are never a target nor merged)."""
    import cv2

    key = key.copy()
    cross = np.ones((3, 3), np.uint8)
    for _ in range(passes):
        changed = False
        for k in np.unique(key):
            if k < 0:
                continue
            mask = (key == k).astype(np.uint8)
            _n, lab, stats, _c = cv2.connectedComponentsWithStats(mask, connectivity=8)
            small = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < min_cells) + 1
            for comp in small:
                x, y, w, h = stats[comp, :4]
                r0, c0 = max(0, y - 1), max(0, x - 1)
                r1, c1 = min(key.shape[0], y + h + 1), min(key.shape[1], x + w + 1)
                win = lab[r0:r1, c0:c1] == comp
                ring = cv2.dilate(win.astype(np.uint8), cross).astype(bool) & ~win
                neigh = key[r0:r1, c0:c1][ring]
                neigh = neigh[(neigh >= 0) & (neigh != k)]
                if neigh.size == 0:
                    continue
                vals, counts = np.unique(neigh, return_counts=True)
                sub = key[r0:r1, c0:c1]
                sub[win] = vals[np.argmax(counts)]
                changed = True
        if not changed:
            break
    return key


def regions_from_layers(
    layers: SemanticLayers, min_area: float = 1.0, observed_only: bool = True
) -> list[Region]:
    """Polygons of the connected regions of equal terrain class and navigability per
    platform. Regions smaller than ``min_area`` (m^2) are first merged into their most
    common neighbour; unobserved cells form no region when ``observed_only``."""
    import cv2

    if min_area < 0:
        raise MappingError(f"min_area must be >= 0, got {min_area}")
    grid = layers.grid
    res = grid.resolution
    min_cells = int(np.ceil(min_area / (res * res)))
    key = _region_keys(layers, observed_only)
    if min_cells > 1:
        key = _merge_small(key, min_cells)
    platforms = layers.platforms
    rule = layers.rule
    out: list[Region] = []

    def to_world(contour: NDArray[np.int32]) -> FloatArray:
        pts = contour.reshape(-1, 2).astype(np.float64)
        return np.stack(
            [grid.origin_x + (pts[:, 0] + 0.5) * res, grid.origin_y + (pts[:, 1] + 0.5) * res], 1
        )

    for k in np.unique(key):
        if k < 0:
            continue
        mask = (key == k).astype(np.uint8)
        _n, lab, stats, _c = cv2.connectedComponentsWithStats(mask, connectivity=8)
        contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        if hierarchy is None:
            continue
        hier = hierarchy[0]
        terrain = int(k % 256)
        rest = int(k // 256)
        nav: dict[str, int] = {}
        for p in platforms:
            nav[p] = rest % 3 + NAV_UNKNOWN
            rest //= 3
        for i, cnt in enumerate(contours):
            if hier[i][3] != -1:
                continue
            x0, y0 = cnt.reshape(-1, 2)[0]
            comp = int(lab[y0, x0])
            cells = int(stats[comp, cv2.CC_STAT_AREA])
            poly = to_world(cnt)
            if _signed_area(poly) < 0:
                poly = poly[::-1]
            holes = []
            j = hier[i][2]
            while j != -1:
                h = to_world(contours[j])
                if _signed_area(h) > 0:
                    h = h[::-1]
                holes.append(h)
                j = hier[j][0]
            rv = rule[lab == comp]
            rv = rv[rv >= 0]
            if rv.size:
                top = int(np.bincount(rv).argmax())
                rname = layers.rule_names[top]
            else:
                rname = ""
            out.append(
                Region(
                    polygon=poly,
                    holes=tuple(holes),
                    terrain=terrain,
                    terrain_name=CLASS_BY_CODE[terrain].name if terrain in CLASS_BY_CODE else "?",
                    navigable=nav,
                    area=cells * res * res,
                    rule=rname,
                    cells=cells,
                )
            )
    return out
