"""datasets_synthetic: worlds, robots and sensor simulators that write runs.

Never imports ``perception`` or ``mapping``: ground truth must not come from the code
under test.

* :func:`simulate` -- one run of a ground or aerial robot with exact ground truth;
* :func:`load_world`, :func:`world_names`, :func:`procedural_world`, :class:`World` --
  the named worlds (office, park, campus, plaza), procedural worlds and world files;
* :mod:`datasets_synthetic.navigability` -- the truth navigability rules.

The names above are exported lazily: importing a submodule (``semslam.config`` imports
``datasets_synthetic.config`` for every command) does not pull in the simulator and
scipy with it.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names as static analysers see them
    from datasets_synthetic.config import SimulationConfig
    from datasets_synthetic.errors import SimulationError, WorldFormatError
    from datasets_synthetic.simulate import simulate
    from datasets_synthetic.world import World, read_world
    from datasets_synthetic.worlds import load_world, procedural_world, world_names

#: public name -> "module:attribute", imported on first use
_LAZY = {
    "SimulationConfig": "datasets_synthetic.config:SimulationConfig",
    "SimulationError": "datasets_synthetic.errors:SimulationError",
    "World": "datasets_synthetic.world:World",
    "WorldFormatError": "datasets_synthetic.errors:WorldFormatError",
    "load_world": "datasets_synthetic.worlds:load_world",
    "procedural_world": "datasets_synthetic.worlds:procedural_world",
    "read_world": "datasets_synthetic.world:read_world",
    "simulate": "datasets_synthetic.simulate:simulate",
    "world_names": "datasets_synthetic.worlds:world_names",
}


def __getattr__(name: str) -> Any:
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, attr = target.split(":")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


class _Package(types.ModuleType):
    """The package's module type: the ``simulate`` function shares its name with the
    ``simulate`` submodule, and the import system sets a submodule as an attribute of its
    package when it first loads it (``from datasets_synthetic.simulate import ...``);
    without this, ``datasets_synthetic.simulate`` would then be the module rather than
    the function."""

    def __setattr__(self, name: str, value: Any) -> None:
        target = _LAZY.get(name)
        if (
            target is not None
            and isinstance(value, types.ModuleType)
            and value.__name__ == target.split(":")[0]
        ):
            value = getattr(value, target.split(":")[1])
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

__all__ = [
    "SimulationConfig",
    "SimulationError",
    "World",
    "WorldFormatError",
    "load_world",
    "procedural_world",
    "read_world",
    "simulate",
    "world_names",
]
