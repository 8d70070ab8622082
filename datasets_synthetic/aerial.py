"""The aerial robot (placeholder until the aerial simulator lands)."""

from __future__ import annotations

import numpy as np

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError
from datasets_synthetic.world import World
from semslam.core.progress import ProgressFn
from semslam.core.run import Run


def simulate_aerial(
    world: World,
    duration_s: float,
    seed: int,
    cfg: SimulationConfig,
    rngs: dict[str, np.random.Generator],
    progress: ProgressFn,
) -> Run:
    raise SimulationError("the aerial platform is not implemented yet")
