"""perception.camera: the ORB camera front-end. It imports ``cv2``: import it explicitly
(``import perception`` alone stays light).

- :func:`detect`, :func:`match`: ORB features and Hamming matching (ratio test + mutual check).
- :func:`estimate_relative_pose` (essential matrix, RANSAC), :func:`stereo_match`,
  :func:`triangulate_bearings`.
- :class:`VisualTracker`: feature tracks -> robot-frame ``BearingObservations``.
- :class:`KeyframeDatabase`, :class:`LoopDetector`, :func:`verify_loop`: loop closure.
- :class:`AerialOdometry`, :class:`Orthomosaic`: downward-camera odometry and mosaic.
- :class:`GroundOdometry`, :func:`ground_motion`: the forward camera's metric motion
  from the ground plane at its known height.
- :func:`ground_cues`: colour/texture samples of the ground in the world frame.
"""

from perception.camera.aerial_vo import (
    AerialOdometry,
    Orthomosaic,
    PlanarMotion,
    ground_points,
    planar_motion,
)
from perception.camera.geometry import (
    GeometryError,
    RelativePose,
    StereoMatches,
    estimate_relative_pose,
    pixel_rays,
    refine_matches,
    relative_pose_from_features,
    robot_bearings,
    rotation_angle,
    stereo_match,
    triangulate_bearings,
    undistort_points,
)
from perception.camera.ground_vo import (
    GroundOdometry,
    GroundView,
    ground_homography,
    ground_mask,
    ground_motion,
)
from perception.camera.loop import (
    KeyframeDatabase,
    LoopCandidate,
    LoopDetector,
    VerifiedLoop,
    Vocabulary,
    VocabularyError,
    verify_loop,
)
from perception.camera.orb import (
    Features,
    ImageError,
    Matches,
    detect,
    grey_image,
    match,
    match_descriptors,
)
from perception.camera.terrain_cues import FEATURE_NAMES, GroundCues, ground_cues
from perception.camera.tracks import VisualTracker, empty_bearings

__all__ = [
    "FEATURE_NAMES",
    "AerialOdometry",
    "Features",
    "GeometryError",
    "GroundCues",
    "GroundOdometry",
    "GroundView",
    "ImageError",
    "KeyframeDatabase",
    "LoopCandidate",
    "LoopDetector",
    "Matches",
    "Orthomosaic",
    "PlanarMotion",
    "RelativePose",
    "StereoMatches",
    "VerifiedLoop",
    "VisualTracker",
    "Vocabulary",
    "VocabularyError",
    "detect",
    "empty_bearings",
    "estimate_relative_pose",
    "grey_image",
    "ground_cues",
    "ground_homography",
    "ground_mask",
    "ground_motion",
    "ground_points",
    "match",
    "match_descriptors",
    "pixel_rays",
    "planar_motion",
    "refine_matches",
    "relative_pose_from_features",
    "robot_bearings",
    "rotation_angle",
    "stereo_match",
    "triangulate_bearings",
    "undistort_points",
    "verify_loop",
]
