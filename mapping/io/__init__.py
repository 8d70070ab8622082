"""Readers of pose-graph and planar-SLAM text files into numpy records.

``load_g2o`` (g2o SE2: ``VERTEX_SE2``, ``VERTEX_XY``, ``EDGE_SE2``, ``EDGE_SE2_XY``) gives a
:class:`PoseGraphProblem`; ``load_gtsam_planar`` (GTSAM's ``ODOMETRY`` / ``LANDMARK`` /
``BR`` text) gives a :class:`PlanarSlamProblem`. Bad input raises
:class:`mapping.errors.GraphFormatError` naming the file and line.
"""

from mapping.io.g2o import PoseGraphProblem, load_g2o, write_g2o
from mapping.io.gtsam_planar import PlanarSlamProblem, load_gtsam_planar, xy_to_range_bearing

__all__ = [
    "PlanarSlamProblem",
    "PoseGraphProblem",
    "load_g2o",
    "load_gtsam_planar",
    "write_g2o",
    "xy_to_range_bearing",
]
