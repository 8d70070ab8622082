"""PLY point cloud of a labelled map: occupied cells and landmarks (open3d writes the file).

Occupied cells (``occupancy > 0.65``, observed) become points at their cell centres,
``z = 0``, coloured by terrain class. Landmarks are at ``z = 0`` too: point landmarks at
their centre (cylinders also as a ring of points on their radius), walls sampled every
``spacing`` metres; coloured by object class.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from semslam.core.bundle import OCCUPIED_THRESH
from semslam.core.classes import CLASS_BY_CODE, OBJECT_CLASSES
from semslam.core.labelled_map import LabelledMap
from semslam.core.observations import LandmarkKind
from semslam.core.types import FloatArray

#: object class colours (RGB 0..1), by OBJECT_CLASSES code
_OBJECT_COLOURS = np.array(
    [
        (0.5, 0.5, 0.5),  # unknown
        (0.8, 0.1, 0.1),  # wall
        (0.1, 0.6, 0.1),  # tree
        (0.9, 0.6, 0.1),  # pillar
        (0.6, 0.3, 0.8),  # post
        (0.2, 0.5, 0.9),  # pole
        (1.0, 0.0, 1.0),  # corner
        (0.6, 0.4, 0.2),  # bench
        (0.7, 0.2, 0.2),  # building
        (0.0, 0.8, 0.8),  # visual
    ]
)
assert len(_OBJECT_COLOURS) == len(OBJECT_CLASSES)


def map_point_cloud(
    m: LabelledMap, spacing: float | None = None, ring_points: int = 16
) -> tuple[FloatArray, FloatArray]:
    """``(points (N, 3), colours (N, 3))`` of the occupied cells and the landmarks."""
    L = m.layers
    step = spacing or L.grid.resolution
    occ = L.observed & (L.occupancy > OCCUPIED_THRESH)
    rc = np.argwhere(occ)
    cell_xy = L.grid.cell_to_world(rc)
    tcol = (
        np.array([CLASS_BY_CODE.get(int(c), CLASS_BY_CODE[0]).colour for c in range(256)], float)
        / 255.0
    )
    cell_rgb = tcol[L.terrain[occ].astype(np.int64)]
    pts = [cell_xy]
    rgb = [cell_rgb]
    lm = m.landmarks
    cls = np.clip(lm.cls.astype(np.int64), 0, len(OBJECT_CLASSES) - 1)
    for i in range(len(lm)):
        colour = _OBJECT_COLOURS[cls[i]]
        if lm.kind[i] == LandmarkKind.LINE:
            length = float(np.linalg.norm(lm.xy2[i] - lm.xy[i]))
            t = np.linspace(0.0, 1.0, max(2, int(np.ceil(length / step)) + 1))
            p = lm.xy[i][None] + t[:, None] * (lm.xy2[i] - lm.xy[i])[None]
        else:
            p = lm.xy[i][None]
            if lm.kind[i] == LandmarkKind.CYLINDER and lm.radius[i] > 0:
                a = np.linspace(0, 2 * np.pi, ring_points, endpoint=False)
                ring = lm.xy[i][None] + lm.radius[i] * np.stack([np.cos(a), np.sin(a)], 1)
                p = np.concatenate([p, ring])
        pts.append(p)
        rgb.append(np.tile(colour, (p.shape[0], 1)))
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    out = np.zeros((xy.shape[0], 3))
    out[:, :2] = xy
    return out, np.concatenate(rgb)


def write_map_ply(m: LabelledMap, path: str | Path, spacing: float | None = None) -> Path:
    from mapping.export.open3d_adapter import write_ply

    points, colours = map_point_cloud(m, spacing)
    return write_ply(path, points, colours)


def read_ply(path: str | Path) -> tuple[FloatArray, FloatArray]:
    from mapping.export.open3d_adapter import read_ply as _read

    return _read(path)
