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

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.errors import ConfigError
from graspbag.transforms import Affine


@dataclass(frozen=True, slots=True)
class PreprocessConfig:
    """Crop and output sizes (pixels)."""

    crop_px: int = 350
    input_px: int = 256
    map_px: int = 128

    def __post_init__(self) -> None:
        if self.crop_px < 16 or self.input_px < 16 or self.map_px < 8:
            raise ConfigError(f"crop/input/map sizes are too small: {self}")
        if self.input_px % self.map_px:
            raise ConfigError(f"input_px ({self.input_px}) must be a multiple of map_px ({self.map_px})")

    def to_input(self, width_px: int, height_px: int, augment: Affine | None = None) -> Affine:
        """Original image → network input."""
        crop = Affine.centre_crop(width_px, height_px, self.crop_px, self.input_px)
        return crop if augment is None else augment.then(crop)

    def to_map(self, width_px: int, height_px: int, augment: Affine | None = None) -> Affine:
        """Original image → belief map."""
        crop = Affine.centre_crop(width_px, height_px, self.crop_px, self.map_px)
        return crop if augment is None else augment.then(crop)


@dataclass(frozen=True, slots=True)
class AugmentConfig:
    """Ranges of the random augmentation; ``copies`` augmented samples per image (the paper: six)."""

    max_rotation_deg: float = 60.0
    max_translation_px: float = 20.0
    min_scale: float = 0.9
    max_scale: float = 1.1
    copies: int = 6

    def __post_init__(self) -> None:
        if not 0 <= self.max_rotation_deg <= 180:
            raise ConfigError(f"max_rotation_deg must be in [0, 180], got {self.max_rotation_deg}")
        if self.max_translation_px < 0:
            raise ConfigError(f"max_translation_px must be >= 0, got {self.max_translation_px}")
        if not 0 < self.min_scale <= self.max_scale:
            raise ConfigError(f"need 0 < min_scale <= max_scale, got {self.min_scale}, {self.max_scale}")
        if self.copies < 1:
            raise ConfigError(f"copies must be >= 1, got {self.copies}")


def random_augmentation(
    rng: np.random.Generator, config: AugmentConfig, width_px: int, height_px: int
) -> Affine:
    """Draw one augmentation: rotation and scale about the image centre, then a translation."""
    angle = math.radians(rng.uniform(-config.max_rotation_deg, config.max_rotation_deg))
    scale = rng.uniform(config.min_scale, config.max_scale)
    tx, ty = rng.uniform(-config.max_translation_px, config.max_translation_px, size=2)
    return Affine.similarity(
        angle_rad=angle,
        scale=scale,
        centre=((width_px - 1) / 2, (height_px - 1) / 2),
        shift=(float(tx), float(ty)),
    )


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
