"""Property tests of the SE(2) group laws and angle wrapping."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from semslam.core.se2 import (
    Pose2,
    between_poses,
    compose_poses,
    fit_points,
    invert_poses,
    transform_points_batch,
    wrap,
    wrap_angle,
)

coord = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
poses = st.builds(Pose2, coord, coord, angle)


def close(a: Pose2, b: Pose2, tol: float = 1e-6) -> bool:
    return (
        abs(a.x - b.x) < tol * (1 + abs(a.x))
        and abs(a.y - b.y) < tol * (1 + abs(a.y))
        and abs(float(wrap_angle(a.theta - b.theta))) < 1e-9
    )


@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_angle_lands_in_half_open_interval(a: float) -> None:
    w = float(wrap_angle(a))
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-6)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-6)


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_scalar_wrap_is_wrap_angle_bit_for_bit(a: float) -> None:
    # Pose2 wraps with the scalar form; it must not drift from the array form
    with np.errstate(invalid="ignore"):  # np.mod of an infinity warns, Python's % does not
        ref = float(wrap_angle(a))
    w = wrap(a)
    assert (math.isnan(w) and math.isnan(ref)) or (
        w == ref and math.copysign(1.0, w) == math.copysign(1.0, ref)
    )


def test_scalar_wrap_at_the_interval_edges() -> None:
    below = math.nextafter(-math.pi, -math.inf)
    for a in (math.pi, -math.pi, below, 0.0, -0.0, 2 * math.pi, -3 * math.pi, 1e300, -5e-324):
        assert wrap(a) == float(wrap_angle(a)), a
        assert -math.pi <= wrap(a) < math.pi


def test_wrap_angle_maps_pi_to_minus_pi() -> None:
    assert float(wrap_angle(math.pi)) == -math.pi
    assert float(wrap_angle(-math.pi)) == -math.pi


@given(poses, poses, poses)
def test_compose_is_associative(a: Pose2, b: Pose2, c: Pose2) -> None:
    assert close((a @ b) @ c, a @ (b @ c), tol=1e-6)


@given(poses)
def test_inverse_composes_to_identity(a: Pose2) -> None:
    assert close(a @ a.inverse(), Pose2.identity(), tol=1e-6)
    assert close(a.inverse() @ a, Pose2.identity(), tol=1e-6)


@given(poses, poses)
def test_between_recovers_the_relative_motion(a: Pose2, b: Pose2) -> None:
    assert close(a @ a.between(b), b, tol=1e-6)


@given(poses)
def test_matrix_round_trip(a: Pose2) -> None:
    assert close(Pose2.from_matrix(a.as_matrix()), a, tol=1e-9)


@given(poses, poses)
def test_compose_matches_matrix_product(a: Pose2, b: Pose2) -> None:
    assert np.allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-6, rtol=1e-9)


@given(poses, st.lists(st.tuples(coord, coord), min_size=1, max_size=5))
def test_transform_points_is_inverted_by_the_inverse(
    a: Pose2, pts: list[tuple[float, float]]
) -> None:
    p = np.array(pts)
    back = a.inverse().transform_points(a.transform_points(p))
    assert np.allclose(back, p, atol=1e-6)


def test_batch_functions_agree_with_pose2() -> None:
    rng = np.random.default_rng(1)
    a = rng.uniform(-5, 5, (20, 3))
    b = rng.uniform(-5, 5, (20, 3))
    c = compose_poses(a, b)
    inv = invert_poses(a)
    rel = between_poses(a, b)
    pts = transform_points_batch(a, b[:, :2])
    for i in range(20):
        pa, pb = Pose2.from_array(a[i]), Pose2.from_array(b[i])
        assert close(Pose2.from_array(c[i]), pa @ pb)
        assert close(Pose2.from_array(inv[i]), pa.inverse())
        assert close(Pose2.from_array(rel[i]), pa.between(pb))
        assert np.allclose(pts[i], pa.transform_points(b[i : i + 1, :2])[0])


def test_pose_rejects_non_finite_values() -> None:
    import pytest

    with pytest.raises(ValueError, match="finite"):
        Pose2(float("nan"), 0.0, 0.0)


@given(poses, st.floats(0.5, 2.0), st.integers(0, 2**32 - 1))
def test_fit_points_recovers_a_rigid_motion_and_a_similarity(t: Pose2, k: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-20, 20, (12, 2))
    dst = t.transform_points(src)
    fit, s = fit_points(src, dst)
    assert close(fit, t) and s == 1.0
    scaled = t.transform_points(k * src)
    fit, s = fit_points(src, scaled, scale=True)
    assert close(fit, t) and math.isclose(s, k, rel_tol=1e-9)
    # the scale is clamped when asked, and a rigid fit ignores it
    _, s = fit_points(src, scaled, scale=True, max_scale_error=0.01)
    assert 0.99 <= s <= 1.01


def test_fit_points_weights_silence_outliers_and_degenerate_sets_keep_unit_scale() -> None:
    rng = np.random.default_rng(3)
    t = Pose2(1.0, -2.0, 0.7)
    src = rng.uniform(-5, 5, (10, 2))
    dst = t.transform_points(src)
    dst[:3] += rng.uniform(5, 10, (3, 2))  # three gross outliers
    w = np.r_[np.zeros(3), np.ones(7)]
    fit, _ = fit_points(src, dst, w)
    assert close(fit, t)
    unweighted, _ = fit_points(src, dst)
    assert not close(unweighted, t, tol=1e-3)
    same = np.ones((4, 2))
    _, s = fit_points(same, same + 1.0, scale=True)
    assert s == 1.0
