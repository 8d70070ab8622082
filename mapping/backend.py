"""The one interface every SLAM back-end implements.

The pipeline drives a back-end in time order:

1. ``add_pose(stamp, odometry)`` for each keyframe (``odometry`` is ``None`` for the
   first, which is anchored at ``initial_pose``); returns the pose index;
2. sightings of already-associated landmarks at that pose (``add_point_sightings``,
   ``add_line_sightings``, ``add_bearing_sightings``), landmark ids chosen by data
   association (``mapping.association``) or taken from the input (``--association known``);
3. ``add_relative`` for scan-match / loop-closure / visual-odometry constraints;
4. ``update()`` once per keyframe; ``finish()`` once at the end (final relinearisation
   or batch solve); ``estimate()`` at any time.

Back-ends that associate internally (FastSLAM: per particle) set
``associates_internally`` and accept ``landmark_ids = -1`` for unknown identities.
``belief()`` gives what association needs: the latest pose and landmark estimates with
covariances.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from semslam.core.observations import LineObservations, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray, IntArray

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@dataclass(frozen=True, slots=True)
class LandmarkEstimates:
    """Current landmark estimates. Points: ``state`` is world ``[x, y]``; lines: world
    Hesse ``[rho, alpha]``. ``covariance`` is the 2x2 marginal of ``state``."""

    ids: IntArray
    kind: IntArray
    state: FloatArray
    covariance: FloatArray

    @classmethod
    def empty(cls) -> LandmarkEstimates:
        return cls(
            np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros((0, 2)), np.zeros((0, 2, 2))
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True, slots=True)
class Belief:
    """The latest pose with its covariance, and the landmarks with theirs."""

    pose: FloatArray
    pose_covariance: FloatArray
    landmarks: LandmarkEstimates
    #: ``(N, 3, 2)`` pose-landmark cross-covariance where the back-end has it (EKF), else None
    cross_covariance: FloatArray | None = None


@dataclass(frozen=True, slots=True)
class Estimate:
    """A back-end's answer: every keyframe pose, every landmark, the pose-graph edges."""

    stamps: IntArray
    poses: FloatArray
    landmarks: LandmarkEstimates
    #: ``(E, 2)`` pose index pairs, ``(E, 3)`` measured ``i_from_j``, ``(E, 3, 3)`` information
    edges: IntArray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    edge_measurements: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    edge_information: FloatArray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    #: 3x3 covariance of the last pose (NEES and reporting)
    last_pose_covariance: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))
    #: back-end specific scalars for the manifest (e.g. final graph error, particles' ESS)
    stats: dict[str, float] = field(default_factory=dict)


class Backend(ABC):
    """Base class of every back-end; see the module docstring for the calling order."""

    #: registry name (``--backend NAME``)
    name: str = ""
    #: True when the back-end does its own data association (FastSLAM)
    associates_internally: bool = False

    def __init__(
        self, initial_pose: Pose2 | None = None, initial_covariance: ArrayLike | None = None
    ) -> None:
        self.initial_pose = initial_pose or Pose2.identity()
        self.initial_covariance = (
            np.diag([1e-6, 1e-6, 1e-8])
            if initial_covariance is None
            else np.asarray(initial_covariance, float)
        )

    @abstractmethod
    def add_pose(self, stamp: int, odometry: RelativePoseMeasurement | None) -> int:
        """Add a keyframe; ``odometry`` is ``previous_from_this``. Returns its index."""

    @abstractmethod
    def add_point_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: PointObservations
    ) -> None:
        """Range-bearing sightings (robot frame) at ``pose`` of landmarks ``landmark_ids``."""

    @abstractmethod
    def add_line_sightings(
        self, pose: int, landmark_ids: ArrayLike, observations: LineObservations
    ) -> None:
        """Hesse-line sightings (robot frame) of wall landmarks."""

    @abstractmethod
    def add_bearing_sightings(
        self, pose: int, landmark_ids: ArrayLike, bearings: ArrayLike, sigmas: ArrayLike
    ) -> None:
        """Bearing-only sightings (visual landmarks); a back-end without them says so in a warning."""

    @abstractmethod
    def add_relative(
        self, pose_a: int, pose_b: int, measurement: RelativePoseMeasurement, robust: bool = True
    ) -> None:
        """A relative constraint ``a_from_b`` between two keyframes (loop closure, scan match)."""

    def update(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Fold in what was added since the last call."""

    def finish(self) -> None:
        """Final optimisation at the end of a run."""
        self.update()

    @abstractmethod
    def belief(self) -> Belief:
        """Latest pose and landmark estimates with covariances, for data association."""

    @abstractmethod
    def estimate(self) -> Estimate:
        """Every keyframe pose and landmark estimate."""

    def add_yaw_rate(
        self, pose_a: int, pose_b: int, turn: float, duration_s: float, sigma: float
    ) -> None:
        """A yaw-rate sensor's integrated turn between two keyframes (see the graph
        back-ends); back-ends without a model for it ignore it, saying so once."""
        if not getattr(self, "_warned_yaw_rate", False):
            log.warning("back-end %r ignores yaw-rate measurements", self.name)
            self._warned_yaw_rate = True

    def sighting_labels(self) -> dict[int, tuple[IntArray, IntArray]] | None:
        """Back-ends that associate internally (``associates_internally``): per keyframe
        index, the landmark id of the estimate each of its point and line sightings went
        to, in the order they were added (-1: in no landmark of the estimate), for
        scoring the association. ``None`` (the default): the back-end takes the ids it is
        given."""
        return None

    def poses(self) -> FloatArray:
        """Every keyframe's current pose estimate ``(N, 3)``; back-ends override it with
        something cheaper than a whole :meth:`estimate` (loop search asks after each
        closure)."""
        return self.estimate().poses
