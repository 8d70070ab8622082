"""Write a run as a ROS 2 bag (rosbag2, sqlite3 storage) through the ``rosbags`` library.

Topics (ROS 2 Humble message definitions, CDR serialisation):

- ``/scan`` ``sensor_msgs/msg/LaserScan`` from ``run.lidar`` (frame ``laser``);
- ``/odom`` ``nav_msgs/msg/Odometry`` (``odom`` -> ``base_link``) dead-reckoned from the
  wheel encoders (or the velocity samples), else ``run.odometry`` as recorded;
- ``/camera/image_raw`` ``sensor_msgs/msg/Image`` (``rgb8`` or ``mono8``) for the first
  camera, ``/<name>/image_raw`` for any further one, unless ``images=False``;
- ``/tf_static`` ``tf2_msgs/msg/TFMessage`` with ``base_link`` -> ``laser``.

:func:`semslam.logs.rosbag.load_rosbag` reads the result back. The bag folder is
written into a temporary sibling and renamed into place, so an interrupted export
leaves the previous bag or none.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from semslam.core.atomic import atomic_directory
from semslam.core.odometry import integrate_encoders, integrate_velocities
from semslam.core.records import Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.logs._common import LogFormatError

__all__ = ["write_rosbag2"]

SCAN_TOPIC = "/scan"
ODOM_TOPIC = "/odom"
TF_STATIC_TOPIC = "/tf_static"
LASER_FRAME = "laser"
BASE_FRAME = "base_link"
ODOM_FRAME = "odom"


def _odometry(run: Run) -> Trajectory | None:
    if run.encoders is not None and len(run.encoders):
        return integrate_encoders(run.encoders)
    if run.velocities is not None and len(run.velocities):
        return integrate_velocities(run.velocities)
    return run.odometry


class _Msgs:
    """Message constructors of one typestore (keeps the rosbags names in one place)."""

    def __init__(self, typestore: Any) -> None:
        t = typestore.types
        self.ts = typestore
        self.Time = t["builtin_interfaces/msg/Time"]
        self.Header = t["std_msgs/msg/Header"]
        self.LaserScan = t["sensor_msgs/msg/LaserScan"]
        self.Image = t["sensor_msgs/msg/Image"]
        self.Odometry = t["nav_msgs/msg/Odometry"]
        self.PoseCov = t["geometry_msgs/msg/PoseWithCovariance"]
        self.TwistCov = t["geometry_msgs/msg/TwistWithCovariance"]
        self.Pose = t["geometry_msgs/msg/Pose"]
        self.Twist = t["geometry_msgs/msg/Twist"]
        self.Point = t["geometry_msgs/msg/Point"]
        self.Vector3 = t["geometry_msgs/msg/Vector3"]
        self.Quaternion = t["geometry_msgs/msg/Quaternion"]
        self.Transform = t["geometry_msgs/msg/Transform"]
        self.TransformStamped = t["geometry_msgs/msg/TransformStamped"]
        self.TFMessage = t["tf2_msgs/msg/TFMessage"]

    def header(self, ns: int, frame: str) -> Any:
        sec, nsec = divmod(int(ns), 1_000_000_000)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nsec), frame_id=frame)

    def quat(self, yaw: float) -> Any:
        return self.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def cdr(self, msg: Any) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))


def write_rosbag2(run: Run, path: str | Path, images: bool = True) -> Path:
    """Write ``run`` as a ROS 2 bag folder at ``path`` (replaced as a whole); return it.

    Raises :class:`LogFormatError` when the run has none of lidar, odometry or cameras.
    """
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    target = Path(path)
    odom = _odometry(run)
    cams = list(run.cameras.items()) if images else []
    if run.lidar is None and odom is None and not cams:
        raise LogFormatError("run has no lidar, odometry or camera to write to a bag")
    m = _Msgs(get_typestore(Stores.ROS2_HUMBLE))
    with atomic_directory(target) as tmp:
        # the Writer creates its own folder: make it inside the temporary one, named as
        # the target (rosbag2 names the storage file after its folder), then lift it up
        inner = tmp / target.name
        with Writer(inner, version=8) as writer:
            laser_pose = run.lidar.spec.robot_from_lidar if run.lidar is not None else None
            if laser_pose is not None:
                _write_tf_static(writer, m, laser_pose, _first_stamp(run))
            if run.lidar is not None:
                _write_scans(writer, m, run)
            if odom is not None:
                _write_odometry(writer, m, odom)
            for k, (name, stream) in enumerate(cams):
                topic = "/camera/image_raw" if k == 0 else f"/{name}/image_raw"
                conn = writer.add_connection(topic, m.Image.__msgtype__, typestore=m.ts)
                for i in range(len(stream)):
                    fr = stream.frame(i)
                    img = np.ascontiguousarray(fr.image, dtype=np.uint8)
                    ch = 3 if img.ndim == 3 else 1
                    msg = m.Image(
                        header=m.header(fr.stamp, name),
                        height=img.shape[0],
                        width=img.shape[1],
                        encoding="rgb8" if ch == 3 else "mono8",
                        is_bigendian=0,
                        step=img.shape[1] * ch,
                        data=img.reshape(-1),
                    )
                    writer.write(conn, int(fr.stamp), m.cdr(msg))
        for child in inner.iterdir():
            shutil.move(str(child), tmp / child.name)
        inner.rmdir()
    return target


def _first_stamp(run: Run) -> int:
    stamps = [
        s.stamps[0] for s in (run.lidar, run.encoders, run.odometry) if s is not None and len(s)
    ]
    return int(min(stamps)) if stamps else 0


def _write_tf_static(writer: Any, m: _Msgs, pose: Pose2, stamp: int) -> None:
    conn = writer.add_connection(TF_STATIC_TOPIC, m.TFMessage.__msgtype__, typestore=m.ts)
    tr = m.TransformStamped(
        header=m.header(stamp, BASE_FRAME),
        child_frame_id=LASER_FRAME,
        transform=m.Transform(
            translation=m.Vector3(x=float(pose.x), y=float(pose.y), z=0.0),
            rotation=m.quat(float(pose.theta)),
        ),
    )
    writer.write(conn, stamp, m.cdr(m.TFMessage(transforms=[tr])))


def _write_scans(writer: Any, m: _Msgs, run: Run) -> None:
    assert run.lidar is not None
    spec = run.lidar.spec
    conn = writer.add_connection(SCAN_TOPIC, m.LaserScan.__msgtype__, typestore=m.ts)
    angle_max = spec.angle_min + spec.angle_increment * (spec.beams - 1)
    scan_time = 1.0 / spec.rate_hz if spec.rate_hz > 0 else 0.0
    empty = np.zeros(0, np.float32)
    for stamp, ranges in zip(run.lidar.stamps.tolist(), run.lidar.ranges, strict=True):
        msg = m.LaserScan(
            header=m.header(stamp, LASER_FRAME),
            angle_min=spec.angle_min,
            angle_max=angle_max,
            angle_increment=spec.angle_increment,
            time_increment=0.0,
            scan_time=scan_time,
            range_min=spec.range_min,
            range_max=spec.range_max,
            ranges=np.asarray(ranges, np.float32),
            intensities=empty,
        )
        writer.write(conn, int(stamp), m.cdr(msg))


def _write_odometry(writer: Any, m: _Msgs, odom: Trajectory) -> None:
    conn = writer.add_connection(ODOM_TOPIC, m.Odometry.__msgtype__, typestore=m.ts)
    poses = odom.poses
    stamps = odom.stamps
    # body-frame velocities by finite differences (zero for a single pose)
    twist = np.zeros((len(odom), 3))
    if len(odom) > 1:
        dt = np.diff(stamps) / 1e9
        d = np.diff(poses, axis=0)
        d[:, 2] = (d[:, 2] + math.pi) % (2 * math.pi) - math.pi
        c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
        twist[1:, 0] = (c * d[:, 0] + s * d[:, 1]) / dt
        twist[1:, 1] = (-s * d[:, 0] + c * d[:, 1]) / dt
        twist[1:, 2] = d[:, 2] / dt
    cov = np.zeros(36)
    for stamp, (x, y, th), (vx, vy, w) in zip(stamps.tolist(), poses, twist, strict=True):
        msg = m.Odometry(
            header=m.header(stamp, ODOM_FRAME),
            child_frame_id=BASE_FRAME,
            pose=m.PoseCov(
                pose=m.Pose(
                    position=m.Point(x=float(x), y=float(y), z=0.0), orientation=m.quat(float(th))
                ),
                covariance=cov,
            ),
            twist=m.TwistCov(
                twist=m.Twist(
                    linear=m.Vector3(x=float(vx), y=float(vy), z=0.0),
                    angular=m.Vector3(x=0.0, y=0.0, z=float(w)),
                ),
                covariance=cov,
            ),
        )
        writer.write(conn, int(stamp), m.cdr(msg))
