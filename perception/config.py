"""Options of the front-ends (lidar landmark extraction, scan matching, camera).

The RANSAC defaults are the seed's algorithm parameters: N trials, S samples drawn
within D degrees of a random reading, X metres to the line, consensus C.
"""

from __future__ import annotations

import math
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
    consensus: int = 10
    #: readings further apart than this along a line split it into segments, metres
    #: (and further than 2.5 beam spacings there, so sparse far walls stay whole)
    max_gap: float = 0.3
    #: segments shorter than this are not reported, metres
    min_length: float = 0.5
    #: trials drawn together in one vectorised batch (each counts against N); 40 finds the
    #: walls of a 360-beam room scan in about two batches (25 needed three)
    batch: int = 40
    #: adaptive stop before N trials: once this sure that no wall of C readings remains
    confidence: float = 0.999
    #: the refit weights each reading by 1 / cos^2(incidence), the cosine capped at this
    #: (grazing returns are not trusted without limit)
    min_cos_incidence: float = 0.3
    #: a wall whose rho standard deviation exceeds this many range sigmas is not reported
    #: (its readings still count as wall): 1.5 cm at 1 cm noise
    max_sigma_rho_ratio: float = 1.5
    #: a wall whose alpha standard deviation (rad) exceeds this times the range sigma (m) is
    #: not reported: 0.5 degrees at 1 cm noise
    max_sigma_alpha_per_m: float = math.radians(0.5) / 0.01


@dataclass(frozen=True, slots=True)
class SpikeConfig:
    #: a range step larger than this (m) between neighbouring beams marks a spike edge
    min_jump: float = 0.3
    #: the spike's width limit in beams (a thin pole hits only a few)
    max_width_beams: int = 4
    #: beams on each side of a candidate whose median range is its background, against noise
    median_window: int = 3
    #: holes of at most this many missing returns do not cut a run (dropouts)
    bridge_beams: int = 1
    #: each spike reports the radius of its trunk from its width in beams at its range
    #: (``perception.lidar.spikes.spike_radii``) and sits at the trunk's centre (its range
    #: lengthened by pi/4 of that radius, the spread of this in its covariance); the
    #: back-ends then lengthen nothing (``mapping.models.SurfaceRadii``). Off: spikes report
    #: radius 0 and their nearest surface, which the back-ends lengthen by the radius of
    #: the landmark's cylinder sightings or by ``GraphConfig.spike_radius_prior``
    width_radius: bool = False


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
    #: the arc's angular width must be at least this fraction of the cylinder's visible width
    min_arc_fraction: float = 0.5
    #: the geometric fit weights each reading by 1 / cos^2(incidence), the cosine capped at this
    min_cos_incidence: float = 0.3
    #: a fit whose centre standard deviation (major axis) exceeds this many range sigmas is
    #: not reported: 2 cm at 1 cm noise
    max_centre_sigma_ratio: float = 2.0
    #: the silhouette: a beam beside the arc bounds the radius from above ("missed it") when
    #: it returns at least this much farther than the arc's farthest reading, or nothing (m)
    silhouette_margin: float = 0.1
    #: the reported circle is the posterior mean and covariance of (centre, radius) under
    #: the exact range likelihood of its readings, its silhouette (every reading's beam meets
    #: the circle, the beams beside it pass it) and a flat radius prior on [min_radius,
    #: max_radius]: importance samples per pass (0: the truncated-normal silhouette update).
    #: Off by default: on synthetic scans it trims the tail (1200 held-out scans: beyond
    #: 3 cm 1.13 % -> 0.82 %, worst 6.5 -> 4.5 cm), but real clutter is not circles: the
    #: Freiburg 079 slice (120 s, perturbed odometry) went 0.0945 -> 0.1016 m with it
    posterior_samples: int = 0
    #: adaptive importance-sampling passes (each re-centres the proposal)
    posterior_rounds: int = 3

    def __post_init__(self) -> None:
        if self.posterior_samples < 0 or self.posterior_rounds < 1:
            raise ValueError(
                "posterior_samples must be >= 0 and posterior_rounds >= 1, got "
                f"{self.posterior_samples}, {self.posterior_rounds}"
            )
        # a zero, negative or non-finite bandwidth makes every reading its own cluster (or
        # every distance comparison false): a configuration mistake, not an empty scan
        if not (math.isfinite(self.bandwidth) and self.bandwidth > 0.0):
            raise ValueError(
                f"bandwidth must be a finite number > 0 (metres), got {self.bandwidth}"
            )


