"""Sensor records: what a run holds and what the front-ends consume.

Records are frozen dataclasses with read-only numpy arrays inside; streams hold bulk
arrays (one row per sample), never lists of objects. Time is integer nanoseconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from semslam.core.checks import all_finite, as_array, check_increasing, check_shape
from semslam.core.errors import ShapeError
from semslam.core.mapped import is_mapped
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.types import FloatArray, IntArray

NS_PER_S = 1_000_000_000
#: samples per piece when a long stream is processed in pieces (bounded memory)
CHUNK_SAMPLES = 1 << 16


def stamps_array(
    values: ArrayLike, name: str, strict: bool = True, in_place: bool = False
) -> IntArray:
    """Validated read-only int64 nanosecond stamps, increasing; with ``in_place``, int64
    stamps mapped from a file (:mod:`semslam.core.mapped`) are checked without a copy."""
    if in_place and is_mapped(values) and values.dtype == np.int64:  # type: ignore[union-attr]
        mapped: IntArray = values  # type: ignore[assignment]
        check_shape(mapped, (None,), name)
        check_increasing(mapped, name, strict=strict)
        return mapped
    stamps: IntArray = as_array(values, (None,), name, dtype=np.int64)  # type: ignore[assignment]
    check_increasing(stamps, name, strict=strict)
    return stamps


def _check_len(name: str, n: int, array: NDArray[np.generic]) -> None:
    if array.shape[0] != n:
        raise ShapeError(f"{name}: expected {n} rows (one per stamp), got {array.shape[0]}")


@dataclass(frozen=True, slots=True)
class EncoderTicks:
    """Cumulative per-wheel encoder counts sampled at their own rate (seed: 1000 Hz)."""

    stamps: IntArray
    left: IntArray
    right: IntArray
    metres_per_tick: float
    wheel_base: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", stamps_array(self.stamps, "encoders.stamps"))
        n = self.stamps.shape[0]
        for name in ("left", "right"):
            arr = as_array(getattr(self, name), (n,), f"encoders.{name}", dtype=np.int64)
            object.__setattr__(self, name, arr)
        if not (self.metres_per_tick > 0 and math.isfinite(self.metres_per_tick)):
            raise ShapeError(
                f"encoders.metres_per_tick must be positive, got {self.metres_per_tick}"
            )
        if not (self.wheel_base > 0 and math.isfinite(self.wheel_base)):
            raise ShapeError(f"encoders.wheel_base must be positive, got {self.wheel_base}")

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def travel(self) -> tuple[FloatArray, FloatArray]:
        """Cumulative wheel travel in metres (left, right)."""
        return self.left * self.metres_per_tick, self.right * self.metres_per_tick

    def chunks(self, size: int = CHUNK_SAMPLES) -> Iterator[EncoderTicks]:
        """Consecutive pieces of at most ``size`` samples, in time order (the same
        interface as :meth:`EncoderStream.chunks`)."""
        step = max(1, int(size))
        for i in range(0, len(self), step):
            yield EncoderTicks(
                self.stamps[i : i + step],
                self.left[i : i + step],
                self.right[i : i + step],
                self.metres_per_tick,
                self.wheel_base,
            )


@dataclass(frozen=True, slots=True)
class EncoderStream:
    """Wheel encoder ticks left in storage and read in chunks, each an
    :class:`EncoderTicks`, so a long 1000 Hz log is never held whole (``load_run(path,
    stream=True)`` gives one; ``reader(size)`` yields the validated chunks in order)."""

    metres_per_tick: float
    wheel_base: float
    length: int
    first_stamp: int
    last_stamp: int
    reader: Callable[[int], Iterator[EncoderTicks]]

    def __len__(self) -> int:
        return self.length

    def chunks(self, size: int = CHUNK_SAMPLES) -> Iterator[EncoderTicks]:
        return self.reader(max(1, int(size)))

    def load(self) -> EncoderTicks:
        """The whole stream in memory."""
        parts = list(self.chunks())
        return EncoderTicks(
            np.concatenate([p.stamps for p in parts]) if parts else np.zeros(0, np.int64),
            np.concatenate([p.left for p in parts]) if parts else np.zeros(0, np.int64),
            np.concatenate([p.right for p in parts]) if parts else np.zeros(0, np.int64),
            self.metres_per_tick,
            self.wheel_base,
        )


@dataclass(frozen=True, slots=True)
class VelocitySamples:
    """Logged body velocities (seed: 200 Hz): forward speed (m/s) and yaw rate (rad/s)."""

    stamps: IntArray
    linear: FloatArray
    angular: FloatArray

    def __post_init__(self) -> None:
        # arrays mapped from a run's file (``load_run(path, stream=True)``) are checked
        # in place rather than copied into memory (see :mod:`semslam.core.mapped`)
        object.__setattr__(
            self, "stamps", stamps_array(self.stamps, "velocities.stamps", in_place=True)
        )
        n = self.stamps.shape[0]
        for name in ("linear", "angular"):
            value = getattr(self, name)
            if is_mapped(value) and value.dtype == np.float64:
                check_shape(value, (n,), f"velocities.{name}")
                if not all_finite(value):
                    raise ShapeError(f"velocities.{name}: contains NaN or inf")
            else:
                value = as_array(value, (n,), f"velocities.{name}")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass(frozen=True, slots=True)
class Trajectory:
    """Poses ``world_from_robot`` (or ``odom_from_base``) at increasing stamps."""

    stamps: IntArray
    poses: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", stamps_array(self.stamps, "trajectory.stamps"))
        poses = np.array(self.poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ShapeError(f"trajectory.poses: expected shape (N, 3), got {poses.shape}")
        _check_len("trajectory.poses", self.stamps.shape[0], poses)
        if not np.all(np.isfinite(poses)):
            raise ShapeError("trajectory.poses: contains NaN or inf")
        poses[:, 2] = wrap_angle(poses[:, 2])
        poses.setflags(write=False)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def pose(self, i: int) -> Pose2:
        return Pose2.from_array(self.poses[i])

    def interpolate(self, stamps: ArrayLike) -> FloatArray:
        """Poses at ``stamps`` by linear interpolation (angles along the short way), clamped."""
        t = np.asarray(stamps, dtype=np.int64)
        if len(self) == 0:
            raise ShapeError("trajectory: cannot interpolate an empty trajectory")
        ts = self.stamps.astype(np.float64)
        tq = t.astype(np.float64)
        x = np.interp(tq, ts, self.poses[:, 0])
        y = np.interp(tq, ts, self.poses[:, 1])
        unwrapped = np.unwrap(self.poses[:, 2])
        th = wrap_angle(np.interp(tq, ts, unwrapped))
        return np.stack([x, y, th], axis=-1)

    def path_length(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(np.sum(np.hypot(*np.diff(self.poses[:, :2], axis=0).T)))


@dataclass(frozen=True, slots=True)
class PositionFixes:
    """Position-only reference fixes in the world frame (e.g. GPS in local metres)."""

    stamps: IntArray
    xy: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", stamps_array(self.stamps, "reference.stamps"))
        object.__setattr__(self, "xy", as_array(self.xy, (self.stamps.shape[0], 2), "reference.xy"))

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass(frozen=True, slots=True)
class LidarSpec:
    """Geometry shared by every scan of one 2D lidar."""

    angle_min: float
    angle_increment: float
    beams: int
    range_min: float
    range_max: float
    rate_hz: float
    robot_from_lidar: Pose2 = field(default_factory=Pose2.identity)

    def __post_init__(self) -> None:
        if self.beams <= 0:
            raise ShapeError(f"lidar.beams must be positive, got {self.beams}")
        if not (0 <= self.range_min < self.range_max and math.isfinite(self.range_max)):
            raise ShapeError(
                f"lidar range limits must satisfy 0 <= min < max, got {self.range_min}, {self.range_max}"
            )
        if not (math.isfinite(self.angle_min) and math.isfinite(self.angle_increment)):
            raise ShapeError("lidar angles must be finite")

    def angles(self) -> FloatArray:
        """Beam bearings in the lidar frame."""
        return self.angle_min + self.angle_increment * np.arange(self.beams)


@dataclass(frozen=True, slots=True)
class LidarScan:
    """One sweep. ``ranges`` may hold NaN/inf/out-of-limit values: they mean no return."""

    stamp: int
    angle_min: float
    angle_increment: float
    ranges: FloatArray
    range_min: float
    range_max: float
    robot_from_lidar: Pose2 = field(default_factory=Pose2.identity)

    def __post_init__(self) -> None:
        r = as_array(self.ranges, (None,), "scan.ranges", finite=False)
        object.__setattr__(self, "ranges", r)
        object.__setattr__(self, "stamp", int(self.stamp))

    @classmethod
    def from_spec(cls, spec: LidarSpec, stamp: int, ranges: ArrayLike) -> LidarScan:
        return cls(
            stamp,
            spec.angle_min,
            spec.angle_increment,
            np.asarray(ranges, dtype=np.float64),
            spec.range_min,
            spec.range_max,
            spec.robot_from_lidar,
        )

    def angles(self) -> FloatArray:
        return self.angle_min + self.angle_increment * np.arange(self.ranges.shape[0])

    def valid(self) -> NDArray[np.bool_]:
        """Beams with a usable return: finite and within [range_min, range_max)."""
        r = self.ranges
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r >= self.range_min) & (r < self.range_max) & (r > 0)

    def points(self, frame: str = "robot") -> FloatArray:
        """``(M, 2)`` points of the valid beams, in the ``"lidar"`` or ``"robot"`` frame."""
        mask = self.valid()
        a = self.angles()[mask]
        r = self.ranges[mask]
        pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        if frame == "lidar":
            return pts
        if frame != "robot":
            raise ValueError(f"frame must be 'lidar' or 'robot', got {frame!r}")
        return self.robot_from_lidar.transform_points(pts)


@dataclass(frozen=True, slots=True)
class LidarScans:
    """A stream of scans: ``ranges`` is ``(N, beams)``, float32 on disk."""

    spec: LidarSpec
    stamps: IntArray
    ranges: NDArray[np.float32]

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", stamps_array(self.stamps, "lidar.stamps"))
        shape = (self.stamps.shape[0], self.spec.beams)
        r: NDArray[np.generic] = self.ranges
        if is_mapped(r) and r.dtype == np.float32:
            # read in place from the run's file (``load_run(path, stream=True)``): the
            # pipeline reads each scan once, :func:`semslam.core.mapped.release_pages`
            # gives the pages back (park's hour: 26 MB no longer held)
            check_shape(r, shape, "lidar.ranges")
        else:
            r = as_array(r, shape, "lidar.ranges", dtype=np.float32, finite=False)
        object.__setattr__(self, "ranges", r)

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def scan(self, i: int) -> LidarScan:
        return LidarScan.from_spec(self.spec, int(self.stamps[i]), self.ranges[i])


@dataclass(frozen=True, slots=True)
class CameraModel:
    """A pinhole camera with radial-tangential distortion ``(k1, k2, p1, p2, k3)``.

    ``robot_from_camera`` is a 4x4 rigid transform; the camera frame is OpenCV's
    (z along the optical axis, x right, y down).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: FloatArray = field(default_factory=lambda: np.zeros(5))
    robot_from_camera: FloatArray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ShapeError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ShapeError(f"camera focal lengths must be positive, got {self.fx}, {self.fy}")
        object.__setattr__(self, "distortion", as_array(self.distortion, (5,), "camera.distortion"))
        object.__setattr__(
            self,
            "robot_from_camera",
            as_array(self.robot_from_camera, (4, 4), "camera.robot_from_camera"),
        )

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class CameraFrame:
    stamp: int
    image: NDArray[np.uint8]

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise ShapeError(
                f"camera frame: expected uint8 (H, W) or (H, W, 3), got {img.dtype} {img.shape}"
            )
        img.setflags(write=False)
        object.__setattr__(self, "image", img)


ImageReader = Callable[[Path], NDArray[np.uint8]]


@dataclass(frozen=True, slots=True)
class CameraStream:
    """Frames of one camera, read lazily from image files (so long runs stay small in memory)."""

    name: str
    model: CameraModel
    stamps: IntArray
    paths: tuple[Path, ...]
    reader: ImageReader

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", stamps_array(self.stamps, f"camera {self.name}.stamps"))
        if len(self.paths) != self.stamps.shape[0]:
            raise ShapeError(
                f"camera {self.name}: {self.stamps.shape[0]} stamps but {len(self.paths)} image files"
            )

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def frame(self, i: int) -> CameraFrame:
        return CameraFrame(int(self.stamps[i]), self.reader(self.paths[i]))
