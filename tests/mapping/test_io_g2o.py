"""g2o SE2 reader (and writer): records, initialisation, every kind of bad input."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from mapping.errors import GraphFormatError
from mapping.io import PoseGraphProblem, load_g2o, write_g2o
from semslam.core.se2 import between_poses, compose_poses, wrap_angle
from tests.conftest import shared_data

INFO = "500 0 0 500 0 1000"
SQUARE = np.array(
    [[0.0, 0.0, 0.0], [2.0, 0.0, math.pi / 2], [2.0, 2.0, math.pi], [0.0, 2.0, -math.pi / 2]]
)


def assert_poses_close(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> None:
    np.testing.assert_allclose(a[:, :2], b[:, :2], atol=tol)
    np.testing.assert_allclose(wrap_angle(a[:, 2] - b[:, 2]), 0.0, atol=tol)


def square_edges(poses: np.ndarray) -> list[str]:
    lines = []
    pairs = [(0, 1), (1, 2), (2, 3), (3, 0)]
    for i, j in pairs:
        m = between_poses(poses[i], poses[j])[0]
        lines.append(f"EDGE_SE2 {10 + i} {10 + j} {m[0]:.17g} {m[1]:.17g} {m[2]:.17g} {INFO}")
    return lines


def write(tmp_path: Path, lines: list[str], name: str = "g.g2o") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_load_g2o_without_vertices_initialises_along_the_odometry_chain(tmp_path: Path) -> None:
    p = load_g2o(write(tmp_path, ["# a comment", *square_edges(SQUARE)]))
    assert isinstance(p, PoseGraphProblem)
    assert not p.has_vertices
    assert p.vertex_ids.tolist() == [10, 11, 12, 13]
    assert p.edges.tolist() == [[0, 1], [1, 2], [2, 3], [3, 0]]
    assert_poses_close(p.initial_poses, SQUARE)
    np.testing.assert_allclose(p.information[0], np.diag([500.0, 500.0, 1000.0]))
    assert not p.initial_poses.flags.writeable


def test_load_g2o_initialises_by_spanning_tree_when_the_chain_is_broken(tmp_path: Path) -> None:
    # 10 -> 11, 10 -> 12 (no 11 -> 12 edge), 13 -> 12 given backwards
    m01 = between_poses(SQUARE[0], SQUARE[1])[0]
    m02 = between_poses(SQUARE[0], SQUARE[2])[0]
    m32 = between_poses(SQUARE[3], SQUARE[2])[0]
    lines = [
        f"EDGE_SE2 10 11 {m01[0]} {m01[1]} {m01[2]} {INFO}",
        f"EDGE_SE2 10 12 {m02[0]} {m02[1]} {m02[2]} {INFO}",
        f"EDGE_SE2 13 12 {m32[0]} {m32[1]} {m32[2]} {INFO}",
    ]
    p = load_g2o(write(tmp_path, lines))
    assert_poses_close(p.initial_poses, SQUARE)


def test_load_g2o_reads_vertices_landmarks_and_fix(tmp_path: Path) -> None:
    lines = [f"VERTEX_SE2 {10 + k} {x} {y} {t}" for k, (x, y, t) in enumerate(SQUARE)]
    lines += ["VERTEX_XY 99 1.0 1.0", *square_edges(SQUARE)]
    lines += [
        "EDGE_SE2_XY 10 99 1.0 1.0 100 0 100",
        "EDGE_SE2_XY 12 99 1.0 1.0 100 0 100",
        "FIX 10",
    ]
    p = load_g2o(write(tmp_path, lines))
    assert p.has_vertices
    assert p.landmark_ids.tolist() == [99]
    assert p.landmark_edges.tolist() == [[0, 0], [2, 0]]
    np.testing.assert_allclose(p.landmark_initial, [[1.0, 1.0]])
    assert p.fixed.tolist() == [0]


def test_write_g2o_round_trips_every_record(tmp_path: Path) -> None:
    lines = [*square_edges(SQUARE), "EDGE_SE2_XY 11 99 0.5 -0.25 80 3 90", "FIX 12"]
    first = load_g2o(write(tmp_path, lines))
    out = tmp_path / "out.g2o"
    write_g2o(out, first)
    again = load_g2o(out)
    assert again.has_vertices
    for name in PoseGraphProblem.__dataclass_fields__:
        if name in ("source", "has_vertices"):
            continue
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)


def test_load_g2o_reads_gzip(tmp_path: Path) -> None:
    path = tmp_path / "g.g2o.gz"
    path.write_bytes(gzip.compress(("\n".join(square_edges(SQUARE)) + "\n").encode()))
    assert load_g2o(path).n_poses == 4


@pytest.mark.parametrize(
    ("lines", "match"),
    [
        (["EDGE_SE2 0 1 1 0 0 1 0 0 1 0"], r"g\.g2o:1: EDGE_SE2 needs 11 fields, got 10"),
        (["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7"], r"g\.g2o:1: EDGE_SE2 needs 11 fields"),
        (["EDGE_SE2 0 1 1 zero 0 1 0 0 1 0 1"], r"g\.g2o:1: EDGE_SE2: bad number"),
        (["EDGE_SE2 0 1 1 nan 0 1 0 0 1 0 1"], r"g\.g2o:1: EDGE_SE2: NaN or inf"),
        (["EDGE_SE2 0 1 1 0 inf 1 0 0 1 0 1"], r"g\.g2o:1: EDGE_SE2: NaN or inf"),
        (["EDGE_SE2 -1 1 1 0 0 1 0 0 1 0 1"], r"g\.g2o:1: EDGE_SE2: negative id"),
        (["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", "EDGE_SE3:QUAT 0 1"], r"g\.g2o:2: unknown tag"),
        (["EDGE_SE2 0 1 1 0 0 1 0 0 -1 0 1"], r"g\.g2o:1: information matrix is not positive"),
        (["EDGE_SE2 0 1 1 0 0 1 2 0 1 0 1"], r"g\.g2o:1: information matrix is not positive"),
        (["EDGE_SE2 0 0 1 0 0 1 0 0 1 0 1"], r"g\.g2o:1: EDGE_SE2 from vertex 0 to itself"),
        (
            ["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1 0 0", "EDGE_SE2 0 2 1 0 0 1 0 0 1 0 1"],
            r"g\.g2o:3: EDGE_SE2 references a pose that does not exist \(2\)",
        ),
        (["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 0 1 0 0"], r"g\.g2o:2: vertex 0 defined twice"),
        (
            ["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", "EDGE_SE2 2 3 1 0 0 1 0 0 1 0 1"],
            r"g\.g2o:2: disconnected graph: pose 2 is not linked to pose 0 \(2 of 4",
        ),
        (
            ["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", "EDGE_SE2_XY 5 9 1 0 1 0 1"],
            r"g\.g2o:2: EDGE_SE2_XY from pose 5, which does not exist",
        ),
        (
            ["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", "EDGE_SE2_XY 0 1 1 0 1 0 1"],
            r"g\.g2o:2: EDGE_SE2_XY: 1 is a pose",
        ),
        (["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", "FIX 7"], r"g\.g2o:2: FIX of vertex 7"),
        (["# only a comment"], r"g\.g2o: no VERTEX_SE2 or EDGE_SE2 lines"),
    ],
)
def test_load_g2o_raises_on_bad_input_naming_file_and_line(
    tmp_path: Path, lines: list[str], match: str
) -> None:
    with pytest.raises(GraphFormatError, match=match):
        load_g2o(write(tmp_path, lines))


def test_load_g2o_raises_on_missing_file(tmp_path: Path) -> None:
    with pytest.raises(GraphFormatError, match="no such file"):
        load_g2o(tmp_path / "absent.g2o")


def test_load_g2o_raises_on_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "g.g2o"
    path.write_bytes(b"\xff\xfe\x00EDGE")
    with pytest.raises(GraphFormatError, match="not a text file"):
        load_g2o(path)


def test_load_g2o_reads_the_csail_and_manhattan_benchmarks() -> None:
    csail = load_g2o(shared_data("g2o", "CSAIL.g2o"))
    assert (csail.n_poses, csail.edges.shape[0]) == (1045, 1172)
    manhattan = load_g2o(shared_data("g2o", "manhattan.g2o"))
    assert (manhattan.n_poses, manhattan.edges.shape[0]) == (3500, 5453)
    # initial poses chain the odometry exactly
    chain = compose_poses(manhattan.initial_poses[:-1], manhattan.measurements[:3499])
    first = manhattan.edges[:3499]
    assert np.all(first[:, 1] == first[:, 0] + 1)
    np.testing.assert_allclose(chain[:, :2], manhattan.initial_poses[1:, :2], atol=1e-6)
