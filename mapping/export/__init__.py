"""Map export beyond the bundle's own formats: PLY point clouds (via open3d).

The nav2, GeoJSON, TUM and g2o readers and writers are numpy + stdlib and live in
``semslam.core.bundle``; this package holds what needs heavier libraries.
"""

from mapping.export.ply import map_point_cloud, read_ply, write_map_ply

__all__ = ["map_point_cloud", "read_ply", "write_map_ply"]
