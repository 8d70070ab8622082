"""The kernel: records, SE(2) math, grid geometry, errors and run file I/O.

numpy and the standard library only; every other layer builds on this one.
"""

from semslam.core.atomic import (
    atomic_directory,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from semslam.core.classes import OBJECT_CLASSES, TERRAIN_CLASSES, class_code, object_code
from semslam.core.errors import (
    ConfigError,
    FormatError,
    MapFormatError,
    RunFormatError,
    SemslamError,
    ShapeError,
    UsageError,
)
from semslam.core.grid import GridSpec
from semslam.core.observations import (
    BearingObservations,
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
    ScanObservations,
)
from semslam.core.records import (
    NS_PER_S,
    CameraFrame,
    CameraModel,
    CameraStream,
    EncoderTicks,
    LidarScan,
    LidarScans,
    LidarSpec,
    Trajectory,
    VelocitySamples,
)
from semslam.core.run import AltimeterSamples, Run, load_run
from semslam.core.se2 import Pose2, between_poses, compose_poses, invert_poses, wrap_angle
from semslam.core.truth import GroundTruth, LandmarkTable

__all__ = [
    "NS_PER_S",
    "OBJECT_CLASSES",
    "TERRAIN_CLASSES",
    "AltimeterSamples",
    "BearingObservations",
    "CameraFrame",
    "CameraModel",
    "CameraStream",
    "ConfigError",
    "EncoderTicks",
    "FormatError",
    "GridSpec",
    "GroundTruth",
    "LandmarkKind",
    "LandmarkTable",
    "LidarScan",
    "LidarScans",
    "LidarSpec",
    "LineObservations",
    "MapFormatError",
    "PointObservations",
    "Pose2",
    "RelativePoseMeasurement",
    "Run",
    "RunFormatError",
    "ScanObservations",
    "SemslamError",
    "ShapeError",
    "Trajectory",
    "UsageError",
    "VelocitySamples",
    "atomic_directory",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "between_poses",
    "class_code",
    "compose_poses",
    "invert_poses",
    "load_run",
    "object_code",
    "wrap_angle",
]
