"""ROS 1 and ROS 2 bags through the ``rosbags`` library.

Reads ``sensor_msgs/LaserScan`` (one topic), ``nav_msgs/Odometry``, ``sensor_msgs/Image``
and ``CompressedImage``, and static TF for the laser's extrinsics. Topics are chosen
automatically (the first of each type) or by name.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semslam.core.records import CameraModel, CameraStream, LidarScans, LidarSpec, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.core.types import UInt8Array
from semslam.logs._common import LogFormatError, strictly_increasing

log = logging.getLogger(__name__)

SCAN = "sensor_msgs/msg/LaserScan"
ODOM = "nav_msgs/msg/Odometry"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
TF = "tf2_msgs/msg/TFMessage"


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _stamp(msg: Any, fallback: int) -> int:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is None:
        return fallback
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return ns if ns > 0 else fallback


def _pick(reader: Any, msgtype: str, topic: str | None, what: str) -> list[Any]:
    conns = [c for c in reader.connections if c.msgtype == msgtype]
    if topic is not None:
        conns = [c for c in conns if c.topic == topic]
        if not conns:
            known = sorted({c.topic for c in reader.connections})
            raise LogFormatError(
                f"no {what} topic {topic!r} in the bag (topics: {', '.join(known)})"
            )
    return conns[:1]


def load_rosbag(
    path: str | Path,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    image_topic: str | None = None,
) -> Run:
    """Load a ROS 1 ``.bag`` or a ROS 2 bag folder into a run."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as err:  # pragma: no cover - rosbags is a dependency
        raise LogFormatError(f"reading bags needs the rosbags package ({err})") from err
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file or folder")
    try:
        with AnyReader([p]) as reader:
            return _read(reader, p, scan_topic, odom_topic, image_topic)
    except LogFormatError:
        raise
    except Exception as err:  # rosbags raises its own exception types for corrupt bags
        raise LogFormatError(f"{p}: cannot read bag ({type(err).__name__}: {err})") from err


def _read(
    reader: Any, p: Path, scan_topic: str | None, odom_topic: str | None, image_topic: str | None
) -> Run:
    scan_conns = _pick(reader, SCAN, scan_topic, "LaserScan")
    odom_conns = _pick(reader, ODOM, odom_topic, "Odometry")
    image_conns = _pick(reader, IMAGE, image_topic, "Image") or _pick(
        reader, COMPRESSED, image_topic, "CompressedImage"
    )
    tf_conns = [c for c in reader.connections if c.msgtype == TF]
    lidar = None
    laser_frame = "laser"
    if scan_conns:
        stamps, rows, geom = [], [], None
        for conn, t, raw in reader.messages(connections=scan_conns):
            m = reader.deserialize(raw, conn.msgtype)
            g = (
                float(m.angle_min),
                float(m.angle_increment),
                len(m.ranges),
                float(m.range_min),
                float(m.range_max),
            )
            if geom is None:
                geom, laser_frame = g, m.header.frame_id or "laser"
            elif g[:3] != geom[:3]:
                raise LogFormatError(f"{p}: LaserScan geometry changes within topic {conn.topic}")
            stamps.append(_stamp(m, t))
            rows.append(np.asarray(m.ranges, dtype=np.float32))
        if geom is not None:
            st = np.asarray(stamps, np.int64)
            keep = strictly_increasing(st, f"{p} {scan_conns[0].topic}")
            rate = (keep.size - 1) / ((st[keep][-1] - st[keep][0]) / 1e9) if keep.size > 1 else 0.0
            robot_from_lidar = _static_tf(reader, tf_conns, laser_frame)
            spec = LidarSpec(
                geom[0], geom[1], geom[2], max(geom[3], 0.0), geom[4], float(rate), robot_from_lidar
            )
            lidar = LidarScans(spec, st[keep], np.stack(rows)[keep])
    odometry = None
    if odom_conns:
        o_stamps: list[int] = []
        poses: list[tuple[float, float, float]] = []
        for conn, t, raw in reader.messages(connections=odom_conns):
            m = reader.deserialize(raw, conn.msgtype)
            pp = m.pose.pose
            o_stamps.append(_stamp(m, t))
            poses.append((pp.position.x, pp.position.y, _yaw(pp.orientation)))
        if o_stamps:
            sa = np.asarray(o_stamps, np.int64)
            keep = strictly_increasing(sa, f"{p} {odom_conns[0].topic}")
            odometry = Trajectory(sa[keep], np.asarray(poses)[keep])
    cameras: dict[str, CameraStream] = {}
    if image_conns:
        cameras["camera"] = _images(reader, image_conns, p)
    if lidar is None and odometry is None and not cameras:
        raise LogFormatError(f"{p}: the bag has no LaserScan, Odometry or Image messages")
    return Run(
        platform="ground",
        robot="rosbag",
        odometry=odometry,
        lidar=lidar,
        cameras=cameras,
        info={
            "source": str(p),
            "format": "rosbag",
            "topics": sorted(c.topic for c in scan_conns + odom_conns + image_conns),
        },
    )


def _static_tf(reader: Any, tf_conns: Sequence[Any], child: str) -> Pose2:
    """``base_link``-to-``child`` from the first TF message that has it (identity when absent)."""
    if not tf_conns:
        return Pose2.identity()
    for conn, _, raw in reader.messages(connections=list(tf_conns)):
        m = reader.deserialize(raw, conn.msgtype)
        for tr in m.transforms:
            if tr.child_frame_id.lstrip("/") == child.lstrip("/"):
                v = tr.transform.translation
                return Pose2(float(v.x), float(v.y), _yaw(tr.transform.rotation))
    return Pose2.identity()


def _images(reader: Any, conns: Sequence[Any], p: Path) -> CameraStream:
    import cv2

    frames: list[UInt8Array] = []
    stamps: list[int] = []
    for conn, t, raw in reader.messages(connections=list(conns)):
        m = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype == COMPRESSED:
            img = cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                log.warning("%s: undecodable compressed image at %d skipped", p, t)
                continue
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        else:
            data = np.frombuffer(bytes(m.data), np.uint8)
            ch = {"mono8": 1, "rgb8": 3, "bgr8": 3}.get(m.encoding)
            if ch is None or data.size != m.height * m.width * ch:
                log.warning("%s: image with encoding %r skipped", p, m.encoding)
                continue
            img = (
                data.reshape(m.height, m.width, ch) if ch == 3 else data.reshape(m.height, m.width)
            )
            if m.encoding == "bgr8":
                img = img[:, :, ::-1]
        frames.append(np.ascontiguousarray(img))
        stamps.append(_stamp(m, t))
    if not frames:
        raise LogFormatError(f"{p}: no decodable images on {conns[0].topic}")
    h, w = frames[0].shape[:2]
    st = np.asarray(stamps, np.int64)
    keep = strictly_increasing(st, f"{p} {conns[0].topic}")
    kept = [frames[i] for i in keep.tolist()]
    # no calibration in a bare image topic: a nominal 60 degree pinhole, stated in the model
    f = w / (2 * math.tan(math.radians(30)))
    model = CameraModel(w, h, f, f, w / 2, h / 2)
    paths = tuple(Path(f"{p}#{i}") for i in range(len(kept)))
    return CameraStream(
        "camera", model, st[keep], paths, lambda q: kept[int(str(q).rsplit("#", 1)[1])]
    )
