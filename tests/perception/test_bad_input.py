"""Bad input never raises: NaN, inf, negative, zero, max-range, empty and single-return scans."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from perception.config import LidarConfig
from perception.lidar import extract_landmarks, match_scans
from semslam.core.observations import ScanObservations
from semslam.core.records import LidarScan
from semslam.core.se2 import Pose2

SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -1.0, 6.0, 81.91, 1e300, -0.0, 5e-324]

reading = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(min_value=-10.0, max_value=10.0, allow_nan=False),
    st.floats(min_value=1.0, max_value=1.05),  # near-collinear clusters
)


def _check(obs: ScanObservations, stamp: int) -> None:
    assert obs.stamp == stamp
    p, lines = obs.points, obs.lines
    for arr in (
        p.range,
        p.bearing,
        p.radius,
        p.covariance,
        lines.rho,
        lines.alpha,
        lines.endpoints,
        lines.covariance,
    ):
        assert np.all(np.isfinite(arr))
    assert np.all(p.range >= 0)
    assert np.all(p.radius >= 0)
    assert np.all(lines.rho >= 0)
    assert np.all(np.abs(p.bearing) <= math.pi) and np.all(np.abs(lines.alpha) <= math.pi)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ranges=st.lists(reading, min_size=0, max_size=400),
    stamp=st.integers(min_value=-(2**62), max_value=2**62),
    increment=st.sampled_from(
        [math.radians(1.0), math.radians(0.5), -math.radians(1.0), 0.0, 1e-9]
    ),
    range_max=st.sampled_from([6.0, 80.0, math.inf]),
)
def test_extract_landmarks_never_raises_on_bad_readings(
    ranges: list[float], stamp: int, increment: float, range_max: float
) -> None:
    scan = LidarScan(stamp, -math.pi, increment, np.array(ranges, dtype=np.float64), 0.0, range_max)
    _check(extract_landmarks(scan), stamp)


@settings(max_examples=60, deadline=None)
@given(
    ranges_a=st.lists(reading, min_size=0, max_size=360),
    ranges_b=st.lists(reading, min_size=0, max_size=360),
    guess=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi)),
)
def test_match_scans_never_raises_on_bad_readings(
    ranges_a: list[float], ranges_b: list[float], guess: tuple[float, float, float]
) -> None:
    inc = math.radians(1.0)
    a = LidarScan(0, -math.pi, inc, np.array(ranges_a, dtype=np.float64), 0.05, 6.0)
    b = LidarScan(1, -math.pi, inc, np.array(ranges_b, dtype=np.float64), 0.05, 6.0)
    m = match_scans(a, b, Pose2(*guess))
    assert np.all(np.isfinite(m.covariance))
    assert 0.0 <= m.score <= 1.0
    assert isinstance(m.converged, bool)


def test_degenerate_scans_give_empty_or_valid_outputs() -> None:
    inc = math.radians(1.0)
    cases = [
        np.zeros(0),
        np.full(360, np.nan),
        np.full(360, np.inf),
        np.full(360, 6.0),  # all at max range = no return
        np.full(360, -1.0),
        np.zeros(360),
        np.where(np.arange(360) == 7, 2.0, np.nan),  # a single return
        np.full(1, 2.0),
        np.full(360, 2.0),  # a circle of returns around the sensor
    ]
    for k, r in enumerate(cases):
        obs = extract_landmarks(LidarScan(k, -math.pi, inc, r, 0.05, 6.0))
        _check(obs, k)
        if k in (6, 7):
            # one return against open space is a spike at most
            assert len(obs.lines) == 0 and len(obs.points) <= 1
            assert np.all(obs.points.radius == 0)
        elif k < 6:
            assert len(obs.points) == 0 and len(obs.lines) == 0
    # NaN geometry in the scan header: nothing usable
    obs = extract_landmarks(LidarScan(0, math.nan, inc, np.full(360, 2.0), 0.05, 6.0))
    assert len(obs.points) == 0 and len(obs.lines) == 0


def test_config_with_zero_trials_or_huge_consensus_finds_no_walls() -> None:
    from perception.config import RansacConfig

    r = 3.0 / np.maximum(np.abs(np.cos(np.radians(np.arange(360) - 180.0))), 0.5)
    scan = LidarScan(0, -math.pi, math.radians(1.0), r, 0.05, 6.0)
    assert len(extract_landmarks(scan, LidarConfig(ransac=RansacConfig(trials=0))).lines) == 0
    assert (
        len(extract_landmarks(scan, LidarConfig(ransac=RansacConfig(consensus=10_000))).lines) == 0
    )
    assert len(extract_landmarks(scan).lines) >= 2


def test_readings_at_the_sensor_itself_warn_of_nothing() -> None:
    """A scan with range_min 0 and denormal ranges (readings at the sensor, on the wall's
    line through it) and a zero increment: no RuntimeWarning from the wall gap test."""
    import warnings

    r = np.concatenate([np.full(40, 5e-324), np.full(40, 2.0)])
    for inc in (0.0, math.radians(1.0)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _check(extract_landmarks(LidarScan(3, -math.pi, inc, r, 0.0, 80.0)), 3)


def test_denormal_mean_shift_bandwidth_gives_no_cylinders_and_no_exception() -> None:
    """A denormal bandwidth (a zero one is a config error): every reading is its own
    cluster, too small to fit."""
    from perception.config import MeanShiftConfig
    from semslam.core.observations import LandmarkKind
    from tests.perception.scenes import random_pose, random_scene, simulate_scan

    rng = np.random.default_rng(1)
    scene, _ = random_scene(rng)
    scan, _ = simulate_scan(scene, random_pose(scene, rng, clearance=1.0), rng, stamp=3)
    for kernel in ("flat", "gaussian"):
        for bandwidth in (1e-300, 5e-324):
            cfg = LidarConfig(mean_shift=MeanShiftConfig(kernel=kernel, bandwidth=bandwidth))
            obs = extract_landmarks(scan, cfg)
            _check(obs, 3)
            assert not np.any(obs.points.kind == int(LandmarkKind.CYLINDER))
