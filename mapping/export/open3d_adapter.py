"""The only module of ``mapping`` that imports open3d: PLY files and ICP refinement."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from mapping.errors import MappingError
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray


def _o3d():  # type: ignore[no-untyped-def]
    try:
        import open3d
    except ImportError as err:  # pragma: no cover - open3d is a dependency
        raise MappingError(f"open3d is not available ({err})") from err
    return open3d


def write_ply(path: str | Path, points: FloatArray, colours: FloatArray | None = None) -> Path:
    """Write ``(N, 3)`` points (and ``(N, 3)`` colours in [0, 1]) as a binary PLY, atomically."""
    o3d = _o3d()
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(pts)
    if colours is not None:
        pc.colors = o3d.utility.Vector3dVector(
            np.clip(np.asarray(colours, dtype=np.float64).reshape(-1, 3), 0.0, 1.0)
        )
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".ply", dir=target.parent)
    os.close(fd)
    try:
        if not o3d.io.write_point_cloud(tmp, pc, write_ascii=False):
            raise MappingError(f"{target}: open3d could not write the PLY file")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return target


def read_ply(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """Points ``(N, 3)`` and colours ``(N, 3)`` (empty when the file has none)."""
    o3d = _o3d()
    p = Path(path)
    if not p.is_file():
        raise MappingError(f"{p}: no such PLY file")
    pc = o3d.io.read_point_cloud(str(p), format="ply")
    return np.asarray(pc.points, dtype=np.float64), np.asarray(pc.colors, dtype=np.float64)


def icp_refine(
    source_xy: FloatArray,
    target_xy: FloatArray,
    target_from_source: Pose2,
    max_distance: float = 0.3,
    iterations: int = 30,
) -> tuple[Pose2, float, float]:
    """Point-to-point ICP in the plane (points at z = 0, rotation kept about z).

    Returns the refined transform, open3d's fitness and inlier RMSE.
    """
    o3d = _o3d()

    def cloud(xy: FloatArray):  # type: ignore[no-untyped-def]
        pc = o3d.geometry.PointCloud()
        pts = np.zeros((xy.shape[0], 3))
        pts[:, :2] = xy
        pc.points = o3d.utility.Vector3dVector(pts)
        return pc

    init = np.eye(4)
    init[:2, :2] = target_from_source.as_matrix()[:2, :2]
    init[:2, 3] = [target_from_source.x, target_from_source.y]
    result = o3d.pipelines.registration.registration_icp(
        cloud(source_xy),
        cloud(target_xy),
        max_distance,
        init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    m = np.asarray(result.transformation)
    pose = Pose2(float(m[0, 3]), float(m[1, 3]), float(np.arctan2(m[1, 0], m[0, 0])))
    return pose, float(result.fitness), float(result.inlier_rmse)
