"""datasets_synthetic: worlds, robots and sensor simulators that write runs.

Never imports ``perception`` or ``mapping``: ground truth must not come from the code
under test.
"""

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError, WorldFormatError

__all__ = ["SimulationConfig", "SimulationError", "WorldFormatError"]
