"""perception.camera: the ORB camera front-end (imports ``cv2``: import it explicitly).

- :func:`detect`, :func:`match`: ORB features and Hamming matching (ratio + mutual).
- :func:`estimate_relative_pose`, :func:`stereo_match`, :func:`triangulate_bearings`.
"""

from perception.camera.geometry import (
    GeometryError,
    RelativePose,
    StereoMatches,
    estimate_relative_pose,
    pixel_rays,
    relative_pose_from_features,
    robot_bearings,
    rotation_angle,
    stereo_match,
    triangulate_bearings,
    undistort_points,
)
from perception.camera.orb import Features, ImageError, Matches, detect, match, match_descriptors

__all__ = [
    "Features",
    "GeometryError",
    "ImageError",
    "Matches",
    "RelativePose",
    "StereoMatches",
    "detect",
    "estimate_relative_pose",
    "match",
    "match_descriptors",
    "pixel_rays",
    "relative_pose_from_features",
    "robot_bearings",
    "rotation_angle",
    "stereo_match",
    "triangulate_bearings",
    "undistort_points",
]
