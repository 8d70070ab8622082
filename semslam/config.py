"""The effective configuration: every layer's options under one root.

``semslam config --dump`` prints it as TOML; ``--config FILE`` overrides any subset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from datasets_synthetic.config import SimulationConfig
from mapping.config import AssociationConfig, BackendConfig, LayersConfig
from perception.config import CameraConfig, LidarConfig, WideLoopConfig
from semslam.core.config import from_mapping, load_toml, to_toml


@dataclass(frozen=True, slots=True)
class PlaceCheckConfig:
    """The lidar check of loops closed by landmark re-sightings (``semslam.place_check``):
    re-sightings of landmarks last seen ``min_gap`` keyframes back whose predicted
    correction moves the scan by ``min_shift`` or more are refused when the old scans of
    the place say the estimate was right. Off by default."""

    enabled: bool = False
    #: a sighting closes a loop when its landmark's last sighting is this many keyframes back
    min_gap: int = 40
    #: the check runs when the loop sightings' predicted correction moves the current
    #: scan's returns by this much (RMS, m) or more
    min_shift: float = 1.0
    #: old keyframes within this distance of the estimate (m) make the place's grid
    radius: float = 40.0
    #: at most this many of them (evenly thinned)
    old_keyframes: int = 300
    #: returns within this range (m) are used, old and new
    max_range: float = 30.0
    #: the grid's cell (m); a return within about a cell of an old one overlaps
    cell: float = 0.25
    #: the current submap: this keyframe's scan and the previous ones'
    window_keyframes: int = 20
    #: at most this many of its returns (evenly thinned)
    max_points: int = 1500
    #: each hypothesis (estimate, corrected) is refined within this window (m each axis, rad)
    refine_xy: float = 0.5
    refine_theta: float = 0.026
    #: the place is recognised at the estimate from this overlap on
    min_overlap: float = 0.3
    #: the loop sightings are refused when the corrected pose overlaps less by this much
    margin: float = 0.15

    def __post_init__(self) -> None:
        if self.min_gap < 1 or self.window_keyframes < 0 or self.old_keyframes < 1:
            raise ValueError(
                "place_check: min_gap and old_keyframes must be >= 1, window_keyframes >= 0"
            )
        if not (self.cell > 0.0 and self.radius > 0.0 and self.max_range > 0.0):
            raise ValueError("place_check: cell, radius and max_range must be > 0")
        if self.max_points < 1:
            raise ValueError(f"place_check: max_points must be >= 1, got {self.max_points}")


@dataclass(frozen=True, slots=True)
class LoopClosureConfig:
    """Loop closure: candidates by place recognition (camera) or by proximity of the
    estimated poses, verified by lidar scan matching, added as robust constraints."""

    enabled: bool = True
    #: a candidate keyframe must lie within this distance of the current estimate (m)
    search_radius: float = 3.0
    #: and at least this many keyframes back
    min_separation: int = 40
    #: after a verification attempt, wait this many keyframes before the next
    cooldown: int = 5
    #: a scan match with a smaller inlier fraction is rejected
    min_score: float = 0.6
    #: the scan match may move the guess at most this much (m, rad): larger is a false loop
    max_correction: float = 1.5
    max_correction_angle: float = 0.5
    #: the candidate's scan is merged with the scans of this many keyframes either side of
    #: it (placed with their estimated poses) into the reference the new scan is matched
    #: against: more of the old place than one scan saw (0: the candidate's scan alone)
    reference_keyframes: int = 0
    #: place recognition runs (and adds to its database) every n-th keyframe: consecutive
    #: keyframes see the same place, and each query verifies candidates geometrically
    camera_every: int = 5
    #: the wide verifier for candidates whose drift is beyond the scan match's reach: a
    #: correlative search of submaps over the pose uncertainty, then ICP (off by default:
    #: with landmark factors the re-seen landmarks already close the loops; turn it on for
    #: a pose graph without them, ``pipeline.lidar_landmarks = false``)
    wide: WideLoopConfig = field(default_factory=WideLoopConfig)
    #: the lidar check of loops closed by landmark re-sightings (off by default)
    place_check: PlaceCheckConfig = field(default_factory=PlaceCheckConfig)

    def __post_init__(self) -> None:
        if self.reference_keyframes < 0:
            raise ValueError(f"reference_keyframes must be >= 0, got {self.reference_keyframes}")


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    #: comma-separated sensor streams to use; empty means every sensor the run has
    sensors: str = ""
    #: minimum motion between keyframes (m, rad): poses are added to the graph only then
    keyframe_distance: float = 0.2
    keyframe_angle: float = 0.2
    loops: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    #: lidar odometry: match each keyframe's scan against the previous keyframe's and add
    #: the result as a relative constraint next to the wheel odometry (it removes the
    #: heading drift of wheel odometry); matches below this inlier fraction are dropped
    scan_matching: bool = True
    #: tracked ORB features as bearing-only landmarks in the graph (graph back-ends; the
    #: bearings are taken from the camera's pose, see docs/camera.md). Off by default:
    #: measured against lidar-only (200 s, 18 Dec, the factors widened by
    #: ``backend.graph.visual_sigma_scale`` = 4) plaza seeds 0-4 change by -18 / -19 / -5 /
    #: -0.4 / +9 %, park seeds 1 / 2 by +18 / +8 %, campus seed 0 by +9 %, office seed 1
    #: by +8 %, at 3-5x the CPU (docs/camera.md); the camera still serves loop closure and
    #: terrain cues
    visual_landmarks: bool = False
    #: lidar landmarks (walls, cylinders, spikes) as graph factors; false gives a pose graph
    #: of odometry, scan matches and loop closures only (what loop closure is measured on
    #: in docs/camera.md: office 600 s, loops cut the ATE by 77-91 % there)
    lidar_landmarks: bool = True
    #: every n-th keyframe's camera frame contributes terrain cues (colour, texture)
    terrain_cues_every: int = 2
    scan_match_min_score: float = 0.6
    #: the consecutive scan match of a keyframe is against the scans of this many
    #: keyframes before it (a local submap, each scan placed where its own match put it,
    #: the readings merged into one reference); 1 matches the previous keyframe's scan only
    scan_match_window: int = 1
    #: fuse the logged yaw rate's turn between keyframes as its own factor when the wheels
    #: give the increment (graph back-ends); sigma (rad) = per_sqrt_s * sqrt(dt) + floor.
    #: Park 600 s, automatic association (A/B at the same load): seed 0 ATE 0.209 ->
    #: 0.179 m, recall 0.767 -> 0.894; seed 1 ATE 0.183 -> 0.105 m, recall 0.889 -> 0.957
    yaw_rate: bool = True
    yaw_rate_sigma_per_sqrt_s: float = 0.002
    yaw_rate_sigma_floor: float = 2e-4

    def __post_init__(self) -> None:
        if self.scan_match_window < 1:
            raise ValueError(f"scan_match_window must be >= 1, got {self.scan_match_window}")


@dataclass(frozen=True, slots=True)
class SemslamConfig:
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    layers: LayersConfig = field(default_factory=LayersConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)


def load_config(path: str | Path | None = None) -> SemslamConfig:
    """The defaults, overridden by the TOML file at ``path`` when given."""
    if path is None:
        return SemslamConfig()
    return load_toml(SemslamConfig, path)


def dump_config(config: SemslamConfig) -> str:
    return to_toml(config)


__all__ = [
    "LoopClosureConfig",
    "PipelineConfig",
    "PlaceCheckConfig",
    "SemslamConfig",
    "dump_config",
    "from_mapping",
    "load_config",
]
