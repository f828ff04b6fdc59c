"""Explicit, invertible 2-D affine transforms between image, network-input and belief-map pixels.

Coordinates are in pixels with the centre of pixel ``(col, row)`` at ``(col, row)``, the convention of
Cornell's annotations and of OpenCV's ``warpAffine``. A crop of ``crop_px`` pixels starting at
``(x0, y0)`` resized to ``out_px`` maps ``x`` to ``(x - x0 + 0.5) * out_px / crop_px - 0.5``: pixel edges
map to pixel edges, as in a bilinear resize with half-pixel centres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from graspbag.core.grasp import FloatArray, Grasp

REFERENCE_HEIGHT_PX = 480  #: crops are given for 480-row images (Cornell) and scale with the image
#: the side of the standard crop around the image centre, at 480 rows (Cornell's 640x480 images): the
#: one definition training, evaluation and runs use, and a checkpoint's default
STANDARD_CROP_PX = 350


def crop_side_px(width_px: int, height_px: int, crop_px: int) -> int:
    """The standard crop's side in an image's pixels: ``crop_px`` at 480 rows, scaled with the image's
    height and kept inside it."""
    return max(1, min(round(crop_px * height_px / REFERENCE_HEIGHT_PX), width_px, height_px))


@dataclass(frozen=True, slots=True)
class Affine:
    """``p' = A p + t`` with ``A`` 2x2 and ``t`` 2-vector, stored row-major as the 2x3 ``[A | t]``."""

    a11: float
    a12: float
    tx: float
    a21: float
    a22: float
    ty: float

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Affine:
        m = np.asarray(matrix, dtype=np.float64).reshape(-1)
        if m.size != 6:
            raise ValueError(f"an affine transform is a 2x3 matrix, got {m.size} values")
        return cls(*(float(v) for v in m))

    @classmethod
    def identity(cls) -> Affine:
        return cls(1.0, 0.0, 0.0, 0.0, 1.0, 0.0)

    @classmethod
    def similarity(
        cls,
        *,
        angle_rad: float = 0.0,
        scale: float = 1.0,
        centre: tuple[float, float] = (0.0, 0.0),
        shift: tuple[float, float] = (0.0, 0.0),
    ) -> Affine:
        """Rotate by ``angle_rad`` (counter-clockwise on screen) and scale about ``centre``, then shift."""
        c, s = math.cos(angle_rad) * scale, math.sin(angle_rad) * scale
        # On screen (y down) a counter-clockwise turn is R(-angle) in maths axes.
        a11, a12, a21, a22 = c, s, -s, c
        cx, cy = centre
        return cls(
            a11,
            a12,
            cx - a11 * cx - a12 * cy + shift[0],
            a21,
            a22,
            cy - a21 * cx - a22 * cy + shift[1],
        )

    @classmethod
    def reduced(cls, scale: int) -> Affine:
        """Pixels of an image at 1/``scale`` of its size → the image's: pixel ``i`` is the mean of pixels
        ``s i`` to ``s i + s - 1``, centred at ``s i + (s - 1) / 2`` (libjpeg's scaled decode, and what
        ``cv2.resize`` assumes back)."""
        s = float(scale)
        return cls(s, 0.0, (s - 1) / 2, 0.0, s, (s - 1) / 2)

    @classmethod
    def crop_resize(cls, x0_px: float, y0_px: float, crop_px: float, out_px: int) -> Affine:
        """A square crop of ``crop_px`` at top-left ``(x0, y0)`` resized to ``out_px`` square pixels."""
        if crop_px <= 0 or out_px <= 0:
            raise ValueError(f"crop and output sizes must be positive, got {crop_px} and {out_px}")
        s = out_px / crop_px
        return cls(s, 0.0, (0.5 - x0_px) * s - 0.5, 0.0, s, (0.5 - y0_px) * s - 0.5)

    @classmethod
    def centre_crop(
        cls,
        width_px: int,
        height_px: int,
        crop_px: int,
        out_px: int,
        roi: tuple[int, int, int] | None = None,
    ) -> Affine:
        """The one image → network-input (or map) crop of graspbag, for training, evaluation and runs:
        ``crop_px`` square (given for 480-row images, Cornell's; scaled with the image's height and
        kept inside it) around the image centre, resized to ``out_px``; or the ``roi`` (x0, y0, side)."""
        if roi is not None:
            x0, y0, side = roi
            return cls.crop_resize(x0, y0, side, out_px)
        scaled = crop_side_px(width_px, height_px, crop_px)
        return cls.crop_resize((width_px - scaled) / 2, (height_px - scaled) / 2, scaled, out_px)

    @property
    def matrix(self) -> FloatArray:
        """The 2x3 matrix, as ``cv2.warpAffine`` takes it."""
        return np.array([[self.a11, self.a12, self.tx], [self.a21, self.a22, self.ty]])

    @property
    def determinant(self) -> float:
        return self.a11 * self.a22 - self.a12 * self.a21

    @property
    def scale(self) -> float:
        """Length scale factor, ``sqrt(|det A|)``; exact for similarity transforms."""
        return math.sqrt(abs(self.determinant))

    def apply(self, points: ArrayLike) -> FloatArray:
        """Transform points of shape ``(..., 2)``."""
        p = np.asarray(points, dtype=np.float64)
        x, y = p[..., 0], p[..., 1]
        return np.stack([self.a11 * x + self.a12 * y + self.tx, self.a21 * x + self.a22 * y + self.ty], -1)

    def inverse(self) -> Affine:
        det = self.determinant
        if abs(det) < 1e-12:
            raise ValueError("the transform is singular and has no inverse")
        i11, i12 = self.a22 / det, -self.a12 / det
        i21, i22 = -self.a21 / det, self.a11 / det
        return Affine(i11, i12, -(i11 * self.tx + i12 * self.ty), i21, i22, -(i21 * self.tx + i22 * self.ty))

    def then(self, other: Affine) -> Affine:
        """The transform that applies ``self`` first and ``other`` second."""
        m = other.matrix[:, :2] @ self.matrix[:, :2]
        t = other.matrix[:, :2] @ self.matrix[:, 2] + other.matrix[:, 2]
        return Affine(m[0, 0], m[0, 1], t[0], m[1, 0], m[1, 1], t[1])

    def apply_grasp(self, grasp: Grasp) -> Grasp:
        """Transform a grasp exactly (through its corners); meant for similarity transforms."""
        return Grasp.from_corners(self.apply(grasp.corners()))
