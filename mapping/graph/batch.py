"""The batch GTSAM back-end (``--backend batch``): Levenberg–Marquardt over the whole
graph at ``finish()``.

``update()`` collects factors and re-solves the graph so far (warm-started) on a
geometric schedule (``GraphConfig.batch_resolve_every``, ``batch_resolve_growth``). In
between, ``belief()`` (needed by data association) dead-reckons new poses from the last
solution with propagated covariances, gives new landmarks their inverse-model
initialisation and covariance, and older ones the marginals of the last solve.
"""

from __future__ import annotations

from numpy.typing import ArrayLike

from mapping.config import BackendConfig
from mapping.graph.common import GraphBackend
from mapping.graph.gtsam_adapter import BatchSolver, GraphSolution, LmOptions
from semslam.core.se2 import Pose2


class BatchBackend(GraphBackend):
    """Levenberg–Marquardt over every keyframe and landmark."""

    name = "batch"

    def __init__(
        self,
        config: BackendConfig,
        initial_pose: Pose2 | None = None,
        initial_covariance: ArrayLike | None = None,
    ) -> None:
        self._batch = BatchSolver(LmOptions(max_iterations=config.graph.lm_max_iterations))
        super().__init__(config, self._batch, initial_pose, initial_covariance)
        self._solved_at = -1
        self._solves = 0

    def update(self) -> None:
        """Collect factors; re-solve the graph so far, warm-started, after
        ``max(batch_resolve_every, (batch_resolve_growth - 1) * solved)`` new keyframes
        (a geometric schedule: O(n log n) work in all), so that the final solve starts near
        the optimum
        (Levenberg–Marquardt from dead reckoning alone stalls in a poor minimum on long
        runs such as Victoria Park)."""
        g = self.config.graph
        every = g.batch_resolve_every
        since = max(self._solved_at, 0)
        if every > 0 and self.n_poses - since >= max(every, (g.batch_resolve_growth - 1.0) * since):
            self._solve()

    def _solve(self) -> None:
        self._flush()
        self._batch.solve()
        self._solves += 1
        self._solved_at = self.n_poses
        self._lm_cov.clear()
        self._pos_stale = True
        if self.n_poses:
            self._tip = self._batch.pose(self.n_poses - 1)
            self._refresh_bias()

    def finish(self) -> None:
        self._solve()
        self._finished = True

    def _before_belief(self) -> None:
        # marginals of the last solve stay valid while nothing is handed to the solver, so
        # new keyframes and landmarks wait (dead-reckoned, inverse-model covariances) for
        # the next scheduled re-solve in update()
        if self._solved_at < 0:
            self._solve()

    def _stats(self, sol: GraphSolution) -> dict[str, float]:
        stats = super()._stats(sol)
        stats["lm_iterations"] = float(self._batch.iterations)
        stats["lm_solves"] = float(self._solves)
        return stats
