"""How well a merge placed its inputs, measured against ground truth.

Each input map's frame is tied to the world by the rigid least-squares fit of its
trajectory onto the true trajectory at the same stamps (the alignment the ATE uses), so
the true ``merged_from_input`` of input ``i`` is ``world_from_map_0^-1 world_from_map_i``
(input 0 is the merge's reference). The alignment error is the estimated transform's
offset from that: ``true^-1 estimated`` as a translation (m) and a rotation (rad). The
translation at the input's origin depends on where that origin lies (a small rotation
error moves a far origin a lot), so the error is also given where the map is: the RMS
distance, over the input's own trajectory, between where the merge put each point and
where it belongs (``displacement_m``).

An input the merge fitted with a scale (a camera-only map, ``target = T(scale * input)``)
is tied to the world by a similarity fit (Umeyama with scale) likewise; the scale's own
error is reported beside.

That "true" transform carries the inputs' own errors: a map whose landmarks are a few
centimetres off its own trajectory, or whose metric scale is off (a wheel-odometry map
0.5 % short), is merged by its landmarks, and the trajectory-based truth counts that
against the merge. Two options separate the merge's part:

- ``reference_similarity``: the reference input too is tied to the world by a
  similarity, so its own scale error is not counted (the merge puts the other input
  where the reference map, as it is, would have it);
- ``truth_points``: each input is tied to the world by its own landmarks instead of its
  trajectory: the landmarks within 0.5 m (after the trajectory fit) of one of the true
  points given for it are fitted onto those points.

And what the merge could reproduce at best: :func:`true_match_estimates` fits each
input onto the reference on the landmark pairs that are the same true point (the
correspondences a perfect matcher finds), and :func:`transform_errors` scores that
estimate as the merge's is scored; the gap between the two is the merge's own.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mapping.errors import MappingError
from semslam.core.labelled_map import LabelledMap
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, fit_points
from semslam.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class AlignmentError:
    input_index: int
    translation_m: float
    rotation_rad: float
    #: estimated scale / true scale - 1 (0 for rigid inputs)
    scale_error: float = 0.0
    #: RMS misplacement of the input's trajectory points in the merged frame (m)
    displacement_m: float = 0.0

    @property
    def rotation_deg(self) -> float:
        return math.degrees(self.rotation_rad)


def world_from_map(estimate: Trajectory, truth: Trajectory) -> Pose2:
    """Rigid least-squares ``world_from_map`` of an estimated trajectory onto the truth."""
    return world_from_map_similarity(estimate, truth, scale=False)[0]


def world_from_map_similarity(
    estimate: Trajectory, truth: Trajectory, scale: bool = True
) -> tuple[Pose2, float]:
    """Least-squares ``world = T(s * map)`` of an estimated trajectory onto the truth."""
    st = truth.stamps.astype(np.float64)
    se = estimate.stamps.astype(np.float64)
    inside = (se >= st[0]) & (se <= st[-1])
    if int(inside.sum()) < 3:
        raise MappingError("alignment error: the trajectory and the truth share < 3 stamps")
    est = estimate.poses[inside, :2]
    tru = np.stack([np.interp(se[inside], st, truth.poses[:, k]) for k in (0, 1)], axis=1)
    return fit_points(est, tru, scale=scale)


def world_from_landmarks(
    m: LabelledMap, truth: Trajectory, points: np.ndarray, scale: bool, gate: float = 0.5
) -> tuple[Pose2, float]:
    """``world = T(s * map)`` fitted on the map's point landmarks near the true ``points``
    ``(P, 2)`` (matched after the trajectory fit, within ``gate``)."""
    from scipy.spatial import cKDTree

    w, k = world_from_map_similarity(m.trajectory, truth, scale)
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if pts.shape[0] < 3 or len(m.landmarks) < 3:
        raise MappingError("alignment error: fewer than 3 true points or landmarks")
    xy = m.landmarks.xy
    d, j = cKDTree(pts).query(w.transform_points(k * xy))
    ok = d <= gate
    if int(ok.sum()) < 3:
        raise MappingError("alignment error: fewer than 3 landmarks near the true points")
    return fit_points(xy[ok], pts[j[ok]], scale=scale)


def alignment_errors(
    merged: LabelledMap,
    inputs: Sequence[LabelledMap],
    truths: Sequence[Trajectory],
    reference_similarity: bool = False,
    truth_points: Sequence[np.ndarray] | None = None,
) -> list[AlignmentError]:
    """Per input (after the reference), the error of its ``merged_from_input``.

    ``inputs`` and ``truths`` are in the merge's input order; ``merged`` is the merge's
    result, whose provenance holds the estimated transforms. ``reference_similarity`` and
    ``truth_points`` (true landmark positions per input, e.g. its world's trees): see the
    module's docstring.
    """
    est: dict[int, tuple[Pose2, float]] = {}
    for e in merged.provenance.get("inputs", []):
        if "input_index" in e and "merged_from_input" in e:
            est.setdefault(
                int(e["input_index"]),
                (Pose2.from_array(e["merged_from_input"]), float(e.get("scale", 1.0))),
            )
    return transform_errors(est, inputs, truths, reference_similarity, truth_points)


def transform_errors(
    estimates: Mapping[int, tuple[Pose2, float]],
    inputs: Sequence[LabelledMap],
    truths: Sequence[Trajectory],
    reference_similarity: bool = False,
    truth_points: Sequence[np.ndarray] | None = None,
) -> list[AlignmentError]:
    """:func:`alignment_errors` of given estimates ``{input index: (merged_from_input,
    scale)}`` (``merged = T(scale * input)``), input 0 being the merged frame."""
    if len(inputs) != len(truths) or len(inputs) < 2:
        raise MappingError("alignment error: need one truth trajectory per input (>= 2 inputs)")
    if truth_points is not None and len(truth_points) != len(inputs):
        raise MappingError("alignment error: need one set of true points per input")

    def tie(i: int, scale: bool) -> tuple[Pose2, float]:
        if truth_points is not None:
            return world_from_landmarks(inputs[i], truths[i], truth_points[i], scale)
        return world_from_map_similarity(inputs[i].trajectory, truths[i], scale)

    w0, k0 = tie(0, reference_similarity)
    out = []
    for i in range(1, len(inputs)):
        if i not in estimates:
            raise MappingError(f"alignment error: the merged map has no transform of input {i}")
        t_est, s_est = estimates[i]
        wi, si = tie(i, s_est != 1.0)
        # merged = w0^-1(wi(si p)) / k0: rotation w0^-1 wi, translation w0^-1(t_i) / k0,
        # scale si / k0
        q = w0.inverse().compose(wi)
        true = Pose2(q.x / k0, q.y / k0, q.theta)
        si = si / k0
        d = true.inverse().compose(t_est)
        xy = inputs[i].trajectory.poses[:, :2]
        moved = t_est.transform_points(s_est * xy) - true.transform_points(si * xy)
        disp = float(np.sqrt(np.mean(np.sum(moved**2, axis=1))))
        out.append(AlignmentError(i, math.hypot(d.x, d.y), abs(d.theta), s_est / si - 1.0, disp))
    return out


def true_match_estimates(
    inputs: Sequence[LabelledMap],
    truths: Sequence[Trajectory],
    truth_points: Sequence[np.ndarray],
    scaled: Sequence[bool],
    gate: float = 0.5,
) -> dict[int, tuple[Pose2, float, int]]:
    """What a merge of the *true* landmark correspondences gives: per input ``i >= 1``,
    ``(merged_from_input, scale, pairs)`` fitted (least squares, equal weights; a
    similarity where ``scaled[i]``) on the landmarks of input ``i`` and of input 0 that
    are the same true point (each map's landmarks matched to its ``truth_points``
    within ``gate`` after the similarity fit of its trajectory).

    An alignment of landmarks can at best reproduce this: its error
    (:func:`transform_errors`) is the part of the alignment error that the input maps
    themselves carry (their landmarks' errors, and how far those are from the
    trajectories that tie each map to the world), not the merge's choice of matches.
    Inputs sharing fewer than 2 true points (3 for a similarity) are left out."""
    from scipy.spatial import cKDTree

    def matched(i: int) -> dict[int, FloatArray]:
        w, k = world_from_map_similarity(inputs[i].trajectory, truths[i], True)
        pts = np.asarray(truth_points[i], np.float64).reshape(-1, 2)
        xy = inputs[i].landmarks.xy
        if pts.shape[0] == 0 or xy.shape[0] == 0:
            return {}
        d, j = cKDTree(pts).query(w.transform_points(k * xy))
        out: dict[int, FloatArray] = {}
        for n in np.argsort(d):
            if d[n] <= gate and int(j[n]) not in out:
                out[int(j[n])] = xy[n]
        return out

    ref = matched(0)
    # the reference's true points, as keys comparable with another input's
    ref_pts = np.asarray(truth_points[0], np.float64).reshape(-1, 2)
    result: dict[int, tuple[Pose2, float, int]] = {}
    for i in range(1, len(inputs)):
        mine = matched(i)
        pts = np.asarray(truth_points[i], np.float64).reshape(-1, 2)
        src, dst = [], []
        if ref and mine:
            d, j = cKDTree(ref_pts).query(pts[list(mine)])
            for xy, dist, r in zip(mine.values(), d, j, strict=True):
                if dist < 1e-6 and int(r) in ref:
                    src.append(xy)
                    dst.append(ref[int(r)])
        if len(src) < (3 if scaled[i] else 2):
            continue
        t, s = fit_points(np.array(src), np.array(dst), scale=scaled[i])
        result[i] = (t, s, len(src))
    return result


__all__ = [
    "AlignmentError",
    "alignment_errors",
    "transform_errors",
    "true_match_estimates",
    "world_from_landmarks",
    "world_from_map",
    "world_from_map_similarity",
]
