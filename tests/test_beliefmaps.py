from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from graspbag.core.beliefmaps import BeliefMapConfig, encode, render_map_grasp
from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.metric import is_correct, polygon_iou
from graspbag.core.ranking import decode_map
from graspbag.core.transforms import Affine
from graspbag.errors import ConfigError


def test_peaks_are_one_at_the_plate_centres() -> None:
    g = Grasp(64, 64, 0.0, 10, 30)
    m = render_map_grasp(g)
    assert m.dtype == np.float32 and m.shape == (128, 128)
    assert m[64, 79] == pytest.approx(1.0, abs=1e-6) and m[64, 49] == pytest.approx(1.0, abs=1e-6)
    assert m.max() == pytest.approx(1.0, abs=1e-6)
    assert m[64, 64] < 1e-6  # nothing between the plates


def test_binarised_at_a_fifth_of_the_peak_the_plate_is_h_long() -> None:
    # theta = 0: the opening runs along x, the plates along y. h = 21 crosses 0.2 at ±10.5 px.
    g = Grasp(64, 64, 0.0, 21, 40)
    column = render_map_grasp(g)[:, 84]
    assert int((column >= 0.2).sum()) == 21


def test_the_long_axis_follows_the_plate() -> None:
    g = Grasp(64, 64, math.pi / 4, 30, 40)
    m = render_map_grasp(g)
    c1 = g.plate_centres()[0]
    along = c1 + 5 * g.plate_direction
    across = c1 + 5 * g.opening_direction
    assert m[round(along[1]), round(along[0])] > m[round(across[1]), round(across[0])]


map_grasps = st.builds(
    Grasp,
    x_px=st.floats(40, 88),
    y_px=st.floats(40, 88),
    theta_rad=st.floats(-math.pi / 2, math.pi / 2),
    h_px=st.floats(4, 25),
    w_px=st.floats(8, 45),  # closer plates overlap; see test_close_plates_still_pass_the_metric
)


@settings(max_examples=40, deadline=None)
@given(map_grasps)
def test_decode_encode_recovers_the_grasp(g: Grasp) -> None:
    identity = Affine.identity()
    back = decode_map(encode(g, identity), identity).grasp
    assert back is not None
    assert np.hypot(back.x_px - g.x_px, back.y_px - g.y_px) < 0.1
    assert back.w_px == pytest.approx(g.w_px, abs=0.2)
    # h is measured on the pixel grid (the binarised blob), so allow one map pixel.
    assert back.h_px == pytest.approx(g.h_px, rel=0.12, abs=1.0)
    assert math.degrees(angle_difference(back.theta_rad, g.theta_rad)) < 1.0
    assert polygon_iou(back.corners(), g.corners()) > 0.85


def test_close_plates_still_pass_the_metric() -> None:
    # w = 5 map px is 3.3 sigmas across: the blobs overlap and the means are pulled in slightly.
    identity = Affine.identity()
    for theta in np.linspace(-1.5, 1.5, 7):
        g = Grasp(64, 64, float(theta), 5, 5)
        back = decode_map(encode(g, identity), identity).grasp
        assert back is not None and is_correct(back, [g.corners()])
        assert back.w_px == pytest.approx(5, abs=0.5)


def test_decode_reports_image_pixels_through_the_crop() -> None:
    config = BeliefMapConfig()
    t = config.centre_crop(640, 480)
    g = Grasp(300, 250, 0.7, 30, 60)
    back = decode_map(encode(g, t, config), t).grasp
    assert back is not None
    assert (back.x_px, back.y_px) == pytest.approx((300, 250), abs=0.3)
    assert back.w_px == pytest.approx(60, abs=0.5)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"map_px": 4},
        {"crop_px": 10},
        {"sigma_across_px": 0.0},
        {"sigma_across_px": 100.0},
        {"min_sigma_along_px": 0},
    ],
)
def test_config_is_validated(kwargs: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        BeliefMapConfig(**kwargs)  # type: ignore[arg-type]
