"""datasets_synthetic: worlds, robots and sensor simulators that write runs.

Never imports ``perception`` or ``mapping``: ground truth must not come from the code
under test.

* :func:`simulate` -- one run of a ground or aerial robot with exact ground truth;
* :func:`load_world`, :func:`world_names`, :func:`procedural_world`, :class:`World` --
  the named worlds (office, park, campus, plaza), procedural worlds and world files;
* :mod:`datasets_synthetic.navigability` -- the truth navigability rules.
"""

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError, WorldFormatError
from datasets_synthetic.simulate import simulate
from datasets_synthetic.world import World, read_world
from datasets_synthetic.worlds import load_world, procedural_world, world_names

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
