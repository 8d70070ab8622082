"""The aerial robot's pipeline: a downward camera, dead-reckoned odometry and an altimeter.

Per frame (a keyframe): the odometry increment; the visual-odometry motion between
frames (ORB + homography at known altitude, ``perception.camera.AerialOdometry``) and its
loop closures as robust relative constraints; tree canopies (``detect_canopies``)
tracked across frames. A canopy track is triangulated in 3D from its views (the canopy
top lies above the trunk at an unknown height ``h``: each view gives
``xy = c_k + (a_k - h) r_k`` with camera position ``c_k``, altitude ``a_k`` and the
horizontal ray ``r_k`` per metre of depth, linear in ``(x, y, h)``), and its sightings go
to the back-end as range-bearing observations of a cylinder landmark: the aerial map's
trees, which the ground robot's lidar sees as trunks. The layers come from the images'
terrain cues and the canopies as obstacles, and from the height of what the camera sees:
motion stereo of each cue frame against the two frames before it
(``perception.camera.aerial_depth``) places each terrain patch at the height it shows (a
roof's on the roof; a crown's side, not the ground, is left out) and gives the
obstacle-height layer its roofs and crowns. The airspace is decided by what the camera
saw of it: a cell's column over the aerial platform's band is clear only where the
views' rays passed through it on their way to a surface below
(``mapping.layers.evidence.airspace_seen_free``); seeing the ground at a cell says
nothing of the air above it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from mapping.backend import Backend, LandmarkEstimates
from mapping.layers.evidence import (
    AIRSPACE_MARGIN,
    airspace_seen_free,
    build_cues,
    fuse_image_cues,
    obstacle_distance,
)
from mapping.layers.occupancy import OccupancyGrid
from mapping.registry import make_backend
from perception.camera.aerial_depth import (
    GROUND_BAND_M,
    SCALE,
    HeightMap,
    View,
    half_grey,
    patch_heights,
    sweep_heights,
)
from perception.camera.aerial_vo import AerialOdometry
from perception.camera.canopies import detect_canopies
from perception.camera.terrain_cues import ground_cues
from perception.regions import load_rules
from perception.regions.platforms import AERIAL
from semslam.config import SemslamConfig
from semslam.core.classes import class_code, object_code
from semslam.core.errors import UsageError
from semslam.core.grid import GridSpec
from semslam.core.labelled_map import MapLandmarks, SemanticLayers
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.odometry import odometry_covariance
from semslam.core.progress import ProgressFn, no_progress
from semslam.core.records import CameraModel, CameraStream, Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2, between_poses
from semslam.core.types import FloatArray, IntArray
from semslam.layers_stage import classify_cues
from semslam.mapbuild import map_landmarks
from semslam.pipeline import Keyframes, PipelineResult, StageTimer

log = logging.getLogger(__name__)

#: a new canopy sighting joins a track whose predicted position is within this (m)
TRACK_GATE_M = 2.5
#: depth assumed for a canopy before it is triangulated: this far above ground (m)
NOMINAL_CANOPY_HEIGHT_M = 8.0
#: a track unseen for this many frames is finished
TRACK_TIMEOUT = 3
MIN_VIEWS = 3
MIN_BASELINE_M = 2.0
#: canopy-centre pixel noise (1 sigma) for the sightings' covariances (rim fits: ~0.5 px)
PIXEL_SIGMA = 1.0
#: a finished track within this of a mapped tree (m) and this of its height is that tree
REVISIT_GATE_M = 1.0
REVISIT_HEIGHT_M = 2.0
#: a visual-odometry step whose length differs from dead reckoning's by more than this
#: fraction is rejected (a roof plane, not the ground); steps shorter than the minimum (m)
#: are not checked
VO_SCALE_TOLERANCE = 0.05
VO_MIN_STEP_M = 0.5
#: such a roof step still measures the turn (a plane's depth scales the motion, not the
#: rotation): kept as a turn-only constraint when it agrees with dead reckoning's turn
#: within this (rad); its translation is left to dead reckoning (``ROOF_LOOSE_XY`` sigma)
ROOF_TURN_GATE = math.radians(1.0)
ROOF_LOOSE_XY = 10.0
#: the altimeter is averaged over this window around each frame (s)
ALT_WINDOW_S = 1.0
#: added to every loop closure's covariance (1 sigma, m and rad): see ``_loose``
LOOP_SIGMA_XY = 0.15
LOOP_SIGMA_THETA = math.radians(0.5)
#: a loop closure is kept only when it agrees with the current estimate of the same
#: relative pose within this (m, rad) plus ``LOOP_GATE_DRIFT`` of the distance flown
#: between its two frames (the visual odometry drifts by well under 1 %): see
#: ``loop_agrees``
LOOP_GATE_M = 0.5
LOOP_GATE_THETA = math.radians(5.0)
LOOP_GATE_DRIFT = 0.01
#: every n-th frame contributes terrain cues (neighbouring frames overlap heavily)
CUE_EVERY = 2
#: the trunk under a mapped canopy, for the ground robot (m): the aerial camera sees the
#: canopy, not the trunk; a ground robot passes under the canopy and meets only the
#: trunk (the simulator's trunks: 0.15-0.55 m). A generous nominal radius: the cells
#: within it plus the robot's radius are not ground-navigable
TRUNK_RADIUS_M = 0.5
#: the airspace over a cell is clear for the aerial platform when every height of its
#: column from the platform's ``altitude_min`` up to this (m) was seen free
#: (``airspace_seen_free``): the simulator draws a canopy as a flat disc and a building
#: as its roof, so an oblique ray passes beneath either and a column seen free at 10 m
#: can still hold a canopy at 19 m; the column must be seen free up to the tallest
#: tops (the named worlds' trees reach 19.9 m, campus roofs 25 m)
AIRSPACE_TOP_M = 20.0
#: cells within this (m) of what the image reads as a roof count as roof: the terrain
#: layer blurs a roof's edge by about a patch's footprint (``MAX_SPLAT_RADIUS`` 0.3 m
#: plus the 0.2 m pooling), and the ground seen under a tall roof's edge by oblique rays
#: reads grass there (campus seed 2, 60 s: of the cells whose column was seen clear,
#: 0.67 % falsely navigable, most within 0.3 m of a roof inside a 25 m building; 0.08 %
#: with the margin)
ROOF_MARGIN_M = 0.5
#: the surface heights the airspace is carved with are kept this much coarser than the
#: stereo's half-resolution grid (each block the highest of its pixels, unknown if any
#: is): 4 full-resolution pixels, 6 cm at 10 m depth, under the 0.2 m cells
AIRSPACE_BLOCK = 2
#: motion stereo (``perception.camera.aerial_depth``) between each cue frame and the
#: frame before it: each frame's measured points are binned on the map's cell size in the
#: robot frame, each bin keeping the ``STEREO_VIEW_QUANTILE`` of its heights (what stands
#: highest in that column, as seen from there; a crown's side gives all heights below its
#: top) when it holds ``STEREO_MIN_SAMPLES``; a cell's height is the median of its bins
#: over every view, placed with the final poses
STEREO_VIEW_QUANTILE = 0.9
#: each cue frame is matched against this many frames before it (two baselines: the
#: simulator's material tiles repeat every 4 m, and one baseline matches a repeat at a
#: wrong height; park seed 2, volume crowns, true poses, 11 frames: pixels off by more
#: than 2 m 6.8 -> 4.0 %, measured 33 -> 43 %, 0.11 -> 0.26 s CPU per frame at load 17)
STEREO_VIEWS = 2
#: what a terrain patch whose pixels the stereo could not tell (neither a height, nor
#: ground, nor not-ground) claims: 0, the ground plane (as without stereo). NaN (no cue:
#: where its content lies is not known) was tried: park seed 2, volume crowns, aerial
#: 0.853 / 11.6 % false-navigable over 50 436 observed cells -> 0.930 / 3.8 % over
#: 36 791, disc 0.845 / 13.2 % -> 0.896 / 7.8 %, but the map gives up a quarter of its
#: cells, and on campus seed 1 (40 s) 37 % of the observed cells of roofs taller than
#: 10 m came out aerial-navigable (the roofs' own patches dropped, the ground seen
#: inside a roof drawn as its top only kept): not shipped
STEREO_UNKNOWN = 0.0
STEREO_MIN_SAMPLES = 2


@dataclass
class _Track:
    id: int
    poses: list[int] = field(default_factory=list)
    rays: list[FloatArray] = field(default_factory=list)  # robot-frame (fwd, left) per metre
    altitudes: list[float] = field(default_factory=list)
    radii_px: list[float] = field(default_factory=list)
    last_seen: int = 0
    guess: FloatArray = field(default_factory=lambda: np.zeros(2))
    height: float = NOMINAL_CANOPY_HEIGHT_M


@dataclass
class CanopyTracker:
    """Tracks canopy detections across frames and triangulates finished tracks."""

    fx: float
    tracks: dict[int, _Track] = field(default_factory=dict)
    next_id: int = 0

    def add(
        self,
        k: int,
        pose: FloatArray,
        altitude: float,
        rays: FloatArray,
        radii_px: FloatArray,
        poses: list[FloatArray],
    ) -> None:
        """Join each detection to the live track it continues, or start a track.

        A detection's ground position depends on the canopy's height; each track carries
        its own height estimate (triangulated once it has two views far enough apart), so
        the detection is placed with that height before it is compared with the track.
        """
        active = [t for t in self.tracks.values() if k - t.last_seen <= TRACK_TIMEOUT]
        n = rays.shape[0]
        cost = np.full((n, len(active)), np.inf)
        for j, t in enumerate(active):
            world = _world_points(pose, rays * max(altitude - t.height, 1.0))
            cost[:, j] = np.hypot(*(world - t.guess).T)
        used_det = np.zeros(n, bool)
        used_track = np.zeros(len(active), bool)
        if active:
            # greedy unique assignment, closest pairs first
            for flat in np.argsort(cost, axis=None):
                i, j = divmod(int(flat), len(active))
                if cost[i, j] > TRACK_GATE_M:
                    break
                if used_det[i] or used_track[j]:
                    continue
                used_det[i] = used_track[j] = True
                self._extend(active[j], k, pose, altitude, rays[i], float(radii_px[i]), poses)
        for i in np.flatnonzero(~used_det).tolist():
            t = _Track(self.next_id)
            self.next_id += 1
            self.tracks[t.id] = t
            self._extend(t, k, pose, altitude, rays[i], float(radii_px[i]), poses)

    @staticmethod
    def _extend(
        t: _Track,
        k: int,
        pose: FloatArray,
        altitude: float,
        ray: FloatArray,
        radius_px: float,
        poses: list[FloatArray],
    ) -> None:
        t.poses.append(k)
        t.rays.append(ray.copy())
        t.altitudes.append(altitude)
        t.radii_px.append(radius_px)
        t.last_seen = k
        if len(t.poses) >= 2:
            sol = triangulate_canopy(t, poses, min_views=2, min_baseline=1.0)
            if sol is not None:
                t.height = float(sol[0][2])
        t.guess = _world_points(pose, ray * max(altitude - t.height, 1.0))[0]

    def expire(
        self, k: int | None, poses: list[FloatArray]
    ) -> list[tuple[_Track, FloatArray, NDArray[np.bool_]]]:
        """Finish tracks unseen since ``TRACK_TIMEOUT`` frames (all when ``k`` is None)."""
        done = [t for t in self.tracks.values() if k is None or k - t.last_seen > TRACK_TIMEOUT]
        out = []
        for t in done:
            del self.tracks[t.id]
            sol = triangulate_canopy(t, poses)
            if sol is not None:
                out.append((t, sol[0], sol[1]))
        return out


def _world_points(pose: FloatArray, robot_xy: FloatArray) -> FloatArray:
    return Pose2.from_array(pose).transform_points(robot_xy.reshape(-1, 2))


def triangulate_canopy(
    t: _Track,
    poses: list[FloatArray],
    min_views: int = MIN_VIEWS,
    min_baseline: float = MIN_BASELINE_M,
) -> tuple[FloatArray, NDArray[np.bool_]] | None:
    """``(x, y, h)`` of a canopy and the views kept, or None when the geometry is too weak.

    Each view gives two rows linear in ``(x, y, h)``; a view's xy error grows with its
    depth ``a - h`` (pixel noise times depth over the focal length), so the rows are
    weighted by ``1 / depth`` (from the previous solve) and views more than 3 sigma off
    (a wrong association, a canopy partly hidden) are dropped before the final solve.
    """
    if len(t.poses) < min_views:
        return None
    centres = np.array([poses[k][:2] for k in t.poses])
    if float(np.max(np.hypot(*(centres - centres[0]).T))) < min_baseline:
        return None
    th = np.array([poses[k][2] for k in t.poses])
    rays = np.asarray(t.rays)
    alts = np.asarray(t.altitudes)
    c, s = np.cos(th), np.sin(th)
    rw = np.stack([c * rays[:, 0] - s * rays[:, 1], s * rays[:, 0] + c * rays[:, 1]], axis=1)
    m = rw.shape[0]
    a = np.zeros((2 * m, 3))
    a[0::2, 0] = 1.0
    a[1::2, 1] = 1.0
    a[0::2, 2] = rw[:, 0]
    a[1::2, 2] = rw[:, 1]
    # x + h rw_x = c_x + a rw_x ; y + h rw_y = c_y + a rw_y
    b = np.empty(2 * m)
    b[0::2] = centres[:, 0] + alts * rw[:, 0]
    b[1::2] = centres[:, 1] + alts * rw[:, 1]
    use = np.ones(m, bool)
    w = np.ones(m)
    sol = np.zeros(3)
    for it in range(3):
        rows = np.repeat(use, 2)
        ww = np.repeat(w, 2)[rows]
        sol, *_ = np.linalg.lstsq(a[rows] * ww[:, None], b[rows] * ww, rcond=None)
        depth = np.maximum(alts - sol[2], 1.0)
        w = 1.0 / depth
        res = np.hypot(*(a @ sol - b).reshape(m, 2).T) * w  # ~ pixel error / fx
        if it < 2 and use.sum() > min_views:
            sig = max(1.4826 * float(np.median(res[use])), 1e-4)
            new = res <= 3.0 * sig
            if new.sum() >= min_views:
                use = new
    if not (0.5 <= sol[2] <= float(alts.min()) - 1.0):
        return None
    resid = (a @ sol - b).reshape(m, 2)[use]
    if float(np.sqrt(np.mean(resid**2))) > 1.0:
        return None
    return sol, use


def agrees_with_odometry(rel: RelativePoseMeasurement, odom: FloatArray, stamps: IntArray) -> bool:
    """Whether a visual-odometry step has the dead-reckoned step's length (within
    ``VO_SCALE_TOLERANCE``).

    The homography sees the dominant plane: over a roof it is the roof, whose depth is
    the altitude minus the building's height, so the step comes out too long by
    ``altitude / (altitude - height)`` (tens of percent). Dead reckoning is off by a
    percent or so; a step that disagrees by more is the roof's, not the ground's.
    """
    ia = int(np.searchsorted(stamps, rel.stamp_a))
    ib = int(np.searchsorted(stamps, rel.stamp_b))
    if not (0 <= ia < ib < len(stamps)):
        return True
    inc = between_poses(odom[ia], odom[ib])[0]
    d_odo = math.hypot(inc[0], inc[1])
    if d_odo < VO_MIN_STEP_M:
        return True
    d_vo = math.hypot(rel.a_from_b.x, rel.a_from_b.y)
    return abs(d_vo / d_odo - 1.0) <= VO_SCALE_TOLERANCE


def roof_turn(
    rel: RelativePoseMeasurement, odom: FloatArray, stamps: IntArray
) -> RelativePoseMeasurement | None:
    """A visual-odometry step rejected as a roof's (:func:`agrees_with_odometry`) as a
    turn-only constraint: its rotation, with dead reckoning's translation at a
    ``ROOF_LOOSE_XY`` sigma, or None when the turn differs from dead reckoning's by more
    than ``ROOF_TURN_GATE`` (a look-alike roof, not a plane at another depth).

    A roof's plane scales the step's translation by ``altitude / (altitude - height)``
    but not its rotation; dead reckoning's gyro drifts. Campus seed 0, 180 s, visual
    odometry chained without loop closure, its roof steps bridged by dead reckoning:
    worst drift after 20 m 1.14 % of the distance flown, 0.80 % with their turns kept
    (campus 2 0.73 -> 0.69 %; without the gate 7.6 %)."""
    ia = int(np.searchsorted(stamps, rel.stamp_a))
    ib = int(np.searchsorted(stamps, rel.stamp_b))
    if not (0 <= ia < ib < len(stamps)):
        return None
    inc = between_poses(odom[ia], odom[ib])[0]
    if abs(math.remainder(rel.a_from_b.theta - inc[2], math.tau)) > ROOF_TURN_GATE:
        return None
    cov = np.diag([ROOF_LOOSE_XY**2, ROOF_LOOSE_XY**2, float(np.asarray(rel.covariance)[2, 2])])
    step = Pose2(float(inc[0]), float(inc[1]), rel.a_from_b.theta)
    return dataclasses.replace(rel, a_from_b=step, covariance=cov)


def loop_agrees(
    loop: RelativePoseMeasurement, pose_a: FloatArray, pose_b: FloatArray, flown_m: float
) -> bool:
    """Whether a loop closure ``a_from_b`` agrees with the current estimate of the two
    poses (world_from_robot) within ``LOOP_GATE_M`` plus ``LOOP_GATE_DRIFT`` of the
    distance flown between them, and ``LOOP_GATE_THETA``.

    Look-alike roofs (one material, one texture) match two different buildings with a
    homography of 80-90 % inliers and a sub-centimetre fit, 4-20 m off (campus seed 0).
    Between the two frames the visual odometry, checked step by step against dead
    reckoning, drifts by well under a percent of the distance flown, so a loop that the
    estimate contradicts by more is a look-alike place, not a closure."""
    est = between_poses(pose_a, pose_b)[0]
    off = math.hypot(loop.a_from_b.x - est[0], loop.a_from_b.y - est[1])
    turn = abs(math.remainder(loop.a_from_b.theta - est[2], math.tau))
    return off <= LOOP_GATE_M + LOOP_GATE_DRIFT * flown_m and turn <= LOOP_GATE_THETA


@dataclass
class LoopFilter:
    """Which aerial loop closures go to the back-end (:meth:`accept`).

    Over a roof the homography fits the roof's plane, at the altitude minus the
    building's height, so a planar motion measured between two views of the same roof is
    too long by ``altitude / (altitude - height)``: the consecutive steps over it are
    rejected against dead reckoning (:func:`agrees_with_odometry`), and a loop closure
    from or to such a view is skipped too (:meth:`step_rejected` records those views).
    Campus seed 0, 180 s: 45 of its 385 loop closures were 0.3-20 m off; 43 of them had
    a roof view at one end (against 1 of the 340 right ones), a family ~1.3 m off
    (about half their length) that agreed with each other, the rest look-alike roofs
    (one material, one texture) 4-20 m off. A loop the estimate contradicts
    (:func:`loop_agrees`) is skipped as well."""

    roof_views: set[int] = field(default_factory=set)
    kept: int = 0
    over_roofs: int = 0
    contradicted: int = 0

    def step_rejected(self, step: RelativePoseMeasurement) -> None:
        """A visual-odometry step rejected as a roof's: both of its views saw the roof."""
        self.roof_views.update((int(step.stamp_a), int(step.stamp_b)))

    def accept(
        self, loop: RelativePoseMeasurement, poses: FloatArray, index_a: int, index_b: int
    ) -> bool:
        """Whether ``loop`` (``a_from_b`` between keyframes ``index_a`` < ``index_b`` of
        the current estimate ``poses``, ``(N, 3)`` world_from_robot) is kept."""
        if loop.stamp_a in self.roof_views or loop.stamp_b in self.roof_views:
            self.over_roofs += 1
            return False
        path = poses[min(index_a, index_b) : max(index_a, index_b) + 1, :2]
        flown = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
        if not loop_agrees(loop, poses[index_a], poses[index_b], flown):
            self.contradicted += 1
            return False
        self.kept += 1
        return True


