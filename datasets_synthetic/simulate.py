"""``simulate()``: one synthetic run (ground or aerial robot) with exact ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.errors import SimulationError
from datasets_synthetic.ground import (
    GroundRobotParams,
    OdometryNoise,
    drive,
    encoder_ticks,
    velocity_samples,
)
from datasets_synthetic.lidar import LidarNoise, LidarSimulator, piccolo_spec
from datasets_synthetic.navigability import navigable_rasters, terrain_on_grid
from datasets_synthetic.world import World
from datasets_synthetic.worlds import load_world
from semslam.core.grid import GridSpec
from semslam.core.progress import ProgressFn, no_progress
from semslam.core.records import LidarScans, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.core.truth import GroundTruth

PLATFORMS = ("ground", "aerial")


def truth_grid(world: World, resolution: float) -> GridSpec:
    """The grid of a run's truth rasters: the world's extent at ``resolution``."""
    x0, y0, x1, y1 = world.bounds
    return GridSpec.covering(x0, y0, x1, y1, max(resolution, world.grid.resolution))


def truth_rasters(
    world: World, grid: GridSpec
) -> tuple[NDArray[np.uint8], dict[str, NDArray[np.uint8]]]:
    """Terrain and navigability over ``grid`` (cached per world and grid)."""
    key = ("truth", grid)
    if key not in world._cache:
        world._cache[key] = (terrain_on_grid(world, grid), navigable_rasters(world, grid))
    terrain, nav = world._cache[key]
    return terrain, dict(nav)


def _rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators per purpose, so adding a sensor does not shift the others."""
    names = ("route", "encoders", "velocities", "lidar", "camera", "aerial", "altimeter")
    seqs = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, seqs, strict=True)}


def _check(cfg: SimulationConfig, duration_s: float) -> None:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise SimulationError(f"duration must be a positive number of seconds, got {duration_s}")
    for name in ("encoder_rate_hz", "velocity_rate_hz", "lidar_rate_hz", "camera_rate_hz"):
        rate = getattr(cfg, name)
        if not (rate > 0 and abs(1000.0 / rate - round(1000.0 / rate)) < 1e-9):
            raise SimulationError(f"simulation.{name} must divide 1000 Hz, got {rate}")
    if cfg.lidar_beams <= 0 or not (0 < cfg.lidar_fov_deg <= 360):
        raise SimulationError("simulation: lidar_beams must be > 0 and lidar_fov_deg in (0, 360]")


def simulate(
    world: str | World,
    platform: str = "ground",
    duration_s: float = 60.0,
    seed: int = 0,
    config: SimulationConfig | None = None,
    progress: ProgressFn | None = None,
) -> Run:
    """Simulate ``duration_s`` seconds of a ``platform`` robot in ``world``.

    Same ``seed`` (and configuration) gives the same run, byte for byte on disk.
    """
    cfg = config or SimulationConfig()
    report = progress or no_progress
    if platform not in PLATFORMS:
        raise SimulationError(f"platform must be one of {', '.join(PLATFORMS)}, got {platform!r}")
    _check(cfg, duration_s)
    w = load_world(world)
    rngs = _rng_streams(seed)
    if platform == "aerial":
        from datasets_synthetic.aerial import simulate_aerial

        run = simulate_aerial(w, duration_s, seed, cfg, rngs, report)
    else:
        run = _simulate_ground(w, duration_s, seed, cfg, rngs, report)
    if not cfg.faults:
        return run
    from datasets_synthetic.faults import apply_faults

    return apply_faults(run, cfg.faults, seed, cfg.fault_severity)