@dataclass(frozen=True, slots=True)
class IcpConfig:
    max_iterations: int = 30
    #: correspondences further than this (m) are ignored
    max_correspondence: float = 0.5
    #: a match with a smaller inlier fraction is a failure
    min_inlier_fraction: float = 0.5
    #: convergence: stop when the update is below this (metres, and radians)
    tolerance: float = 1e-4
    #: Huber threshold on point-to-line residuals, metres
    huber: float = 0.05
    #: each iteration drops the pairs further off their line than this many robust sigmas
    #: (1.4826 x the median absolute residual) ...
    trim_sigmas: float = 3.0
    #: ... but never closer than this, metres
    trim_min: float = 0.1
    #: after convergence, a reading within this distance of its line is an inlier, metres
    inlier_distance: float = 0.05
    #: neighbouring readings further apart than this give no normal, metres
    normal_max_gap: float = 0.3
    #: ... nor do readings further apart than a surface this many degrees off the beam
    #: would put them (adaptive breakpoint, plus 3 range sigmas): a short spurious return
    #: in front of a wall is no neighbour of the wall's readings
    normal_break_angle_deg: float = 10.0
    #: a match whose information matrix is this ill-conditioned (min/max eigenvalue, with the
    #: rotation scaled by the scan's RMS radius) is a failure: a corridor, a single wall
    min_conditioning: float = 0.01
    #: ... and so is a match that is ill-conditioned without the pairs of this many
    #: reference readings that constrain its weakest direction most (a direction held by
    #: one or two readings, such as a spurious return in a corridor, is not held)
    min_support: int = 2
    #: fewer correspondences than this is a failure
    min_correspondences: int = 20

    def __post_init__(self) -> None:
        if not 0.0 < self.normal_break_angle_deg < 90.0:
            raise ValueError(
                f"normal_break_angle_deg must be in (0, 90) degrees, got {self.normal_break_angle_deg}"
            )
        if not (self.trim_sigmas > 0.0 and self.trim_min > 0.0):
            raise ValueError(
                f"trim_sigmas and trim_min must be > 0, got {self.trim_sigmas}, {self.trim_min}"
            )
        if self.min_support < 0:
            raise ValueError(f"min_support must be >= 0, got {self.min_support}")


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
class TrackingConfig:
    """Feature tracks of the ground camera (perception.camera.VisualTracker)."""

    #: a track not re-observed for more than this many frames is dropped
    max_missed: int = 2
    #: a track is reported once it has been seen in this many frames
    min_length: int = 2
    #: 1-sigma keypoint noise at pyramid level 0, pixels (scaled by the level's scale)
    pixel_sigma: float = 1.0
    #: frame-to-frame epipolar RANSAC threshold, pixels
    ransac_px: float = 1.5
    #: maximum pixel displacement of a track between consecutive frames
    max_flow_px: float = 80.0
    #: tracks whose ray is within this elevation (rad) of the robot's horizontal plane
    #: are tracked but not reported (0: every track is reported). What a ground camera
    #: sees on its horizon is silhouettes and far points; on the simulator the rendered
    #: ground also ends 40 m out, an edge that moves with the camera. Off by default
    #: because it cuts both ways (200 s, camera + lidar against lidar-only,
    #: docs/camera.md): at 0.03 rad plaza seed 0 went from +57 % to -7 %, seed 1 from
    #: -31 % to -8 %
    horizon_band: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.horizon_band < 1.5):
            raise ValueError(f"horizon_band must be in [0, 1.5) rad, got {self.horizon_band}")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """Keyframe database and geometric verification of loop candidates."""

    #: candidates returned by a database query (before verification)
    candidates: int = 5
    #: the most recent keyframes are not loop candidates
    exclude_recent: int = 10
    #: minimum bag-of-words similarity (0..1) of a candidate
    min_score: float = 0.05
    #: minimum RANSAC inliers of a verified loop
    min_inliers: int = 40
    #: minimum inliers / ratio-tested matches
    min_inlier_ratio: float = 0.35
    #: minimum spread of the inliers: std of their pixel coordinates / image size
    min_spread: float = 0.12
    #: RANSAC threshold of the verification, pixels
    ransac_px: float = 1.5
    #: inliers within this distance (pixels) of the dominant homography lie on one plane
    plane_px: float = 3.0
    #: a loop needs this many inliers off the dominant plane (a repeated texture on one
    #: wall, a poster, is planar: it alone never closes a loop)
    min_off_plane: int = 6


