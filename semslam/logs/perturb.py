"""Noise on a log's odometry, for logs whose odometry is already corrected (Freiburg 079's
"corrected" CARMEN log): each relative motion between consecutive odometry poses gets
zero-mean Gaussian noise proportional to its length, and the perturbed increments are
chained again, so the run behaves like one with raw wheel odometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from semslam.core.odometry import chain_increments
from semslam.core.records import Trajectory
from semslam.core.run import Run
from semslam.core.se2 import between_poses


def perturb_odometry(
    run: Run, trans_fraction: float = 0.05, rot_deg_per_m: float = 1.0, seed: int = 0
) -> Run:
    """``run`` with its odometry stream perturbed (translation noise ``trans_fraction`` of
    the distance, rotation noise ``rot_deg_per_m`` per metre, both 1 sigma)."""
    if run.odometry is None or len(run.odometry) < 2:
        raise ValueError("perturb_odometry: the run has no odometry stream")
    rng = np.random.default_rng(seed)
    poses = run.odometry.poses
    inc = between_poses(poses[:-1], poses[1:])
    dist = np.hypot(inc[:, 0], inc[:, 1])
    noisy = inc.copy()
    noisy[:, 0] += rng.standard_normal(dist.shape) * trans_fraction * dist
    noisy[:, 1] += rng.standard_normal(dist.shape) * trans_fraction * dist
    noisy[:, 2] += rng.standard_normal(dist.shape) * math.radians(rot_deg_per_m) * dist
    chained = chain_increments(noisy, poses[0])
    info = {
        **run.info,
        "odometry_perturbed": {
            "trans_fraction": trans_fraction,
            "rot_deg_per_m": rot_deg_per_m,
            "seed": seed,
        },
    }
    return dataclasses.replace(run, odometry=Trajectory(run.odometry.stamps, chained), info=info)
