"""few_beam_scans counts its valid beams in blocks of scans: the same count as over the
whole ranges array at once."""

from __future__ import annotations

import math

import numpy as np
import pytest

import semslam.degradation as deg
from semslam.core.records import LidarScans, LidarSpec


def _whole(lidar: LidarScans) -> int:
    r = lidar.ranges
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(r) & (r >= lidar.spec.range_min) & (r < lidar.spec.range_max) & (r > 0)
    valid = ok.sum(axis=1)
    return int(np.sum(valid < deg.FEW_BEAMS_FRACTION * np.median(valid)))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("block", [1, 7, 64, 10_000])
def test_blocks_count_as_the_whole_array(
    seed: int, block: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(seed)
    n, beams = 203, 90
    ranges = rng.uniform(-0.5, 7.0, (n, beams)).astype(np.float32)
    ranges[rng.random((n, beams)) < 0.05] = np.inf
    ranges[rng.random((n, beams)) < 0.05] = np.nan
    # a stretch of scans with most beams gone: the ones to count
    ranges[40:70, : beams * 3 // 4] = np.inf
    spec = LidarSpec(-math.pi, 2 * math.pi / beams, beams, 0.05, 6.0, 5.0)
    lidar = LidarScans(spec, np.arange(n, dtype=np.int64) * 200_000_000, ranges)
    expected = _whole(lidar)
    assert expected >= 30
    monkeypatch.setattr(deg, "FEW_BEAMS_BLOCK", block)
    assert deg.few_beam_scans(lidar) == expected
