"""Grasp-quality maps (the GG-CNN / GR-ConvNet output convention) decoded into ranked hypotheses.

A network of that family (GG-CNN, Morrison et al. 2018, dougsm/ggcnn; GR-ConvNet, Kumra et al. 2020,
skumra/robotic-grasping) outputs, at its input's resolution, four maps: a grasp quality in [0, 1], the
grasp angle as ``cos 2θ`` and ``sin 2θ``, and the gripper opening as a fraction of ``width_scale_px``.
Their post-processing, written here after their description (``post_process_output`` and
``detect_grasps`` of both projects), with every constant a field of :class:`PeakDecode`:

- the quality map smoothed with a Gaussian of ``quality_sigma_px``, the angle map (``½ atan2(sin,
  cos)``) with ``angle_sigma_px``, the opening map (times ``width_scale_px``) with ``width_sigma_px``
  (scipy's ``gaussian_filter``: nearest-pixel borders, truncated at 4 sigma, as scikit-image's
  ``gaussian`` that they call);
- grasp centres at the local maxima of the smoothed quality (``peak_local_max`` as they call it: a
  pixel equal to the maximum of its ``2 d + 1`` square, above ``threshold``, at least ``d`` =
  ``min_distance_px`` from the border and more than ``d`` (Chebyshev) from every stronger peak taken);
- each peak a hypothesis: its opening from the opening map, its plate length half of that (their
  ``width = length / 2``), its score the smoothed quality there.

Angles: those projects measure θ counter-clockwise with the image's y axis up (``atan2(-dy, dx)`` of the
rectangle's first edge); graspbag's ``theta_rad`` is ``atan2(dy, dx)`` with y down (rows), so
``theta_rad = -θ``. The first edge is the jaw-closing one in both (their "length" is the opening, their
"width" the plate), so the rectangles are the same rectangles.

A frame with fewer peaks than asked for fills the rest with "no grasp" (:attr:`NoGrasp.EMPTY`), ranked
last, so every frame has the same number of hypotheses.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from graspbag.core.grasp import Grasp
from graspbag.core.ranking import NoGrasp, RankingResult
from graspbag.errors import ConfigError

#: the four output maps, in the order the projects return them
ROLES = ("quality", "cos", "sin", "width")


@dataclass(frozen=True, slots=True)
class PeakDecode:
    """The post-processing of a quality-map network (the projects' defaults; pixels of its output)."""

    peaks: int = 5  #: hypotheses per frame (``--hypotheses``): the strongest peaks
    threshold: float = 0.2  #: a peak's smoothed quality must exceed this
    min_distance_px: int = 20  #: peaks keep this far from the border and from each other
    quality_sigma_px: float = 2.0
    angle_sigma_px: float = 2.0
    width_sigma_px: float = 1.0
    width_scale_px: float = 150.0  #: the opening map's 1.0, in output pixels (their ``* 150.0``)

    def __post_init__(self) -> None:
        if self.peaks < 1:
            raise ConfigError(f"--hypotheses must be at least 1, got {self.peaks}")
        if self.min_distance_px < 1:
            raise ConfigError(f"min_distance_px must be at least 1, got {self.min_distance_px}")
        sizes = (self.quality_sigma_px, self.angle_sigma_px, self.width_sigma_px)
        if not all(math.isfinite(s) and s >= 0 for s in sizes):
            raise ConfigError(f"smoothing sigmas must be finite and >= 0, got {sizes}")
        if not (math.isfinite(self.width_scale_px) and self.width_scale_px > 0):
            raise ConfigError(f"width_scale_px must be positive, got {self.width_scale_px}")
        if not math.isfinite(self.threshold):
            raise ConfigError(f"threshold must be finite, got {self.threshold}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _smooth(maps: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """``(B, H, W)`` each map smoothed on its own (no smoothing across the batch)."""
    if sigma == 0:
        return maps
    out: NDArray[np.float32] = ndimage.gaussian_filter(maps, (0, sigma, sigma), mode="nearest", truncate=4.0)
    return out


def smoothed(maps: NDArray[np.float32], config: PeakDecode) -> tuple[NDArray[np.float32], ...]:
    """``(B, 4, H, W)`` raw outputs → the smoothed quality, angle (rad, their convention) and opening
    (output pixels) maps, each ``(B, H, W)``; NaN and infinities become 0 first."""
    arr = np.nan_to_num(np.asarray(maps, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if arr.ndim != 4 or arr.shape[1] != len(ROLES):
        raise ValueError(f"quality-map outputs must be shaped (B, 4, H, W), got {tuple(arr.shape)}")
    quality = _smooth(arr[:, 0], config.quality_sigma_px)
    angle = _smooth((0.5 * np.arctan2(arr[:, 2], arr[:, 1])).astype(np.float32), config.angle_sigma_px)
    width = _smooth(arr[:, 3] * np.float32(config.width_scale_px), config.width_sigma_px)
    return quality, angle, width


def local_peaks(quality: NDArray[np.float32], config: PeakDecode) -> list[tuple[int, int]]:
    """The strongest local maxima ``(row, col)`` of one smoothed ``(H, W)`` quality map, strongest first,
    at most ``config.peaks`` (see the module docstring for the rule)."""
    d = config.min_distance_px
    height, width = quality.shape
    if height <= 2 * d or width <= 2 * d:
        return []
    neighbourhood = ndimage.maximum_filter(quality, size=2 * d + 1, mode="nearest")
    candidate = (quality == neighbourhood) & (quality > config.threshold)
    candidate[:d], candidate[height - d :], candidate[:, :d], candidate[:, width - d :] = (
        False,
        False,
        False,
        False,
    )
    rows, cols = np.nonzero(candidate)
    if rows.size == 0:
        return []
    # strongest first; equal values in row-major order (stable), as a plateau's first pixel
    order = np.argsort(-quality[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    taken: list[tuple[int, int]] = []
    while rows.size and len(taken) < config.peaks:
        r, c = int(rows[0]), int(cols[0])
        taken.append((r, c))
        far = np.maximum(np.abs(rows - r), np.abs(cols - c)) > d
        rows, cols = rows[far], cols[far]
    return taken


def decode_quality_maps(maps: Any, config: PeakDecode = PeakDecode()) -> RankingResult:
    """Decode a ``(B, 4, H, W)`` batch of quality-map outputs (array, or tensor on any device) into a
    :class:`RankingResult` of ``config.peaks`` hypotheses per frame, strongest first, grasps in output
    pixels; ``peak`` is the smoothed quality (the score), ``nll`` and ``template`` do not exist (NaN)."""
    if hasattr(maps, "detach"):
        maps = maps.detach().float().cpu().numpy()
    quality, angle, opening = smoothed(maps, config)
    b, k = quality.shape[0], config.peaks
    peak = np.zeros((b, k), np.float32)
    reason = np.full((b, k), int(NoGrasp.EMPTY), np.int64)
    grasp_map = np.full((b, k, 5), np.nan, np.float32)
    means = np.full((b, k, 2, 2), np.nan, np.float32)
    for i in range(b):
        for j, (r, c) in enumerate(local_peaks(quality[i], config)):
            w = max(float(opening[i, r, c]), 0.0)
            g = Grasp(float(c), float(r), -float(angle[i, r, c]), w / 2, w)
            peak[i, j], reason[i, j] = quality[i, r, c], int(NoGrasp.VALID)
            grasp_map[i, j] = (g.x_px, g.y_px, g.theta_rad, g.h_px, g.w_px)
            means[i, j] = g.plate_centres()
    order = np.tile(np.arange(k, dtype=np.int64), (b, 1))  # peaks come strongest first, invalid last
    nan = np.full((b, k), np.nan, np.float32)
    return RankingResult(
        nll=nan,
        peak=peak,
        reason=reason,
        grasp_map=grasp_map,
        means=means,
        covariances=np.zeros((b, k, 2, 2, 2), np.float32),
        weights=np.full((b, k, 2), 0.5, np.float32),
        background=np.zeros((b, k), np.float32),
        template=nan.copy(),
        rank=order.copy(),
        order=order,
        iterations=0,
        converged=np.ones((b, k), np.bool_),
    )
