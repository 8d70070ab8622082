"""Options of the simulators."""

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
