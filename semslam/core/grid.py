"""Grid geometry, kept apart from grid storage (as in Cartographer).

Cell ``(row, col)`` covers ``x in [ox + col*res, ox + (col+1)*res)`` and
``y in [oy + row*res, oy + (row+1)*res)``: row 0 is the **minimum** y (the origin is the
lower-left corner, as nav2's map origin). Image writers flip rows when they need to.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.checks import check_shape
from semslam.core.errors import ShapeError
from semslam.core.types import FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class GridSpec:
    resolution: float
    origin_x: float
    origin_y: float
    rows: int
    cols: int

    def __post_init__(self) -> None:
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise ShapeError(f"grid resolution must be positive, got {self.resolution}")
        if self.rows <= 0 or self.cols <= 0:
            raise ShapeError(f"grid shape must be positive, got ({self.rows}, {self.cols})")
        if not (math.isfinite(self.origin_x) and math.isfinite(self.origin_y)):
            raise ShapeError("grid origin must be finite")

    @classmethod
    def covering(
        cls,
        xmin: float,
        ymin: float,
        xmax: float,
        ymax: float,
        resolution: float,
        margin: float = 0.0,
    ) -> GridSpec:
        """The smallest grid at ``resolution`` covering the box (plus ``margin``)."""
        x0, y0 = xmin - margin, ymin - margin
        cols = max(1, math.ceil((xmax + margin - x0) / resolution))
        rows = max(1, math.ceil((ymax + margin - y0) / resolution))
        return cls(resolution, x0, y0, rows, cols)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)``, as matplotlib's ``imshow(extent=...)`` wants."""
        return (
            self.origin_x,
            self.origin_x + self.cols * self.resolution,
            self.origin_y,
            self.origin_y + self.rows * self.resolution,
        )

    def world_to_cell(self, xy: ArrayLike) -> IntArray:
        """``(N, 2)`` world points to ``(N, 2)`` integer ``(row, col)`` (may lie outside)."""
        p = np.asarray(xy, dtype=np.float64)
        check_shape(p, (None, 2), "xy")
        col = np.floor((p[:, 0] - self.origin_x) / self.resolution)
        row = np.floor((p[:, 1] - self.origin_y) / self.resolution)
        return np.stack([row, col], axis=1).astype(np.int64)

    def cell_to_world(self, cells: ArrayLike) -> FloatArray:
        """``(N, 2)`` ``(row, col)`` to the world coordinates of the cell centres."""
        c = np.asarray(cells, dtype=np.float64)
        check_shape(c, (None, 2), "cells")
        x = self.origin_x + (c[:, 1] + 0.5) * self.resolution
        y = self.origin_y + (c[:, 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=1)

    def contains(self, cells: ArrayLike) -> NDArray[np.bool_]:
        c = np.asarray(cells)
        return (c[:, 0] >= 0) & (c[:, 0] < self.rows) & (c[:, 1] >= 0) & (c[:, 1] < self.cols)

    def cell_centres(self) -> tuple[FloatArray, FloatArray]:
        """Meshgrid ``(X, Y)`` of cell centres, each ``(rows, cols)``."""
        xs = self.origin_x + (np.arange(self.cols) + 0.5) * self.resolution
        ys = self.origin_y + (np.arange(self.rows) + 0.5) * self.resolution
        return np.meshgrid(xs, ys)

    def as_dict(self) -> dict[str, float | int]:
        return {
            "resolution": self.resolution,
            "origin_x": self.origin_x,
            "origin_y": self.origin_y,
            "rows": self.rows,
            "cols": self.cols,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GridSpec:
        try:
            return cls(
                float(d["resolution"]),
                float(d["origin_x"]),
                float(d["origin_y"]),
                int(d["rows"]),
                int(d["cols"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ShapeError(f"grid spec: missing or invalid field ({err})") from err
