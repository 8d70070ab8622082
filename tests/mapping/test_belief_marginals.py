"""belief()'s landmark marginals on a long-reach sensor: a tree seen on every keyframe
for a hundred of them is asked of the solver less and less often as it ages (its
information grows about with its sightings), and what belief() reports stays as close
to the exact marginal as with a refresh every ``marginals_every`` keyframes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import mapping.graph.common as common
from mapping.config import BackendConfig, GraphConfig
from mapping.graph.isam2 import Isam2Backend
from tests.mapping.test_graph_scaling import corridor, sightings, truth_odometry

EVERY = 10
REACH = 25.0  # m: each tree of the corridor is in view for about 100 keyframes


def drive(growth: float, monkeypatch: pytest.MonkeyPatch) -> tuple[int, list[float]]:
    """The corridor with a long reach; returns how many landmark marginals belief()
    asked of the solver, and every 10th keyframe's reported/exact trace ratios (a
    marginal moves with the linearisation point too, so a cached one is not strictly
    wider than the exact one)."""
    monkeypatch.setattr(common, "_MARGINAL_GROWTH", growth)
    b = Isam2Backend(BackendConfig(graph=GraphConfig(marginals_every=EVERY)))
    asked = 0
    ask = b._solver.landmark_covariance

    def counted(lid: int) -> Any:
        nonlocal asked
        asked += 1
        return ask(lid)

    b._solver.landmark_covariance = counted  # type: ignore[method-assign, assignment]
    truth, trees = corridor(150)
    rng = np.random.default_rng(0)
    cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    ratios: list[float] = []
    for k in range(truth.shape[0]):
        b.add_pose(k, truth_odometry(truth, k, cov))
        belief = b.belief()
        if k % 10 == 0:
            lm = belief.landmarks
            for row, lid in enumerate(lm.ids.tolist()):
                if b._pending.has_landmark(lid):
                    continue
                exact = ask(lid)
                ratios.append(float(np.trace(lm.covariance[row]) / np.trace(exact)))
        ids, obs = sightings(truth[k], trees, rng, REACH)
        b.add_point_sightings(k, ids, obs)
        b.update()
    return asked, ratios


def test_an_old_landmarks_marginal_is_refreshed_less_often_and_stays_close(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    growth = common._MARGINAL_GROWTH
    # growth 0: every ``EVERY`` keyframes while the landmark is seen (the former rule)
    every_time, every_ratios = drive(0.0, monkeypatch)
    growing, ratios = drive(growth, monkeypatch)
    assert growing < 0.75 * every_time, (growing, every_time)
    # and the reported marginals are as close to the exact ones as before (the widest
    # are young landmarks' initial covariances, the same under both rules)
    for q in (50, 90):
        assert np.percentile(ratios, q) < 1.1 * np.percentile(every_ratios, q), q