def _loose(loop: RelativePoseMeasurement) -> RelativePoseMeasurement:
    """A loop closure with its covariance floored at ``LOOP_SIGMA_XY`` / ``LOOP_SIGMA_THETA``.

    A loop's planar fit between two images far apart in time sees the scene's relief
    (canopies, roofs) from two viewpoints, which no ground-plane homography models; its
    fitted covariance (a couple of cm) is then far too tight: campus seed 0 had two loop
    closures 0.35 m off at 2 cm sigma, which twisted the whole trajectory (ATE 2.76 m;
    0.06 m without any loop closure)."""
    floor = np.diag([LOOP_SIGMA_XY**2, LOOP_SIGMA_XY**2, LOOP_SIGMA_THETA**2])
    return dataclasses.replace(loop, covariance=np.asarray(loop.covariance) + floor)


def smoothed_altitude(
    stamps: IntArray, altitude: FloatArray, at: IntArray, window_s: float = ALT_WINDOW_S
) -> FloatArray:
    """The altimeter's mean over ``window_s`` around each time in ``at``.

    An altimeter's white noise (tens of cm) scales the downward camera's metric motion
    and canopy ranges frame by frame; its bias drifts far more slowly than the window.
    """
    t = np.asarray(stamps, np.float64)
    a = np.asarray(altitude, np.float64)
    ok = np.isfinite(a)
    t, a = t[ok], a[ok]
    if t.size == 0:
        raise UsageError("the altimeter stream has no finite sample")
    c = np.concatenate([[0.0], np.cumsum(a)])
    half = 0.5 * window_s * 1e9
    q = np.asarray(at, np.float64)
    lo = np.searchsorted(t, q - half, side="left")
    hi = np.searchsorted(t, q + half, side="right")
    mean = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    return np.where(hi > lo, mean, np.interp(q, t, a))


