"""Landmarks of a smoothed map that are one object mapped twice: which pairs to merge.

Used after FastSLAM's end-of-run smoothing (:meth:`mapping.fastslam.FastSlam._merge_duplicates`),
on the map, its sightings and the smoother's joint landmark covariance
(:class:`mapping.smoothing.SmoothingResult`): a revisit no particle associated, a trunk
mapped once from its cylinder and once from its spike sightings, a wall mapped twice.
Nothing here depends on the filter, so a graph back-end's map can use it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.association import DUPLICATE_M, chi2_quantile
from mapping.backend import LandmarkEstimates
from mapping.models import SurfaceRadii
from mapping.smoothing import SmoothingResult, sightings_batch
from semslam.core.observations import LandmarkKind
from semslam.core.se2 import wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = [
    "MERGE_FAR_MAX",
    "MERGE_MARGIN",
    "MERGE_SEARCH_M",
    "MapSightings",
    "duplicate_pairs",
    "spike_shifts",
]

#: candidate pairs are at most this far apart (m; lines: ``line_scale`` m per radian)
MERGE_SEARCH_M = 10.0
#: a pair is ambiguous when a rival of either landmark is less than this much less
#: likely (squared Mahalanobis distance: 2 ln 100, a likelihood ratio of 100)
MERGE_MARGIN = 2.0 * math.log(100.0)
#: constellations are grown from (and of) at most this many of the most likely far
#: pairs (growing costs their number squared chi-squares per group)
MERGE_FAR_MAX = 40


@dataclass(frozen=True, slots=True)
class MapSightings:
    """A map's sightings as the smoother takes them: keyframe, whether a line, the
    landmark id the association gave it, measurement, covariance, kind and fitted radius
    (points)."""

    pose: IntArray
    line: np.ndarray
    landmark: IntArray
    z: FloatArray
    covariance: FloatArray
    kind: IntArray
    radius: FloatArray

    def subset(self, rows: np.ndarray) -> MapSightings:
        """The sightings selected by ``rows`` (a mask or indices), in order."""
        return MapSightings(
            self.pose[rows],
            self.line[rows],
            self.landmark[rows],
            self.z[rows],
            self.covariance[rows],
            self.kind[rows],
            self.radius[rows],
        )


def duplicate_pairs(
    result: SmoothingResult,
    lms: LandmarkEstimates,
    sight: MapSightings,
    probability: float,
    constellation_min: int,
    spike_radius_prior: float | None,
    line_scale: float,
) -> list[tuple[int, int]]:
    """Pairs of rows of the smoothed map ``lms`` (solved in ``result``, seen in ``sight``)
    that are one object mapped twice, to merge in one round:

    - the same family (points, cylinders and spikes alike; lines), and points never seen
      in one keyframe (a point landmark takes at most one sighting per scan, so two seen
      together are two objects; a wall may be several segments of one scan);
    - the squared Mahalanobis distance of their difference under the smoother's joint
      covariance below the chi-square gate (``probability``, 2 dof). With the spike
      surface correction (``spike_radius_prior`` not None) the difference is taken as it
      would be with the spike sightings of both lengthened by the merged landmark's radius
      (first order, the poses held): a spike landmark was lengthened by the prior, and a
      trunk's cylinder landmark knows its radius;
    - each the other's most likely candidate, with no rival of either less than
      :data:`MERGE_MARGIN` less likely (a rival: a candidate that is not one of the
      partner's, so another object);
    - jointly compatible (the stacked differences' chi-square under the joint covariance
      below the quantile of 2 dof per pair; the least likely pair dropped until it is), and
      pairs whose gate reaches farther than ``DUPLICATE_M`` (a revisit after a long
      exploration: a look-alike could be in it) only as a group of at least
      ``constellation_min`` (a constellation, one correction for all).

    ``line_scale``: metres per radian of a line's normal direction in distances."""
    n = len(lms)
    if n < 2:
        return []
    state = result.landmarks
    line = lms.kind == int(LandmarkKind.LINE)
    joint = result.landmark_joint_covariance.reshape(n, 2, n, 2)
    row_of = {int(lid): r for r, lid in enumerate(lms.ids.tolist())}
    s_row = np.array([row_of[int(i)] for i in sight.landmark.tolist()], np.int64)
    seen = np.zeros((n, result.poses.shape[0]), np.float32)
    seen[s_row, sight.pose] = 1.0
    together = (seen @ seen.T) > 0.0
    a, b = np.triu_indices(n, 1)
    d = state[a] - state[b]
    d[:, 1] = np.where(line[a], wrap_angle(d[:, 1]), d[:, 1])
    scale = np.where(line[a], line_scale, 1.0)
    ok = (line[a] == line[b]) & (line[a] | ~together[a, b])
    ok &= np.hypot(d[:, 0], d[:, 1] * scale) < MERGE_SEARCH_M
    a, b, d = a[ok], b[ok], d[ok]
    if a.size == 0:
        return []
    if spike_radius_prior is not None:
        d = d + spike_shifts(result, lms, sight, s_row, a, b, spike_radius_prior)
    cov = joint[a, :, a] + joint[b, :, b] - joint[a, :, b] - joint[b, :, a]
    d2 = np.einsum("ki,kij,kj->k", d, np.linalg.inv(cov), d)
    gate = chi2_quantile(probability, 2)
    hit = np.flatnonzero(d2 < gate)
    if hit.size == 0:
        return []
    # how far the gate reaches (lines: line_scale metres per radian)
    w = np.stack([np.ones(hit.size), np.where(line[a[hit]], line_scale, 1.0)], axis=1)
    reach = np.sqrt(gate * np.linalg.eigvalsh(cov[hit] * w[:, :, None] * w[:, None, :])[:, -1])
    wide = dict(zip(hit.tolist(), (reach > DUPLICATE_M).tolist(), strict=True))
    cands: dict[int, dict[int, float]] = {}
    for k in hit.tolist():
        cands.setdefault(int(a[k]), {})[int(b[k])] = float(d2[k])
        cands.setdefault(int(b[k]), {})[int(a[k])] = float(d2[k])

    def rival(e: int, f: int) -> bool:
        mine = cands[e][f]
        return any(
            v - mine < MERGE_MARGIN for o, v in cands[e].items() if o != f and o not in cands[f]
        )

    def joint_d2(ks: list[int]) -> float:
        """The stacked differences' chi-square under their joint covariance."""
        ia, ib = a[ks], b[ks]
        c_d = joint[ia][:, :, ia] - joint[ia][:, :, ib] - joint[ib][:, :, ia] + joint[ib][:, :, ib]
        stacked = d[ks].reshape(-1)
        return float(stacked @ np.linalg.solve(c_d.reshape(stacked.size, -1), stacked))

    # near pairs: mutual best without a close rival, then jointly compatible
    chosen: list[int] = []
    for k in hit[np.argsort(d2[hit])].tolist():
        i, j = int(a[k]), int(b[k])
        if wide[k] or min(cands[i], key=cands[i].__getitem__) != j:
            continue
        if min(cands[j], key=cands[j].__getitem__) != i or rival(i, j) or rival(j, i):
            continue
        chosen.append(k)
    while chosen and not joint_d2(chosen) < chi2_quantile(probability, 2 * len(chosen)):
        chosen.remove(max(chosen, key=lambda k: float(d2[k])))
    # far pairs: constellations grown from each candidate, the next pair always the one
    # whose chi-square given the group is least (one landmark per pair at most); the
    # largest wins when no other as large is within MERGE_MARGIN of its chi-square and
    # contradicts it (the start taken for its neighbours; not: a tree mapped three times)
    taken = {int(r) for k in chosen for r in (a[k], b[k])}
    far = [k for k in hit.tolist() if wide[k] and int(a[k]) not in taken and int(b[k]) not in taken]
    far = sorted(far, key=lambda k: float(d2[k]))[:MERGE_FAR_MAX]
    groups: dict[frozenset[int], float] = {}
    for seed in far:
        group, chi = [seed], float(d2[seed])
        while True:
            used = {int(r) for k in group for r in (a[k], b[k])}
            step = [
                (joint_d2([*group, k]), k)
                for k in far
                if int(a[k]) not in used and int(b[k]) not in used
            ]
            if not step:
                break
            best_chi, k = min(step)
            if not best_chi - chi < gate:
                break
            group.append(k)
            chi = best_chi
        groups[frozenset(group)] = chi

    def contradicts(one: list[int], other: list[int]) -> bool:
        """Whether merging both groups would make one object of two points seen in one
        keyframe (a landmark mapped three times gives groups that agree)."""
        root = list(range(n))

        def find(r: int) -> int:
            while root[r] != r:
                root[r] = root[root[r]]
                r = root[r]
            return r

        for k in one + other:
            root[find(int(a[k]))] = find(int(b[k]))
        rows = sorted({int(r) for k in one + other for r in (a[k], b[k])})
        comp = np.array([find(r) for r in rows])
        same = (comp[:, None] == comp[None, :]) & ~np.eye(len(rows), dtype=bool)
        return bool(np.any(same & together[np.ix_(rows, rows)] & ~line[rows][:, None]))

    if groups:
        size = max(len(g) for g in groups)
        top = sorted((chi, sorted(g)) for g, chi in groups.items() if len(g) == size)
        unique = all(
            chi - top[0][0] >= MERGE_MARGIN or not contradicts(top[0][1], g) for chi, g in top[1:]
        )
        if size >= constellation_min and unique:
            chosen += top[0][1]
    return [(int(a[k]), int(b[k])) for k in chosen]


def spike_shifts(
    result: SmoothingResult,
    lms: LandmarkEstimates,
    sight: MapSightings,
    s_row: IntArray,
    a: IntArray,
    b: IntArray,
    prior: float,
) -> FloatArray:
    """Per pair ``(a[k], b[k])`` of map rows, how their difference would change if the
    spike sightings of both were lengthened by the merged landmark's radius instead of
    each landmark's own (:class:`mapping.models.SurfaceRadii`): per landmark the
    least-squares shift of lengthening its spikes by 1 m with its poses held,
    ``(sum H^T W H)^-1 sum_spikes H^T W e_range``, times the change of radius."""
    n = len(lms)
    _, _, hl = sightings_batch(
        result.poses[sight.pose], result.landmarks[s_row], sight.line, sight.z
    )
    hw = hl.transpose(0, 2, 1) @ np.linalg.inv(sight.covariance)
    info = np.zeros((n, 2, 2))
    np.add.at(info, s_row, hw @ hl)
    spike = sight.kind == int(LandmarkKind.SPIKE)
    g = np.zeros((n, 2))
    np.add.at(g, s_row[spike], hw[spike][:, :, 0])
    per_metre = np.linalg.solve(info + np.eye(2) * 1e-12, g[:, :, None])[:, :, 0]
    own = SurfaceRadii(prior)
    own.record(sight.landmark, sight.kind, sight.radius)
    radius = own.radii(lms.ids)
    rows_of = [np.flatnonzero(s_row == r) for r in range(n)]
    shift = np.zeros((a.size, 2))
    has = np.any(g != 0.0, axis=1)
    for k in np.flatnonzero(has[a] | has[b]).tolist():
        i, j = int(a[k]), int(b[k])
        both = np.concatenate([rows_of[i], rows_of[j]])
        one = SurfaceRadii(prior)
        one.record(np.zeros(both.size, np.int64), sight.kind[both], sight.radius[both])
        r_m = one.radius(0)
        shift[k] = (r_m - radius[i]) * per_metre[i] - (r_m - radius[j]) * per_metre[j]
    return shift
