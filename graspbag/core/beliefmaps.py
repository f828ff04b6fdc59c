"""Grasp belief maps (paper Eq. 1): a grasp as two elliptical Gaussians at its plate centres.

Each Gaussian is centred on a plate centre and rotated with the grasp; its long axis lies along the
plate. The sigma along the plate is ``h / (2 sqrt(2 ln 5))`` so that the map binarised at 0.2 of its peak
has a major axis of exactly ``h`` (the paper decodes ``h`` that way); the sigma across the plate is a
constant in map pixels. Each Gaussian peaks at 1.0 at its centre and the two are summed, as in Eq. 1.

Encoding is pure numpy. Decoding a map is the GMM fit of :mod:`graspbag.core.ranking` (torch), reachable
from here through :func:`decode_map` for a single map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graspbag.core.grasp import Grasp
from graspbag.core.transforms import STANDARD_CROP_PX, Affine
from graspbag.errors import ConfigError

#: ``h = SIGMA_TO_H * sigma_along``: the full width of a Gaussian at 0.2 of its peak, in sigmas.
SIGMA_TO_H = 2.0 * math.sqrt(2.0 * math.log(5.0))
#: the belief maps' sigma across the plate, map pixels: the training default and a checkpoint's default
SIGMA_ACROSS_PX = 1.5


@dataclass(frozen=True, slots=True)
class BeliefMapConfig:
    """How grasps become belief maps.

    Attributes:
        map_px: side of the square belief map (128 for a 256x256 network input).
        crop_px: side of the square image crop the map covers (350 on Cornell's 640x480 images).
        sigma_across_px: sigma of each Gaussian across the plate, in map pixels.
        min_sigma_along_px: floor of the sigma along the plate, so a degenerate ``h`` still renders.
    """

    map_px: int = 128
    crop_px: int = STANDARD_CROP_PX
    sigma_across_px: float = SIGMA_ACROSS_PX
    min_sigma_along_px: float = 0.3

    def __post_init__(self) -> None:
        if self.map_px < 8:
            raise ConfigError(f"map_px must be >= 8, got {self.map_px}")
        if self.crop_px < self.map_px:
            raise ConfigError(f"crop_px ({self.crop_px}) must be >= map_px ({self.map_px})")
        if not 0.25 <= self.sigma_across_px <= self.map_px / 8:
            raise ConfigError(
                f"sigma_across_px must be in [0.25, map_px/8 = {self.map_px / 8}], got {self.sigma_across_px}"
            )
        if not 0.0 < self.min_sigma_along_px <= self.sigma_across_px * 4:
            raise ConfigError(
                f"min_sigma_along_px must be in (0, 4*sigma_across_px], got {self.min_sigma_along_px}"
            )

    def centre_crop(self, width_px: int, height_px: int) -> Affine:
        """The standard image→map transform: ``crop_px`` around the image centre, resized to ``map_px``."""
        return Affine.centre_crop(width_px, height_px, self.crop_px, self.map_px)


def render_map_grasp(grasp: Grasp, config: BeliefMapConfig = BeliefMapConfig()) -> NDArray[np.float32]:
    """Render a grasp given in *map* pixels as a ``(map_px, map_px)`` float32 belief map."""
    n = config.map_px
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    along = grasp.plate_direction
    across = grasp.opening_direction
    s_along = max(grasp.h_px / SIGMA_TO_H, config.min_sigma_along_px)
    s_across = config.sigma_across_px
    out = np.zeros((n, n), dtype=np.float64)
    for cx, cy in grasp.plate_centres():
        dx, dy = xs - cx, ys - cy
        u = dx * along[0] + dy * along[1]
        v = dx * across[0] + dy * across[1]
        out += np.exp(-0.5 * ((u / s_along) ** 2 + (v / s_across) ** 2))
    return out.astype(np.float32)


def encode(
    grasp: Grasp, transform: Affine, config: BeliefMapConfig = BeliefMapConfig()
) -> NDArray[np.float32]:
    """Encode a grasp in *image* pixels through ``transform`` (image → map) as a belief map."""
    return render_map_grasp(transform.apply_grasp(grasp), config)
