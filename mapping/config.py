"""Options of the back-ends, data association and map layers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True, slots=True)
class NoiseConfig:
    #: odometry noise per metre travelled (x, y) and per radian turned; the heading also
    #: gets half the translation sigma per metre (wheel-scale differences turn the robot
    #: as it drives), see semslam.core.odometry.odometry_covariance
    odom_trans_sigma: float = 0.05
    odom_rot_sigma: float = 0.1
    range_sigma: float = 0.05
    bearing_sigma: float = 0.01
    line_rho_sigma: float = 0.03
    line_alpha_sigma: float = 0.01
    visual_bearing_sigma: float = 0.005
    #: heading drift (rad per metre) of a wheel-scale mismatch, a *bias* that the random
    #: walk above cannot represent: 0.2 % per wheel on a 0.4 m base is 0.007 rad/m (1
    #: sigma); the simulated park wheels drift 0.0096 rad/m (seed 0), so 0.01. The data
    #: association adds it to the relative pose uncertainty since a landmark's last sighting
    odom_heading_bias_sigma: float = 0.01
    #: online calibration of that bias by the pipeline (semslam.pipeline.HeadingBias):
    #: every ``odom_heading_bias_window`` metres the mean heading correction per metre
    #: the back-end applied to the dead reckoning, times this gain, is taken off the
    #: wheel increments (0 disables). Measured on park seed 0 (600 s): iSAM2 ATE 28 m
    #: without (the drift outran every gate), 0.21 m with
    odom_heading_bias_gain: float = 1.0
    odom_heading_bias_window: float = 20.0


@dataclass(frozen=True, slots=True)
class AssociationConfig:
    #: "auto": Mahalanobis nearest neighbour + JCBB; "known": identities from the input
    mode: Literal["auto", "known"] = "auto"
    #: chi-square gate probability
    gate_probability: float = 0.99
    #: a tentative landmark is confirmed after this many sightings
    confirm_after: int = 3
    #: tentative landmarks not confirmed within this many scans are pruned
    prune_after: int = 10
    #: density (per m^2) of point landmarks not yet mapped: a point sighting goes to a
    #: mapped landmark only when the innovation density there, N(nu; 0, S) in world
    #: coordinates, beats this (the likelihood of "a new landmark"). With metre-sized
    #: gates after drift every new tree is inside some landmark's gate; this rule makes
    #: it a new landmark unless the landmark really explains it. 0 disables the test.
    #: The park world has 0.014 point landmarks per m^2 overall, about 0.05 in its groups
    new_point_density: float = 0.02
    #: a point sighting alone inside several gates goes to the most likely landmark only
    #: when its posterior (against the others and "new") is at least this
    min_association_probability: float = 0.9
    #: a tentative point landmark that started inside the (wide) gate of a mapped one it
    #: did not explain is "contested": it may be that landmark seen from a drifted pose.
    #: It waits this many scans before it is confirmed as new, while its group is matched
    #: against the map (below)
    contested_wait: int = 50
    #: constellation matching: this many tentative points whose mutual distances and
    #: positions fit mapped landmarks under one rigid correction (uniquely) are taken as
    #: those landmarks; this re-finds the map after drift that single gates cannot
    constellation_min: int = 3
    #: ... within this distance (m) of the mapped landmark after the correction
    constellation_tolerance: float = 0.4
    #: tentatives move with the back-end's corrections of the pose, mapped landmarks'
    #: gates include the corrections' size, and a constellation pairing may put two
    #: tentatives of one object on one landmark (mapping.association): the revisits of
    #: park close (seed 0 with the spike surface settings 0.977 -> 0.128 m). Victoria Park
    #: turns it off (configs/victoria_park.toml: its first 300 s 1.08 m without, 4.5 m
    #: with; why is not known)
    follow_corrections: bool = True
    #: a wall sighting outside every mapped wall's gate but inside this many times the
    #: gate's size of one (its innovation covariance scaled by the square) starts a
    #: contested tentative: it may be that wall seen from a pose the back-end has not
    #: corrected yet. It waits like a contested point and is given to the wall when the
    #: two coincide (mapping.association). 0: walls are never contested
    line_contest_scale: float = 2.0
    #: a tentative that coincides with a mapped landmark (within their joint covariance,
    #: no rival) gives its rows to it when it is confirmed: "lines" (walls only), "all" or
    #: "off" (a contested tentative, one that waits for a map match, is given to a
    #: landmark it coincides with in every family, whatever this says). Walls: office 600 s seed 3 mapped walls twice from a belief pose carried
    #: forward between iSAM2 refreshes. Not points: on park 3600 s seed 1 it gave rows to
    #: the wrong trees and the map broke (ATE 0.089 -> 8.6 m, 43 -> 123 landmarks)
    merge_coinciding: Literal["off", "lines", "all"] = "lines"


@dataclass(frozen=True, slots=True)
class GraphConfig:
    """Options of the GTSAM back-ends (``isam2``, ``batch``)."""

    #: iSAM2 relinearises a variable whose delta exceeds this (per component)
    relinearize_threshold: float = 0.1
    #: iSAM2 checks for relinearisation every this many updates
    relinearize_skip: int = 10
    #: iSAM2 takes keyframes one at a time until its Bayes tree has
    #: ``isam2_group_from`` cliques, then in groups of ``1 + (cliques -
    #: isam2_group_from) // isam2_group_cliques`` (see ``mapping.graph.isam2``): every
    #: update costs a fixed part per clique, so groups keep the hour's cost per keyframe
    #: near the first minutes'. 1000 / 1000 (park 3600 s seed 1 75 s against 87 s CPU with
    #: 0 / 2000, ATE +0.8 %; runs under ~2000 keyframes unchanged); Victoria Park keeps
    #: 0 / 2000 (configs/victoria_park.toml)
    isam2_group_from: int = 1000
    isam2_group_cliques: int = 1000
    #: ``finish()``: relinearise everything with a Levenberg–Marquardt pass from iSAM2's
    #: estimate, then re-seed iSAM2 there (else: only forced-relinearisation iSAM2 updates)
    finish_lm: bool = True
    #: forced-relinearisation iSAM2 updates in ``finish()`` when ``finish_lm`` is off
    finish_iterations: int = 10
    #: robust kernel also on landmark sightings (outlier associations), not only on relatives
    robust_sightings: bool = False
    #: landmark marginals older than this many keyframes are recomputed in ``belief()``
    marginals_every: int = 20
    #: a visual (bearing-only) landmark is initialised once two rays differ this much (rad).
    #: (The landmark 6 m outside the loop world of tests/mapping/test_graph_backends.py that
    #: 0.1 used to drop was a dead-reckoned ray taken for a feature jump: fixed with the
    #: parallax sigmas below; docs/camera.md, "Visual landmarks in the pipeline".)
    visual_min_parallax: float = 0.035
    #: ... and this many sigmas of that parallax: the two rays' bearing sigmas and the
    #: odometry's heading variance between their keyframes (pose guesses that drift
    #: within the odometry model fake parallax; mapping.graph.common.GraphBackend._triangulate)
    visual_parallax_sigmas: float = 3.0
    #: a visual bearing factor's sigma is the tracker's times this (the gate's: times
    #: ``visual_gate_sigma_scale``). On the true poses the tracks' bearings are better than the tracker says
    #: (plaza 200 s seed 0: 1.5 mrad RMS residual per track against 5.8 mrad, lag-1
    #: correlation 0.12), yet the graph trusts them beyond what they give it: without the
    #: lidar their relative heading over 200 keyframes is 10 mrad RMS off (lidar-only
    #: 3.8), and the camera + lidar ATE fell as the factors were widened (seed 0: 0.0372 /
    #: 0.0254 / 0.0195 / 0.0182 m at 1 / 2 / 4 / 8, lidar-only 0.0237). At 4 the worst of
    #: 12 runs went from +57 % to +9 % on lidar-only, two of them lost part of their gain
    #: (docs/camera.md, "Camera + lidar against lidar-only")
    visual_sigma_scale: float = 4.0
    #: the triangulation gate's sigma is the tracker's times this; 0.35 is what the
    #: tracks' bearings scatter by on the true poses (plaza 200 s: 1.5 mrad RMS against
    #: the tracker's 5.8), and such a gate catches tracks whose rays miss their point by a
    #: few mrad. 1 (the default) gates on the tracker's sigma (docs/camera.md, "18 Dec,
    #: 07:00-08:30")
    visual_gate_sigma_scale: float = 1.0
    #: a visual landmark's rays are checked again by that gate every this many new
    #: sightings (its first and last rays and some between, ``<= 8``); a track that has
    #: drifted off its point (a feature sliding along an edge, the silhouette of a trunk)
    #: is retired: its later sightings are ignored. 0 (the default): never checked after
    #: creation. With 2 and a gate of 0.35, 200 s camera + lidar: park seed 1 +18 -> +5 %
    #: on lidar-only, plaza seed 4 +9 -> +14 % (docs/camera.md)
    visual_recheck_every: int = 0
    #: a triangulated visual landmark nearer than this to either camera position is rejected (m)
    visual_min_range: float = 0.5
    #: sigma (m) of the weak prior that keeps a bearing-only landmark determinate
    visual_prior_sigma: float = 10.0
    #: ... and only when the triangulated point is within this range of both poses (m)
    visual_max_range: float = 100.0
    #: Levenberg–Marquardt iterations (batch back-end, pose-graph files)
    lm_max_iterations: int = 100
    #: batch back-end: re-solve (warm-started) every this many new keyframes (0: never)
    batch_resolve_every: int = 50
    #: ... and at least (growth - 1) x the keyframes solved so far (geometric schedule)
    batch_resolve_growth: float = 1.5
    #: pose-graph files: "g2o" (the file's information matrices) or "isotropic"
    #: (SE-Sync's kappa = I33, tau = 2 / trace(inv(I_xy)))
    pose_graph_noise: Literal["g2o", "isotropic"] = "g2o"
    #: pose-graph files: "chordal" relaxation or the file's VERTEX_SE2 / spanning tree
    pose_graph_init: Literal["chordal", "file"] = "chordal"
    #: ``belief()`` reports the landmarks within this distance (m) of the newest pose
    #: (walls: whose line passes within it); 0: automatic, the longest range (or wall
    #: distance) sighted so far + 3 sigma of the pose position + ``belief_margin``
    belief_radius: float = 0.0
    #: margin (m) of the automatic belief radius
    belief_margin: float = 2.0
    #: maps with at most this many landmarks are reported whole (selecting costs more)
    belief_min_landmarks: int = 64
    #: wheel odometry carries heading-bias variables (rad per metre driven, rad per rad
    #: turned), one per segment of keyframes; ``run_planar`` turns it off for files that
    #: bring their own noise model. The first segment's prior is
    #: ``NoiseConfig.odom_heading_bias_sigma`` and ``odometry_turn_scale_sigma``
    odometry_bias: bool = True
    #: keyframes per bias segment (0: one bias for the whole run)
    odometry_bias_segment: int = 250
    #: random-walk sigma of the bias between consecutive segments (rad/m and rad/rad)
    odometry_bias_walk: float = 0.002
    #: prior sigma of the turn-scale bias (rad per rad turned): a 1 % wheel-base error
    #: scales every turn by 1 %
    odometry_turn_scale_sigma: float = 0.02
    #: wheel odometry carries a distance-scale variable (the distance driven is the
    #: measured one times it: a wheel-radius error, tyre pressure, slip), one per bias
    #: segment, estimated from the landmark re-sightings; independent of ``odometry_bias``
    odometry_scale: bool = False
    #: prior sigma of the first segment's scale around 1 ...
    odometry_scale_sigma: float = 0.02
    #: ... and its random walk between consecutive segments
    odometry_scale_walk: float = 0.002
    #: ``add_yaw_rate()``: prior sigma (rad/s) of the yaw-rate bias ...
    gyro_bias_sigma: float = 0.01
    #: ... and its random walk between bias segments (rad/s)
    gyro_bias_walk: float = 0.0005
    #: a spike sighting is a trunk's nearest surface: its range is lengthened by the mean
    #: radius of the landmark's cylinder sightings (``mapping.models.SurfaceRadii``) so that
    #: it measures the centre, as a cylinder sighting does (iSAM2 and batch), and the
    #: association predicts spikes on the surface to match (``Associator.for_backend``).
    #: With ``AssociationConfig.follow_corrections`` (both defaults since 17 Dec), park 600
    #: s, automatic association, seeds 0-4: iSAM2 ATE 0.18 / 0.09 / 0.16 / 0.17 / 0.22 m ->
    #: 0.13 / 0.05 / 0.12 / 0.11 / 0.17 m, recall 0.88-0.94 -> 0.94-1.00; Victoria Park's
    #: first 300 s 11.2 -> 4.5 m (1.08 m with configs/victoria_park.toml)
    spike_surface_correction: bool = True
    #: ... and by this radius (m) while the landmark has fewer than three cylinder
    #: sightings: a spike-only object is a pole too thin for the cylinder fit, and taking
    #: its radius as 0 measures it short by its radius (park 600 s seed 4: the 11 poles
    #: seen only as spikes are 0.06 m in radius, their spikes 0.047 m short of the centre;
    #: that bias shrank the map by 0.35 % and was most of its ATE)
    spike_radius_prior: float = 0.05
    #: iSAM2 divergence check (every ``relinearize_skip`` updates and at ``finish()``): an
    #: odometry-bias estimate beyond this many sigmas of its prior (with the random walk)
    #: is a run-away (park 600 s: turn-scale estimates of 24 and 9e8 against a prior sigma
    #: of 0.02); so are a non-finite value and a keyframe farther from the first than the
    #: odometry path allows. It triggers a whole-graph Levenberg–Marquardt re-solve from the
    #: last good estimate (0: no bias check)
    divergence_sigmas: float = 10.0
    #: the last good estimate is copied every this many iSAM2 updates (a copy
    #: back-substitutes everything)
    recovery_snapshot_every: int = 100
    #: a run stops with an error after this many whole-graph re-solves
    max_recoveries: int = 10
    #: Levenberg–Marquardt iterations of one re-solve: from the last good estimate a few
    #: suffice, and an unbounded one stalled the whole Victoria Park log for over 700 s
    #: of CPU at keyframe 6219; the next check re-solves again if it did not
    recovery_iterations: int = 20

    def __post_init__(self) -> None:
        for name in (
            "belief_radius",
            "belief_margin",
            "odometry_bias_walk",
            "odometry_turn_scale_sigma",
            "odometry_scale_sigma",
            "odometry_scale_walk",
            "gyro_bias_sigma",
            "gyro_bias_walk",
            "divergence_sigmas",
            "spike_radius_prior",
            "visual_parallax_sigmas",
            "visual_sigma_scale",
            "visual_gate_sigma_scale",
        ):
            value = getattr(self, name)
            if not (value >= 0.0 and value < float("inf")):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.odometry_scale and not (
            self.odometry_scale_sigma > 0.0 and self.odometry_scale_walk > 0.0
        ):
            raise ValueError("odometry_scale needs odometry_scale_sigma and _walk > 0")
        for name in ("visual_sigma_scale", "visual_gate_sigma_scale"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "belief_min_landmarks",
            "odometry_bias_segment",
            "max_recoveries",
            "visual_recheck_every",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.isam2_group_from < 0 or self.isam2_group_cliques < 1:
            raise ValueError(
                "isam2_group_from must be >= 0 and isam2_group_cliques >= 1, got "
                f"{self.isam2_group_from} and {self.isam2_group_cliques}"
            )
        if self.recovery_iterations < 1:
            raise ValueError(f"recovery_iterations must be >= 1, got {self.recovery_iterations}")
        if self.recovery_snapshot_every < 1:
            raise ValueError(
                f"recovery_snapshot_every must be >= 1, got {self.recovery_snapshot_every}"
            )


@dataclass(frozen=True, slots=True)
class EkfConfig:
    """Options of the EKF-SLAM back-end (``ekf``). The priors of its bias states are the
    graph back-ends': ``NoiseConfig.odom_heading_bias_sigma``, ``GraphConfig``'s
    ``odometry_turn_scale_sigma``, ``gyro_bias_sigma``, and their random walks
    (``odometry_bias_walk``, ``gyro_bias_walk`` per ``odometry_bias_segment`` keyframes,
    spread evenly over the keyframes of a segment). Spike sightings are lengthened to the
    trunk's centre under the graph's switches too (``GraphConfig.spike_surface_correction``,
    ``spike_radius_prior``)."""

    #: odometry heading-bias states (rad per metre driven, rad per rad turned): the
    #: odometry's turn is corrected by ``beta . (distance, turn)``, as in the graph
    odometry_bias: bool = True
    #: ``add_yaw_rate()``: the integrated yaw rate between the previous and the current
    #: keyframe is an update through the cloned previous pose, with a yaw-rate bias state
    #: (rad/s); off: yaw rates are ignored with a warning
    yaw_rate: bool = True
    #: Gauss-Newton iterations of each keyframe's batch of sightings (iterated EKF; 1 is
    #: the plain EKF): the mean is relinearised, the covariance downdated once
    iterations: int = 1
    #: a batch whose plain step moved the state so far that a sighting's model at the new
    #: mean differs from its linearisation by more than this many of its own sigmas (a
    #: loop's correction of metres through near landmarks' bearings) is iterated
    #: (Gauss-Newton, up to ``mapping.ekf.RELIN_ITERATIONS``); 0: never
    relinearise_sigma: float = 1.0
    #: ``finish()``: every keyframe pose re-estimated against the final map (odometry,
    #: yaw rates, scan matches and sightings, the map and biases fixed at their final
    #: estimates); off: the estimate is the filtered pose of each keyframe
    smooth: bool = True

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not self.relinearise_sigma >= 0.0:
            raise ValueError(f"relinearise_sigma must be >= 0, got {self.relinearise_sigma}")


@dataclass(frozen=True, slots=True)
class FastSlamConfig:
    """Options of the FastSLAM back-end (``fastslam``; the particle count is
    ``BackendConfig.particles``). Each keyframe's motion is sampled from the odometry
    conditioned on the measurements of that motion that come before the sightings."""

    #: ``add_yaw_rate()`` conditions the motion on the integrated yaw rate, with a yaw-rate
    #: bias per particle (prior ``GraphConfig.gyro_bias_sigma``, random walk
    #: ``gyro_bias_walk`` per ``odometry_bias_segment`` keyframes); off: ignored (warning)
    yaw_rate: bool = True
    #: ``add_relative()`` between the previous and the current keyframe (scan matching)
    #: conditions the motion on the match; off: ignored (warning)
    scan_matches: bool = True
    #: FastSLAM 2.0: each particle's pose is sampled from its motion Gaussian updated with
    #: the keyframe's sightings (off: FastSLAM 1.0, the sightings only weight the
    #: particles). Park 600 s seed 0: ATE 2.21 -> 0.52 m, minimum ESS 18 -> 15 of 100 with
    #: 181 instead of 307 resamples; the test loop (internal association): 0.27 -> 0.10 m
    sighting_proposal: bool = True
    #: ``finish()`` smooths the best particle's path with the sightings it associated
    #: (:mod:`mapping.smoothing`): "map" solves the poses, the landmarks and the yaw-rate
    #: biases together (a full-SLAM smoothing of the particle's data association);
    #: "poses" re-estimates the poses against the particle's final map (the EKF's
    #: smoother); "off": the particle's path and map as they are
    smooth: Literal["off", "poses", "map"] = "map"
    #: the smoother also uses the relative constraints the filter cannot (loop closures
    #: of ``PipelineConfig.loops``, Huber at ``BackendConfig.robust_threshold``)
    smooth_loop_closures: bool = True
    #: the yaw-rate bias of the "map" smoother: "constant" (one for the run) or
    #: "segments" (the graph's, one per ``odometry_bias_segment`` keyframes with the
    #: random walk ``gyro_bias_walk``). Without a loop closure the sightings cannot tell a
    #: wandering bias from a turning map: park 600 s seeds 0 / 4 (no revisit of the start
    #: associated) 1.06 / 1.02 m with segments, 0.32 / 0.30 m constant (bias within
    #: 0.00004 rad/s of the simulator's, which is constant)
    smooth_gyro_bias: Literal["constant", "segments"] = "constant"
    #: after the "map" smoothing, landmarks that are one object mapped twice are merged
    #: and the map smoothed again (:meth:`mapping.fastslam.FastSlam._merge_duplicates`):
    #: the revisit of a start the particles came back to metres off, and a trunk mapped
    #: once from its cylinder and once from its spike sightings
    merge_duplicates: bool = True
    #: two landmarks are candidates when the chi-square probability of their difference
    #: under the smoother's joint covariance is below this; a round of merges stands when
    #: the merged problem's cost rose by less than the quantile for its 2 dof per merge
    merge_probability: float = 0.999
    #: merges whose gate reaches farther than ``mapping.association.DUPLICATE_M`` (a
    #: revisit after a long exploration) stand only as a jointly compatible group of at
    #: least this many (a constellation: the same correction for all)
    merge_constellation_min: int = 3

    def __post_init__(self) -> None:
        if not 0.0 < self.merge_probability < 1.0:
            raise ValueError(f"merge_probability must be in (0, 1), got {self.merge_probability}")
        if self.merge_constellation_min < 1:
            raise ValueError(
                f"merge_constellation_min must be >= 1, got {self.merge_constellation_min}"
            )


@dataclass(frozen=True, slots=True)
class BackendConfig:
    name: Literal["isam2", "batch", "ekf", "fastslam"] = "isam2"
    robust_kernel: Literal["none", "huber", "cauchy"] = "huber"
    robust_threshold: float = 1.345
    particles: int = 100
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    fastslam: FastSlamConfig = field(default_factory=FastSlamConfig)


@dataclass(frozen=True, slots=True)
class LayersConfig:
    resolution: float = 0.1
    #: log-odds added for a hit and for a pass-through
    log_odds_hit: float = 0.85
    log_odds_miss: float = -0.4
    log_odds_min: float = -4.0
    log_odds_max: float = 4.0
    #: optional rules file (TOML); empty means the built-in default rules
    rules_file: str = ""
    classifier: Literal["rules", "onnx"] = "rules"
    #: optional ONNX model for classifier = "onnx"; empty means the shipped model
    model_file: str = ""
    #: storage tile side, cells (memory grows per touched tile)
    tile_size: int = 64
    #: ray sampling step as a fraction of the resolution
    ray_step: float = 0.7
    #: beams without a return (inf, >= range_max) clear free space up to range_max
    clear_no_return: bool = True
    #: consecutive scans per submap (each anchored to the pose of its first scan)
    scans_per_submap: int = 25
    #: a submap is re-ray-cast when a pose moved this much relative to its anchor (m, rad)
    recast_translation: float = 0.05
    recast_rotation: float = 0.01
    #: a cell with P(occupied) above this is an obstacle
    occupied_threshold: float = 0.6
    #: subtracted from the centre-to-centre obstacle distance (the surface lies inside the
    #: hit cell): a value of resolution/2 keeps clearance conservative
    obstacle_distance_margin: float = 0.05
    #: width (m) of wall landmarks rasterised into the obstacle layer
    wall_thickness: float = 0.1
    #: std (m) of the spatial Gaussian that pools image evidence of neighbouring cells
    #: before the class posterior is taken (terrain is piecewise constant; 0 disables)
    terrain_smoothing: float = 0.2
    #: tree landmarks: their canopy may reach this far (m) beyond the trunk (aerial no-fly
    #: when the tree is tall or of unknown height)
    canopy_margin: float = 3.5
    #: observed cells without image evidence take the terrain probabilities of the
    #: nearest cell with evidence within this distance (m; 0 disables)
    terrain_fill_distance: float = 4.0
    #: the terrain_evidence given to such filled cells
    terrain_fill_evidence: float = 0.1


@dataclass(frozen=True, slots=True)
class MappingConfig:
    backend: BackendConfig = field(default_factory=BackendConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    layers: LayersConfig = field(default_factory=LayersConfig)