#: the altimeter's bias (``altitude_from_zooms``): its 1-sigma at the start (m) and its
#: random walk (m / sqrt(s)); the simulator's altimeter (``datasets_synthetic.aerial``)
ALTIMETER_BIAS_SIGMA_M = 0.2
ALTIMETER_BIAS_WALK = 0.045
#: altimeter samples within this of a frame (s) measure that frame's altitude (with the
#: bias interpolated between frames); samples between frames are left out: over a
#: climb onto a roof (several m/s) the altitude between two frames 0.5 s apart is not
#: their linear interpolation, and those samples biased the scale by +0.5 % (24 runs)
ALTIMETER_NEAR_S = 0.06
#: a frame's altitude is also held to the smoothed altimeter at this 1-sigma (m): it
#: only keeps a frame that neither a zoom nor a near sample ties determined
ALTITUDE_PRIOR_M = 10.0
#: a zoom further than this (in log) from the smoothed altimeter's ratio between its two
#: frames is dropped: a wrong match or a roof's plane. Right zooms lie within 0.5 % (sd),
#: at most 3.4 % (the 1 s average lags over a climb; campus seeds 0 and 1); after the
#: solve an outlier cannot be told from the residuals: the zooms' chain spreads a single
#: wrong one over all of them, each within its sigma
ZOOM_GATE = 0.05
#: fewer image zooms than this leave the smoothed altimeter as it is
MIN_ZOOMS = 10


