"""The heatmap image of a frame: its belief maps coloured and blended over it, at the image's size.

The blend ``alpha * colour + (1 - alpha) * image`` (RGB, ``alpha`` 25 % where the maps are empty, 85 %
on a blob's peak) is split so that only the image side is per image pixel: ``alpha * colour`` and
``1 - alpha`` are made at map resolution (:func:`_tint_keep`), warped once each over the box the maps
cover, and composed with the image in one pass into the output (:func:`_compose`), which also dims the
image outside the box to 75 %. The kernels are C (``_heatmap.c``, built at install) and release the GIL,
so stage threads blend frames at once; :func:`encode_jpeg` encodes the RGB result without a channel swap.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.native import I64, INT, array, bind
from graspbag.core.transforms import Affine

KEEP_OFF_MAP = 191  #: ``1 - alpha`` in 1/255 where there is no map: the image at 75 %


@functools.cache
def turbo() -> NDArray[np.uint8]:
    """OpenCV's TURBO colour map as a (256, 3) RGB table: applyColorMap rebuilds it on every call."""
    table = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)
    return np.ascontiguousarray(table[:, 0, ::-1])


@functools.cache
def palette() -> NDArray[np.uint8]:
    """(256, 4): per map level ``l`` (a map value of ``l / 255`` of the peak), ``alpha * colour`` (RGB)
    and ``1 - alpha`` in 1/255, with ``alpha = 0.25 + 0.6 * l / 255``."""
    alpha = 0.25 + 0.6 * np.arange(256) / 255
    tint = turbo() * alpha[:, None] + 0.5
    keep = (1 - alpha) * 255 + 0.5
    return np.ascontiguousarray(np.concatenate([tint, keep[:, None]], axis=1).astype(np.uint8))


_HEATMAP = "graspbag.run._heatmap"
_U8_1 = array(np.uint8, 1)
_c_tint_keep = bind(
    _HEATMAP, "graspbag_tint_keep", INT, array(np.float32, 3), I64, I64, array(np.int64, 1), I64,
    array(np.uint8, 2), array(np.uint8, 3, True), array(np.uint8, 2, True), array(np.float32, 1, True),
)  # fmt: skip
_c_compose = bind(
    _HEATMAP,
    "graspbag_compose",
    INT,
    _U8_1,
    array(np.uint8, 1, True),
    I64,
    I64,
    _U8_1,
    _U8_1,
    I64,
    I64,
    I64,
    I64,
)


def _tint_keep(
    maps: NDArray[np.float32],
    chosen: NDArray[np.int64],
    colours: NDArray[np.uint8],
    tint: NDArray[np.uint8],
    keep: NDArray[np.uint8],
) -> None:
    """``tint`` (h, w, 3) ``alpha * colour`` (RGB) and ``keep`` (h, w) ``1 - alpha`` (in 1/255) of the
    pixelwise maximum of the ``chosen`` maps, normalised to its peak, from the :func:`palette`
    ``colours``; negative and NaN values count as 0, an infinite peak gives level 0."""
    n_maps, h, w = maps.shape
    if tint.shape != (h, w, 3) or keep.shape != (h, w) or colours.shape != (256, 4):
        raise ValueError(f"tint, keep and colours must be ({h}, {w}, 3), ({h}, {w}) and (256, 4)")
    scratch = np.empty(h * w, dtype=np.float32)
    if _c_tint_keep(maps, n_maps, h * w, chosen, len(chosen), colours, tint, keep, scratch):
        raise IndexError(f"a chosen map index is not one of {n_maps} maps: {chosen.tolist()}")


