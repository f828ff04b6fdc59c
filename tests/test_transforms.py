from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.transforms import Affine

similarities = st.builds(
    lambda a, s, cx, cy, tx, ty: Affine.similarity(angle_rad=a, scale=s, centre=(cx, cy), shift=(tx, ty)),
    st.floats(-3, 3),
    st.floats(0.5, 2),
    st.floats(0, 640),
    st.floats(0, 480),
    st.floats(-50, 50),
    st.floats(-50, 50),
)


@given(similarities)
def test_inverse_and_composition(t: Affine) -> None:
    pts = np.array([[0.0, 0.0], [640.0, 480.0], [123.4, 56.7]])
    assert np.allclose(t.inverse().apply(t.apply(pts)), pts, atol=1e-6)
    crop = Affine.centre_crop(640, 480, 350, 128)
    assert np.allclose(t.then(crop).apply(pts), crop.apply(t.apply(pts)), atol=1e-6)


def test_centre_crop_maps_pixel_edges_to_pixel_edges() -> None:
    t = Affine.centre_crop(640, 480, 350, 128)
    # The crop's outer pixel edges (x0 - 0.5) land on the map's outer edges (-0.5).
    assert np.allclose(
        t.apply([[145 - 0.5, 65 - 0.5], [495 - 0.5, 415 - 0.5]]), [[-0.5, -0.5], [127.5, 127.5]]
    )
    assert t.scale == pytest.approx(128 / 350)


def test_similarity_matches_opencv_rotation() -> None:
    mine = Affine.similarity(angle_rad=math.radians(25), scale=1.1, centre=(320, 240))
    theirs = cv2.getRotationMatrix2D((320, 240), 25, 1.1)
    assert np.allclose(mine.matrix, theirs)


@given(similarities)
def test_grasps_move_with_the_image(t: Affine) -> None:
    g = Grasp(320, 240, 0.4, 20, 50)
    moved = t.apply_grasp(g)
    assert np.allclose(moved.centre, t.apply(g.centre), atol=1e-6)
    assert moved.w_px == pytest.approx(g.w_px * t.scale)
    assert moved.h_px == pytest.approx(g.h_px * t.scale)
    c = t.apply(g.plate_centres())
    expected = math.atan2(c[0, 1] - c[1, 1], c[0, 0] - c[1, 0])
    assert angle_difference(moved.theta_rad, expected) < 1e-9


def test_warp_affine_puts_a_pixel_where_the_transform_says() -> None:
    dot = np.zeros((480, 640), np.float32)
    dot[300, 200] = 1.0
    image = cv2.GaussianBlur(dot, (0, 0), 3)
    t = Affine.similarity(angle_rad=0.5, scale=0.9, centre=(320, 240), shift=(10, -7)).then(
        Affine.centre_crop(640, 480, 350, 256)
    )
    out = cv2.warpAffine(image, t.matrix, (256, 256), flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:256, 0:256]
    centroid = np.array([(out * xs).sum(), (out * ys).sum()]) / out.sum()
    assert np.allclose(centroid, t.apply([200, 300]), atol=0.05)


def test_singular_transform_has_no_inverse() -> None:
    with pytest.raises(ValueError, match="singular"):
        Affine(0, 0, 0, 0, 0, 0).inverse()
