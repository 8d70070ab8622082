"""The incremental GTSAM back-end (``--backend isam2``, the default).

Each ``update()`` hands iSAM2 only the factors and values added since the previous
call. iSAM2 only relinearises variables whose change exceeds its threshold, so its running
estimate sits slightly above the optimum (Victoria Park: 3.7 % in graph error); ``finish()``
therefore relinearises everything once: a Levenberg–Marquardt pass over iSAM2's factors
from iSAM2's estimate (two iterations there), after which iSAM2 is re-seeded at the result
(``GraphConfig.finish_lm``; without it, a few forced-relinearisation iSAM2 updates).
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
        # belief() between add_pose and update() must not cost an extra iSAM2 update:
        # unsolved poses are dead-reckoned, unsolved landmarks carry propagated covariances
        self._track_pending_cov = True
        self._finish_iterations = 0

    def update(self) -> None:
        self._flush()
        # the next keyframe is dead-reckoned from the newest estimate; asking iSAM2 for it
        # back-substitutes, so refresh it only as often as iSAM2 relinearises
        if self._isam.updates % max(1, self.config.graph.relinearize_skip) == 0:
            self._tip = self._isam.pose(self.n_poses - 1)
            self._refresh_bias()

    def finish(self) -> None:
        self._flush()
        self._finished = True
        if not self._isam.updates:
            return
        g = self.config.graph
        if g.finish_lm:
            self._finish_iterations = self._isam.polish(g.lm_max_iterations)
        else:
            self._finish_iterations = self._isam.relinearise(g.finish_iterations)
        self._tip = self._isam.pose(self.n_poses - 1)
        self._refresh_bias()
        self._pos_stale = True

    def _stats(self, sol: GraphSolution) -> dict[str, float]:
        stats = super()._stats(sol)
        stats["isam2_updates"] = float(self._isam.updates)
        stats["finish_iterations"] = float(self._finish_iterations)
        return stats
