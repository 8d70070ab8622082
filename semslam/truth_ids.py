"""Which true landmark an observation saw: for ``--association known`` on synthetic runs
and for scoring data association. Uses only the run's ground truth, never the estimate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from semslam.core.observations import LandmarkKind, LineObservations, PointObservations
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.truth import LandmarkTable
from semslam.core.types import FloatArray, IntArray

#: an observed point further than this from every true landmark of its kind is spurious
POINT_GATE_M = 0.5
#: a line whose Hesse parameters differ more than this from every true wall is spurious
LINE_GATE_RHO_M = 0.3
LINE_GATE_ALPHA_RAD = np.deg2rad(5.0)
POINT_KINDS = (int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE))
#: free wall ends (door jambs, open ends) are real, fixed points that the lidar sees as
#: spikes, but the truth table lists only the walls: they get identities from this base,
#: two per table row (``base + 2 * row + end``)
WALL_END_ID_BASE = 1_000_000
#: a wall end within this distance of another wall is a corner or a joint, not free
WALL_END_JOINT_M = 0.15


def wall_end_points(truth: LandmarkTable) -> tuple[IntArray, FloatArray]:
    """Identities and positions of the free ends of the walls (see ``WALL_END_ID_BASE``):
    ends not within ``WALL_END_JOINT_M`` of another wall nor within ``POINT_GATE_M`` of a
    point landmark (a corner spike already in the table)."""
    walls = np.flatnonzero(truth.kind == int(LandmarkKind.LINE))
    if walls.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    a, b = truth.xy[walls], truth.xy2[walls]
    ends = np.concatenate([a, b])
    ids = np.concatenate([WALL_END_ID_BASE + 2 * walls, WALL_END_ID_BASE + 2 * walls + 1])
    owner = np.concatenate([np.arange(walls.size), np.arange(walls.size)])
    # distance of every end to every wall segment
    ab = b - a
    t = np.einsum("ewk,wk->ew", ends[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("wk,wk->w", ab, ab), 1e-12
    )
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    d = np.linalg.norm(ends[:, None, :] - foot, axis=2)
    d[np.arange(ends.shape[0]), owner] = np.inf
    free = d.min(axis=1) > WALL_END_JOINT_M
    pts = np.flatnonzero(np.isin(truth.kind, POINT_KINDS))
    if pts.size:
        near = np.linalg.norm(ends[:, None, :] - truth.xy[None, pts], axis=2).min(axis=1)
        free &= near > POINT_GATE_M
    return ids[free].astype(np.int64), ends[free]


def point_truth_ids(
    true_pose: Pose2,
    points: PointObservations,
    truth: LandmarkTable,
    wall_ends: tuple[IntArray, FloatArray] | None = None,
) -> IntArray:
    """True landmark id per point observation (-1: none within the gate).

    Cylinders and spikes are matched against every point landmark: a thin pole is a
    spike to one scan and a small cylinder to the next, and both sightings saw it. Free
    wall ends (:func:`wall_end_points`, computed here unless given) count as point
    landmarks of radius 0.
    """
    out = np.full(len(points), -1, np.int64)
    if len(points) == 0:
        return out
    ids, xy, radius = _point_candidates(truth, wall_ends)
    if ids.size == 0:
        return out
    world = true_pose.transform_points(points.xy())
    # distance to the landmark's surface: an observed cylinder centre sits on the true centre,
    # a spike on the near surface of a thin pole
    d = np.linalg.norm(world[:, None, :] - xy[None, :, :], axis=2)
    best = d.argmin(axis=1)
    ok = d[np.arange(len(points)), best] <= POINT_GATE_M + radius[best]
    out[ok] = ids[best[ok]]
    return out


#: the last table's point candidates (the pipeline asks once per keyframe of one run):
#: (truth, wall_ends) as given, then ids, positions, radii
_CANDIDATES: list[Any] = []


def _point_candidates(
    truth: LandmarkTable, wall_ends: tuple[IntArray, FloatArray] | None
) -> tuple[IntArray, FloatArray, FloatArray]:
    """Ids, positions and radii of the landmarks a point observation can be of: the point
    landmarks of ``truth`` and the free wall ends. Kept for the last ``truth`` and
    ``wall_ends`` objects (records are immutable)."""
    if _CANDIDATES and _CANDIDATES[0] is truth and _CANDIDATES[1] is wall_ends:
        return _CANDIDATES[2], _CANDIDATES[3], _CANDIDATES[4]
    cand = np.flatnonzero(np.isin(truth.kind, POINT_KINDS))
    end_ids, end_xy = wall_end_points(truth) if wall_ends is None else wall_ends
    ids = np.concatenate([truth.ids[cand], end_ids])
    xy = np.concatenate([truth.xy[cand], end_xy]).reshape(-1, 2)
    radius = np.concatenate([truth.radius[cand], np.zeros(end_ids.size)])
    _CANDIDATES[:] = [truth, wall_ends, ids, xy, radius]
    return ids, xy, radius


def collinear_wall_ids(
    truth: LandmarkTable, rho_tol: float = 0.05, alpha_tol: float = np.deg2rad(1.0)
) -> IntArray:
    """Per landmark, the smallest id of the walls on the same infinite line (a wall broken
    by doors is one Hesse-line landmark to the back-ends); other kinds keep their id."""
    out = truth.ids.copy()
    walls = np.flatnonzero(truth.kind == int(LandmarkKind.LINE))
    if walls.size == 0:
        return out
    d = truth.xy2[walls] - truth.xy[walls]
    alpha = np.arctan2(d[:, 0], -d[:, 1])  # the normal's direction
    rho = truth.xy[walls, 0] * np.cos(alpha) + truth.xy[walls, 1] * np.sin(alpha)
    flip = rho < 0
    rho[flip] *= -1
    alpha[flip] += np.pi
    alpha = wrap_angle(alpha)
    for a in range(walls.size):
        for b in range(a):
            if (
                abs(rho[a] - rho[b]) <= rho_tol
                and abs(float(wrap_angle(alpha[a] - alpha[b]))) <= alpha_tol
            ):
                out[walls[a]] = min(out[walls[a]], out[walls[b]])
    return out


def line_truth_ids(
    true_pose: Pose2,
    lines: LineObservations,
    truth: LandmarkTable,
    canonical: IntArray | None = None,
) -> IntArray:
    """True wall id per line observation: the wall on whose line the observed segment lies
    and whose extent it overlaps (-1: none). Collinear walls share one id (the smallest),
    as they are one line landmark; pass ``canonical`` (:func:`collinear_wall_ids`) to
    avoid recomputing it per scan."""
    out = np.full(len(lines), -1, np.int64)
    walls, a, wall_len, u, wall_angle = _wall_geometry(truth)
    if len(lines) == 0 or walls.size == 0:
        return out
    if canonical is None:
        canonical = collinear_wall_ids(truth)
    # every line against every wall at once: ``(L, W)``, the same operations per pair as
    # one line at a time (each segment's ends mapped by its own call, as before)
    ends = np.stack([true_pose.transform_points(e) for e in lines.endpoints])
    mid = ends.mean(axis=1)
    direction = ends[:, 1] - ends[:, 0]
    obs_angle = np.arctan2(direction[:, 1], direction[:, 0])
    # perpendicular distance of the observed midpoint to each wall line
    rel = mid[:, None, :] - a[None, :, :]
    perp = np.abs(rel[..., 0] * u[:, 1] - rel[..., 1] * u[:, 0])
    along = rel[..., 0] * u[:, 0] + rel[..., 1] * u[:, 1]
    ang = np.abs(wrap_angle(2 * (obs_angle[:, None] - wall_angle[None, :]))) / 2
    ok = (
        (perp <= LINE_GATE_RHO_M)
        & (ang <= LINE_GATE_ALPHA_RAD)
        & (along > -0.5)
        & (along < wall_len + 0.5)
    )
    hit = ok.any(axis=1)
    if hit.any():
        # the nearest line of those that pass (the first of equals, as argmin over them)
        j = np.where(ok, perp, np.inf).argmin(axis=1)
        out[hit] = canonical[walls[j[hit]]]
    return out


#: the last table's wall geometry (the pipeline asks once per keyframe of one run): the
#: table, then its walls' rows, first ends, lengths, unit directions and their angles
_WALLS: list[Any] = []


def _wall_geometry(
    truth: LandmarkTable,
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The walls of ``truth`` (rows), their first ends, lengths (at least 1e-9), unit
    directions and the directions' angles. Kept for the last ``truth`` object (records
    are immutable)."""
    if _WALLS and _WALLS[0] is truth:
        return _WALLS[1], _WALLS[2], _WALLS[3], _WALLS[4], _WALLS[5]
    walls = np.flatnonzero(truth.kind == int(LandmarkKind.LINE))
    a, b = truth.xy[walls], truth.xy2[walls]
    wall_dir = b - a
    wall_len = np.maximum(np.linalg.norm(wall_dir, axis=1), 1e-9)
    u = wall_dir / wall_len[:, None]
    _WALLS[:] = [truth, walls, a, wall_len, u, np.arctan2(u[:, 1], u[:, 0])]
    return walls, a, wall_len, u, _WALLS[5]
