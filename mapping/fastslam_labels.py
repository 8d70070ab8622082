"""Which landmark each FastSLAM particle gave every sighting, kept once for all particles.

A particle's association decisions are part of its hypothesis, so they are resampled
with it. Copying every particle's label history at every resampling would cost
O(particles x sightings) each time; instead the history is a tree of *generations*: the
labels decided between two resamplings are stored once, one row per sighting (a single
id when every particle agreed, as they mostly do), and each generation keeps the
resampling's ancestor indices. A particle's labels are read back by walking the tree
from its index in the newest generation to the first one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from semslam.core.types import IntArray

__all__ = ["SightingLabels"]


@dataclass(slots=True)
class _Generation:
    """Labels decided between two resamplings; ``parent[i]``: the index in the previous
    generation of the particle that is particle ``i`` here (None for the first)."""

    parent: IntArray | None
    #: (pose, family, labels): ``labels`` an int when every particle agreed, else ``(M,)``
    rows: list[tuple[int, int, int | IntArray]] = field(default_factory=list)


class SightingLabels:
    """Per-particle sighting labels with resampled ancestry (see the module docstring)."""

    def __init__(self) -> None:
        self._generations: list[_Generation] = [_Generation(None)]

    def record(self, pose: int, family: int, labels: ArrayLike) -> None:
        """One sighting of keyframe ``pose`` (family 0 points, 1 lines): the landmark id
        each current particle gave it (``(M,)``)."""
        lab = np.asarray(labels, np.int64).reshape(-1)
        first = int(lab[0]) if lab.size else -1
        value: int | IntArray = first if bool(np.all(lab == first)) else lab.copy()
        self._generations[-1].rows.append((int(pose), int(family), value))

    def resampled(self, ancestors: ArrayLike) -> None:
        """The particles were resampled: new particle ``i`` is old ``ancestors[i]``."""
        gen = self._generations[-1]
        parent = np.asarray(ancestors, np.int64).reshape(-1).copy()
        if not gen.rows and gen.parent is not None:
            gen.parent = gen.parent[parent]  # nothing recorded since: compose the maps
        else:
            self._generations.append(_Generation(parent))

    def lineage(self, particle: int) -> dict[int, tuple[list[int], list[int]]]:
        """Particle ``particle``'s labels per keyframe: ``(point labels, line labels)``
        in the order the sightings were recorded."""
        out: dict[int, tuple[list[int], list[int]]] = {}
        per_gen: list[list[tuple[int, int, int]]] = []
        p = int(particle)
        for gen in reversed(self._generations):
            per_gen.append(
                [
                    (pose, fam, lab if isinstance(lab, int) else int(lab[p]))
                    for pose, fam, lab in gen.rows
                ]
            )
            if gen.parent is not None:
                p = int(gen.parent[p])
        for rows in reversed(per_gen):
            for pose, fam, lab in rows:
                out.setdefault(pose, ([], []))[fam].append(lab)
        return out
