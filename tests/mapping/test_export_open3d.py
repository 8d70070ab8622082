"""The open3d adapter: PLY round trip and planar ICP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapping.errors import MappingError
from mapping.export.open3d_adapter import icp_refine, read_ply, write_ply
from semslam.core.se2 import Pose2


@pytest.mark.parametrize("colours", [True, False])
def test_ply_round_trip(tmp_path: Path, colours: bool) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 20
    rgb = rng.random((500, 3)) if colours else None
    out = write_ply(tmp_path / "p.ply", pts, rgb)
    back, back_rgb = read_ply(out)
    assert np.array_equal(back, pts)
    if colours:
        assert np.abs(back_rgb - rgb).max() <= 0.5 / 255 + 1e-9  # 8-bit colour channels
    else:
        assert back_rgb.shape[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.ply"]


def test_read_ply_of_a_missing_file_fails(tmp_path: Path) -> None:
    with pytest.raises(MappingError, match="no such PLY"):
        read_ply(tmp_path / "none.ply")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icp_refines_a_small_misalignment(seed: int) -> None:
    rng = np.random.default_rng(seed)
    target = rng.uniform(-10, 10, (400, 2))
    truth = Pose2(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi))
    source = truth.inverse().transform_points(target) + rng.normal(0, 0.005, target.shape)
    start = truth.compose(Pose2(0.1, -0.08, math.radians(1.5)))
    est, fitness, rmse = icp_refine(source, target, start, max_distance=0.5)
    d = truth.inverse().compose(est)
    assert math.hypot(d.x, d.y) < 0.01 and abs(d.theta) < math.radians(0.1)
    assert fitness > 0.95 and rmse < 0.02