def altitude_from_zooms(
    frame_stamps: IntArray,
    alt_stamps: IntArray,
    altitude: FloatArray,
    zooms: list[tuple[int, int, float, float]],
    smoothed: FloatArray,
) -> FloatArray:
    """The altitude of each frame from the altimeter and the images' zooms.

    The altimeter reads the altitude plus a bias that drifts as a random walk
    (``ALTIMETER_BIAS_WALK``; 0.6 m over 180 s in the simulator), and that bias over the
    altitude is the aerial map's scale error: the visual odometry's steps, the canopy
    ranges and the stereo all scale with the altitude they are given (campus and park
    seeds 0 / 1 / 2: the altimeter averages 0.63 / 0.37 / 1.92 % low, the maps came out
    0.52 / 0.24 / 1.43 % short). The images measure the altitude's ratio between two
    frames exactly, whatever the altimeter says (``zooms``: ``(i, j, log(a_j / a_i),
    sigma)`` per frame pair, :func:`perception.camera.aerial_vo.image_zoom`), i.e. its
    shape up to one factor; the altimeter gives that factor where the altitude changes
    by more than the bias does.

    A sparse linear least squares over each frame's altitude ``a_k`` and bias ``b_k``:
    each altimeter sample within ``ALTIMETER_NEAR_S`` of a frame reads ``a + b``
    (interpolated between the frames around it) at its white noise (estimated from the
    samples' second differences), each zoom ``a_j - exp(z) a_i = 0``, the bias a random
    walk from ``0 +- ALTIMETER_BIAS_SIGMA_M``; zooms more than ``ZOOM_GATE`` from the
    smoothed altimeter's ratio are dropped first. Returns ``smoothed`` unchanged with fewer than
    ``MIN_ZOOMS`` zooms or a result that is not a positive altitude everywhere.

    Not used by :class:`AerialPipeline` (``bench/bench_aerial_merge.py --altitude``
    measures it): the bias's random walk follows the 15 s altitude profile closely
    enough that the factor is determined only to 0.28-0.50 % (1 sigma, the Cramer-Rao
    bound of this model on the simulator's altimeter, campus and park seeds 0-5). Over
    24 simulated flights (park, campus seeds 0-11) the altitude's scale error is
    1.20 % RMS with the altimeter and 0.46 % with the zooms, better on 19; but on a given
    flight it can come out worse, and the aerial maps built on it (18 Dec, docs/bundle.md)
    gave park seeds 0-2 worse merges (3.4 / 1.0 / 1.4 cm -> 6.1 cm / refused / 4.2 cm).
    """
    import scipy.sparse as sps
    from scipy.sparse.linalg import spsolve

    n = int(np.asarray(frame_stamps).shape[0])
    if len(zooms) < MIN_ZOOMS or n < 2:
        return smoothed
    t = np.asarray(frame_stamps, np.float64) / 1e9
    ta = np.asarray(alt_stamps, np.float64) / 1e9
    y = np.asarray(altitude, np.float64)
    fin = np.isfinite(y)
    ta, y = ta[fin], y[fin]
    if y.size >= 5:
        d2 = y[1:-1] - 0.5 * (y[:-2] + y[2:])
        sigma_n = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(1.5)
    else:
        sigma_n = 0.3
    sigma_n = max(sigma_n, 0.01)
    j = np.clip(np.searchsorted(t, ta, side="right") - 1, 0, n - 2)
    w = np.clip((ta - t[j]) / np.maximum(t[j + 1] - t[j], 1e-9), 0.0, 1.0)
    near = np.minimum(np.abs(ta - t[j]), np.abs(ta - t[j + 1])) <= ALTIMETER_NEAR_S
    j, w, yn = j[near], w[near], y[near]
    m = yn.size
    # rows: samples (4 entries), the frames' priors, bias walk, bias start, zooms
    r_s = np.repeat(np.arange(m), 4)
    c_s = np.stack([j, j + 1, n + j, n + j + 1], axis=1).ravel()
    v_s = (np.stack([1 - w, w, 1 - w, w], axis=1) / sigma_n).ravel()
    rhs_s = yn / sigma_n
    base = m
    r_p, c_p = base + np.arange(n), np.arange(n)
    v_p = np.full(n, 1.0 / ALTITUDE_PRIOR_M)
    rhs_p = np.asarray(smoothed, np.float64) / ALTITUDE_PRIOR_M
    base += n
    walk = ALTIMETER_BIAS_WALK * np.sqrt(np.maximum(np.diff(t), 1e-3))
    r_w = np.repeat(base + np.arange(n - 1), 2)
    c_w = np.stack([n + np.arange(1, n), n + np.arange(n - 1)], axis=1).ravel()
    v_w = np.stack([1 / walk, -1 / walk], axis=1).ravel()
    base += n - 1
    r_b, c_b, v_b = np.array([base]), np.array([n]), np.array([1 / ALTIMETER_BIAS_SIGMA_M])
    base += 1
    z = np.array(zooms, np.float64).reshape(-1, 4)
    sm = np.maximum(np.asarray(smoothed, np.float64), 1.0)
    zi, zj = z[:, 0].astype(np.int64), z[:, 1].astype(np.int64)
    z = z[np.abs(z[:, 2] - np.log(sm[zj] / sm[zi])) <= ZOOM_GATE]
    if z.shape[0] < MIN_ZOOMS:
        return smoothed
    zi, zj = z[:, 0].astype(np.int64), z[:, 1].astype(np.int64)
    sig = z[:, 3] * sm[zj]
    k = z.shape[0]
    zm = sps.csr_matrix(
        (
            np.stack([1 / sig, -np.exp(z[:, 2]) / sig], axis=1).ravel(),
            (np.repeat(np.arange(k), 2), np.stack([zj, zi], axis=1).ravel()),
        ),
        shape=(k, 2 * n),
    )
    fixed = sps.csr_matrix(
        (
            np.concatenate([v_s, v_p, v_w, v_b]),
            (np.concatenate([r_s, r_p, r_w, r_b]), np.concatenate([c_s, c_p, c_w, c_b])),
        ),
        shape=(base, 2 * n),
    )
    a_mat = sps.vstack([fixed, zm]).tocsc()
    rhs = np.concatenate([rhs_s, rhs_p, np.zeros(n - 1), [0.0], np.zeros(k)])
    x = spsolve((a_mat.T @ a_mat).tocsc(), a_mat.T @ rhs)
    alt = np.asarray(x[:n], np.float64)
    if not (np.all(np.isfinite(alt)) and np.all(alt > 0)):
        log.warning("aerial altitude from the image zooms failed; the altimeter is used as is")
        return smoothed
    return alt


