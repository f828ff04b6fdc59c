"""Preprocessing and augmentation (paper, Implementation details), as pure functions.

A random rotation in [-60°, 60°] and scale in [0.9, 1.1] about the image centre and a translation in
[-20, 20] px are applied before the crop: a square of ``crop_px`` around the image centre (never around
the ground truth, which would leak the answer), resized bilinearly to ``input_px`` for the network and
to ``map_px`` for the belief maps. Everything is one explicit affine transform from the original image,
so rectangles move exactly with the pixels and predictions map back to original image pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.transforms import STANDARD_CROP_PX, Affine, crop_side_px
from graspbag.errors import ConfigError

Roi = tuple[int, int, int]  #: a square crop (x0, y0, side) in image pixels


@dataclass(frozen=True, slots=True)
class PreprocessConfig:
    """Crop and output sizes (pixels)."""

    crop_px: int = STANDARD_CROP_PX  #: at 480 rows; scaled with the image's height
    input_px: int = 256
    map_px: int = 128

    def __post_init__(self) -> None:
        if self.crop_px < 16 or self.input_px < 16 or self.map_px < 8:
            raise ConfigError(f"crop/input/map sizes are too small: {self}")
        if self.input_px % self.map_px:
            raise ConfigError(f"input_px ({self.input_px}) must be a multiple of map_px ({self.map_px})")

    def to_input(
        self, width_px: int, height_px: int, augment: Affine | None = None, roi: Roi | None = None
    ) -> Affine:
        """Original image → network input (the standard crop, or ``roi`` (x0, y0, side) in pixels)."""
        crop = Affine.centre_crop(width_px, height_px, self.crop_px, self.input_px, roi)
        return crop if augment is None else augment.then(crop)

    def decode_scale(self, width_px: int, height_px: int, roi: Roi | None = None) -> int:
        """How far a JPEG of this size may be reduced as it is decoded: the largest of 8, 4 and 2 that
        divides both sides and leaves the crop (the standard one, or ``roi``) at least ``input_px``
        pixels on a side, so the network input is still made by shrinking; else 1."""
        side = roi[2] if roi is not None else crop_side_px(width_px, height_px, self.crop_px)
        for scale in (8, 4, 2):
            if width_px % scale == 0 and height_px % scale == 0 and side >= scale * self.input_px:
                return scale
        return 1

    def to_map(
        self, width_px: int, height_px: int, augment: Affine | None = None, roi: Roi | None = None
    ) -> Affine:
        """Original image → belief map."""
        crop = Affine.centre_crop(width_px, height_px, self.crop_px, self.map_px, roi)
        return crop if augment is None else augment.then(crop)


@dataclass(frozen=True, slots=True)
class AugmentConfig:
    """Ranges of the random augmentation; ``copies`` augmented samples per image (the paper: six)."""

    max_rotation_deg: float = 60.0
    max_translation_px: float = 20.0
    min_scale: float = 0.9
    max_scale: float = 1.1
    copies: int = 6
    flip: bool = False  #: mirror half of the copies left-right (grasps mirror with them)
    brightness: float = 0.0  #: pixel values scaled by 1 ± this (photometric, per copy)
    contrast: float = 0.0  #: deviations from the mean scaled by 1 ± this
    saturation: float = 0.0  #: colour deviations from grey scaled by 1 ± this
    blur: float = 0.0  #: the share of copies blurred with a Gaussian of sigma 0.5..1.5 px

    def __post_init__(self) -> None:
        if not 0 <= self.max_rotation_deg <= 180:
            raise ConfigError(f"max_rotation_deg must be in [0, 180], got {self.max_rotation_deg}")
        if self.max_translation_px < 0:
            raise ConfigError(f"max_translation_px must be >= 0, got {self.max_translation_px}")
        if not 0 < self.min_scale <= self.max_scale:
            raise ConfigError(f"need 0 < min_scale <= max_scale, got {self.min_scale}, {self.max_scale}")
        if self.copies < 1:
            raise ConfigError(f"copies must be >= 1, got {self.copies}")
        for name in ("brightness", "contrast", "saturation", "blur"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"{name} must be in [0, 1), got {getattr(self, name)}")

    @property
    def photometric(self) -> bool:
        return bool(self.brightness or self.contrast or self.saturation or self.blur)


@dataclass(frozen=True, slots=True)
class Photometric:
    """One copy's colour changes (identity by default)."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    blur_sigma_px: float = 0.0

    def apply(self, pixels: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """``(3, H, W)`` uint8 → the same with the changes applied."""
        x = pixels.astype(np.float32)
        if self.saturation != 1.0:
            grey = x.mean(axis=0, keepdims=True)
            x = grey + (x - grey) * self.saturation
        if self.contrast != 1.0:
            x = x.mean() + (x - x.mean()) * self.contrast
        x = x * self.brightness
        if self.blur_sigma_px > 0:
            x = np.stack([cv2.GaussianBlur(c, (0, 0), self.blur_sigma_px) for c in x])
        return np.ascontiguousarray(np.clip(x, 0, 255).astype(np.uint8))


def random_photometric(rng: np.random.Generator, config: AugmentConfig) -> Photometric:
    return Photometric(
        brightness=float(rng.uniform(1 - config.brightness, 1 + config.brightness)),
        contrast=float(rng.uniform(1 - config.contrast, 1 + config.contrast)),
        saturation=float(rng.uniform(1 - config.saturation, 1 + config.saturation)),
        blur_sigma_px=float(rng.uniform(0.5, 1.5)) if rng.random() < config.blur else 0.0,
    )


def random_augmentation(
    rng: np.random.Generator, config: AugmentConfig, width_px: int, height_px: int
) -> Affine:
    """Draw one augmentation: rotation and scale about the image centre, then a translation."""
    angle = math.radians(rng.uniform(-config.max_rotation_deg, config.max_rotation_deg))
    scale = rng.uniform(config.min_scale, config.max_scale)
    tx, ty = rng.uniform(-config.max_translation_px, config.max_translation_px, size=2)
    move = Affine.similarity(
        angle_rad=angle,
        scale=scale,
        centre=((width_px - 1) / 2, (height_px - 1) / 2),
        shift=(float(tx), float(ty)),
    )
    if config.flip and rng.random() < 0.5:
        mirror = Affine(-1.0, 0.0, width_px - 1.0, 0.0, 1.0, 0.0)
        return mirror.then(move)
    return move


def warp_image(image: NDArray[np.uint8], transform: Affine, out_px: int) -> NDArray[np.uint8]:
    """Resample ``image`` through ``transform`` (image → output) into ``out_px`` square, bilinear."""
    out = cv2.warpAffine(
        image,
        transform.matrix,
        (out_px, out_px),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0),
    )
    return np.ascontiguousarray(out)


