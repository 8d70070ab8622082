"""The incremental GTSAM back-end (``--backend isam2``, the default).

Each ``update()`` hands iSAM2 only the factors and values added since the previous
call. iSAM2 only relinearises variables whose change exceeds its threshold, so its running
estimate sits slightly above the optimum (Victoria Park: 3.7 % in graph error); ``finish()``
therefore relinearises everything once: a Levenberg–Marquardt pass over iSAM2's factors
from iSAM2's estimate (two iterations there), after which iSAM2 is re-seeded at the result
(``GraphConfig.finish_lm``; without it, a few forced-relinearisation iSAM2 updates).

iSAM2's Gauss–Newton steps are not damped, and a large correction can make the estimate
run away without any error from GTSAM. Every ``relinearize_skip`` updates (when the next
keyframe's anchor is read back anyway) and at ``finish()`` the estimate is checked for
what is physically impossible (``Isam2Backend._divergence``); a run-away is
re-solved from the last good estimate (``Isam2Solver.recover``) and counted in the
estimate's stats (``isam2_recoveries``).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from mapping.config import BackendConfig
from mapping.errors import MappingError
from mapping.graph.common import GraphBackend
from mapping.graph.gtsam_adapter import GraphSolution, Isam2Solver
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: a keyframe farther from the first than this factor times the odometry path so far
#: (plus ``_REACH_MARGIN_M`` and three sigmas of the first pose) cannot be where the
#: robot was: the odometry's translation is good to a few per cent
_REACH_FACTOR = 1.2
_REACH_MARGIN_M = 10.0

#: keyframes are handed to iSAM2 one at a time while its Bayes tree has fewer cliques than
#: ``GraphConfig.isam2_group_from``, then in groups of ``1 + (cliques - isam2_group_from)
#: // isam2_group_cliques`` (:func:`keyframe_group`). Every iSAM2 update of this
#: GTSAM (4.3) visits each clique below the part it re-eliminates: the eliminated top is
#: built as a temporary Bayes tree with the orphaned subtrees attached, and that tree's
#: non-recursive destructor walks all of them (``~BayesTree``, the largest entry of a
#: ``perf`` profile). So an update costs a fixed ~0.3 ms per 1000 cliques on top of its
#: own work: park seed 1's hour, replayed, 0.45 -> 2.9 ms median from the first sixth to
#: the last for updates of 2-3 factors, re-eliminating 12 variables throughout. Grouping
#: keeps that cost per keyframe bounded (linear in the run length in all); keyframes
#: waiting for their group are dead-reckoned by ``belief()`` as the batch back-end's are,
#: and a loop closure is handed over at once. Runs of up to ~2000 keyframes (park 600 s:
#: 1516) are not affected. The hour of park seed 1 ends with groups of 9 (5 with 0 / 2000).


def keyframe_group(cliques: int, group_from: int, group_cliques: int) -> int:
    """How many keyframes one iSAM2 update takes with a Bayes tree of ``cliques``."""
    return 1 + max(0, cliques - group_from) // group_cliques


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
        self._isam = Isam2Solver(
            g.relinearize_threshold,
            g.relinearize_skip,
            snapshot_every=g.recovery_snapshot_every,
            max_recoveries=g.max_recoveries,
            recovery_iterations=g.recovery_iterations,
        )
        super().__init__(config, self._isam, initial_pose, initial_covariance)
        self._finish_iterations = 0
        self._recoveries_seen = 0
        #: odometry path length (m) of keyframes ``< _path_n``
        self._path = 0.0
        self._path_n = 1
        #: multiplies the bias bound once the whole-graph optimum itself lies beyond it
        self._bias_bound_scale = 1.0
        #: keyframe count when the newest keyframe's estimate was last read back
        self._tip_at = 0

    def update(self) -> None:
        g = self.config.graph
        group = keyframe_group(self._isam.cliques, g.isam2_group_from, g.isam2_group_cliques)
        waiting = self.n_poses - self._n_solved
        if 0 < waiting < group and not self._loop_pending:
            return  # the next keyframes join this one (see keyframe_group)
        self._flush()
        # the next keyframe is dead-reckoned from the newest estimate; asking iSAM2 for it
        # back-substitutes, so refresh it (and check it) only as often as iSAM2 relinearises,
        # and, with keyframes in groups, as often in keyframes as without them
        skip = max(1, self.config.graph.relinearize_skip)
        if self._isam.updates % skip == 0 or (group > 1 and self.n_poses - self._tip_at >= skip):
            self._refresh_tip()
            self._guard(self._tip[None, :], first=self.n_poses - 1)
        self._after_recovery()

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
        self._guard(self._isam.poses(self.n_poses), first=0)
        self._refresh_tip()
        self._pos_stale = True
        self._after_recovery()

    def _refresh_tip(self) -> None:
        self._tip = self._isam.pose(self.n_poses - 1)
        self._tip_at = self.n_poses
        self._refresh_bias()

    def _guard(self, poses: FloatArray, first: int) -> None:
        """Recover when :meth:`divergence` finds the estimate impossible; raise when the
        re-solved estimate is impossible too (a bias beyond its bound there is the
        optimum's answer, not a run-away: the bound widens and the run goes on)."""
        found = self._divergence(poses, first)
        if found is None and self._isam.snapshot_due():
            # the start of a later recovery must be good everywhere, not only at the tip
            snapshot, every = self._isam.snapshot(self.n_poses)
            found = self._divergence(every, 0)
            if found is None:
                self._isam.keep(snapshot)
        if found is None:
            return
        self._isam.recover(f"iSAM2 estimate diverged: {found[1]}")
        self._refresh_tip()
        again = self._divergence(self._isam.poses(self.n_poses), 0)
        if again is None:
            return
        if again[0] == "bias":
            self._bias_bound_scale *= 2.0
            log.warning(
                "the whole-graph optimum has %s too: the bias bound is widened %gx",
                again[1],
                self._bias_bound_scale,
            )
            return
        raise MappingError(
            f"iSAM2 estimate diverged: {again[1]}, also after a whole-graph re-solve"
        )

    def _after_recovery(self) -> None:
        """After a whole-graph re-solve (here or inside the solver): the next keyframe's
        anchor, the landmark marginals and positions of belief() are stale."""
        if self._isam.recoveries == self._recoveries_seen:
            return
        self._recoveries_seen = self._isam.recoveries
        self._refresh_tip()
        self._lm_cov.clear()
        self._pos_stale = True

    def _path_length(self) -> float:
        """Odometry path length (m) up to the newest keyframe (incremental)."""
        for i in range(self._path_n, self.n_poses):
            e = self._odom_edge[i]
            if e >= 0:
                m = self._edge_meas[e]
                self._path += math.hypot(float(m[0]), float(m[1]))
        self._path_n = max(self._path_n, self.n_poses)
        return self._path

    def _divergence(self, poses: FloatArray, first: int) -> tuple[str, str] | None:
        """What makes the estimate impossible (``("pose" | "bias", why)``), or ``None``:
        ``poses`` (rows of keyframes ``first, first + 1, ...``) not finite or farther
        from the first pose than the odometry path allows; an odometry-bias or distance-scale
        estimate (of any segment) beyond ``GraphConfig.divergence_sigmas`` of its prior. Cheap: a
        few numbers per call when ``poses`` is the newest pose only."""
        if poses.shape[0] and not np.all(np.isfinite(poses)):
            k = int(np.flatnonzero(~np.all(np.isfinite(poses), axis=1))[0])
            return "pose", f"keyframe {first + k} is not finite"
        path = self._path_length()
        start = self.initial_pose.as_array()
        spread = 3.0 * math.sqrt(float(np.trace(np.asarray(self.initial_covariance)[:2, :2])))
        reach = _REACH_FACTOR * path + _REACH_MARGIN_M + spread
        if poses.shape[0]:
            dist = np.hypot(poses[:, 0] - start[0], poses[:, 1] - start[1])
            k = int(np.argmax(dist))
            if dist[k] > reach:
                return "pose", (
                    f"keyframe {first + k} is {dist[k]:.3g} m from the first after "
                    f"{path:.3g} m of odometry"
                )
        sigmas = float(self.config.graph.divergence_sigmas) * self._bias_bound_scale
        worst = self._odometry_model_excess()
        if sigmas <= 0 or worst is None or not worst[2] > sigmas:  # NaN too
            return None
        what, value, z, unit = worst
        return "bias", f"the {what} is {value:.3g}{unit} ({z:.3g} sigma of its prior)"

    def _odometry_model_excess(self) -> tuple[str, float, float, str] | None:
        """The odometry-model variable farthest from its prior, in prior sigmas widened by
        the random walk up to its segment: ``(what, value, z, unit)``, or ``None`` when
        the graph models neither an odometry bias nor a distance scale. A NaN ``z`` (a
        non-finite estimate) is left to the pose checks, as the comparison drops it."""
        g, noise = self.config.graph, self.config.noise
        rows: list[tuple[str, float, float, str]] = []
        if self.model_odometry_bias and self._bias_segments:
            biases = self._biases()
            seg = np.arange(biases.shape[0])[:, None]
            prior = np.array([noise.odom_heading_bias_sigma, g.odometry_turn_scale_sigma])
            sigma = np.sqrt(prior[None, :] ** 2 + seg * g.odometry_bias_walk**2)
            z = np.abs(biases) / np.maximum(sigma, 1e-12)
            s, c = np.unravel_index(int(np.argmax(z)), z.shape)
            what = ("heading bias", "turn-scale bias")[int(c)]
            unit = (" rad/m", "")[int(c)]
            rows.append((f"{what} of odometry segment {int(s)}", biases[s, c], z[s, c], unit))
        if self.model_odometry_scale and self._scale_segments:
            scales = self._scales()
            seg1 = np.arange(scales.shape[0])
            sigma1 = np.sqrt(g.odometry_scale_sigma**2 + seg1 * g.odometry_scale_walk**2)
            z1 = np.abs(scales - 1.0) / np.maximum(sigma1, 1e-12)
            k = int(np.argmax(z1))
            rows.append((f"distance scale of odometry segment {k}", scales[k], z1[k], ""))
        if not rows:
            return None
        worst = max(rows, key=lambda r: -math.inf if math.isnan(r[2]) else float(r[2]))
        return worst[0], float(worst[1]), float(worst[2]), worst[3]

    def _stats(self, sol: GraphSolution) -> dict[str, float]:
        stats = super()._stats(sol)
        stats["isam2_updates"] = float(self._isam.updates)
        stats["finish_iterations"] = float(self._finish_iterations)
        stats["isam2_recoveries"] = float(self._isam.recoveries)
        stats["isam2_divergences"] = float(self._isam.divergences)
        return stats