def _compose(
    image: NDArray[np.uint8],
    out: NDArray[np.uint8],
    tint: NDArray[np.uint8],
    keep: NDArray[np.uint8],
    width: int,
    box: tuple[int, int, int, int],
) -> None:
    """``out`` = ``tint + keep * image / 255`` over the box ``(x0, y0, w, h)`` that ``tint`` and ``keep``
    (flat, three bytes a pixel) cover, the image at 75 % elsewhere; ``image`` and ``out`` flat, ``width``
    pixels a row, three bytes a pixel. ``round(v * k / 255)`` exactly, without a division."""
    x0, y0, bw, bh = box
    rows = len(out) // (3 * width)
    if len(image) != len(out) or len(out) != 3 * width * rows or not len(tint) == len(keep) == 3 * bw * bh:
        raise ValueError(f"image, out ({rows} rows of {width}) and the box {box} do not agree")
    if _c_compose(image, out, rows, width, tint, keep, x0, y0, bw, bh):
        raise ValueError(f"the box {box} is not inside the {width}x{rows} image")


def heatmap_blend(
    rgb: NDArray[np.uint8], maps: NDArray[np.float32], chosen: list[int], to_map: Affine, scale: int = 1
) -> NDArray[np.uint8]:
    """The ``chosen`` maps (``(M, h, w)``, indices into it) over the image ``rgb`` (``to_map``: image →
    map pixels), RGB at the image's size; ``rgb`` decoded at 1/``scale`` of the image (``to_map`` still
    from the image's pixels) is blended at that size and resized to the image's: a softer image under
    the same maps."""
    if scale > 1:
        small = heatmap_blend(rgb, maps, chosen, Affine.reduced(scale).then(to_map))
        size = (rgb.shape[1] * scale, rgb.shape[0] * scale)
        return np.asarray(cv2.resize(small, size, interpolation=cv2.INTER_LINEAR), dtype=np.uint8)
    side_y, side_x = maps.shape[-2:]
    tint = np.empty((side_y, side_x, 3), dtype=np.uint8)
    keep = np.empty((side_y, side_x), dtype=np.uint8)
    chosen_ = np.asarray(chosen, dtype=np.int64)
    _tint_keep(np.ascontiguousarray(maps, dtype=np.float32), chosen_, palette(), tint, keep)
    height, width = rgb.shape[:2]
    back = to_map.inverse()
    corners = back.apply(np.array([[-1, -1], [side_x, -1], [side_x, side_y], [-1, side_y]], dtype=np.float64))
    x0, y0 = (max(0, math.floor(v)) for v in corners.min(axis=0))
    x1, y1 = (math.ceil(v) + 1 for v in corners.max(axis=0))
    x1, y1 = min(width, x1), min(height, y1)
    image = np.ascontiguousarray(rgb).reshape(-1)
    out = np.empty((height, width, 3), dtype=np.uint8)
    flat = out.reshape(-1)
    if x1 > x0 and y1 > y0:
        size = (x1 - x0, y1 - y0)
        to_box = back.then(Affine(1.0, 0.0, -x0, 0.0, 1.0, -y0)).matrix  # map → the box's pixels
        tint_px = cv2.warpAffine(tint, to_box, size, flags=cv2.INTER_LINEAR)  # 0 off the map: no tint
        keep_px = cv2.warpAffine(
            keep,
            to_box,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=KEEP_OFF_MAP,  # off the map: the image at 75 %
        )
        keep3 = np.asarray(cv2.merge([keep_px] * 3), dtype=np.uint8).reshape(-1)
        tint_flat = np.asarray(tint_px, dtype=np.uint8).reshape(-1)
        _compose(image, flat, tint_flat, keep3, width, (x0, y0, *size))
    else:  # the maps cover none of the image
        empty = np.zeros(0, dtype=np.uint8)
        _compose(image, flat, empty, empty, width, (0, 0, 0, 0))
    return out


def encode_jpeg(rgb: NDArray[np.uint8], quality: int = 85) -> bytes:
    """An RGB image as JPEG (4:2:0), through libjpeg-turbo (simplejpeg: RGB in, so no channel swap)."""
    import simplejpeg

    return bytes(simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality, "RGB", "420"))