def image_zooms(
    stream: CameraStream,
    altitude: FloatArray,
    odom: FloatArray | None,
    config: SemslamConfig,
) -> list[tuple[int, int, float, float]]:
    """The zoom ``(i, j, log(a_j / a_i), sigma)`` between each pair of consecutive usable
    frames of the downward stream (:class:`AerialOdometry` without loop closure, at the
    smoothed ``altitude``), leaving out the steps the pipeline rejects as a roof's
    (:func:`agrees_with_odometry`: a roof's plane zooms by ``(a_j - h) / (a_i - h)``)."""
    stamps = stream.stamps
    index = {int(st): k for k, st in enumerate(stamps.tolist())}
    vo = AerialOdometry(stream.model, config.camera, loop_closure=False, warn=False)
    out: list[tuple[int, int, float, float]] = []
    for k in range(len(stream)):
        rel = vo.process(stream.frame(k), float(altitude[k]))
        mot = vo.last_motion
        if rel is None or mot is None or not math.isfinite(mot.log_zoom):
            continue
        if odom is not None and not agrees_with_odometry(rel, odom, stamps):
            continue
        i = index.get(int(rel.stamp_a))
        if i is not None:
            out.append((i, k, mot.log_zoom, mot.log_zoom_sigma))
    return out


def _rays(stream: CameraStream, centres: FloatArray) -> FloatArray:
    """Robot-frame horizontal offset per metre of depth of pixel centres (down camera)."""
    m = stream.model
    k_inv = np.linalg.inv(m.K)
    pix = np.column_stack([centres, np.ones(centres.shape[0])])
    cam = pix @ k_inv.T  # z = 1 in the camera frame: per metre of depth along the axis
    robot = cam @ m.robot_from_camera[:3, :3].T
    down = -robot[:, 2:3]
    return robot[:, :2] / np.where(np.abs(down) < 1e-9, 1e-9, down)


