"""Options of the front-ends (lidar landmark extraction, scan matching, camera).

The RANSAC defaults are the seed's algorithm parameters: N trials, S samples drawn
within D degrees of a random reading, X metres to the line, consensus C.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class RansacConfig:
    #: N: maximum number of trials
    trials: int = 200
    #: S: readings sampled around the seed reading
    samples: int = 6
    #: D: the sampling window, degrees either side of the seed reading
    window_deg: float = 10.0
    #: X: maximum distance of a consensus reading from the line, metres
    distance: float = 0.03
    #: C: minimum consensus (readings on the line)
    consensus: int = 15
    #: readings further apart than this along a line split it into segments, metres
    max_gap: float = 0.3
    #: segments shorter than this are not reported, metres
    min_length: float = 0.5


@dataclass(frozen=True, slots=True)
class SpikeConfig:
    #: a range step larger than this (m) between neighbouring beams marks a spike edge
    min_jump: float = 0.3
    #: the spike's width limit in beams (a thin pole hits only a few)
    max_width_beams: int = 4
    #: median-filter window (beams) applied before differentiation, against noise
    median_window: int = 3


@dataclass(frozen=True, slots=True)
class MeanShiftConfig:
    #: kernel bandwidth, metres
    bandwidth: float = 0.5
    kernel: str = "flat"
    max_iterations: int = 30
    #: clusters with fewer points are dropped
    min_points: int = 4
    #: circle fits with a larger RMS residual (m) are rejected as non-circular
    max_residual: float = 0.02
    min_radius: float = 0.03
    max_radius: float = 1.5


@dataclass(frozen=True, slots=True)
class IcpConfig:
    max_iterations: int = 30
    #: correspondences further than this (m) are ignored
    max_correspondence: float = 0.5
    #: a match with a smaller inlier fraction is a failure
    min_inlier_fraction: float = 0.5
    tolerance: float = 1e-6


@dataclass(frozen=True, slots=True)
class LidarConfig:
    ransac: RansacConfig = field(default_factory=RansacConfig)
    spikes: SpikeConfig = field(default_factory=SpikeConfig)
    mean_shift: MeanShiftConfig = field(default_factory=MeanShiftConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    #: 1-sigma range noise assumed for observation covariances, metres
    range_sigma: float = 0.01
    #: random seed of the RANSAC sampler (outputs are reproducible)
    seed: int = 0


@dataclass(frozen=True, slots=True)
class CameraConfig:
    orb_features: int = 500
    orb_levels: int = 8
    orb_scale: float = 1.2
    ratio: float = 0.8
    mutual: bool = True


@dataclass(frozen=True, slots=True)
class PerceptionConfig:
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
