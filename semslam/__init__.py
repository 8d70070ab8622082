"""semslam: semantic 2D SLAM with labelled, shareable maps.

The kernel (``semslam.core``) imports eagerly; the facade (pipeline, evaluation,
queries, plots) is exported lazily so that ``import perception`` in a fresh
interpreter does not pull in the whole stack.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

#: public name -> "module:attribute", imported on first use
_LAZY = {
    "load_run": "semslam.core.run:load_run",
    "Run": "semslam.core.run:Run",
    "Pose2": "semslam.core.se2:Pose2",
    "SemslamError": "semslam.core.errors:SemslamError",
    "SemslamConfig": "semslam.config:SemslamConfig",
    "load_config": "semslam.config:load_config",
    "load_map": "semslam.core.bundle:load_map",
    "LabelledMap": "semslam.core.labelled_map:LabelledMap",
    "merge_maps": "mapping.merge:merge_maps",
    "MapQuery": "semslam.queries:MapQuery",
    "open_map": "semslam.queries:open_map",
}


def __getattr__(name: str) -> Any:
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module 'semslam' has no attribute {name!r}")
    module, attr = target.split(":")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = ["__version__", *_LAZY]
