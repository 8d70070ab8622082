"""Park scenario, lidar landmarks and wheel odometry, automatic data association: a short
version of the issue-5 scenario figures (bench/bench_scenarios.py has the 600 s ones).

300 s is one loop of about 100 m and the start of a second: the wheels' heading drift is
metres by the time the robot is back, so this breaks when the association takes new trees
for mapped ones, loses the map on the revisit, or the drift calibration stops working.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semslam.cli.main import main
from semslam.config import SemslamConfig
from semslam.core.observations import RelativePoseMeasurement
from semslam.core.run import load_run
from semslam.core.se2 import Pose2
from semslam.evaluation import ate
from semslam.pipeline import HeadingBias, Pipeline


@pytest.mark.parametrize(("drift", "fraction"), [(0.0096, 0.75), (-0.007, 0.4), (0.0, 0.6)])
def test_heading_bias_calibration_converges_to_the_wheels_drift(drift, fraction):
    # wheels that turn the robot by `drift` rad per metre, and a back-end whose landmarks
    # take off `fraction` of the heading error at each keyframe
    rng = np.random.default_rng(1)
    cal = HeadingBias(gain=1.0, window=20.0)
    true_heading = est = 0.0
    for k in range(2000):  # 400 m in 0.2 m steps
        turn = 0.02 * rng.standard_normal()
        true_heading += turn
        odo = RelativePoseMeasurement(k, k + 1, Pose2(0.2, 0.0, turn + drift * 0.2), np.eye(3))
        meas = cal.correct(odo)
        cal.advance(meas)
        est += float(meas.a_from_b.as_array()[2])
        cal.observe(est)
        est -= fraction * (est - true_heading)
    assert cal.updates >= 15
    assert abs(cal.bias - drift) < 0.1 * abs(drift) + 2e-4


def test_heading_bias_calibration_stays_bounded_when_the_back_end_runs_away() -> None:
    # a back-end whose heading keeps turning away from the dead reckoning (no landmarks
    # to hold it: Victoria Park without spikes ran the estimate up to 0.15 rad/m)
    cal = HeadingBias(gain=1.0, window=20.0)
    est = 0.0
    for k in range(2000):
        meas = cal.correct(RelativePoseMeasurement(k, k + 1, Pose2(0.2, 0.0, 0.0), np.eye(3)))
        cal.advance(meas)
        est += float(meas.a_from_b.as_array()[2]) - 0.02  # 0.1 rad/m away
        cal.observe(est)
    assert cal.updates >= 15
    assert abs(cal.bias) <= cal.limit + 1e-12
    assert abs(cal.bias) == pytest.approx(cal.limit)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_park_loop_with_automatic_association_stays_accurate(tmp_path: Path, seed: int) -> None:
    out = tmp_path / "park"
    args = ["simulate", "park", "--duration", "300", "--seed", str(seed), "--no-camera", "-q"]
    assert main([*args, "--out", str(out)]) == 0
    run = load_run(out)
    assert run.truth is not None
    cfg = SemslamConfig()
    res = Pipeline(cfg).run(run)
    rmse, _, _ = ate(res.trajectory, run.truth.trajectory)
    stats = res.stats
    assert stats["association_precision"] >= 0.99
    assert stats["association_recall"] >= 0.8
    assert rmse < 0.3