@dataclass(frozen=True, slots=True)
class CorrelativeConfig:
    """Correlative scan matching over a wide window (perception.lidar.correlative)."""

    #: translation grid of the search and of the likelihood grid, metres
    resolution: float = 0.05
    #: a point's likelihood is exp(-d^2 / 2 sigma^2), d its distance to the reference (m)
    sigma: float = 0.08
    #: at most this many levels of block maxima (2^h cells a side) above the fine grid
    max_heights: int = 6
    #: a larger point set is thinned evenly to this many points
    max_points: int = 500
    #: no pose scoring below this mean likelihood is a match
    min_score: float = 0.3
    #: the runner-up is the best pose at least this far from the best one (m, or rad)
    exclusion_xy: float = 0.3
    exclusion_theta: float = 0.1

    def __post_init__(self) -> None:
        if not (self.resolution > 0.0 and self.sigma > 0.0):
            raise ValueError(
                f"correlative resolution and sigma must be > 0, got {self.resolution}, {self.sigma}"
            )
        if self.max_heights < 1 or self.max_points < 3:
            raise ValueError(
                f"correlative max_heights must be >= 1 and max_points >= 3, got "
                f"{self.max_heights}, {self.max_points}"
            )


@dataclass(frozen=True, slots=True)
class WideLoopConfig:
    """Loop verification beyond ICP's reach: a correlative search of the new keyframe's
    submap over the old one's, within the window the pose uncertainty allows, then ICP
    refinement and strict acceptance tests (semslam.loops.LoopCloser)."""

    enabled: bool = False
    #: keyframes in each submap (the old keyframe's neighbours either side, the new one's
    #: predecessors)
    submap_keyframes: int = 30
    #: the search window is this many standard deviations of the relative pose ...
    n_sigma: float = 3.0
    #: ... within these bounds (m for each translation axis, rad) ...
    min_window_xy: float = 0.5
    max_window_xy: float = 3.0
    #: ... and for a candidate beyond ``loops.search_radius`` of the estimate, found by its
    #: uncertainty (within ``n_sigma`` of the relative position), this bound; 0 takes no
    #: such candidates (the default: at 8 m the pose graph's park seed 4 went from -13 to
    #: -20 % against loops off but seed 2 from -84 to -61 %, and waiting only for each
    #: other's cooldown they accepted a loop 1.26 m off on seed 4; docs/camera.md)
    max_window_far_xy: float = 0.0
    min_window_theta: float = 0.1
    max_window_theta: float = 0.5
    #: without a covariance from the back-end, this window (m, rad)
    window_xy: float = 2.0
    window_theta: float = 0.3
    #: each submap needs at least this many returns
    min_points: int = 60
    #: the runner-up peak may score at most this fraction of the best
    max_ambiguity: float = 0.8
    #: at least this fraction of the new submap's returns lies within sigma of the old one's
    min_overlap: float = 0.5
    #: ICP from the correlative pose may move it at most this much (m, rad)
    max_refinement: float = 0.15
    max_refinement_angle: float = 0.05
    #: standard deviations added to the ICP covariance of a submap loop (m, rad): the
    #: submaps' own odometry error, which the matcher's covariance does not see
    sigma_xy: float = 0.05
    sigma_theta: float = 0.01
    #: > 0: a place-recognition (camera) candidate whose scans no verifier matches adds a
    #: heading-only loop, the camera's relative yaw with this standard deviation (rad), when
    #: the yaw lies within the heading window and the two estimates within ``n_sigma`` of
    #: their relative position (plus ``loops.search_radius``) of each other; 0: off
    camera_yaw_sigma: float = 0.0
    correlative: CorrelativeConfig = field(default_factory=CorrelativeConfig)

    def __post_init__(self) -> None:
        if not self.camera_yaw_sigma >= 0.0:
            raise ValueError(f"camera_yaw_sigma must be >= 0, got {self.camera_yaw_sigma}")


@dataclass(frozen=True, slots=True)
class AerialConfig:
    """Downward-camera visual odometry (perception.camera.AerialOdometry)."""

    #: homography RANSAC reprojection threshold, pixels
    ransac_px: float = 3.0
    #: minimum homography inliers of an accepted frame pair
    min_inliers: int = 25
    #: floor of the translation standard deviation, metres
    min_sigma_xy: float = 0.005
    #: floor of the yaw standard deviation, radians
    min_sigma_theta: float = 0.001
    #: a keyframe for loop closure every this many metres flown
    keyframe_spacing_m: float = 2.0


@dataclass(frozen=True, slots=True)
class CueConfig:
    """Colour/texture statistics of ground pixels (perception.camera.ground_cues)."""

    #: side of the square image patch summarised by one sample, pixels
    patch_px: int = 16
    #: ground samples further than this from the robot are dropped, metres
    max_range_m: float = 8.0


