"""The differential-drive model of seed 001, with its y-term sign error corrected."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from semslam.core.motion import diff_drive_jacobians, diff_drive_step

travel = st.floats(-0.5, 0.5, allow_nan=False)
heading = st.floats(-math.pi, math.pi, allow_nan=False)


def test_straight_motion_moves_along_the_heading() -> None:
    out = diff_drive_step([1.0, 2.0, math.pi / 2], 0.3, 0.3, 0.5)
    assert np.allclose(out, [1.0, 2.3, math.pi / 2])


def test_turning_on_the_spot_keeps_the_centre() -> None:
    out = diff_drive_step([0.0, 0.0, 0.0], -0.1, 0.1, 0.4)
    assert np.allclose(out[:2], [0.0, 0.0], atol=1e-12)
    assert math.isclose(out[2], 0.5)


def test_quarter_circle_ends_where_geometry_says() -> None:
    # centre radius R: arc length R * pi/2 for the centre; wheels at R -+ w/2
    w, radius = 0.5, 2.0
    left = (radius - w / 2) * math.pi / 2
    right = (radius + w / 2) * math.pi / 2
    out = diff_drive_step([0.0, 0.0, 0.0], left, right, w)
    assert np.allclose(out, [radius, radius, math.pi / 2], atol=1e-12)


@given(travel, travel, heading)
def test_arc_form_tends_to_the_straight_form(l: float, delta_sign: float, th: float) -> None:
    # the corrected y term is continuous at r == l; the seed's form is not
    eps = 1e-7 * (1 if delta_sign >= 0 else -1)
    near = diff_drive_step([0.0, 0.0, th], l, l + eps, 0.5)
    straight = diff_drive_step([0.0, 0.0, th], l, l, 0.5)
    assert np.allclose(near[:2], straight[:2], atol=1e-6)


@given(travel, travel, heading)
def test_jacobians_match_finite_differences(l: float, r: float, th: float) -> None:
    w = 0.5
    pose = np.array([0.3, -0.2, th])
    g_pose, g_ctrl = diff_drive_jacobians(pose, l, r, w)
    h = 1e-6

    def f(p: np.ndarray, ll: float, rr: float) -> np.ndarray:
        return np.asarray(diff_drive_step(p, ll, rr, w))

    base = f(pose, l, r)
    num_pose = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        diff = f(pose + d, l, r) - base
        diff[2] = (diff[2] + math.pi) % (2 * math.pi) - math.pi
        num_pose[:, k] = diff / h
    num_ctrl = np.zeros((3, 2))
    for k, (dl, dr) in enumerate(((h, 0.0), (0.0, h))):
        diff = f(pose, l + dl, r + dr) - base
        diff[2] = (diff[2] + math.pi) % (2 * math.pi) - math.pi
        num_ctrl[:, k] = diff / h
    assert np.allclose(g_pose, num_pose, atol=1e-4)
    # near r == l the control Jacobian uses the first-order straight form
    assert np.allclose(g_ctrl, num_ctrl, atol=2e-3)
