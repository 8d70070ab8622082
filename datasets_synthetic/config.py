"""Options of the simulators (the ``[simulation]`` section of the configuration)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class SimulationConfig:
    duration_s: float = 60.0
    seed: int = 0
    #: lidar defaults: the seed's Piccolo sensor (360 beams, 1 degree, 6 m, 5 Hz)
    lidar_beams: int = 360
    lidar_fov_deg: float = 360.0
    lidar_range_max: float = 6.0
    lidar_rate_hz: float = 5.0
    lidar_range_sigma: float = 0.01
    #: encoders at 1000 Hz and velocities at 200 Hz, as on the seed's ground vehicle
    encoder_rate_hz: float = 1000.0
    velocity_rate_hz: float = 200.0
    camera: bool = True
    camera_rate_hz: float = 5.0
    camera_width: int = 320
    camera_height: int = 240
    # --- additions (issue 3) -----------------------------------------------------------
    lidar: bool = True
    lidar_range_min: float = 0.15
    #: extra range sigma per metre of range
    lidar_range_sigma_per_m: float = 0.002
    #: range quantisation step (m); 0 disables it
    lidar_quantum: float = 0.001
    lidar_dropout: float = 0.01
    #: lidar mounting: forward offset on the robot (m) and height above ground (m)
    lidar_x: float = 0.1
    lidar_height: float = 0.2
    #: horizontal field of view of the forward camera (degrees)
    camera_hfov_deg: float = 70.0
    camera_height_m: float = 0.5
    #: the aerial robot's downward camera
    aerial_camera_width: int = 640
    aerial_camera_height: int = 480
    aerial_camera_hfov_deg: float = 60.0
    aerial_camera_rate_hz: float = 2.0
    aerial_altitude_min: float = 10.0
    aerial_altitude_max: float = 40.0
    aerial_speed: float = 4.0
    aerial_odometry_rate_hz: float = 50.0
    altimeter_rate_hz: float = 20.0
    altimeter_sigma: float = 0.3
    #: ground robot drive and odometry errors
    max_speed: float = 0.8
    wheel_base: float = 0.4
    wheel_base_error: float = 0.01
    #: per-wheel scale error (1 sigma) of a calibrated robot: 0.2 %. With a 0.4 m wheel base
    #: a difference of d between the wheels turns the heading by d / 0.4 rad per metre, so
    #: 0.5 % (an uncalibrated robot) drifts about 1 rad per 60 m
    encoder_scale_sigma: float = 0.002
    encoder_slip_sigma: float = 0.02
    encoder_random_walk: float = 0.0005
    velocity_sigma: float = 0.01
    yaw_rate_bias_sigma: float = 0.005
    #: resolution of the truth rasters stored in a run (m); the world raster is finer
    truth_resolution: float = 0.1
    # --- sensor faults (issue 11; datasets_synthetic/faults.py) ----------------------------
    #: comma-separated fault names (empty: a clean run), e.g. "lidar_dropout,wheel_slip"
    faults: str = ""
    #: scales how often fault events happen (1.0: the rates documented in docs/simulation.md)
    fault_severity: float = 1.0
