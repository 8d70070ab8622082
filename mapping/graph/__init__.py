"""GTSAM factor-graph back-ends and pose-graph solving.

``Isam2Backend`` (``mapping.graph.isam2``) and ``BatchBackend`` (``mapping.graph.batch``)
implement :class:`mapping.backend.Backend`. ``solve_pose_graph``, ``chi2`` and
``sesync_objective`` work on :class:`mapping.io.PoseGraphProblem`; ``run_planar`` feeds a
:class:`mapping.io.PlanarSlamProblem` through any back-end. Names are imported lazily so
that ``import mapping.graph`` does not load GTSAM until a solver is used.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "BatchBackend",
    "Isam2Backend",
    "chi2",
    "run_planar",
    "sesync_objective",
    "solve_pose_graph",
]

_WHERE = {
    "BatchBackend": "mapping.graph.batch",
    "Isam2Backend": "mapping.graph.isam2",
    "chi2": "mapping.graph.posegraph",
    "sesync_objective": "mapping.graph.posegraph",
    "solve_pose_graph": "mapping.graph.posegraph",
    "run_planar": "mapping.graph.planar",
}


def __getattr__(name: str) -> Any:
    try:
        module = _WHERE[name]
    except KeyError:
        raise AttributeError(f"module 'mapping.graph' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), name)
