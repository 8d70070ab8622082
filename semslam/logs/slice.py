"""The first seconds of a log, for quick looks at long real runs (tests, benchmarks)."""

from __future__ import annotations

import dataclasses

from semslam.core.records import LidarScans, PositionFixes, Trajectory
from semslam.core.run import Run


def first_seconds(run: Run, seconds: float) -> Run:
    """The first ``seconds`` of a run's lidar, odometry and reference streams (counted
    from the first scan); a run without lidar is returned unchanged."""
    if run.lidar is None:
        return run
    t_end = int(run.lidar.stamps[0] + seconds * 1e9)
    keep = run.lidar.stamps <= t_end
    lidar = LidarScans(run.lidar.spec, run.lidar.stamps[keep], run.lidar.ranges[keep])
    odom = run.odometry
    if odom is not None:
        k = odom.stamps <= t_end
        odom = Trajectory(odom.stamps[k], odom.poses[k])
    ref = run.reference
    if ref is not None:
        k = ref.stamps <= t_end
        ref = PositionFixes(ref.stamps[k], ref.xy[k])
    return dataclasses.replace(run, lidar=lidar, odometry=odom, reference=ref)
