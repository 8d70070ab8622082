"""Back-ends by name (``--backend NAME``), imported on first use so that choosing the
EKF never loads GTSAM."""

from __future__ import annotations

import importlib
from typing import Any

from mapping.backend import Backend
from mapping.config import BackendConfig
from mapping.errors import MappingError
from semslam.core.se2 import Pose2

#: name -> "module:Class"; each class derives from :class:`mapping.backend.Backend`
BACKENDS: dict[str, str] = {
    "isam2": "mapping.graph.isam2:Isam2Backend",
    "batch": "mapping.graph.batch:BatchBackend",
    "ekf": "mapping.ekf:EkfSlam",
    "fastslam": "mapping.fastslam:FastSlam",
}


def backend_class(name: str) -> type[Backend]:
    try:
        target = BACKENDS[name]
    except KeyError:
        raise MappingError(
            f"unknown back-end {name!r} (choose from {', '.join(BACKENDS)})"
        ) from None
    module, cls = target.split(":")
    try:
        found = getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as err:
        raise MappingError(f"back-end {name!r} is not available: {err}") from err
    if not (isinstance(found, type) and issubclass(found, Backend)):
        raise MappingError(f"back-end {name!r}: {target} is not a Backend")
    return found


def make_backend(config: BackendConfig, initial_pose: Pose2 | None = None) -> Backend:
    """The back-end ``config.name``, built as ``Cls(config, initial_pose)``."""
    cls: Any = backend_class(config.name)
    backend: Backend = cls(config, initial_pose)
    return backend
