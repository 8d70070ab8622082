"""g2o SE2 pose-graph files.

Lines (ids are arbitrary non-negative ints, one id space for poses and landmarks):

- ``VERTEX_SE2 id x y theta``, ``VERTEX_XY id x y``;
- ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``: pose ``j`` in pose ``i``'s frame and
  the upper triangle of the 3x3 information matrix (x, y, theta);
- ``EDGE_SE2_XY i l dx dy I11 I12 I22``: landmark ``l`` in pose ``i``'s frame;
- ``FIX id``: the pose is held fixed (the solver anchors it with a tight prior).

Without VERTEX_SE2 lines the poses are initialised along a spanning tree of the edges,
odometry-chain edges (``j`` the next id after ``i``) first; landmarks without VERTEX_XY
lines from their first sighting. A graph that does not connect every pose is an error.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.errors import GraphFormatError
from mapping.io._text import check_pd, numbers, read_lines, symmetric
from semslam.core.atomic import atomic_write_bytes
from semslam.core.checks import freeze_array_fields
from semslam.core.se2 import between_poses, compose_poses, transform_points_batch, wrap_angle
from semslam.core.types import FloatArray, IntArray

__all__ = ["PoseGraphProblem", "load_g2o", "spanning_tree_poses", "write_g2o"]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@dataclass(frozen=True, slots=True)
class PoseGraphProblem:
    """A 2D pose graph with optional point landmarks, in dense indices.

    ``vertex_ids`` (N,) file ids (sorted); ``initial_poses`` (N, 3); ``has_vertices``: the
    file gave VERTEX_SE2 values (else ``initial_poses`` come from a spanning tree);
    ``edges`` (E, 2) pose indices with ``measurements`` (E, 3) ``i_from_j`` and
    ``information`` (E, 3, 3); ``landmark_ids`` (L,), ``landmark_initial`` (L, 2);
    ``landmark_edges`` (M, 2) ``[pose index, landmark index]`` with
    ``landmark_measurements`` (M, 2) and ``landmark_information`` (M, 2, 2);
    ``fixed`` (K,) pose indices held fixed.
    """

    source: str
    vertex_ids: IntArray
    initial_poses: FloatArray
    has_vertices: bool
    edges: IntArray
    measurements: FloatArray
    information: FloatArray
    landmark_ids: IntArray
    landmark_initial: FloatArray
    landmark_edges: IntArray
    landmark_measurements: FloatArray
    landmark_information: FloatArray
    fixed: IntArray

    def __post_init__(self) -> None:
        freeze_array_fields(self)

    @property
    def n_poses(self) -> int:
        return int(self.vertex_ids.shape[0])

    def with_initial(self, poses: FloatArray) -> PoseGraphProblem:
        """The same problem starting from other initial poses (``(N, 3)``)."""
        p = np.asarray(poses, dtype=np.float64)
        if p.shape != (self.n_poses, 3):
            raise ValueError(f"initial poses: expected shape ({self.n_poses}, 3), got {p.shape}")
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        fields["initial_poses"] = p.copy()
        return PoseGraphProblem(**fields)


def spanning_tree_poses(n: int, edges: IntArray, measurements: FloatArray) -> FloatArray | None:
    """Poses along a BFS spanning tree from pose 0 (chain edges ``k -> k+1`` preferred);
    ``None`` when the edges do not connect all ``n`` poses."""
    poses = np.full((n, 3), np.nan)
    if n == 0:
        return poses
    poses[0] = 0.0
    adjacency: list[list[tuple[int, int, bool]]] = [[] for _ in range(n)]
    for e, (a, b) in enumerate(edges):
        adjacency[int(a)].append((int(b), e, True))
        adjacency[int(b)].append((int(a), e, False))
    seen = np.zeros(n, bool)
    seen[0] = True
    # chain first: follow k -> k+1 edges while they exist
    chain = {(int(a), int(b)): e for e, (a, b) in enumerate(edges) if b == a + 1}
    for k in range(n - 1):
        ce = chain.get((k, k + 1))
        if ce is None or not seen[k]:
            continue
        poses[k + 1] = compose_poses(poses[k], measurements[ce])[0]
        seen[k + 1] = True
    queue = deque(int(k) for k in np.flatnonzero(seen))
    while queue:
        k = queue.popleft()
        for other, e, forward in adjacency[k]:
            if seen[other]:
                continue
            m = measurements[e]
            if forward:
                poses[other] = compose_poses(poses[k], m)[0]
            else:
                poses[other] = compose_poses(poses[k], _inverse(m))[0]
            seen[other] = True
            queue.append(other)
    return poses if bool(seen.all()) else None


def _inverse(m: FloatArray) -> FloatArray:
    c, s = math.cos(m[2]), math.sin(m[2])
    return np.array([-c * m[0] - s * m[1], s * m[0] - c * m[1], -m[2]])


def load_g2o(path: str | Path) -> PoseGraphProblem:
    """Read a g2o SE2 file; :class:`GraphFormatError` names file and line on bad input."""
    src = str(path)
    vertices: dict[int, tuple[int, FloatArray]] = {}
    points: dict[int, tuple[int, FloatArray]] = {}
    edges: list[tuple[int, int, int, FloatArray, FloatArray]] = []
    xy_edges: list[tuple[int, int, int, FloatArray, FloatArray]] = []
    fixed: list[tuple[int, int]] = []
    for number, tokens in read_lines(path):
        tag = tokens[0]
        if tag == "VERTEX_SE2":
            (i,), f = numbers(src, number, tokens, 1, 3)
            if i in vertices or i in points:
                raise GraphFormatError(f"{src}:{number}: vertex {i} defined twice")
            f[2] = float(wrap_angle(f[2]))
            vertices[i] = (number, f)
        elif tag == "VERTEX_XY":
            (i,), f = numbers(src, number, tokens, 1, 2)
            if i in vertices or i in points:
                raise GraphFormatError(f"{src}:{number}: vertex {i} defined twice")
            points[i] = (number, f)
        elif tag == "EDGE_SE2":
            (i, j), f = numbers(src, number, tokens, 2, 9)
            if i == j:
                raise GraphFormatError(f"{src}:{number}: EDGE_SE2 from vertex {i} to itself")
            info = symmetric(f[3:], 3)
            check_pd(src, number, info, "information matrix")
            edges.append((number, i, j, f[:3].copy(), info))
        elif tag == "EDGE_SE2_XY":
            (i, j), f = numbers(src, number, tokens, 2, 5)
            info = symmetric(f[2:], 2)
            check_pd(src, number, info, "information matrix")
            xy_edges.append((number, i, j, f[:2].copy(), info))
        elif tag == "FIX":
            if len(tokens) < 2:
                raise GraphFormatError(f"{src}:{number}: FIX needs a vertex id")
            for t in tokens[1:]:
                try:
                    fixed.append((number, int(t)))
                except ValueError:
                    raise GraphFormatError(f"{src}:{number}: FIX: bad id {t!r}") from None
        else:
            raise GraphFormatError(f"{src}:{number}: unknown tag {tag!r}")
    if not edges and not vertices:
        raise GraphFormatError(f"{src}: no VERTEX_SE2 or EDGE_SE2 lines")
    has_vertices = bool(vertices)
    if has_vertices:
        ids = np.array(sorted(vertices), np.int64)
    else:
        ids = np.unique(np.array([[i, j] for _, i, j, _, _ in edges], np.int64).reshape(-1))
    index = {int(v): k for k, v in enumerate(ids)}
    n = ids.shape[0]
    e_idx = np.zeros((len(edges), 2), np.int64)
    for k, (number, i, j, _, _) in enumerate(edges):
        for v in (i, j):
            if v not in index:
                what = "a landmark" if v in points else "a pose that does not exist"
                raise GraphFormatError(f"{src}:{number}: EDGE_SE2 references {what} ({v})")
        e_idx[k] = (index[i], index[j])
    meas = np.array([m for _, _, _, m, _ in edges]).reshape(-1, 3)
    info = np.array([m for _, _, _, _, m in edges]).reshape(-1, 3, 3)
    tree = spanning_tree_poses(n, e_idx, meas)
    if tree is None:
        reached = _reachable(n, e_idx)
        lost = int(np.flatnonzero(~reached)[0])
        line = next(
            (num for num, i, j, _, _ in edges if ids[lost] in (i, j)),
            vertices.get(int(ids[lost]), (0, None))[0],
        )
        raise GraphFormatError(
            f"{src}:{line}: disconnected graph: pose {ids[lost]} is not linked to pose {ids[0]} "
            f"({int((~reached).sum())} of {n} poses unreachable)"
        )
    initial = np.array([vertices[int(v)][1] for v in ids]) if has_vertices else tree
    # landmarks
    lm_ids_list: list[int] = []
    lm_index: dict[int, int] = {}
    for v in sorted(points):
        lm_index[v] = len(lm_ids_list)
        lm_ids_list.append(v)
    for number, i, j, _, _ in xy_edges:
        if i not in index:
            raise GraphFormatError(
                f"{src}:{number}: EDGE_SE2_XY from pose {i}, which does not exist"
            )
        if j in index:
            raise GraphFormatError(f"{src}:{number}: EDGE_SE2_XY: {j} is a pose, not a landmark")
        if j not in lm_index:
            if points:
                raise GraphFormatError(
                    f"{src}:{number}: EDGE_SE2_XY references landmark {j}, which has no VERTEX_XY"
                )
            lm_index[j] = len(lm_ids_list)
            lm_ids_list.append(j)
    lm_edges = np.array([(index[i], lm_index[j]) for _, i, j, _, _ in xy_edges], np.int64)
    lm_edges = lm_edges.reshape(-1, 2)
    lm_meas = np.array([m for _, _, _, m, _ in xy_edges]).reshape(-1, 2)
    lm_info = np.array([m for _, _, _, _, m in xy_edges]).reshape(-1, 2, 2)
    lm_init = np.full((len(lm_ids_list), 2), np.nan)
    for v, (_, xy) in points.items():
        lm_init[lm_index[v]] = xy
    for k in range(lm_edges.shape[0]):
        li = lm_edges[k, 1]
        if np.isnan(lm_init[li, 0]):
            lm_init[li] = transform_points_batch(initial[lm_edges[k, 0]], lm_meas[k][None])[0]
    unseen = np.flatnonzero(np.isnan(lm_init[:, 0]))
    if unseen.size:
        log.warning("%s: %d landmarks have no sighting; kept at their VERTEX_XY", src, unseen.size)
    fixed_idx = []
    for number, v in fixed:
        if v not in index:
            raise GraphFormatError(f"{src}:{number}: FIX of vertex {v}, which is not a pose")
        fixed_idx.append(index[v])
    return PoseGraphProblem(
        source=src,
        vertex_ids=ids,
        initial_poses=np.asarray(initial, dtype=np.float64).reshape(n, 3),
        has_vertices=has_vertices,
        edges=e_idx,
        measurements=meas,
        information=info,
        landmark_ids=np.array(lm_ids_list, np.int64),
        landmark_initial=lm_init,
        landmark_edges=lm_edges,
        landmark_measurements=lm_meas,
        landmark_information=lm_info,
        fixed=np.array(sorted(set(fixed_idx)), np.int64),
    )


def _reachable(n: int, edges: IntArray) -> np.ndarray:
    adjacency: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        adjacency[int(a)].append(int(b))
        adjacency[int(b)].append(int(a))
    seen = np.zeros(n, bool)
    seen[0] = True
    queue = deque([0])
    while queue:
        k = queue.popleft()
        for o in adjacency[k]:
            if not seen[o]:
                seen[o] = True
                queue.append(o)
    return seen


def relative_errors(problem: PoseGraphProblem, poses: FloatArray) -> FloatArray:
    """g2o EDGE_SE2 error ``t2v(Z^-1 (X_i^-1 X_j))`` per edge, ``(E, 3)``."""
    p = np.asarray(poses, dtype=np.float64)
    i, j = problem.edges[:, 0], problem.edges[:, 1]
    pred = between_poses(p[i], p[j])
    return between_poses(problem.measurements, pred)


def _f(v: float) -> str:
    return repr(float(v))


def _upper(m: FloatArray) -> list[float]:
    n = m.shape[0]
    return [float(v) for v in m[np.triu_indices(n)]]


def write_g2o(path: str | Path, problem: PoseGraphProblem, poses: FloatArray | None = None) -> None:
    """Write ``problem`` (vertices at ``poses`` or its initial poses) as a g2o SE2 file,
    atomically; ``load_g2o`` reads it back to the same records."""
    p = problem.initial_poses if poses is None else np.asarray(poses, dtype=np.float64)
    if p.shape != (problem.n_poses, 3):
        raise GraphFormatError(f"{path}: poses must have shape ({problem.n_poses}, 3)")
    ids = problem.vertex_ids
    lm = problem.landmark_initial
    lines = [
        f"VERTEX_SE2 {ids[k]} {_f(p[k, 0])} {_f(p[k, 1])} {_f(p[k, 2])}" for k in range(len(p))
    ]
    lines += [
        f"VERTEX_XY {lid} {_f(lm[k, 0])} {_f(lm[k, 1])}"
        for k, lid in enumerate(problem.landmark_ids)
    ]
    for e, (a, b) in enumerate(problem.edges):
        m = problem.measurements[e]
        fields = [repr(float(v)) for v in m] + [repr(v) for v in _upper(problem.information[e])]
        lines.append(f"EDGE_SE2 {ids[a]} {ids[b]} " + " ".join(fields))
    for e, (a, li) in enumerate(problem.landmark_edges):
        m = problem.landmark_measurements[e]
        fields = [repr(float(v)) for v in m]
        fields += [repr(v) for v in _upper(problem.landmark_information[e])]
        lines.append(f"EDGE_SE2_XY {ids[a]} {problem.landmark_ids[li]} " + " ".join(fields))
    lines += [f"FIX {ids[k]}" for k in problem.fixed]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode("utf-8"))
