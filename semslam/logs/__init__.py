"""Loaders for real robot logs, each producing the same :class:`semslam.core.run.Run`
records as the simulator: Victoria Park (ACFR raw ASCII), CARMEN, ROS bags, EuRoC."""

from semslam.logs.carmen import load_carmen
from semslam.logs.victoria_park import load_victoria_park

__all__ = ["load_carmen", "load_victoria_park"]