@dataclass(frozen=True, slots=True)
class GroundVoConfig:
    """Ground-plane visual odometry of the ground robot's forward camera
    (perception.camera.GroundOdometry; in the pipeline with ``enabled``)."""

    #: the pipeline adds a relative-pose factor per keyframe pair from it
    enabled: bool = False
    #: features whose ground point is farther from the robot than this (m) are not used:
    #: the range error of a ground point grows with its range squared
    max_range_m: float = 5.0
    #: ORB detection in those pixels: its own budget and FAST threshold (low: the
    #: ground's texture has little contrast)
    orb_features: int = 300
    orb_fast_threshold: int = 8
    #: RANSAC threshold on the reprojection into the second frame, pixels (ORB keypoints)
    ransac_px: float = 2.0
    ransac_iterations: int = 64
    #: inlier threshold after the warped Lucas-Kanade refinement, pixels
    refine_px: float = 0.5
    #: refinement passes (warp the second frame with the estimate, track, refit)
    refine_passes: int = 1
    #: Lucas-Kanade window side, pixels
    window_px: int = 11
    #: a frame pair needs this many inliers after refinement ...
    min_inliers: int = 12
    #: ... and this inlier spread in the second image (inlier_spread; 0.29 is uniform)
    min_spread: float = 0.04
    #: the residual covariance is multiplied by this squared (residuals are correlated)
    sigma_scale: float = 10.0
    #: floors of the standard deviations (m, rad)
    min_sigma_xy: float = 0.0005
    min_sigma_theta: float = 0.0005
    #: the pipeline's factor: standard deviations added across the direction of travel (m)
    #: and to the heading (rad) in the first keyframe's frame. The odometry is there for
    #: the distance (the wheels' scale); per step the wheels' lateral motion and the
    #: gyro's heading are better than the camera's (1-4 mm, 1-2 mrad per 0.3 m)
    factor_lateral_sigma_m: float = 0.02
    factor_heading_sigma: float = 0.02
    #: the pipeline drops a step whose translation differs from the wheels' by more than
    #: this fraction of the step plus ``max_disagreement_m`` (points on walls or trunks)
    max_disagreement: float = 0.1
    max_disagreement_m: float = 0.01
    #: the pipeline seeds the odometry with the wheels' motion between the two frames
    #: and tracks every ground keypoint from it (no feature matching)
    seeded: bool = False
    #: with a seed: first inlier gate on the tracked keypoints, pixels
    seed_gate_px: float = 3.0

    def __post_init__(self) -> None:
        for name in ("max_range_m", "ransac_px", "refine_px", "sigma_scale", "seed_gate_px"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ground_vo.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "min_sigma_xy",
            "min_sigma_theta",
            "max_disagreement",
            "min_spread",
            "factor_lateral_sigma_m",
            "factor_heading_sigma",
        ):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"ground_vo.{name} must be >= 0, got {getattr(self, name)}")
        if self.ransac_iterations < 1 or self.refine_passes < 0 or self.min_inliers < 3:
            raise ValueError(
                "ground_vo needs ransac_iterations >= 1, refine_passes >= 0, min_inliers >= 3"
            )
        if self.window_px < 3:
            raise ValueError(f"ground_vo.window_px must be >= 3, got {self.window_px}")
        if self.orb_features < 1 or self.orb_fast_threshold < 1:
            raise ValueError("ground_vo needs orb_features >= 1 and orb_fast_threshold >= 1")


@dataclass(frozen=True, slots=True)
class CameraConfig:
    orb_features: int = 500
    orb_levels: int = 8
    orb_scale: float = 1.2
    ratio: float = 0.8
    mutual: bool = True
    #: FAST threshold of the ORB detector
    orb_fast_threshold: int = 20
    #: matches with a larger Hamming distance are discarded
    max_hamming: int = 80
    #: essential-matrix RANSAC threshold, pixels
    ransac_px: float = 0.5
    ransac_confidence: float = 0.999
    #: a relative pose needs at least this many inliers
    min_inliers: int = 15
    #: images whose grey-level standard deviation is below this are blank (black, saturated)
    min_contrast: float = 2.0
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    aerial: AerialConfig = field(default_factory=AerialConfig)
    cues: CueConfig = field(default_factory=CueConfig)
    ground_vo: GroundVoConfig = field(default_factory=GroundVoConfig)


@dataclass(frozen=True, slots=True)
class PerceptionConfig:
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