class AerialPipeline:
    def __init__(self, config: SemslamConfig, progress: ProgressFn | None = None) -> None:
        self.config = config
        self.progress = progress or no_progress
        self._stereo_cells = 0
        self._airspace_cells = 0
        self._radii: dict[int, float] = {}
        self._heights: dict[int, float] = {}
        self._passes: dict[int, int] = {}
        self._fx = 1.0
        #: per cue frame with motion stereo: (frame index, robot-frame offsets of the
        #: measured surface points, their heights above the ground)
        self._stereo: list[tuple[int, NDArray[np.float32], NDArray[np.float32]]] = []
        #: the half-resolution grey images of the last ``STEREO_VIEWS`` frames
        self._greys: dict[int, np.ndarray] = {}
        self._stereo_rays: FloatArray = np.zeros((0, 2))
        #: per cue frame with motion stereo: (frame index, altitude, the height of what
        #: each block of ``AIRSPACE_BLOCK`` stereo pixels shows, float16, NaN unknown)
        self._surfaces: list[tuple[int, float, NDArray[np.float16]]] = []

    def run(self, run: Run) -> tuple[PipelineResult, SemanticLayers]:
        cfg = self.config
        timer = StageTimer()
        if not run.cameras:
            raise UsageError("the aerial pipeline needs a downward camera stream")
        stream = run.cameras.get("down") or next(iter(run.cameras.values()))
        if run.altimeter is None or len(run.altimeter) < 2:
            raise UsageError("the aerial pipeline needs the altimeter stream")
        self._fx = stream.model.fx
        stamps = stream.stamps
        alt = smoothed_altitude(run.altimeter.stamps, run.altimeter.altitude, stamps)
        odom = run.odometry.interpolate(stamps) if run.odometry is not None else None
        backend: Backend = make_backend(cfg.backend)
        vo = AerialOdometry(stream.model, cfg.camera)
        tracker = CanopyTracker(stream.model.fx)
        self._surfaces = []
        index_of: dict[int, int] = {}
        poses: list[FloatArray] = []
        cue_sets: list[Any] = []
        sightings = 0
        vo_rejected = vo_turns = 0
        loop_filter = LoopFilter()
        n = len(stream)
        noise = cfg.backend.noise
        for k in range(n):
            frame = stream.frame(k)
            with timer.stage("odometry"):
                meas = None
                if k > 0 and odom is not None:
                    inc = between_poses(odom[k - 1], odom[k])[0]
                    cov = odometry_covariance(inc, noise.odom_trans_sigma, noise.odom_rot_sigma)
                    meas = RelativePoseMeasurement(
                        int(stamps[k - 1]), int(stamps[k]), Pose2.from_array(inc), cov
                    )
                elif k > 0:
                    meas = RelativePoseMeasurement(
                        int(stamps[k - 1]),
                        int(stamps[k]),
                        Pose2.identity(),
                        np.diag([25.0, 25.0, 1.0]),
                    )
            with timer.stage("backend"):
                idx = backend.add_pose(int(stamps[k]), meas)
                index_of[int(stamps[k])] = idx
            with timer.stage("camera"):
                rel = vo.process(frame, float(alt[k]))
                if rel is not None and rel.stamp_a in index_of:
                    if odom is not None and not agrees_with_odometry(rel, odom, stamps):
                        vo_rejected += 1
                        loop_filter.step_rejected(rel)
                        turn = roof_turn(rel, odom, stamps)
                        if turn is not None:
                            backend.add_relative(index_of[rel.stamp_a], idx, turn, robust=True)
                            vo_turns += 1
                    else:
                        backend.add_relative(index_of[rel.stamp_a], idx, rel, robust=True)
                loops = vo.take_loop_closures()
                canopies = detect_canopies(frame.image)
            with timer.stage("backend"):
                backend.update()
                pose = backend.belief().pose
                if loops:
                    # checked against the estimate with this frame's odometry folded in;
                    # the next update folds the kept ones in
                    current = backend.poses()
                    for lp in loops:
                        ia, ib = index_of.get(lp.stamp_a), index_of.get(lp.stamp_b)
                        if (
                            ia is not None
                            and ib is not None
                            and loop_filter.accept(lp, current, ia, ib)
                        ):
                            backend.add_relative(ia, ib, _loose(lp), robust=True)
            poses.append(np.asarray(pose, np.float64).copy())
            with timer.stage("canopies"):
                if len(canopies):
                    rays = _rays(stream, canopies.centres)
                    tracker.add(k, pose, float(alt[k]), rays, canopies.radii, poses)
                sightings += self._add_finished(backend, tracker.expire(k, poses))
            if k % CUE_EVERY == 0:
                with timer.stage("layers"):
                    lift = self._motion_heights(k, frame, stream, poses, alt)
                    cues = ground_cues(
                        frame,
                        stream.model,
                        Pose2.from_array(pose),
                        float(alt[k]),
                        cfg.camera,
                        math.inf,
                        patch_height_m=lift,
                    )
                    if len(cues):
                        cue_sets.append(cues.to_image_cues())
            else:
                with timer.stage("layers"):
                    self._keep_grey(k, frame, stream)
            self.progress(k + 1, n)
        with timer.stage("backend"):
            sightings += self._add_finished(backend, tracker.expire(None, poses))
            backend.finish()
            estimate = backend.estimate()
        radii = self._radii
        kfs = Keyframes(np.arange(n), stamps, odom if odom is not None else np.full((n, 3), np.nan))
        with timer.stage("layers"):
            layers = self._layers(estimate.poses, alt, stream, cue_sets, estimate, radii)
        stats: dict[str, Any] = {
            "keyframes": n,
            "camera_frames": n,
            "odometry_source": "odometry" if odom is not None else "visual",
            "backend": cfg.backend.name,
            "canopy_sightings": sightings,
            "vo_rejected": vo_rejected,
            "vo_roof_turns": vo_turns,
            "aerial_loops": loop_filter.kept,
            "loops_over_roofs": loop_filter.over_roofs,
            "loops_contradicted": loop_filter.contradicted,
            "stereo_frames": len(self._stereo),
            "stereo_cells": self._stereo_cells,
            "airspace_clear_cells": self._airspace_cells,
            "sensors": ["camera", "altimeter", *(["odometry"] if odom is not None else [])],
            **estimate.stats,
        }
        result = PipelineResult(
            estimate,
            Trajectory(estimate.stamps, estimate.poses),
            kfs,
            {},
            radii,
            dict(timer.seconds),
            stats,
        )
        return result, layers

    def _keep_grey(self, k: int, frame: Any, stream: CameraStream) -> np.ndarray | None:
        """Keep frame ``k``'s half-resolution grey image (None: a frame of the wrong size)
        for the stereo of the next frames; forget those too old for it."""
        for old in [j for j in self._greys if j < k - STEREO_VIEWS + 1]:
            del self._greys[old]
        img = np.asarray(frame.image)
        m = stream.model
        if img.shape[:2] != (m.height, m.width):
            return None
        self._greys[k] = half_grey(img)
        return self._greys[k]

    def _motion_heights(
        self,
        k: int,
        frame: Any,
        stream: CameraStream,
        poses: list[FloatArray],
        alt: FloatArray,
    ) -> FloatArray | None:
        """Motion stereo of frame ``k`` against the ``STEREO_VIEWS`` frames before it
        (kept by :meth:`_keep_grey`), on the current estimate of their relative poses:
        the measured surface points go to the obstacle-height layer (``self._stereo``),
        and the patches' heights (for ``ground_cues``; None when nothing was measured)."""
        earlier = {j: g for j, g in self._greys.items() if k - STEREO_VIEWS <= j < k}
        grey = self._keep_grey(k, frame, stream)
        if grey is None or len(earlier) < STEREO_VIEWS:
            return None
        here = Pose2.from_array(poses[k])
        views = [
            View(g, here.between(Pose2.from_array(poses[j])), float(alt[j]))
            for j, g in sorted(earlier.items())
        ]
        try:
            hm = sweep_heights(grey, stream.model, float(alt[k]), views)
        except UsageError:
            return None
        self._keep_samples(k, hm, stream, float(alt[k]))
        self._surfaces.append((k, float(alt[k]), _blocks(hm.surface(), AIRSPACE_BLOCK)))
        return patch_heights(hm, int(self.config.camera.cues.patch_px), unknown=STEREO_UNKNOWN)

    def _keep_samples(self, k: int, hm: HeightMap, stream: CameraStream, altitude: float) -> None:
        h = hm.surface().ravel()
        if self._stereo_rays.shape[0] != h.size:
            self._stereo_rays = _rays(stream, hm.pixels())
        ok = np.isfinite(h)
        if not ok.any():
            return
        offsets = self._stereo_rays[ok] * (altitude - h[ok])[:, None]
        res = self._cell_m()
        bins = np.floor(offsets / res).astype(np.int64)
        lo = bins.min(axis=0)
        span = int(bins[:, 1].max() - lo[1]) + 1
        key = (bins[:, 0] - lo[0]) * span + (bins[:, 1] - lo[1])
        keys, top, _ = _group_quantile(key, h[ok], STEREO_VIEW_QUANTILE, STEREO_MIN_SAMPLES)
        centres = (np.column_stack([keys // span, keys % span]) + lo + 0.5) * res
        self._stereo.append((k, centres.astype(np.float32), top.astype(np.float32)))

    def _cell_m(self) -> float:
        """The aerial map's cell size (m)."""
        return max(self.config.layers.resolution, 0.2)

    def _add_finished(
        self, backend: Backend, finished: list[tuple[_Track, FloatArray, NDArray[np.bool_]]]
    ) -> int:
        added = 0
        known = backend.belief().landmarks if finished else None
        taken: set[int] = set()
        for t, (x, y, h), use in finished:
            lm_id = self._revisit(known, x, y, h, taken)
            taken.add(lm_id if lm_id is not None else t.id)
            if lm_id is None:
                lm_id = t.id
            rows_r, rows_b, covs = [], [], []
            views = np.flatnonzero(use)
            for v in views.tolist():
                ray, a = t.rays[v], t.altitudes[v]
                depth = a - h
                off = ray * depth
                r = float(np.hypot(off[0], off[1]))
                b = math.atan2(off[1], off[0])
                # pixel noise scaled to metres at that depth, plus the height uncertainty
                sig = max(PIXEL_SIGMA * depth / self._fx, 0.01)
                sig_r = math.hypot(sig, 0.05 * r)
                covs.append(np.diag([sig_r**2, (sig / max(r, 1.0)) ** 2 + 1e-6]))
                rows_r.append(r)
                rows_b.append(b)
            m = len(rows_r)
            obs = PointObservations(
                np.full(m, int(LandmarkKind.CYLINDER), np.int8),
                np.array(rows_r),
                np.array(rows_b),
                np.zeros(m),
                np.array(covs),
            )
            for j, v in enumerate(views.tolist()):
                backend.add_point_sightings(
                    t.poses[v], np.array([lm_id]), obs.take(slice(j, j + 1))
                )
            # the canopy's radius (not the trunk's): what the aerial robot sees of the tree
            depths = np.asarray(t.altitudes)[use] - h
            radius = float(np.median(np.asarray(t.radii_px)[use] * depths)) / self._fx
            n_prev = self._passes.get(lm_id, 0)
            # a revisited tree: running means over the passes
            self._radii[lm_id] = (self._radii.get(lm_id, 0.0) * n_prev + radius) / (n_prev + 1)
            self._heights[lm_id] = (self._heights.get(lm_id, 0.0) * n_prev + h) / (n_prev + 1)
            self._passes[lm_id] = n_prev + 1
            added += m
        return added

    def _revisit(
        self, known: LandmarkEstimates | None, x: float, y: float, h: float, taken: set[int]
    ) -> int | None:
        """The tree an earlier pass mapped at this place (and height), if any.

        A survey flies over each tree on several lines; each pass gives a new canopy track.
        Joining the track to the tree already mapped there closes the loop between the
        passes (instead of mapping the tree again, slightly shifted, on every pass).
        """
        if known is None or len(known) == 0:
            return None
        pt = known.kind == LandmarkKind.CYLINDER
        if not pt.any():
            return None
        ids = known.ids[pt]
        d = np.hypot(known.state[pt, 0] - x, known.state[pt, 1] - y)
        order = np.argsort(d)
        if d[order[0]] > REVISIT_GATE_M:
            return None
        # ambiguous: two mapped trees both near enough
        if order.size > 1 and d[order[1]] <= 2.0 * REVISIT_GATE_M:
            return None
        i = int(ids[order[0]])
        if i in taken or abs(self._heights.get(i, h) - h) > REVISIT_HEIGHT_M:
            return None
        return i

    def _layers(
        self,
        poses: FloatArray,
        alt: FloatArray,
        stream: CameraStream,
        cue_sets: list[Any],
        estimate: Any,
        radii: dict[int, float],
    ) -> SemanticLayers:
        cfg = self.config
        m = stream.model
        # the ground footprint of every frame bounds the map
        half = np.max(alt) * max(m.width / m.fx, m.height / m.fy) / 2 + 2.0
        lo = poses[:, :2].min(axis=0) - half
        hi = poses[:, :2].max(axis=0) + half
        grid = GridSpec.covering(
            float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), max(cfg.layers.resolution, 0.2)
        )
        occupancy = OccupancyGrid(
            grid, np.zeros(grid.shape, np.float32), np.zeros(grid.shape, bool)
        )
        landmarks = map_landmarks(estimate, {}, radii, None)
        heights = np.array([self._heights.get(int(i), np.nan) for i in landmarks.ids])
        prob, evidence = fuse_image_cues(grid, cue_sets)
        roof = (evidence > 0) & (np.argmax(prob, axis=0) == class_code("building"))
        # a roof's edge in the terrain layer is blurred by the patches' footprints
        roof = ndimage.distance_transform_edt(~roof) * grid.resolution <= ROOF_MARGIN_M
        height = self._obstacle_heights(grid, poses, m, roof, landmarks, heights)
        # the ground robot meets a tree at its trunk, not under its whole canopy: the
        # landmarks the ground rules see are trunks of a nominal radius (the map keeps
        # the canopy radius; the canopy's height is in ``height`` above)
        tree = (landmarks.kind == LandmarkKind.CYLINDER) & (landmarks.cls == object_code("tree"))
        landmarks = dataclasses.replace(
            landmarks,
            radius=np.where(tree, np.minimum(landmarks.radius, TRUNK_RADIUS_M), landmarks.radius),
        )
        cues = build_cues(
            occupancy,
            cfg.layers,
            image_cues=cue_sets,
            landmarks=landmarks,
            landmark_heights=heights if len(landmarks) else None,
            obstacle_height=height,
        )
        return classify_cues(cues, cfg)

    def _obstacle_heights(
        self,
        grid: GridSpec,
        poses: FloatArray,
        model: CameraModel,
        roof: NDArray[np.bool_],
        landmarks: MapLandmarks,
        heights: FloatArray,
    ) -> NDArray[np.float32]:
        """The height of what stands on each cell, as far as the aerial platform's band
        is concerned, from what the aerial run saw.

        - 0 where the column over the cell was seen free at every height of the band
          (``altitude_min`` of the rules' aerial platform up to ``AIRSPACE_TOP_M``): the
          cue frames' rays, each ending on the surface the motion stereo measured in its
          pixel, passed through it (:func:`airspace_seen_free`); a pixel whose surface
          the stereo could not tell sees nothing free;
          except on a roof (``roof``: the image says ``building``), whose height a
          downward camera does not see unless the stereo measured it: the simulator
          draws a building as its roof, so oblique rays pass under a tall roof to the
          ground inside its footprint and see its column free (campus seed 2: 3.8 % of
          the cells so decided falsely navigable, 0.5 % without the roofs);
        - NaN (unknown) elsewhere, however well the camera saw the ground there: the
          ground at a cell says nothing of the column above it (a crown 10-18 m beside
          the flight lies out of frame at its height while the ground under it is in
          frame), and the aerial rules keep out of an unknown height;
        - then raised (:func:`_raise`) to a mapped tree's triangulated height over its
          canopy disc and to the motion stereo's height (:meth:`_stereo_heights`) where
          that measured something above the ground: roofs and crowns, tops and sides.
          Never lowered: a surface measured under a canopy drawn as a flat disc does not
          clear the air above it, and a surface below the band (a canopy triangulated at
          8 m) does not clear a column the views did not see (a taller crown may
          overhang it: park seed 2, 785 falsely navigable cells when it did).
        """
        floor = _band_floor(self.config)
        tops = np.arange(floor, max(AIRSPACE_TOP_M, floor) + 1e-6, AIRSPACE_MARGIN)
        height = np.full(grid.shape, np.nan, np.float32)
        views = [(k, a, surf) for k, a, surf in self._surfaces if k < poses.shape[0]]
        clear: NDArray[np.bool_] = np.zeros(grid.shape, bool)
        if views:
            free = airspace_seen_free(
                grid,
                model,
                poses[[k for k, _, _ in views]],
                np.array([a for _, a, _ in views]),
                [surf for _, _, surf in views],
                tops,
                SCALE * AIRSPACE_BLOCK,
            )
            clear = np.asarray((free > 0).all(axis=0))
        self._airspace_cells = int(clear.sum())
        height[clear & ~roof] = 0.0
        trees = np.full(grid.shape, np.nan, np.float32)
        for i in range(len(landmarks)):
            if np.isfinite(heights[i]):
                circle = [[*landmarks.xy[i], landmarks.radius[i]]]
                _, inside = obstacle_distance(grid, circle, reach=0.5)
                trees[inside] = np.fmax(trees[inside], heights[i])
        _raise(height, trees, clear, floor)
        measured = self._stereo_heights(grid, poses)
        with np.errstate(invalid="ignore"):
            _raise(height, np.where(measured > GROUND_BAND_M, measured, np.nan), clear, floor)
        self._stereo_cells = int(np.isfinite(measured).sum())
        return height

    def _stereo_heights(self, grid: GridSpec, poses: FloatArray) -> NDArray[np.float32]:
        """Each cell's median over the views of the motion-stereo heights measured in it
        (:meth:`_keep_samples`; NaN: none), the views placed with the final poses."""
        out = np.full(grid.shape, np.nan, np.float32)
        flats, hs = [], []
        for k, centres, h in self._stereo:
            if k >= poses.shape[0]:
                continue
            cells = grid.world_to_cell(_world_points(poses[k], centres.astype(np.float64)))
            ok = grid.contains(cells)
            flats.append(cells[ok, 0] * grid.cols + cells[ok, 1])
            hs.append(h[ok])
        if flats:
            keys, med, _ = _group_quantile(np.concatenate(flats), np.concatenate(hs), 0.5, 1)
            out.reshape(-1)[keys] = med
        return out


def _group_quantile(
    keys: IntArray, values: FloatArray, q: float, min_count: int
) -> tuple[IntArray, FloatArray, IntArray]:
    """The ``q`` quantile (lower) of ``values`` per distinct key with at least
    ``min_count`` values: ``(keys, quantiles, counts)``."""
    order = np.lexsort((values, keys))
    k, v = keys[order], values[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    count = np.diff(np.r_[start, k.size])
    keep = count >= min_count
    pick = start + np.floor(q * (count - 1)).astype(np.int64)
    return k[start[keep]], v[pick[keep]], count[keep]


def _blocks(surface: FloatArray, block: int) -> NDArray[np.float16]:
    """``surface`` on a grid ``block`` times coarser: each block's highest value, NaN
    when any of its pixels is NaN (a ray through it sees free only what all of them do)."""
    rows, cols = surface.shape[0] // block, surface.shape[1] // block
    s = np.asarray(surface, np.float32)[: rows * block, : cols * block]
    out = s.reshape(rows, block, cols, block).max(axis=(1, 3))
    return out.astype(np.float16)


def _band_floor(config: SemslamConfig) -> float:
    """The lowest height (m) the aerial platform of the configured rules flies at."""
    rules = load_rules(config.layers.rules_file or None)
    aerial = [p for p in rules.platforms.values() if p.kind == "aerial"]
    return min((p.altitude_min for p in aerial), default=AERIAL.altitude_min)


def _raise(
    height: NDArray[np.float32],
    values: NDArray[np.float32],
    clear: NDArray[np.bool_],
    floor: float,
) -> None:
    """Raise ``height`` (in place) to ``values`` where those are known: on cells whose
    column was seen ``clear`` (a roof's measured height is its height), or where the
    value stands above the band's ``floor`` (m; a tall obstacle is one whatever else is
    unknown). A value below the floor on a cell whose column was not seen leaves it
    unknown: something low stands there, what is above it was not seen."""
    with np.errstate(invalid="ignore"):
        up = np.isfinite(values) & (clear | (values > floor))
    height[up] = np.fmax(height[up], values[up])
