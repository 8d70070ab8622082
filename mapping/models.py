"""Measurement models shared by every back-end, with wrap-aware innovations.

Poses are ``world_from_robot`` ``[x, y, theta]``. Point landmarks are world ``[x, y]``;
line landmarks are world Hesse lines ``[rho, alpha]`` (points ``p`` with
``p . (cos alpha, sin alpha) = rho``, ``rho >= 0``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from mapping.errors import MappingError
from semslam.core.observations import LandmarkKind, PointObservations
from semslam.core.se2 import wrap, wrap_angle
from semslam.core.types import FloatArray

_CYLINDER = int(LandmarkKind.CYLINDER)
_SPIKE = int(LandmarkKind.SPIKE)


def range_bearing(pose: ArrayLike, landmark: ArrayLike) -> FloatArray:
    """Predicted ``[range, bearing]`` of a world point seen from ``pose``."""
    x, y, th = np.asarray(pose, dtype=np.float64)
    lx, ly = np.asarray(landmark, dtype=np.float64)
    dx, dy = lx - x, ly - y
    return np.array([math.hypot(dx, dy), wrap(math.atan2(dy, dx) - th)])


def range_bearing_jacobians(pose: ArrayLike, landmark: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`range_bearing`: w.r.t. the pose (2x3) and the landmark (2x2)."""
    x, y, _ = np.asarray(pose, dtype=np.float64)
    lx, ly = np.asarray(landmark, dtype=np.float64)
    dx, dy = lx - x, ly - y
    q = max(dx * dx + dy * dy, 1e-12)
    r = math.sqrt(q)
    h_lm = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    h_pose = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    return h_pose, h_lm


def point_from_range_bearing(pose: ArrayLike, z: ArrayLike) -> FloatArray:
    """Inverse model: the world point at ``z = [range, bearing]`` from ``pose``."""
    x, y, th = np.asarray(pose, dtype=np.float64)
    r, b = np.asarray(z, dtype=np.float64)
    return np.array([x + r * math.cos(th + b), y + r * math.sin(th + b)])


