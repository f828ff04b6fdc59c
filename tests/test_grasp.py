from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from graspbag.core.grasp import Grasp, angle_difference, wrap_angle

coords = st.floats(-1000, 1000, allow_nan=False)
angles = st.floats(-10, 10, allow_nan=False)
sizes = st.floats(0.5, 300, allow_nan=False)
grasps = st.builds(Grasp, x_px=coords, y_px=coords, theta_rad=angles, h_px=sizes, w_px=sizes)


@given(angles)
def test_wrap_angle_is_half_open_and_pi_periodic(theta: float) -> None:
    w = wrap_angle(theta)
    assert -math.pi / 2 <= w < math.pi / 2
    assert angle_difference(w, theta) < 1e-9
    assert angle_difference(wrap_angle(theta + math.pi), w) < 1e-9


@given(angles, angles)
def test_angle_difference_is_symmetric_and_bounded(a: float, b: float) -> None:
    d = angle_difference(a, b)
    assert 0 <= d <= math.pi / 2 + 1e-12
    assert d == pytest.approx(angle_difference(b, a), abs=1e-12)
    assert angle_difference(a, b + math.pi) == pytest.approx(d, abs=1e-9)


def test_angle_difference_examples() -> None:
    assert math.degrees(angle_difference(math.radians(85), math.radians(-85))) == pytest.approx(10)
    assert math.degrees(angle_difference(0, math.radians(90))) == pytest.approx(90)


@given(grasps)
def test_corners_round_trip(g: Grasp) -> None:
    back = Grasp.from_corners(g.corners())
    assert back.x_px == pytest.approx(g.x_px, abs=1e-6)
    assert back.y_px == pytest.approx(g.y_px, abs=1e-6)
    assert back.h_px == pytest.approx(g.h_px, rel=1e-9, abs=1e-6)
    assert back.w_px == pytest.approx(g.w_px, rel=1e-9, abs=1e-6)
    assert angle_difference(back.theta_rad, g.theta_rad) < 1e-9


@given(grasps)
def test_theta_and_theta_plus_pi_are_the_same_grasp(g: Grasp) -> None:
    turned = Grasp(g.x_px, g.y_px, g.theta_rad + math.pi, g.h_px, g.w_px)
    assert angle_difference(turned.theta_rad, g.theta_rad) < 1e-9
    # Same rectangle as a point set: the corner sets agree up to order.
    a = sorted(map(tuple, np.round(g.corners(), 6)))
    b = sorted(map(tuple, np.round(turned.corners(), 6)))
    assert np.allclose(a, b, atol=1e-5)


def test_cornell_edge_convention() -> None:
    # p0→p1 is the jaw-closing direction; p1–p2 and p3–p0 are the plates (docs/design.md).
    corners = [(253, 319.7), (309, 324), (307, 350), (251, 345.7)]
    g = Grasp.from_corners(corners)
    assert g.w_px == pytest.approx(math.hypot(56, 4.3))
    assert g.h_px == pytest.approx(math.hypot(2, 26))
    assert g.theta_rad == pytest.approx(math.atan2(4.3, 56))
    c1, c2 = g.plate_centres()
    assert np.allclose(c1, [308.0, 337.0], atol=1.0) and np.allclose(c2, [252.0, 332.7], atol=1.0)


def test_winding_does_not_matter() -> None:
    corners = np.array([(253, 319.7), (309, 324), (307, 350), (251, 345.7)])
    # The reversed order p1, p0, p3, p2 describes the same grasp with the other winding.
    a = Grasp.from_corners(corners)
    b = Grasp.from_corners(corners[[1, 0, 3, 2]])
    assert angle_difference(a.theta_rad, b.theta_rad) < 1e-12
    assert (a.h_px, a.w_px) == pytest.approx((b.h_px, b.w_px))


def test_from_plate_centres() -> None:
    g = Grasp.from_plate_centres((10, 0), (0, 0), h_px=4)
    assert (g.x_px, g.y_px, g.theta_rad, g.h_px, g.w_px) == pytest.approx((5, 0, 0, 4, 10))


def test_invalid_grasps_are_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        Grasp(float("nan"), 0, 0, 1, 1)
    with pytest.raises(ValueError, match=">= 0"):
        Grasp(0, 0, 0, -1, 1)
    with pytest.raises(ValueError, match="4 vertices"):
        Grasp.from_corners([(0, 0), (1, 1), (2, 2)])
