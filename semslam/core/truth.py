"""Ground truth carried by synthetic runs: poses, landmark identities, label rasters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from semslam.core.checks import as_array
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec
from semslam.core.records import Trajectory
from semslam.core.types import FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class LandmarkTable:
    """True landmarks. ``kind`` is a :class:`LandmarkKind`, ``cls`` an ``OBJECT_CLASSES`` code.

    Point landmarks (cylinders, spikes) use ``xy``; walls are the segment ``xy``-``xy2``
    (for points ``xy2 == xy``).
    """

    ids: IntArray
    kind: IntArray
    cls: IntArray
    xy: FloatArray
    xy2: FloatArray
    radius: FloatArray
    height: FloatArray

    def __post_init__(self) -> None:
        n = np.asarray(self.ids).reshape(-1).shape[0]
        object.__setattr__(self, "ids", as_array(self.ids, (n,), "landmarks.ids", dtype=np.int64))
        if np.unique(self.ids).shape[0] != n:
            raise ShapeError("landmarks.ids: identities must be unique")
        object.__setattr__(self, "kind", as_array(self.kind, (n,), "landmarks.kind", dtype=np.int8))
        object.__setattr__(self, "cls", as_array(self.cls, (n,), "landmarks.cls", dtype=np.int16))
        for name, shape in (("xy", (n, 2)), ("xy2", (n, 2)), ("radius", (n,)), ("height", (n,))):
            object.__setattr__(
                self, name, as_array(getattr(self, name), shape, f"landmarks.{name}")
            )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def empty(cls) -> LandmarkTable:
        z = np.zeros(0)
        i = np.zeros(0, np.int64)
        return cls(i, i, i, np.zeros((0, 2)), np.zeros((0, 2)), z, z)

    def as_arrays(self, prefix: str = "landmarks_") -> dict[str, np.ndarray]:
        return {
            prefix + k: getattr(self, k)
            for k in ("ids", "kind", "cls", "xy", "xy2", "radius", "height")
        }


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """``trajectory`` holds ``world_from_robot`` at (at least) every sensor stamp.

    ``beam_hits[i, k]`` is the id of the landmark that beam ``k`` of scan ``i`` hit
    (-1: nothing, or a surface that is not a landmark). ``terrain`` is the label raster
    (terrain class codes) over ``grid``; ``navigable`` holds one uint8 raster per
    platform (1 navigable, 0 not) by the world's own rules.
    """

    trajectory: Trajectory
    landmarks: LandmarkTable
    grid: GridSpec
    terrain: NDArray[np.uint8]
    navigable: dict[str, NDArray[np.uint8]]
    beam_hits: IntArray | None = None
    #: metres above ground per trajectory row (aerial runs)
    altitude: FloatArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "terrain",
            as_array(self.terrain, self.grid.shape, "truth.terrain", dtype=np.uint8),
        )
        nav = {}
        for platform, raster in self.navigable.items():
            nav[platform] = as_array(
                raster, self.grid.shape, f"truth.navigable.{platform}", dtype=np.uint8
            )
        object.__setattr__(self, "navigable", nav)
        if self.beam_hits is not None:
            object.__setattr__(
                self,
                "beam_hits",
                as_array(self.beam_hits, (None, None), "truth.beam_hits", dtype=np.int32),
            )
        if self.altitude is not None:
            object.__setattr__(
                self, "altitude", as_array(self.altitude, (len(self.trajectory),), "truth.altitude")
            )
