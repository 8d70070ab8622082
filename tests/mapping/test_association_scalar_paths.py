"""The associator's scalar shortcuts give the batch functions' numbers bit for bit: single
poses composed and inverted in Python floats (``_compose``, ``_invert``) against
``compose_poses`` / ``invert_poses`` / ``between_poses``, and the sightings' records built
without the constructors' checks against the checked constructors."""

from __future__ import annotations

import numpy as np

from mapping.association import Associator, _compose, _invert, points_to_world
from mapping.config import AssociationConfig, NoiseConfig
from semslam.core.observations import LineObservations, PointObservations
from semslam.core.se2 import between_poses, compose_poses, invert_poses


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    p = np.column_stack([rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-4, 4, n)])
    # headings at and around the wrap points too
    p[: n // 10, 2] = rng.choice(
        [np.pi, -np.pi, np.nextafter(np.pi, 0), -np.nextafter(np.pi, 0)], n // 10
    )
    return p


def test_scalar_compose_and_invert_equal_the_batch_functions_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    a, b = _poses(rng, 4000), _poses(rng, 4000)
    for i in range(a.shape[0]):
        pa, pb = a[i].tolist(), b[i].tolist()
        assert np.array_equal(np.array(_compose(pa, pb)), compose_poses(a[i], b[i])[0])
        assert np.array_equal(np.array(_invert(pa)), invert_poses(a[i])[0])
        assert np.array_equal(np.array(_compose(_invert(pa), pb)), between_poses(a[i], b[i])[0])


def _rows_of(obs: PointObservations | LineObservations) -> list[tuple[object, ...]]:
    if isinstance(obs, PointObservations):
        return [
            (int(obs.kind[i]), obs.range[i], obs.bearing[i], obs.radius[i], obs.covariance[i])
            for i in range(len(obs))
        ]
    return [
        (obs.rho[i], obs.alpha[i], obs.endpoints[i], obs.covariance[i]) for i in range(len(obs))
    ]


def test_sightings_records_equal_the_checked_constructors() -> None:
    rng = np.random.default_rng(2)
    n = 7
    cov = rng.normal(size=(n, 2, 2))
    pts = PointObservations(
        rng.integers(0, 2, n).astype(np.int8),
        rng.uniform(0.5, 6, n),
        rng.uniform(-3.2, 3.2, n),
        rng.uniform(0, 0.4, n),
        cov @ cov.transpose(0, 2, 1),
    )
    ends = rng.normal(size=(n, 2, 2))
    lns = LineObservations(
        rng.uniform(0, 5, n), rng.uniform(-3.2, 3.2, n), ends, cov @ cov.transpose(0, 2, 1)
    )
    poses = rng.integers(0, 4, n).tolist()
    assoc = Associator(AssociationConfig(), NoiseConfig())
    got = assoc._sightings(
        {0: poses, 1: poses[::-1]},
        {0: list(range(n)), 1: list(range(n, 2 * n))},
        {0: _rows_of(pts), 1: _rows_of(lns)},
    )
    po = np.argsort(np.asarray(poses), kind="stable")
    lo = np.argsort(np.asarray(poses[::-1]), kind="stable")
    want_p = PointObservations(
        pts.kind[po], pts.range[po], pts.bearing[po], pts.radius[po], pts.covariance[po]
    )
    want_l = LineObservations(lns.rho[lo], lns.alpha[lo], lns.endpoints[lo], lns.covariance[lo])
    for name in ("kind", "range", "bearing", "radius", "covariance"):
        a, b = getattr(got.points, name), getattr(want_p, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
        assert not a.flags.writeable
    for name in ("rho", "alpha", "endpoints", "covariance"):
        a, b = getattr(got.lines, name), getattr(want_l, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert np.array_equal(got.point_ids, np.arange(n)[po])
    assert np.array_equal(got.line_ids, np.arange(n, 2 * n)[lo])


def _points_to_world_stacked(pose, pose_cov, z, r_cov):  # type: ignore[no-untyped-def]
    """``points_to_world`` with its Jacobian built by nested stacks, as it was."""
    a = pose[2] + z[:, 1]
    c, s = np.cos(a), np.sin(a)
    p = np.stack([pose[0] + z[:, 0] * c, pose[1] + z[:, 0] * s], axis=1)
    g_pose = np.zeros((z.shape[0], 2, 3))
    g_pose[:, 0, 0] = g_pose[:, 1, 1] = 1.0
    g_pose[:, 0, 2], g_pose[:, 1, 2] = -z[:, 0] * s, z[:, 0] * c
    g_z = np.stack([np.stack([c, -z[:, 0] * s], 1), np.stack([s, z[:, 0] * c], 1)], 1)
    cov = g_pose @ pose_cov @ g_pose.transpose(0, 2, 1) + g_z @ r_cov @ g_z.transpose(0, 2, 1)
    return p, cov


def test_points_to_world_equals_the_stacked_jacobian_form_bit_for_bit() -> None:
    rng = np.random.default_rng(9)
    for m in (1, 2, 3, 7, 40):
        for _ in range(50):
            pose = rng.normal(0, 10, 3)
            l = rng.normal(size=(3, 3))
            z = np.column_stack([rng.uniform(0.2, 30, m), rng.uniform(-np.pi, np.pi, m)])
            r = rng.normal(size=(m, 2, 2))
            got = points_to_world(pose, l @ l.T, z, r @ r.transpose(0, 2, 1))
            want = _points_to_world_stacked(pose, l @ l.T, z, r @ r.transpose(0, 2, 1))
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def _same_line_clusters_reference(
    assoc: Associator, z: np.ndarray, r_cov: np.ndarray
) -> np.ndarray:
    """``_same_line_clusters`` as it was: pairs from np.argwhere, labels by np.unique."""
    from mapping.association import _mahalanobis2
    from semslam.core.se2 import wrap_angle

    m = z.shape[0]
    parent = list(range(m))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if m > 1:
        nu = z[:, None, :] - z[None, :, :]
        nu[..., 1] = wrap_angle(nu[..., 1])
        flip = z[:, None, :] + z[None, :, :] * np.array([1.0, 0.0])
        flip[..., 1] = wrap_angle(nu[..., 1] + np.pi)
        s = r_cov[:, None] + r_cov[None, :]
        d2 = np.minimum(_mahalanobis2(nu, s), _mahalanobis2(flip, s))
        for i, j in np.argwhere(np.triu(d2 < assoc._gate2, 1)):
            parent[root(int(i))] = root(int(j))
    _, cluster = np.unique([root(i) for i in range(m)], return_inverse=True)
    return np.asarray(cluster, np.int64).reshape(-1)


def test_same_line_clusters_equal_the_unique_based_labels() -> None:
    rng = np.random.default_rng(4)
    assoc = Associator(AssociationConfig(), NoiseConfig())
    merged = 0
    for _ in range(500):
        m = int(rng.integers(1, 9))
        base = np.column_stack([rng.uniform(0, 4, 3), rng.uniform(-np.pi, np.pi, 3)])
        z = base[rng.integers(0, 3, m)] + rng.normal(0, [0.02, 0.01], (m, 2))
        z[:, 0] = np.abs(z[:, 0])
        r_cov = np.tile(np.diag([0.03**2, 0.01**2]), (m, 1, 1))
        got = assoc._same_line_clusters(z, r_cov)
        want = _same_line_clusters_reference(assoc, z, r_cov)
        assert got.dtype == np.int64 and np.array_equal(got, want)
        merged += m - int(got.max()) - 1
    assert merged > 100  # rows of one line were joined, not only singletons compared