def _simulate_ground(
    w: World,
    duration_s: float,
    seed: int,
    cfg: SimulationConfig,
    rngs: dict[str, np.random.Generator],
    report: ProgressFn,
) -> Run:
    params = GroundRobotParams(wheel_base=cfg.wheel_base, max_speed=cfg.max_speed)
    noise = OdometryNoise(
        wheel_base_error=cfg.wheel_base_error,
        scale_sigma=cfg.encoder_scale_sigma,
        slip_sigma=cfg.encoder_slip_sigma,
        random_walk=cfg.encoder_random_walk,
        velocity_sigma=cfg.velocity_sigma,
        yaw_rate_bias_sigma=cfg.yaw_rate_bias_sigma,
    )
    n_lidar = int(duration_s * cfg.lidar_rate_hz) if cfg.lidar else 0
    n_cam = int(duration_s * cfg.camera_rate_hz) if cfg.camera else 0
    total = 10 + n_lidar + 2
    report(0, total)
    motion = drive(w, duration_s, rngs["route"], params, noise)
    report(5, total)
    encoders = encoder_ticks(motion, rngs["encoders"], params, noise, cfg.encoder_rate_hz)
    velocities = velocity_samples(motion, rngs["velocities"], noise, cfg.velocity_rate_hz)
    report(10, total)
    lidar = None
    hits = None
    if cfg.lidar:
        spec = piccolo_spec(
            cfg.lidar_beams,
            cfg.lidar_fov_deg,
            cfg.lidar_range_max,
            cfg.lidar_rate_hz,
            cfg.lidar_range_min,
            Pose2(cfg.lidar_x, 0.0, 0.0),
        )
        lnoise = LidarNoise(
            range_sigma=cfg.lidar_range_sigma,
            range_sigma_per_m=cfg.lidar_range_sigma_per_m,
            quantum=cfg.lidar_quantum,
            dropout=cfg.lidar_dropout,
        )
        sim = LidarSimulator(w, spec, lnoise, cfg.lidar_height)
        step = round(1000 / cfg.lidar_rate_hz)
        idx = np.arange(0, motion.stamps.shape[0], step)[:n_lidar] if n_lidar else np.zeros(0, int)
        ranges = np.empty((idx.shape[0], spec.beams), np.float32)
        hits = np.empty((idx.shape[0], spec.beams), np.int32)
        chunk = 50
        for a in range(0, idx.shape[0], chunk):
            sl = idx[a : a + chunk]
            r, h = sim.scans(motion.poses[sl], rngs["lidar"])
            ranges[a : a + chunk] = r
            hits[a : a + chunk] = h
            report(10 + a + sl.shape[0], total)
        lidar = LidarScans(spec, motion.stamps[idx], ranges)
    cameras = {}
    if cfg.camera and n_cam:
        from datasets_synthetic.camera import forward_camera_stream

        cameras["front"] = forward_camera_stream(w, motion.stamps, motion.poses, cfg, n_cam, seed)
    grid = truth_grid(w, cfg.truth_resolution)
    terrain, nav = truth_rasters(w, grid)
    truth = GroundTruth(
        trajectory=Trajectory(motion.stamps, motion.poses),
        landmarks=w.landmark_table(),
        grid=grid,
        terrain=terrain,
        navigable=nav,
        beam_hits=hits,
    )
    report(total, total)
    info = {
        "simulator": "datasets_synthetic",
        "world": w.name,
        "duration_s": duration_s,
        "true_wheel_base": motion.true_wheel_base,
        "route_length_m": float(np.sum(np.hypot(*np.diff(motion.route, axis=0).T))),
        "config": _config_dict(replace(cfg, duration_s=duration_s, seed=seed)),
    }
    return Run(
        platform="ground",
        robot="ground",
        seed=seed,
        world=w.name,
        encoders=encoders,
        velocities=velocities,
        lidar=lidar,
        cameras=cameras,
        truth=truth,
        info=info,
    )


def _config_dict(cfg: SimulationConfig) -> dict[str, object]:
    # the fault options are recorded only when a fault is on: clean runs stay as they were
    skip = () if cfg.faults else ("faults", "fault_severity")
    return {name: getattr(cfg, name) for name in cfg.__dataclass_fields__ if name not in skip}
