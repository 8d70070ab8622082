"""A small hand-built run with every stream, for format tests (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from semslam.core.grid import GridSpec
from semslam.core.png import read_png
from semslam.core.records import (
    CameraModel,
    CameraStream,
    EncoderTicks,
    LidarScans,
    LidarSpec,
    Trajectory,
    VelocitySamples,
)
from semslam.core.run import AltimeterSamples, Run
from semslam.core.se2 import Pose2
from semslam.core.truth import GroundTruth, LandmarkTable


def small_run(tmp: Path, seed: int = 0, frames: int = 3) -> Run:
    rng = np.random.default_rng(seed)
    n = 50
    stamps = np.arange(n, dtype=np.int64) * 1_000_000
    enc = EncoderTicks(
        stamps, np.cumsum(rng.integers(0, 5, n)), np.cumsum(rng.integers(0, 5, n)), 1e-4, 0.4
    )
    vel = VelocitySamples(stamps[::5], rng.normal(size=10), rng.normal(size=10))
    spec = LidarSpec(-np.pi, np.deg2rad(1.0), 360, 0.05, 6.0, 5.0, Pose2(0.1, 0.0, 0.0))
    ranges = rng.uniform(0.1, 7.0, (4, 360)).astype(np.float32)
    ranges[0, 5] = np.inf
    lidar = LidarScans(spec, stamps[::12][:4], ranges)
    img_dir = tmp / "frames_src"
    img_dir.mkdir(parents=True, exist_ok=True)
    images = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(frames)]
    paths = []
    from semslam.core.png import encode_png

    for i, im in enumerate(images):
        p = img_dir / f"{i}.png"
        p.write_bytes(encode_png(im))
        paths.append(p)
    cam = CameraStream(
        "front",
        CameraModel(32, 24, 30.0, 30.0, 16.0, 12.0, rate_hz=5.0),
        stamps[: frames * 10 : 10],
        tuple(paths),
        read_png,
    )
    grid = GridSpec(0.5, -5.0, -5.0, 20, 20)
    truth = GroundTruth(
        Trajectory(stamps, np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)),
        LandmarkTable(
            np.array([3, 7]),
            np.array([0, 2]),
            np.array([2, 1]),
            np.array([[1.0, 2.0], [0.0, 0.0]]),
            np.array([[1.0, 2.0], [3.0, 0.0]]),
            np.array([0.2, 0.0]),
            np.array([5.0, 2.5]),
        ),
        grid,
        rng.integers(0, 11, grid.shape).astype(np.uint8),
        {
            "ground": rng.integers(0, 2, grid.shape).astype(np.uint8),
            "aerial": np.ones(grid.shape, np.uint8),
        },
        beam_hits=rng.integers(-1, 8, (4, 360)).astype(np.int32),
    )
    return Run(
        platform="ground",
        robot="r1",
        seed=seed,
        world="hand-made",
        encoders=enc,
        velocities=vel,
        odometry=Trajectory(stamps, np.zeros((n, 3))),
        lidar=lidar,
        cameras={"front": cam},
        altimeter=AltimeterSamples(stamps[:3], np.array([10.0, 10.5, 11.0])),
        truth=truth,
        info={"note": "test"},
    )
