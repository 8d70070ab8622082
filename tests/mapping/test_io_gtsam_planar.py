"""GTSAM planar-SLAM text reader: records, shared id space, covariances, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapping.errors import GraphFormatError
from mapping.io import PlanarSlamProblem, load_gtsam_planar, xy_to_range_bearing
from semslam.core.se2 import compose_poses, invert_poses
from tests.conftest import shared_data

COV3 = "0.0001 0 0 4e-06 0 4e-06"


def write(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "p.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


SMALL = [
    f"ODOMETRY 0 1 1.0 0.0 0.1 {COV3}",
    "LANDMARK 1 2 3.0 4.0 0.4 0 0.4",
    f"ODOMETRY 1 3 1.0 0.0 0.1 {COV3}",
    "LANDMARK 3 2 2.0 3.0 0.4 0 0.4",
    "BR 3 7 0.5 6.0 0.01 0.1",
    f"ODOMETRY 3 4 1.0 0.0 0.1 {COV3}",
]


def test_load_gtsam_planar_builds_the_chain_and_sightings(tmp_path: Path) -> None:
    p = load_gtsam_planar(write(tmp_path, SMALL))
    assert isinstance(p, PlanarSlamProblem)
    assert p.pose_ids.tolist() == [0, 1, 3, 4]  # landmark 2 shares the id space
    assert p.landmark_ids.tolist() == [2, 7]
    assert p.sighting_pose.tolist() == [1, 2, 2]
    assert p.sighting_landmark.tolist() == [2, 2, 7]
    np.testing.assert_allclose(p.odometry, [[1.0, 0.0, 0.1]] * 3)
    np.testing.assert_allclose(p.odometry_covariance[0], np.diag([1e-4, 4e-6, 4e-6]))
    np.testing.assert_allclose(p.initial_poses[1], [1.0, 0.0, 0.1])
    np.testing.assert_allclose(p.sighting_range_bearing[0], [5.0, math.atan2(4.0, 3.0)])
    np.testing.assert_allclose(p.sightings_xy()[:2], [[3.0, 4.0], [2.0, 3.0]], atol=1e-12)
    # BR: range 6, bearing 0.5, sigmas (bearing 0.01, range 0.1)
    np.testing.assert_allclose(p.sighting_range_bearing[2], [6.0, 0.5])
    np.testing.assert_allclose(p.sighting_covariance[2], np.diag([0.01, 1e-4]))
    assert p.relative_edges.shape == (0, 2)


def test_xy_covariance_becomes_range_bearing_covariance_to_first_order() -> None:
    xy = np.array([[3.0, 4.0]])
    cov = np.array([[[0.4, 0.1], [0.1, 0.2]]])
    rb, c = xy_to_range_bearing(xy, cov)
    # Monte Carlo of the exact map agrees with J C J^T
    rng = np.random.default_rng(3)
    s = rng.multivariate_normal(xy[0], cov[0] * 1e-4, size=200_000)
    mc = np.cov(np.stack([np.hypot(s[:, 0], s[:, 1]), np.arctan2(s[:, 1], s[:, 0])]))
    np.testing.assert_allclose(c[0] * 1e-4, mc, rtol=0.02, atol=1e-9)
    assert rb[0, 0] == pytest.approx(5.0)
    # isotropic 0.4 at range r: range variance 0.4, bearing variance 0.4 / r^2
    _, iso = xy_to_range_bearing(np.array([[10.0, 0.0]]), np.array([np.eye(2) * 0.4]))
    np.testing.assert_allclose(iso[0], np.diag([0.4, 0.004]))


def test_reversed_odometry_edge_is_inverted(tmp_path: Path) -> None:
    lines = [f"ODOMETRY 1 0 1.0 0.5 0.3 {COV3}", f"ODOMETRY 1 2 1.0 0.0 0.0 {COV3}"]
    p = load_gtsam_planar(write(tmp_path, lines))
    np.testing.assert_allclose(p.odometry[0], invert_poses([1.0, 0.5, 0.3])[0])
    np.testing.assert_allclose(compose_poses(p.odometry[0], [1.0, 0.5, 0.3])[0], 0.0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(p.odometry_covariance[0]) > 0)


def test_extra_odometry_lines_become_relative_constraints(tmp_path: Path) -> None:
    lines = [f"ODOMETRY {k} {k + 1} 1.0 0.0 0.0 {COV3}" for k in range(3)]
    lines.append(f"ODOMETRY 0 3 3.0 0.0 0.0 {COV3}")
    p = load_gtsam_planar(write(tmp_path, lines))
    assert p.relative_edges.tolist() == [[0, 3]]
    np.testing.assert_allclose(p.relative_measurements, [[3.0, 0.0, 0.0]])


@pytest.mark.parametrize(
    ("lines", "match"),
    [
        ([f"ODOMETRY 0 1 1.0 0.0 {COV3}"], r"p\.txt:1: ODOMETRY needs 11 fields, got 10"),
        ([f"ODOMETRY 0 1 1.0 x 0.0 {COV3}"], r"p\.txt:1: ODOMETRY: bad number"),
        ([f"ODOMETRY 0 1 1.0 nan 0.0 {COV3}"], r"p\.txt:1: ODOMETRY: NaN or inf"),
        (
            ["ODOMETRY 0 1 1.0 0 0 0.0001 0 0 -4e-06 0 4e-06"],
            r"p\.txt:1: odometry covariance is not positive definite",
        ),
        ([f"ODOMETRY 0 0 1.0 0 0 {COV3}"], r"p\.txt:1: ODOMETRY from pose 0 to itself"),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", "LANDMARK 1 2 1 1 0.4 1 0.4"],
            r"p\.txt:2: landmark covariance is not positive definite",
        ),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", "LANDMARK 5 2 1 1 0.4 0 0.4"],
            r"p\.txt:2: sighting from pose 5, which does not exist",
        ),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", "LANDMARK 0 1 1 1 0.4 0 0.4"],
            r"p\.txt:2: landmark id 1 is also a pose id",
        ),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", "LANDMARK 0 9 0 0 0.4 0 0.4"],
            r"p\.txt:2: LANDMARK at the pose's origin",
        ),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", "BR 0 9 0.1 -2 0.01 0.1"],
            r"p\.txt:2: BR needs positive range",
        ),
        ([f"ODOMETRY 0 1 1 0 0 {COV3}", "POINT 1 2"], r"p\.txt:2: unknown tag 'POINT'"),
        (
            [f"ODOMETRY 0 1 1 0 0 {COV3}", f"ODOMETRY 2 3 1 0 0 {COV3}"],
            r"p\.txt: disconnected odometry: no ODOMETRY line links pose 1 to pose 2",
        ),
        (["LANDMARK 0 1 1 1 0.4 0 0.4"], r"p\.txt: no ODOMETRY lines"),
    ],
)
def test_load_gtsam_planar_raises_on_bad_input_naming_file_and_line(
    tmp_path: Path, lines: list[str], match: str
) -> None:
    with pytest.raises(GraphFormatError, match=match):
        load_gtsam_planar(write(tmp_path, lines))


def test_load_gtsam_planar_raises_on_missing_file(tmp_path: Path) -> None:
    with pytest.raises(GraphFormatError, match="no such file"):
        load_gtsam_planar(tmp_path / "absent.txt")


def test_load_gtsam_planar_reads_victoria_park() -> None:
    p = load_gtsam_planar(shared_data("victoria_park", "victoria_park.txt"))
    assert p.n_poses == 6969
    assert p.odometry.shape == (6968, 3)
    assert p.sighting_pose.shape == (3640,)
    assert p.landmark_ids.shape == (151,)
    assert not set(p.landmark_ids.tolist()) & set(p.pose_ids.tolist())
    assert np.all(np.diff(p.sighting_pose) >= 0)
    assert p.relative_edges.shape == (0, 2)
