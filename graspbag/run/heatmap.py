"""The heatmap image of a frame: its belief maps coloured and blended over it, at the image's size.

The blend ``alpha * colour + (1 - alpha) * image`` (RGB, ``alpha`` 25 % where the maps are empty, 85 %
on a blob's peak) is split so that only the image side is per image pixel: ``alpha * colour`` and
``1 - alpha`` are made at map resolution (:func:`_tint_keep`), warped once each over the box the maps
cover, and composed with the image in one pass into the output (:func:`_compose`), which also dims the
image outside the box to 75 %. The kernels are compiled (numba) and release the GIL, so stage threads
blend frames at once; :func:`encode_jpeg` encodes the RGB result without a channel swap.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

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


@njit(cache=True, nogil=True)
def _tint_keep(
    maps: NDArray[np.float32],
    chosen: NDArray[np.int64],
    colours: NDArray[np.uint8],
    tint: NDArray[np.uint8],
    keep: NDArray[np.uint8],
) -> None:
    """``tint`` (h, w, 3) ``alpha * colour`` (RGB) and ``keep`` (h, w) ``1 - alpha`` (in 1/255) of the
    pixelwise maximum of the ``chosen`` maps, normalised to its peak, from the :func:`palette`
    ``colours``; negative and NaN values count as 0."""
    h, w = maps.shape[1], maps.shape[2]
    flat = maps.reshape(maps.shape[0], h * w)
    tint_flat, keep_flat = tint.reshape(h * w * 3), keep.reshape(h * w)
    m = np.zeros(h * w, dtype=np.float32)
    for i in chosen:
        row = flat[i]
        for j in range(h * w):
            v = row[j]
            m[j] = v if v > m[j] else m[j]  # (NaN is never greater)
    peak = np.float32(0.0)
    for j in range(h * w):
        peak = max(peak, m[j])
    scale = np.float32(255.0) / peak if 1e-6 < peak < np.inf else np.float32(0.0)  # inf: all level 0
    for j in range(h * w):
        u = m[j] * scale
        level = int(u) if np.float32(0.0) <= u <= np.float32(255.0) else 0  # (inf * 0 is NaN)
        tint_flat[3 * j] = colours[level, 0]
        tint_flat[3 * j + 1] = colours[level, 1]
        tint_flat[3 * j + 2] = colours[level, 2]
        keep_flat[j] = colours[level, 3]


# Each run of bytes is a slice of its own and a loop from 0: the compiler vectorises such loops.


@njit(cache=True, nogil=True)
def _dim(src: NDArray[np.uint8], dst: NDArray[np.uint8], a: int, b: int) -> None:
    image, out = src[a:b], dst[a:b]
    for i in range(len(out)):
        v = np.uint32(image[i]) * np.uint32(KEEP_OFF_MAP) + np.uint32(128)
        out[i] = np.uint8((v + (v >> np.uint32(8))) >> np.uint32(8))


@njit(cache=True, nogil=True)
def _blend(
    image: NDArray[np.uint8], out: NDArray[np.uint8], tint: NDArray[np.uint8], keep: NDArray[np.uint8]
) -> None:
    for i in range(len(out)):
        v = np.uint32(image[i]) * np.uint32(keep[i]) + np.uint32(128)
        out[i] = np.uint8(np.uint32(tint[i]) + ((v + (v >> np.uint32(8))) >> np.uint32(8)))


@njit(cache=True, nogil=True)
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
    row = 3 * width
    rows = len(out) // row
    for y in range(rows):
        start = y * row
        if y0 <= y < y0 + bh:
            _dim(image, out, start, start + 3 * x0)
            o, t = start + 3 * x0, (y - y0) * 3 * bw
            _blend(image[o : o + 3 * bw], out[o : o + 3 * bw], tint[t : t + 3 * bw], keep[t : t + 3 * bw])
            _dim(image, out, start + 3 * (x0 + bw), start + row)
        else:
            _dim(image, out, start, start + row)


def heatmap_blend(
    rgb: NDArray[np.uint8], maps: NDArray[np.float32], chosen: list[int], to_map: Affine
) -> NDArray[np.uint8]:
    """The ``chosen`` maps (``(M, h, w)``, indices into it) over the image ``rgb`` (``to_map``: image →
    map pixels), RGB at the image's size."""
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
