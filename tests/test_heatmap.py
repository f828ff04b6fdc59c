"""The heatmap image: the compiled blend against the blend written plainly in floating point."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from graspbag.core.transforms import Affine
from graspbag.run.heatmap import heatmap_blend, turbo


def reference_blend(rgb: np.ndarray, maps: np.ndarray, chosen: list[int], to_map: Affine) -> np.ndarray:
    """``alpha * colour + (1 - alpha) * image`` per image pixel, the maps warped in float32."""
    m = np.nan_to_num(maps[chosen], nan=0.0).clip(0, None).max(axis=0)
    peak = m.max()
    m = m / peak if peak > 1e-6 else np.zeros_like(m)
    alpha = 0.25 + 0.6 * m
    tint = turbo()[(m * 255).astype(np.uint8)].astype(np.float32) * alpha[..., None]
    h, w = rgb.shape[:2]
    back = to_map.inverse().matrix
    tint_px = cv2.warpAffine(tint.astype(np.float32), back, (w, h), flags=cv2.INTER_LINEAR)
    keep_px = cv2.warpAffine(
        (1 - alpha).astype(np.float32),
        back,
        (w, h),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.75,
    )
    return np.asarray(np.clip(tint_px + keep_px[..., None] * rgb, 0, 255))


def _case(seed: int, shift: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, Affine]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:32, 0:32]
    maps = np.stack(
        [np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0) for cx, cy in ((10, 12), (20, 18), (5, 28))]
    ).astype(np.float32)
    maps += rng.normal(0, 0.02, maps.shape).astype(np.float32)  # negative values too
    to_map = Affine(32 / 100, 0.0, -shift[0] * 32 / 100, 0.0, 32 / 100, -shift[1] * 32 / 100)
    return rgb, maps, to_map


@pytest.mark.parametrize(
    "shift",
    [(30.0, 10.0), (-40.0, -30.0), (100.0, 60.0), (500.0, 500.0)],
    ids=["inside", "over-the-corner", "half-off", "off-the-image"],
)
def test_blend_matches_the_plain_formula(shift: tuple[float, float]) -> None:
    rgb, maps, to_map = _case(0, shift)
    out = heatmap_blend(rgb, maps, [0, 2], to_map)
    ref = reference_blend(rgb, maps, [0, 2], to_map)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    diff = np.abs(out.astype(np.float64) - ref)
    # uint8 at map resolution and the warp's fixed-point weights: within a few levels, mostly exact
    assert diff.max() <= 4 and diff.mean() < 0.6


def test_a_blob_is_coloured_and_the_rest_dimmed() -> None:
    rgb = np.full((120, 160, 3), 200, dtype=np.uint8)
    _, maps, _ = _case(1, (0.0, 0.0))
    maps = np.clip(maps, 0, None)
    maps[1] = 0.0
    maps[1, 18, 20] = 1.0  # one pixel: its centre lands on an image pixel (4 image pixels a map pixel)
    to_map = Affine(0.25, 0.0, -0.25 * 30, 0.0, 0.25, -0.25 * 10)
    out = heatmap_blend(rgb, maps, [1], to_map).astype(int)
    assert (abs(out[82, 110] - (0.85 * turbo()[255] + 0.15 * 200)) <= 1).all()  # the peak: 85 % colour
    assert (abs(out[82, 90] - (0.25 * turbo()[0] + 0.75 * 200)) <= 1).all()  # on the map, no blob
    assert (abs(out[5, 5] - 150) <= 1).all()  # off the maps: the image at 75 %
    assert (abs(out[-1, -1] - 150) <= 1).all()


def test_nan_and_empty_maps_give_the_dimmed_image() -> None:
    rgb = np.full((40, 50, 3), 100, dtype=np.uint8)
    maps = np.full((3, 8, 8), np.nan, dtype=np.float32)
    maps[1] = 0.0
    maps[2, 1:, :] = 0.0
    maps[2, 0, :] = np.inf  # a broken model's output: no tint beyond level 0, never an index past the table
    out = heatmap_blend(rgb, maps, [0, 1, 2], Affine(0.2, 0.0, 0.0, 0.0, 0.2, 0.0)).astype(int)
    tint_of_zero = turbo()[0] * 0.25  # alpha 25 % of the colour map's lowest entry
    inside = out[10, 10]
    assert (abs(inside - (tint_of_zero + 75)) <= 1).all()
    assert (abs(out[-1, -1] - 75) <= 1).all()


def test_the_encoded_heatmap_keeps_its_colours() -> None:
    from graspbag.run.heatmap import encode_jpeg

    rgb = np.zeros((32, 48, 3), dtype=np.uint8)
    rgb[..., 0] = 220  # red
    rgb[:, 24:, 2] = 200  # and the right half also blue
    back = np.asarray(
        cv2.imdecode(np.frombuffer(encode_jpeg(rgb), np.uint8), cv2.IMREAD_COLOR_RGB), dtype=int
    )
    away_from_the_edge = np.r_[0:16, 32:48]  # chroma is subsampled: the edge itself rings
    assert np.abs(back - rgb)[:, away_from_the_edge].max() <= 8


def test_a_chosen_index_that_is_not_a_map_is_refused() -> None:
    """The kernel reads only the maps it has: an index past them is an error, not a read past the array."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    maps = np.ones((3, 16, 16), np.float32)
    to_map = Affine.centre_crop(64, 48, 35, 16)
    with pytest.raises(IndexError, match="not one of 3 maps"):
        heatmap_blend(rgb, maps, [0, 3], to_map)
    with pytest.raises(IndexError, match="not one of 3 maps"):
        heatmap_blend(rgb, maps, [-1], to_map)
