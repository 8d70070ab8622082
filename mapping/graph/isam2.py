"""The incremental GTSAM back-end (``--backend isam2``, the default).

Each ``update()`` hands iSAM2 only the factors and values added since the previous
call; ``finish()`` runs a few extra iSAM2 updates with forced relinearisation so that the
final estimate matches a batch Levenberg–Marquardt solve of the same graph.
"""

from __future__ import annotations

from numpy.typing import ArrayLike

from mapping.config import BackendConfig
from mapping.graph.common import GraphBackend
from mapping.graph.gtsam_adapter import GraphSolution, Isam2Solver
from semslam.core.se2 import Pose2


class Isam2Backend(GraphBackend):
    """iSAM2 over keyframe poses, point, line and bearing-only landmarks."""

    name = "isam2"

    def __init__(
        self,
        config: BackendConfig,
        initial_pose: Pose2 | None = None,
        initial_covariance: ArrayLike | None = None,
    ) -> None:
        g = config.graph
        self._isam = Isam2Solver(g.relinearize_threshold, g.relinearize_skip)
        super().__init__(config, self._isam, initial_pose, initial_covariance)
        self._finish_iterations = 0

    def update(self) -> None:
        self._flush()

    def finish(self) -> None:
        self._flush()
        if self._isam.updates:
            self._finish_iterations = self._isam.relinearise(self.config.graph.finish_iterations)

    def _before_belief(self) -> None:
        self._flush()

    def _stats(self, sol: GraphSolution) -> dict[str, float]:
        stats = super()._stats(sol)
        stats["isam2_updates"] = float(self._isam.updates)
        stats["finish_iterations"] = float(self._finish_iterations)
        return stats
