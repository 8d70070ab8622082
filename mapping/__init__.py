"""mapping: the back-ends and the map.

Factor-graph (GTSAM iSAM2 / batch), EKF-SLAM, omega/xi and FastSLAM back-ends on one
interface; data association; occupancy and label layers; map merge, export and import.
"""

from mapping.config import MappingConfig
from mapping.errors import GraphFormatError, MappingError

__all__ = ["GraphFormatError", "MappingConfig", "MappingError"]