def point_from_range_bearing_jacobians(
    pose: ArrayLike, z: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Jacobians of the inverse model w.r.t. the pose (2x3) and ``z`` (2x2)."""
    _, _, th = np.asarray(pose, dtype=np.float64)
    r, b = np.asarray(z, dtype=np.float64)
    c, s = math.cos(th + b), math.sin(th + b)
    g_pose = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    g_z = np.array([[c, -r * s], [s, r * c]])
    return g_pose, g_z


def range_bearing_innovation(z: ArrayLike, z_hat: ArrayLike) -> FloatArray:
    d = np.asarray(z, dtype=np.float64) - np.asarray(z_hat, dtype=np.float64)
    d[..., 1] = wrap_angle(d[..., 1])
    return d


def bearing_innovation(z: float, z_hat: float) -> float:
    return wrap(z - z_hat)


def line_in_robot(pose: ArrayLike, line: ArrayLike) -> tuple[FloatArray, bool]:
    """Predicted robot-frame Hesse line ``[rho, alpha]`` of a world line; and whether the
    normal was flipped to keep ``rho >= 0``."""
    x, y, th = np.asarray(pose, dtype=np.float64)
    rho_w, a_w = np.asarray(line, dtype=np.float64)
    rho = rho_w - (x * math.cos(a_w) + y * math.sin(a_w))
    alpha = a_w - th
    flipped = rho < 0
    if flipped:
        rho, alpha = -rho, alpha + math.pi
    return np.array([rho, wrap(alpha)]), bool(flipped)


def line_jacobians(pose: ArrayLike, line: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`line_in_robot` w.r.t. the pose (2x3) and the world line (2x2)."""
    x, y, _ = np.asarray(pose, dtype=np.float64)
    _, a_w = np.asarray(line, dtype=np.float64)
    _, flipped = line_in_robot(pose, line)
    c, s = math.cos(a_w), math.sin(a_w)
    h_pose = np.array([[-c, -s, 0.0], [0.0, 0.0, -1.0]])
    h_line = np.array([[1.0, x * s - y * c], [0.0, 1.0]])
    if flipped:
        h_pose[0] *= -1.0
        h_line[0] *= -1.0
    return h_pose, h_line


def line_in_world(pose: ArrayLike, z: ArrayLike) -> FloatArray:
    """Inverse model: the world Hesse line of the robot-frame line ``z = [rho, alpha]``."""
    x, y, th = np.asarray(pose, dtype=np.float64)
    rho_r, a_r = np.asarray(z, dtype=np.float64)
    a_w = a_r + th
    rho_w = rho_r + x * math.cos(a_w) + y * math.sin(a_w)
    if rho_w < 0:
        rho_w, a_w = -rho_w, a_w + math.pi
    return np.array([rho_w, wrap(a_w)])


def line_innovation(z: ArrayLike, z_hat: ArrayLike) -> FloatArray:
    return range_bearing_innovation(z, z_hat)


def line_in_world_jacobians(pose: ArrayLike, z: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`line_in_world` w.r.t. the pose (2x3) and ``z`` (2x2)."""
    x, y, th = np.asarray(pose, dtype=np.float64)
    rho_r, a_r = np.asarray(z, dtype=np.float64)
    a_w = a_r + th
    c, s = math.cos(a_w), math.sin(a_w)
    sign = -1.0 if rho_r + x * c + y * s < 0 else 1.0
    d_a = -x * s + y * c
    g_pose = np.array([[sign * c, sign * s, sign * d_a], [0.0, 0.0, 1.0]])
    g_z = np.array([[sign, sign * d_a], [0.0, 1.0]])
    return g_pose, g_z


class SurfaceRadii:
    """Trunk and pole radii per point landmark, from its cylinder sightings.

    A cylinder sighting is the fitted centre of the trunk; a spike is the nearest return
    of a thin or partly seen trunk, on its *surface*: along the same bearing, but short
    of the centre by the trunk's radius (park, 600 s: spike ranges of trees 0.07 m short
    on average, up to 0.45 m). A point landmark is the centre, so a spike sighting's
    range is lengthened by the mean radius the landmark's cylinder sightings measured so
    far (nothing while it has none).

    Spikes that measure their trunk's radius from their width (a radius > 0 on a spike
    row, ``SpikeConfig.width_radius``) are at the trunk's centre already: the extractor
    moved each by its own radius estimate (``perception.lidar.spikes``). Once such a spike
    is recorded nothing is lengthened (``radius`` is 0), so that the association's
    prediction and the back-end's factor agree with the extractor (Victoria Park: 85 % of
    the sightings are spikes of trunks 0.11-0.44 m in radius, of which the prior, a
    pole's, knows nothing).
    """

    __slots__ = ("_centred", "_count", "_known", "_memo", "_prior", "_sum")

    def __init__(self, prior: float = 0.0) -> None:
        """``prior``: the radius of a landmark with fewer than ``MIN_SIGHTINGS`` cylinder
        sightings (a pole too thin for the cylinder fit is not of radius 0)."""
        if not (0.0 <= prior <= self.MAX_RADIUS):
            raise MappingError(
                f"spike radius prior must be in [0, {self.MAX_RADIUS}] m, got {prior}"
            )
        self._sum: dict[int, float] = {}
        self._count: dict[int, int] = {}
        #: spikes with a width radius have been recorded: the extractor centres them
        self._centred = False
        self._prior = float(prior)
        #: :meth:`radius` by id where ``_known`` (the association asks for every candidate
        #: of every scan); an id's entry is forgotten when its sums change
        self._memo = np.zeros(0)
        self._known = np.zeros(0, bool)

    #: a mean radius is used once this many cylinder sightings agree on it ...
    MIN_SIGHTINGS = 3
    #: ... and only up to this (m): a larger "trunk" is a mis-fit (a wall's arc), and
    #: lengthening spikes by it made park seeds 2 and 4 diverge
    MAX_RADIUS = 0.6

    def radius(self, landmark_id: int) -> float:
        """Mean radius of the landmark's cylinder sightings so far (the prior with fewer
        than ``MIN_SIGHTINGS`` of them, 0 with a mean above ``MAX_RADIUS``); 0 once spikes
        centred by the extractor have been recorded."""
        if self._centred:
            return 0.0
        n = self._count.get(landmark_id, 0)
        if n < self.MIN_SIGHTINGS:
            return self._prior
        mean = self._sum[landmark_id] / n
        return mean if mean <= self.MAX_RADIUS else 0.0

    def radii(self, landmark_ids: ArrayLike) -> FloatArray:
        """:meth:`radius` of each id (0 for ids below 0)."""
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        if self._centred or ids.size == 0:
            return np.zeros(ids.size)
        top = int(ids.max()) + 1
        if top > self._memo.shape[0]:
            size = max(top, 2 * self._memo.shape[0], 256)
            grow = size - self._memo.shape[0]
            self._memo = np.concatenate([self._memo, np.zeros(grow)])
            self._known = np.concatenate([self._known, np.zeros(grow, bool)])
        own = ids >= 0
        safe = np.where(own, ids, 0)
        miss = np.unique(ids[own & ~self._known[safe]])
        if miss.size:
            self._memo[miss] = [self.radius(i) for i in miss.tolist()]
            self._known[miss] = True
        return np.where(own, self._memo[safe], 0.0)

    def _forget(self, *landmark_ids: int) -> None:
        """The memo of these ids is stale (their sums changed)."""
        for i in landmark_ids:
            if 0 <= i < self._known.shape[0]:
                self._known[i] = False

    def record(self, landmark_ids: ArrayLike, kinds: ArrayLike, radii: ArrayLike) -> None:
        """Add the radii of cylinder rows (kind ``CYLINDER``, radius finite and > 0) to
        their landmarks' means; other rows and ids below 0 are ignored. A spike row with a
        radius > 0 says that the extractor centres spikes (``radius`` is 0 from then on)."""
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        kind = np.asarray(kinds).reshape(-1)
        rad = np.asarray(radii, dtype=np.float64).reshape(-1)
        if not self._centred and bool(np.any((kind == _SPIKE) & (rad > 0.0))):
            self._centred = True
        for k in np.flatnonzero((kind == _CYLINDER) & (ids >= 0)).tolist():
            r = float(rad[k])
            if math.isfinite(r) and r > 0.0:
                lid = int(ids[k])
                self._sum[lid] = self._sum.get(lid, 0.0) + r
                self._count[lid] = self._count.get(lid, 0) + 1
                self._forget(lid)

    def merge(self, source: int, target: int) -> None:
        """The radii recorded for landmark ``source`` count for ``target`` from now on
        (a tentative landmark found to be a mapped one)."""
        n = self._count.pop(source, 0)
        if n:
            self._forget(source, target)
            self._sum[target] = self._sum.get(target, 0.0) + self._sum.pop(source)
            self._count[target] = self._count.get(target, 0) + n

    def centre_ranges(
        self, landmark_ids: ArrayLike, kinds: ArrayLike, ranges: ArrayLike, radii: ArrayLike
    ) -> FloatArray:
        """Ranges to the landmarks' centres: cylinder rows (kind ``CYLINDER``) as they are,
        after adding their radii to the landmarks' means (:meth:`record`); spike rows
        (``SPIKE``) plus their landmark's mean radius. Ids below 0 (not associated) are
        left alone."""
        self.record(landmark_ids, kinds, radii)
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        spike = np.asarray(kinds).reshape(-1) == _SPIKE
        out = np.array(ranges, dtype=np.float64).reshape(-1)
        out[spike] += self.radii(ids[spike])
        return out

    def to_centres(
        self, landmark_ids: ArrayLike, observations: PointObservations
    ) -> PointObservations:
        """``observations`` with their spike ranges lengthened to the landmarks' centres
        (:meth:`centre_ranges`; the cylinders' radii are recorded on the way)."""
        if len(observations) == 0:
            return observations
        rng = self.centre_ranges(
            landmark_ids, observations.kind, observations.range, observations.radius
        )
        return PointObservations(
            observations.kind,
            rng,
            observations.bearing,
            observations.radius,
            observations.covariance,
        )
