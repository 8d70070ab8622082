"""A small synthetic landmark world for the filter and association tests.

A differential-drive ground robot drives a rounded-rectangle loop (about 97 m per lap)
among point landmarks (cylinders and spikes) and four walls, with a 360-degree sensor of
``sensing_range`` metres, noisy wheel odometry, range/bearing and Hesse-line noise,
missed detections and spurious point detections. Ground-truth identities: point
landmark ``k`` has id ``k``; wall ``w`` has id ``n_points + w``; spurious rows have -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semslam.core.motion import diff_drive_increment, diff_drive_jacobians, diff_drive_step
from semslam.core.observations import (
    LandmarkKind,
    LineObservations,
    PointObservations,
    RelativePoseMeasurement,
    ScanObservations,
)
from semslam.core.se2 import Pose2, between_poses, wrap, wrap_angle
from semslam.core.types import FloatArray, IntArray

WHEEL_BASE = 0.5
STEP_NS = 250_000_000


@dataclass(frozen=True, slots=True)
class LandmarkWorld:
    wheel_base: float
    stamps: IntArray
    #: ``(K + 1, 3)`` true keyframe poses
    true_poses: FloatArray
    #: ``(K, 2)`` measured wheel travel (left, right) between keyframes and its std
    wheels: FloatArray
    wheel_sigma: FloatArray
    #: odometry ``previous_from_this`` per keyframe after the first (from ``wheels``)
    odometry: tuple[RelativePoseMeasurement, ...]
    #: ``(K + 1, 3)`` dead-reckoned poses
    odometry_poses: FloatArray
    points: FloatArray
    point_kinds: IntArray
    #: ``(W, 2)`` world Hesse lines and ``(W, 2, 2)`` segment endpoints
    walls: FloatArray
    wall_segments: FloatArray
    scans: tuple[ScanObservations, ...]
    point_truth: tuple[IntArray, ...]
    line_truth: tuple[IntArray, ...]
    range_sigma: float
    bearing_sigma: float

    @property
    def n_poses(self) -> int:
        return int(self.true_poses.shape[0])

    def truth_landmark(self, truth_id: int) -> FloatArray:
        n = self.points.shape[0]
        return self.points[truth_id] if truth_id < n else self.walls[truth_id - n]


def _loop_controls(length: float, width: float, radius: float, step: float) -> FloatArray:
    """Nominal wheel travels (left, right) of a counter-clockwise rounded rectangle."""
    controls: list[tuple[float, float]] = []
    for side in (length, width, length, width):
        straight = side - 2 * radius
        n = round(straight / step)
        controls += [(straight / n, straight / n)] * n
        arc = 0.5 * math.pi * radius
        n_arc = max(1, round(arc / step))
        s = arc / n_arc
        dalpha = 0.5 * math.pi / n_arc
        controls += [(s - dalpha * WHEEL_BASE / 2, s + dalpha * WHEEL_BASE / 2)] * n_arc
    return np.asarray(controls)


def _sample_points(
    rng: np.random.Generator, path: FloatArray, n: int, min_sep: float, band: tuple[float, float]
) -> FloatArray:
    out: list[FloatArray] = []
    tries = 0
    while len(out) < n and tries < 100_000:
        tries += 1
        base = path[rng.integers(path.shape[0])]
        side = rng.choice([-1.0, 1.0])
        off = rng.uniform(*band)
        normal = np.array([-math.sin(base[2]), math.cos(base[2])])
        p = base[:2] + side * off * normal + rng.uniform(-0.5, 0.5, 2)
        if np.min(np.linalg.norm(path[:, :2] - p, axis=1)) < band[0]:
            continue
        if out and np.min(np.linalg.norm(np.asarray(out) - p, axis=1)) < min_sep:
            continue
        out.append(p)
    return np.asarray(out)


def _clip_segment_to_disc(
    a: FloatArray, b: FloatArray, centre: FloatArray, r: float
) -> tuple[FloatArray, FloatArray] | None:
    d = b - a
    f = a - centre
    aa, bb, cc = d @ d, 2 * f @ d, f @ f - r * r
    disc = bb * bb - 4 * aa * cc
    if disc <= 0:
        return None
    sq = math.sqrt(disc)
    t0, t1 = max(0.0, (-bb - sq) / (2 * aa)), min(1.0, (-bb + sq) / (2 * aa))
    if t1 <= t0:
        return None
    return a + t0 * d, a + t1 * d


def make_world(
    seed: int,
    *,
    laps: float = 1.0,
    n_points: int = 45,
    sensing_range: float = 6.0,
    wheel_sigma_per_m: float = 0.01,
    range_sigma: float = 0.05,
    bearing_sigma: float = 0.01,
    line_rho_sigma: float = 0.03,
    line_alpha_sigma: float = 0.01,
    detection_probability: float = 0.95,
    spurious_rate: float = 0.3,
    min_separation: float = 2.0,
    walls: bool = True,
    step: float = 0.25,
) -> LandmarkWorld:
    rng = np.random.default_rng(seed)
    lap = _loop_controls(32.0, 18.0, 2.0, step)
    n_steps = round(laps * lap.shape[0])
    controls = np.concatenate([lap] * (math.ceil(laps) + 1))[:n_steps]
    start = np.zeros(3)
    poses = np.empty((n_steps + 1, 3))
    poses[0] = start
    for k in range(n_steps):
        poses[k + 1] = diff_drive_step(poses[k], controls[k, 0], controls[k, 1], WHEEL_BASE)
    sigma = wheel_sigma_per_m * np.abs(controls) + 1e-4
    wheels = controls + sigma * rng.standard_normal(controls.shape)
    odometry_poses = np.empty_like(poses)
    odometry_poses[0] = start
    stamps = np.arange(n_steps + 1, dtype=np.int64) * STEP_NS
    odometry: list[RelativePoseMeasurement] = []
    for k in range(n_steps):
        l, r = float(wheels[k, 0]), float(wheels[k, 1])
        odometry_poses[k + 1] = diff_drive_step(odometry_poses[k], l, r, WHEEL_BASE)
        inc = diff_drive_increment(l, r, WHEEL_BASE)
        _, g = diff_drive_jacobians(np.zeros(3), l, r, WHEEL_BASE)
        cov = g @ np.diag(sigma[k] ** 2) @ g.T + np.diag([1e-8, 1e-8, 1e-10])
        odometry.append(
            RelativePoseMeasurement(stamps[k], stamps[k + 1], Pose2.from_array(inc), cov)
        )

    points = _sample_points(rng, poses, n_points, min_separation, (1.0, 4.5))
    kinds = rng.choice([int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)], points.shape[0])
    lo, hi = poses[:, :2].min(axis=0) - 5.0, poses[:, :2].max(axis=0) + 5.0
    if walls:
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        segments = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
    else:
        segments = np.zeros((0, 2, 2))
    hesse = np.zeros((segments.shape[0], 2))
    for w, (a, b) in enumerate(segments):
        d = b - a
        n = np.array([d[1], -d[0]]) / np.linalg.norm(d)
        rho = float(n @ a)
        if rho < 0:
            rho, n = -rho, -n
        hesse[w] = rho, math.atan2(n[1], n[0])

    n_pts = points.shape[0]
    scans: list[ScanObservations] = []
    point_truth: list[IntArray] = []
    line_truth: list[IntArray] = []
    r_cov = np.diag([range_sigma**2, bearing_sigma**2])
    l_cov = np.diag([line_rho_sigma**2, line_alpha_sigma**2])
    for k in range(n_steps + 1):
        x, y, th = poses[k]
        d = points - poses[k, :2]
        rng_true = np.hypot(d[:, 0], d[:, 1])
        seen = np.flatnonzero(
            (rng_true < sensing_range)
            & (rng_true > 0.3)
            & (rng.random(n_pts) < detection_probability)
        )
        z_r = rng_true[seen] + range_sigma * rng.standard_normal(seen.size)
        z_b = wrap_angle(
            np.arctan2(d[seen, 1], d[seen, 0]) - th + bearing_sigma * rng.standard_normal(seen.size)
        )
        pk = kinds[seen]
        truth = seen.astype(np.int64)
        n_spur = rng.poisson(spurious_rate)
        if n_spur:
            z_r = np.concatenate([z_r, rng.uniform(0.5, sensing_range, n_spur)])
            z_b = np.concatenate([z_b, rng.uniform(-math.pi, math.pi, n_spur)])
            pk = np.concatenate([pk, rng.choice([0, 1], n_spur)])
            truth = np.concatenate([truth, -np.ones(n_spur, np.int64)])
        order = rng.permutation(z_r.size)
        m = z_r.size
        pts = PointObservations(
            pk[order],
            z_r[order],
            z_b[order],
            np.where(pk[order] == int(LandmarkKind.CYLINDER), 0.15, 0.0),
            np.broadcast_to(r_cov, (m, 2, 2)).copy(),
        )
        point_truth.append(truth[order])
        rows: list[tuple[float, float, FloatArray]] = []
        ltruth: list[int] = []
        robot = Pose2(x, y, th)
        for w in range(segments.shape[0]):
            clip = _clip_segment_to_disc(
                segments[w, 0], segments[w, 1], poses[k, :2], sensing_range
            )
            if clip is None or np.linalg.norm(clip[1] - clip[0]) < 1.0:
                continue
            if rng.random() > detection_probability:
                continue
            rho_w, a_w = hesse[w]
            rho = rho_w - (x * math.cos(a_w) + y * math.sin(a_w))
            alpha = a_w - th
            if rho < 0:
                rho, alpha = -rho, alpha + math.pi
            rho += line_rho_sigma * rng.standard_normal()
            alpha = wrap(alpha + line_alpha_sigma * rng.standard_normal())
            ends = robot.inverse().transform_points(np.stack(clip))
            rows.append((rho, alpha, ends))
            ltruth.append(n_pts + w)
        lines = LineObservations(
            np.array([r[0] for r in rows]),
            np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows]).reshape(-1, 2, 2),
            np.broadcast_to(l_cov, (len(rows), 2, 2)).copy(),
        )
        line_truth.append(np.asarray(ltruth, np.int64))
        scans.append(ScanObservations(int(stamps[k]), pts, lines))
    return LandmarkWorld(
        WHEEL_BASE,
        stamps,
        poses,
        wheels,
        sigma,
        tuple(odometry),
        odometry_poses,
        points,
        kinds.astype(np.int8),
        hesse,
        segments,
        tuple(scans),
        tuple(point_truth),
        tuple(line_truth),
        range_sigma,
        bearing_sigma,
    )


def ate_rmse(estimated: FloatArray, truth: FloatArray) -> float:
    """Absolute trajectory error (RMSE of positions), no alignment: both start anchored."""
    d = np.asarray(estimated)[:, :2] - np.asarray(truth)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def relative_error(estimated: FloatArray, truth: FloatArray) -> FloatArray:
    return between_poses(truth, estimated)


@dataclass(frozen=True, slots=True)
class FilterRun:
    #: ``(K + 1, 3)`` filtered poses and ``(K + 1, 3, 3)`` covariances after each keyframe
    poses: FloatArray
    covariances: FloatArray
    #: per point/line observation row of every scan: (truth id, assigned id or -1)
    truth: IntArray
    assigned: IntArray
    confirmed: frozenset[int]


def run_filter(
    world: LandmarkWorld,
    backend: object,
    associator: object | None = None,
    *,
    wheels: bool = False,
    identities: bool = True,
    steps: int | None = None,
) -> FilterRun:
    """Drive a back-end through ``world``: odometry per keyframe (or wheel travel through
    ``predict_wheels``), then the scan's sightings, then ``update()``. Without an
    associator the true identities are used and spurious rows dropped."""
    from mapping.association import Associator
    from mapping.backend import Backend

    assert isinstance(backend, Backend)
    n_poses = world.n_poses if steps is None else min(world.n_poses, steps + 1)
    poses = np.empty((n_poses, 3))
    covs = np.empty((n_poses, 3, 3))
    truth: list[IntArray] = []
    assigned: list[IntArray] = []
    for k in range(n_poses):
        if k == 0:
            index = backend.add_pose(int(world.stamps[0]), None)
        elif wheels:
            l, r = world.wheels[k - 1]
            backend.predict_wheels(float(l), float(r), world.wheel_base, world.wheel_sigma[k - 1])  # type: ignore[attr-defined]
            index = backend.add_pose(int(world.stamps[k]), None)
        else:
            index = backend.add_pose(int(world.stamps[k]), world.odometry[k - 1])
        scan = world.scans[k]
        if associator is None and not identities:
            backend.add_point_sightings(index, np.full(len(scan.points), -1), scan.points)
            backend.add_line_sightings(index, np.full(len(scan.lines), -1), scan.lines)
        elif associator is None:
            ids = world.point_truth[k]
            keep = np.flatnonzero(ids >= 0)
            pts = scan.points
            backend.add_point_sightings(
                index,
                ids[keep],
                type(pts)(
                    pts.kind[keep],
                    pts.range[keep],
                    pts.bearing[keep],
                    pts.radius[keep],
                    pts.covariance[keep],
                ),
            )
            backend.add_line_sightings(index, world.line_truth[k], scan.lines)
        else:
            assert isinstance(associator, Associator)
            s = associator.associate(backend.belief(), index, scan)
            for pose, ids, rows in s.point_groups():
                backend.add_point_sightings(pose, ids, rows)
            for pose, ids, lrows in s.line_groups():
                backend.add_line_sightings(pose, ids, lrows)
            truth += [world.point_truth[k], world.line_truth[k]]
            assigned += [associator.last_point_labels, associator.last_line_labels]
        backend.update()
        b = backend.belief()
        poses[k], covs[k] = b.pose, b.pose_covariance
    confirmed: frozenset[int] = frozenset()
    if associator is not None:
        assert isinstance(associator, Associator)
        confirmed = frozenset(
            i for i in set(np.concatenate(assigned).tolist()) if associator.is_confirmed(i)
        )
    return FilterRun(
        poses,
        covs,
        np.concatenate(truth) if truth else np.zeros(0, np.int64),
        np.concatenate(assigned) if assigned else np.zeros(0, np.int64),
        confirmed,
    )


def association_scores(run: FilterRun) -> tuple[float, float, int]:
    """Precision and recall of the released associations, and the number of duplicate
    landmarks. A released sighting (its id was confirmed) is correct when its truth is
    the majority truth of that id; recall counts correct released sightings over all
    sightings of real landmarks; a duplicate is a second id whose majority truth is a
    landmark that already has one."""
    released = np.isin(run.assigned, np.fromiter(run.confirmed, np.int64, len(run.confirmed)))
    t, a = run.truth[released], run.assigned[released]
    majority: dict[int, int] = {}
    for lid in np.unique(a):
        vals, counts = np.unique(t[a == lid], return_counts=True)
        majority[int(lid)] = int(vals[np.argmax(counts)])
    correct = np.array([majority[int(i)] == int(x) and x >= 0 for i, x in zip(a, t, strict=True)])
    precision = float(correct.mean()) if correct.size else 1.0
    recall = float(correct.sum() / max(1, int(np.sum(run.truth >= 0))))
    real = [m for m in majority.values() if m >= 0]
    duplicates = len(real) - len(set(real))
    return precision, recall, duplicates


def pose_nees(run: FilterRun, world: LandmarkWorld) -> FloatArray:
    """Per-keyframe NEES of the filtered pose (3 dof), skipping the anchored first pose."""
    e = world.true_poses - run.poses
    e[:, 2] = wrap_angle(e[:, 2])
    out = np.array([e[k] @ np.linalg.solve(run.covariances[k], e[k]) for k in range(1, len(e))])
    return out