def fill_depth_holes(depth_m: NDArray[np.float32]) -> NDArray[np.float32]:
    """``depth_m`` (metres) with its holes (0: no return) filled as GG-CNN fills them (its
    ``DepthImage.inpaint``: ``cv2.inpaint``, Navier-Stokes, radius 1, on the image scaled into [0, 1]
    with a one-pixel border); unchanged without holes."""
    holes = depth_m == 0
    if not holes.any():
        return depth_m
    scale = float(np.abs(depth_m).max())
    if scale == 0:
        return depth_m  # no return at all: nothing to fill from
    padded = cv2.copyMakeBorder(depth_m, 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    mask = (padded == 0).astype(np.uint8)
    filled = cv2.inpaint(padded / np.float32(scale), mask, 1, cv2.INPAINT_NS)
    out: NDArray[np.float32] = (filled[1:-1, 1:-1] * np.float32(scale)).astype(np.float32)
    return out


def warp_depth(depth: NDArray[np.float32], transform: Affine, out_px: int) -> NDArray[np.float32]:
    """A depth image (metres) through ``transform`` into an ``out_px`` square (bilinear, edges
    repeated: no false zeros at the border)."""
    warped: Any = cv2.warpAffine(
        np.ascontiguousarray(depth, dtype=np.float32),
        transform.matrix,
        (out_px, out_px),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.asarray(warped, dtype=np.float32)
