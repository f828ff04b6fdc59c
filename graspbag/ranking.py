"""Batched GMM ranking and belief-map decoding (paper Sec. 3.4), in numpy and a compiled EM kernel.

For every predicted map of a ``(B, M, H, W)`` batch a two-component Gaussian mixture is fitted by
weighted EM: the ``top_k`` strongest pixels are the data points, weighted by their clamped map values.
Each fit runs to its own convergence in :mod:`graspbag.gmmfit` (compiled, one pass over the points per
iteration); the seeding, the decoding and the ranking are array operations over the whole batch, with
no Python loop over pixels, hypotheses or frames. Ranking runs on the CPU whatever device made the
maps: they are needed there anyway (the heatmaps), and the work is small and sequential, which a GPU
only launches slower.

The score of a hypothesis is its mean weighted negative log-likelihood (lower is better); the peak
amplitude is offered as an alternative. The decoded grasp follows the paper: the two means are the plate
centres (``w = |mu1 - mu2|``, ``theta`` = angle of ``mu1→mu2``) and ``h`` is the extent along the plate of
each blob binarised at ``binarise_rel`` of the map's peak (``4 * sqrt`` of its second moment, which is the
major axis of an ellipse, with the 1/12 px² of a pixel's own extent). A map from which no rectangle can
honestly be extracted gives "no grasp" with a :class:`NoGrasp` reason and ranks after every valid one.

Initialisation is deterministic: the first seed is the strongest pixel (ties: the first in row-major
order), the second the pixel that maximises ``(weight / peak) ** seed_power * distance²`` from it; every
pixel then starts in its nearest seed's component.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graspbag.errors import ConfigError
from graspbag.grasp import Grasp
from graspbag.transforms import Affine


class Score(StrEnum):
    """How hypotheses are ranked."""

    NLL = "nll"  #: mean weighted negative log-likelihood of the 2-component GMM fit (the paper's)
    PEAK = "peak"  #: the map's peak amplitude, highest first
    TEMPLATE = "template"  #: misfit to the training parametrisation: 1 - cos² between the map and the
    #: belief map re-rendered from the decoded grasp (sigma along from h, sigma across as in training)


_LOG_2PI = math.log(2 * math.pi)


class HeightFrom(StrEnum):
    """How the plate length ``h`` is read off a map."""

    FIT = "fit"  #: the fitted Gaussian binarised analytically at ``binarise_rel`` of the map's peak
    MASK = "mask"  #: the pixel mask at ``binarise_rel`` of the peak, 4 * sqrt of its second moment


class NoGrasp(IntEnum):
    """Why a map decoded to "no grasp" (``VALID`` when it did not)."""

    VALID = 0
    EMPTY = 1  #: the map's peak is below ``min_peak``: nothing was predicted
    DIFFUSE = 2  #: a component spreads wider than ``max_sigma_px``: noise, not a blob
    ONE_BLOB = 3  #: no valley between the two means: a single blob, not two plates
    DEGENERATE = 4  #: a component has (almost) no weight or a collapsed covariance
    TOO_CLOSE = 5  #: the plate centres are closer than ``min_separation_px``
    TOO_WIDE = 6  #: the plates are further apart than the gripper opens (``max_opening_px``)

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


@dataclass(frozen=True, slots=True)
class RankingConfig:
    """Parameters of the GMM fit, the decoding and the ranking. Lengths are in map pixels.

    Attributes:
        max_iterations: EM iteration limit (the paper: up to 1000).
        tolerance: convergence threshold on the change of the mean weighted log-likelihood.
        top_k: number of strongest pixels fitted per map (0 fits every pixel).
        fit_rel: of those, only pixels at or above this fraction of the map's peak are fitted, so the
            low-level noise of a predicted map does not widen the plate blobs; the covariances are
            corrected for the truncation (exact for a Gaussian blob).
        covariance_floor_px2: added to each covariance's diagonal so a fit never collapses to a point.
        min_peak: maps whose maximum is below this are "empty" (targets peak at 1.0).
        binarise_rel: the blob mask for ``h`` is the map at or above this fraction of its peak.
        mask_mahalanobis: mask pixels further than this many sigmas from their blob's mean are ignored.
        max_sigma_px: largest standard deviation a plate blob may have before it counts as diffuse.
        min_component_weight: smallest mixture weight a component may have.
        min_separation_px: smallest distance between the plate centres.
        valley_ratio: "one blob" when the map at the midpoint of the means exceeds this fraction of the
            weaker mean's value.
        seed_power: the second EM seed maximises ``value**seed_power * distance²`` from the first, so a
            far-away noise pixel cannot outbid the second plate blob.
        background: add a uniform background component to the mixture, so the low-level noise of a
            predicted map is not forced into the two plate blobs (a documented addition to the paper's
            plain two-component fit; the NLL is that of the whole mixture).
        max_background_weight: "diffuse" when the background takes more than this share of the mass.
        height_from: how ``h`` is measured (both binarise at ``binarise_rel`` of the map's peak).
        template_sigma_across_px: the training belief maps' sigma across the plate (``template`` score).
        score: the ranking score; ``template`` is the default because it measured best (docs/experiment.md:
            top-1 78.3 / 63.3 % on the two shape-wise folds against 66.7 / 26.7 % for the GMM NLL).
    """

    max_iterations: int = 1000
    tolerance: float = 1e-4
    top_k: int = 512
    fit_rel: float = 0.1
    covariance_floor_px2: float = 0.01
    min_peak: float = 0.05
    binarise_rel: float = 0.2
    mask_mahalanobis: float = 4.0
    max_sigma_px: float = 12.0
    min_component_weight: float = 0.05
    min_separation_px: float = 1.5
    max_opening_px: float | None = None  #: widest opening (plate centre distance) accepted; None: no gate
    valley_ratio: float = 0.85
    seed_power: float = 4.0
    background: bool = True
    max_background_weight: float = 0.5
    height_from: HeightFrom = HeightFrom.FIT
    template_sigma_across_px: float = 1.5
    score: Score = Score.TEMPLATE

    def __post_init__(self) -> None:
        checks = [
            (self.max_iterations >= 1, "max_iterations must be >= 1"),
            (self.tolerance > 0, "tolerance must be > 0"),
            (self.top_k == 0 or self.top_k >= 16, "top_k must be 0 (all pixels) or >= 16"),
            (0 <= self.fit_rel < 0.5, "fit_rel must be in [0, 0.5)"),
            (self.covariance_floor_px2 > 0, "covariance_floor_px2 must be > 0"),
            (0 <= self.min_peak < 1, "min_peak must be in [0, 1)"),
            (0 < self.binarise_rel < 1, "binarise_rel must be in (0, 1)"),
            (self.mask_mahalanobis > 1, "mask_mahalanobis must be > 1"),
            (self.max_sigma_px > 0, "max_sigma_px must be > 0"),
            (0 <= self.min_component_weight < 0.5, "min_component_weight must be in [0, 0.5)"),
            (self.min_separation_px >= 0, "min_separation_px must be >= 0"),
            (self.max_opening_px is None or self.max_opening_px > 0, "max_opening_px must be > 0"),
            (0 < self.valley_ratio <= 1, "valley_ratio must be in (0, 1]"),
            (self.seed_power >= 1, "seed_power must be >= 1"),
            (0 < self.max_background_weight <= 1, "max_background_weight must be in (0, 1]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"RankingConfig: {message} (got {self})")
        object.__setattr__(self, "score", Score(self.score))
        object.__setattr__(self, "height_from", HeightFrom(self.height_from))

    def as_dict(self) -> dict[str, object]:
        """Plain values, for output metadata."""
        d = asdict(self)
        d["score"] = self.score.value
        d["height_from"] = self.height_from.value
        return d


@dataclass(frozen=True, slots=True)
class Hypothesis:
    """One decoded hypothesis of one frame."""

    index: int  #: which output map (head) of the model
    rank: int  #: 0 is the top-ranked hypothesis
    nll: float
    peak: float
    template: float  #: misfit to the re-rendered belief map (0 is perfect)
    reason: NoGrasp
    grasp: Grasp | None  #: in the pixels of the transform given to :meth:`RankingResult.hypotheses`

    @property
    def valid(self) -> bool:
        return self.reason is NoGrasp.VALID


@dataclass(frozen=True, slots=True)
class RankingResult:
    """Fits, decoded grasps (in map pixels) and ranks of a ``(B, M)`` batch of maps, as numpy arrays."""

    nll: NDArray[np.float32]  #: (B, M) mean weighted NLL of the fit
    peak: NDArray[np.float32]  #: (B, M) map maximum
    reason: NDArray[np.int64]  #: (B, M) NoGrasp codes
    grasp_map: NDArray[np.float32]  #: (B, M, 5) x, y, theta, h, w in map pixels (NaN where invalid)
    means: NDArray[np.float32]  #: (B, M, 2, 2) component means (x, y)
    covariances: NDArray[np.float32]  #: (B, M, 2, 2, 2)
    weights: NDArray[np.float32]  #: (B, M, 2) mixture weights of the two plate components
    background: NDArray[np.float32]  #: (B, M) share of the mass the background component took
    template: NDArray[np.float32]  #: (B, M) misfit to the re-rendered belief map, 0 is perfect
    rank: NDArray[np.int64]  #: (B, M) 0 = best; invalid hypotheses rank after every valid one
    order: NDArray[np.int64]  #: (B, M) hypothesis indices, best first
    iterations: int  #: EM iterations run for the batch
    converged: NDArray[np.bool_]  #: (B, M) whether each fit met the tolerance

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.asarray(self.reason == NoGrasp.VALID, dtype=np.bool_)

    @property
    def top(self) -> NDArray[np.int64]:
        """(B,) index of the top-ranked hypothesis of each frame."""
        return self.order[:, 0]

    def grasps_image(self, map_to_image: Affine | list[Affine]) -> NDArray[np.float64]:
        """All decoded grasps as ``(B, M, 5)`` in image pixels, through one transform per frame."""
        b = self.reason.shape[0]
        transforms = map_to_image if isinstance(map_to_image, list) else [map_to_image] * b
        return _grasps_through(self.grasp_map, self.means, self.valid, transforms)

    def hypotheses(self, frame: int, map_to_image: Affine | None = None) -> list[Hypothesis]:
        """The hypotheses of one frame, best first; grasps in image pixels when a transform is given."""
        t = map_to_image or Affine.identity()
        f = slice(frame, frame + 1)
        g = _grasps_through(self.grasp_map[f], self.means[f], self.valid[f], [t])[0]
        out = []
        for i in self.order[frame]:
            reason = NoGrasp(int(self.reason[frame, i]))
            grasp = None if reason is not NoGrasp.VALID else Grasp(*(float(v) for v in g[i]))
            out.append(
                Hypothesis(
                    int(i),
                    int(self.rank[frame, i]),
                    float(self.nll[frame, i]),
                    float(self.peak[frame, i]),
                    float(self.template[frame, i]),
                    reason,
                    grasp,
                )
            )
        return out


def _grasps_through(
    grasp_map: NDArray[np.float32],
    means: NDArray[np.float32],
    valid: NDArray[np.bool_],
    transforms: list[Affine],
) -> NDArray[np.float64]:
    """``(B, M, 5)`` grasps in map pixels → image pixels: the plate centres are moved, ``h`` scaled."""
    mats = np.stack([t.matrix for t in transforms])  # (B, 2, 3)
    c1 = means[..., 0, :].astype(np.float64)
    c2 = means[..., 1, :].astype(np.float64)

    def move(p: NDArray[np.float64]) -> NDArray[np.float64]:
        moved: NDArray[np.float64] = np.einsum("bij,bmj->bmi", mats[:, :, :2], p) + mats[:, None, :, 2]
        return moved

    q1, q2 = move(c1), move(c2)
    d = q1 - q2
    scale = np.sqrt(np.abs(np.linalg.det(mats[:, :, :2])))[:, None]
    theta = np.arctan2(d[..., 1], d[..., 0])
    theta = (theta + math.pi / 2) % math.pi - math.pi / 2
    out = np.stack(
        [
            (q1[..., 0] + q2[..., 0]) / 2,
            (q1[..., 1] + q2[..., 1]) / 2,
            theta,
            grasp_map[..., 3].astype(np.float64) * scale,
            np.hypot(d[..., 0], d[..., 1]),
        ],
        axis=-1,
    )
    out[~valid] = np.nan
    return out


def _bilinear(values: NDArray[np.floating], width: int, pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sample ``values`` (N, H*W) at points ``pts`` (N, P, 2) in pixel coordinates, clamped to the map."""
    height = values.shape[1] // width
    x = np.clip(pts[..., 0], 0, width - 1)
    y = np.clip(pts[..., 1], 0, height - 1)
    x0 = np.minimum(np.floor(x), width - 2).astype(np.int64)
    y0 = np.minimum(np.floor(y), height - 2).astype(np.int64)
    fx, fy = x - x0, y - y0

    def at(yy: NDArray[np.int64], xx: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.take_along_axis(values, yy * width + xx, 1).astype(np.float64)

    top = at(y0, x0) * (1 - fx) + at(y0, x0 + 1) * fx
    bottom = at(y0 + 1, x0) * (1 - fx) + at(y0 + 1, x0 + 1) * fx
    out: NDArray[np.float64] = top * (1 - fy) + bottom * fy
    return out


def _template_misfit(
    values: NDArray[np.float64],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    energy: NDArray[np.float64],
    grasp: NDArray[np.float64],
    config: RankingConfig,
) -> NDArray[np.float64]:
    """``1 - cos²`` between each map and the belief map its decoded grasp renders to (NaN grasps: inf).

    This is the fit "to the same parametric model that was used to create the ground truth" (paper,
    Sec. 3.4) with the amplitude free: a least-squares scale leaves the misfit
    ``1 - (m.T)² / (|m|² |T|²)``. ``m.T`` is summed over the strongest pixels (``values`` at ``x, y``;
    the template is negligible elsewhere), ``|m|²`` (``energy``) over the whole map, so noise counts
    against a map, and ``|T|²`` is the template's exact integral,
    ``2 pi s_along s_across (1 + exp(-w² / (4 s_across²)))``.
    """
    from graspbag.beliefmaps import SIGMA_TO_H

    finite = np.isfinite(grasp).all(1)
    g = np.nan_to_num(grasp, nan=0.0)
    cx, cy, theta, h, w = (g[:, i, None] for i in range(5))
    ux, uy = np.cos(theta), np.sin(theta)  # opening direction; plates run along (-uy, ux)
    s_along = np.maximum(h / SIGMA_TO_H, 0.3)
    s_across = config.template_sigma_across_px
    dot = np.zeros(len(values))
    for sign in (1.0, -1.0):
        dx = x - (cx + sign * ux * w / 2)
        dy = y - (cy + sign * uy * w / 2)
        along = (-dx * uy + dy * ux) / s_along
        across = (dx * ux + dy * uy) / s_across
        dot += (values * np.exp(-0.5 * (along**2 + across**2))).sum(1)
    t_energy = 2 * math.pi * s_along[:, 0] * s_across * (1 + np.exp(-(w[:, 0] ** 2) / (4 * s_across**2)))
    misfit = np.maximum(1 - dot**2 / np.maximum(energy * t_energy, 1e-12), 0.0)
    return np.where(finite, misfit, math.inf)


def _fit_em(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    counts: NDArray[np.int64],
    near2: NDArray[np.bool_],
    total: NDArray[np.float64],
    log_area: float,
    config: RankingConfig,
) -> NDArray[np.float64]:
    """Weighted EM of every map from the hard split ``near2`` (:mod:`graspbag.gmmfit`): ``(N, COLUMNS)``."""
    from graspbag import gmmfit

    out = np.empty((len(w), gmmfit.COLUMNS))
    gmmfit.fit_maps(
        x,
        y,
        w,
        counts,
        near2,
        total,
        log_area,
        config.covariance_floor_px2,
        config.tolerance,
        config.max_iterations,
        config.background,
        out,
    )
    return out


def _plate_length(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    peak: NDArray[np.float64],
    fit: tuple[NDArray[np.float64], ...],
    opening: tuple[NDArray[np.float64], NDArray[np.float64]],
    samples: NDArray[np.float64],
    config: RankingConfig,
) -> tuple[NDArray[np.float64], list[NDArray[np.float64]]]:
    """``h`` of every fit (``config.height_from``), and each blob's mask-based length (both are checked:
    a blob with no pixels above the level is degenerate). ``fit``: the canonical (mx, my, sxx, syy, sxy)
    with the truncation undone; ``opening``: the unit vector from the second mean to the first."""
    eps = 1e-12
    mx, my, sxx, syy, sxy = fit
    ux, uy = opening
    nx, ny = -uy, ux  # plate direction
    midx, midy = (mx[:, 0] + mx[:, 1]) / 2, (my[:, 0] + my[:, 1]) / 2
    # h: each blob's mask (>= binarise_rel * peak), split by the bisector of the means.
    mask = w >= config.binarise_rel * peak[:, None]
    side = (x - midx[:, None]) * ux[:, None] + (y - midy[:, None]) * uy[:, None]
    t_along = (x - midx[:, None]) * nx[:, None] + (y - midy[:, None]) * ny[:, None]
    h_parts = []
    for c, half in enumerate((side > 0, side <= 0)):
        # Stray pixels above the level but far from the blob (noise) are not part of the plate.
        ddx, ddy = x - mx[:, c : c + 1], y - my[:, c : c + 1]
        det_c = np.maximum(sxx[:, c] * syy[:, c] - sxy[:, c] ** 2, eps)[:, None]
        mahal_c = (
            syy[:, c : c + 1] * ddx**2 - 2 * sxy[:, c : c + 1] * ddx * ddy + sxx[:, c : c + 1] * ddy**2
        ) / det_c
        part = mask & half & (mahal_c <= config.mask_mahalanobis**2)
        m0 = np.maximum(part.sum(1), eps)
        m1 = np.where(part, t_along, 0.0).sum(1) / m0
        m2 = np.where(part, t_along**2, 0.0).sum(1) / m0
        h_parts.append(4 * np.sqrt(np.maximum(m2 - m1**2, 0) + 1 / 12))
    if config.height_from is HeightFrom.MASK:
        h = (h_parts[0] + h_parts[1]) / 2
    else:
        # The fitted blob binarised analytically: a Gaussian of amplitude A crosses binarise_rel * peak
        # at sqrt(2 ln(A / (binarise_rel * peak))) sigmas along the plate. Sub-pixel, unlike the mask.
        var_along = sxx * nx[:, None] ** 2 + 2 * sxy * nx[:, None] * ny[:, None] + syy * ny[:, None] ** 2
        level = np.maximum(samples[:, :2] / np.maximum(config.binarise_rel * peak, eps)[:, None], 1.0)
        h = (2 * np.sqrt(np.maximum(var_along, 0) * 2 * np.log(level))).mean(1)

    return h, h_parts


def _reasons(
    *,
    sep: NDArray[np.float64],
    samples: NDArray[np.float64],
    weights: NDArray[np.float64],
    eigenvalues: tuple[NDArray[np.float64], NDArray[np.float64]],
    lengths: tuple[NDArray[np.float64], ...],
    background: NDArray[np.float64],
    peak: NDArray[np.float64],
    total: NDArray[np.float64],
    nll: NDArray[np.float64],
    config: RankingConfig,
) -> NDArray[np.int64]:
    """The :class:`NoGrasp` code of every fit (``VALID`` where a rectangle can honestly be read off)."""
    eps = 1e-12
    eig_min, eig_max = eigenvalues
    h, *h_parts = lengths
    background_weight = background
    weaker = np.minimum(samples[:, 0], samples[:, 1])
    with np.errstate(invalid="ignore"):
        checks = [
            (sep > (config.max_opening_px or math.inf), NoGrasp.TOO_WIDE),
            (sep < config.min_separation_px, NoGrasp.TOO_CLOSE),
            (samples[:, 2] > config.valley_ratio * weaker, NoGrasp.ONE_BLOB),
            (
                (weights.min(1) < config.min_component_weight)
                | (eig_min.min(1) <= 1.5 * config.covariance_floor_px2)
                | (h_parts[0] <= 0)
                | (h_parts[1] <= 0)
                | ~np.isfinite(h)
                | ~np.isfinite(sep)
                | (h <= 0),
                NoGrasp.DEGENERATE,
            ),
            (
                (np.sqrt(eig_max.max(1)) > config.max_sigma_px)
                | (background_weight > config.max_background_weight),
                NoGrasp.DIFFUSE,
            ),
            ((peak < max(config.min_peak, 1e-9)) | (total <= eps) | ~np.isfinite(nll), NoGrasp.EMPTY),
        ]
    reason = np.zeros(len(sep), dtype=np.int64)
    for failed, code in checks:  # later assignments win, so the most basic failure is the one reported
        reason[failed] = int(code)
    return reason


def _strongest(vals: NDArray[np.float32], k: int) -> NDArray[np.int64]:
    """Indices of each row's ``k`` strongest pixels (finite, non-negative values), strongest first,
    ties in pixel order (:func:`graspbag.gmmfit.strongest`)."""
    from graspbag import gmmfit

    out = np.empty((len(vals), k), dtype=np.int64)
    gmmfit.strongest(np.ascontiguousarray(vals), k, out)
    return out


def rank_maps(maps: Any, config: RankingConfig = RankingConfig()) -> RankingResult:
    """Fit, decode and rank every map of a ``(B, M, H, W)`` batch: an array, or a tensor on any device.

    Grasps come out in map pixels; use :meth:`RankingResult.grasps_image` or
    :meth:`RankingResult.hypotheses` with the map→image transform to get image pixels.
    """
    if hasattr(maps, "detach"):  # a torch tensor, wherever it is (torch itself is not imported here)
        maps = maps.detach().float().cpu().numpy()
    arr = np.asarray(maps, dtype=np.float32)
    if arr.ndim != 4:
        raise ValueError(f"maps must be shaped (B, M, H, W), got {tuple(arr.shape)}")
    b, m, height, width = arr.shape
    if height < 2 or width < 2:
        raise ValueError(f"maps must be at least 2x2 pixels, got {height}x{width}")
    from graspbag import gmmfit as G

    n = b * m
    eps = 1e-12
    vals32 = np.fmax(arr.reshape(n, height * width), 0.0)  # NaN and negative values: 0
    if not np.isfinite(vals32.max(initial=0.0)):
        vals32[~np.isfinite(vals32)] = 0.0
    k = height * width if config.top_k == 0 else min(config.top_k, height * width)
    idx = _strongest(vals32, k)
    w_top = np.take_along_axis(vals32, idx, 1).astype(np.float64)  # strongest first
    peak = w_top[:, 0].copy()
    fit_level = config.fit_rel * peak
    fitted = w_top >= fit_level[:, None]
    w = np.where(fitted, w_top, 0.0)
    counts = fitted.sum(1)  # the fitted points are each row's first
    x = (idx % width).astype(np.float64)
    y = (idx // width).astype(np.float64)
    total = np.maximum(w.sum(1), eps)

    # Deterministic seeds (the strongest pixel; the second maximises (w/peak)^p d² from it), then a
    # hard split between them.
    s1x, s1y = x[:, :1], y[:, :1]
    far = (w / np.maximum(peak, eps)[:, None]) ** config.seed_power * ((x - s1x) ** 2 + (y - s1y) ** 2)
    j2 = far.argmax(axis=1)[:, None]
    s2x, s2y = np.take_along_axis(x, j2, 1), np.take_along_axis(y, j2, 1)
    near2 = ((x - s2x) ** 2 + (y - s2y) ** 2) < ((x - s1x) ** 2 + (y - s1y) ** 2)
    fit = _fit_em(x, y, w, counts, near2, total, math.log(height * width), config)
    # Columns MX0 .. NK1: mx, my, sxx, syy, sxy, nk, two components each.
    mx, my, sxx, syy, sxy, nk = (fit[:, G.MX0 + 2 * j : G.MX0 + 2 * j + 2] for j in range(6))
    background_weight, nll = fit[:, G.BACKGROUND], -fit[:, G.LL]

    # Decoding. Component order is made canonical (leftmost first, then topmost) so results do not
    # depend on which seed a blob happened to get.
    swap = ((mx[:, 1] < mx[:, 0]) | ((mx[:, 1] == mx[:, 0]) & (my[:, 1] < my[:, 0])))[:, None]
    mx, my, sxx, syy, sxy, nk = (np.where(swap, t[:, ::-1], t) for t in (mx, my, sxx, syy, sxy, nk))
    weights = nk / nk.sum(1, keepdims=True)
    midx, midy = (mx[:, 0] + mx[:, 1]) / 2, (my[:, 0] + my[:, 1]) / 2
    samples = _bilinear(
        vals32,
        width,
        np.stack(
            [np.stack([mx[:, 0], my[:, 0]], 1), np.stack([mx[:, 1], my[:, 1]], 1), np.stack([midx, midy], 1)],
            1,
        ),
    )
    # Only pixels at or above fit_level were fitted: a Gaussian seen above the level at Mahalanobis
    # radius r0 has its covariance shrunk by c = (1 - e^-q (1 + q)) / (1 - e^-q), q = r0² / 2. Undo it.
    # A component whose mean is not above the level is no blob seen above it: no covariance to recover
    # (NaN, so the fit is reported degenerate).
    if config.fit_rel > 0:
        ratio = samples[:, :2] / np.maximum(fit_level, eps)[:, None]
        q = np.log(np.maximum(ratio, 1 + 1e-6))
        shrink = np.where(ratio > 1 + 1e-6, -np.expm1(-q) - q * np.exp(-q), math.nan) / -np.expm1(-q)
        sxx, syy, sxy = sxx / shrink, syy / shrink, sxy / shrink
    half_trace = (sxx + syy) / 2
    root = np.sqrt(((sxx - syy) / 2) ** 2 + sxy**2)
    eig_max, eig_min = half_trace + root, half_trace - root
    ox, oy = mx[:, 0] - mx[:, 1], my[:, 0] - my[:, 1]
    sep = np.sqrt(ox**2 + oy**2)
    ux, uy = ox / np.maximum(sep, eps), oy / np.maximum(sep, eps)  # opening direction

    h, h_parts = _plate_length(x, y, w, peak, (mx, my, sxx, syy, sxy), (ux, uy), samples, config)

    reason = _reasons(
        sep=sep,
        samples=samples,
        weights=weights,
        eigenvalues=(eig_min, eig_max),
        lengths=(h, *h_parts),
        background=background_weight,
        peak=peak,
        total=total,
        nll=nll,
        config=config,
    )
    valid = reason == 0

    theta = np.arctan2(uy, ux)
    theta = np.remainder(theta + math.pi / 2, math.pi) - math.pi / 2
    grasp = np.stack([midx, midy, theta, h, sep], axis=1)
    grasp[~valid] = math.nan

    template = _template_misfit(w_top, x, y, np.square(vals32).sum(1, dtype=np.float64), grasp, config)
    score = {Score.NLL: nll, Score.PEAK: -peak, Score.TEMPLATE: template}[config.score]
    score = np.where(valid & np.isfinite(score), score, math.inf).reshape(b, m)
    # Stable sort on a score with invalid hypotheses at +inf: ties keep the head order.
    order = np.argsort(score, axis=1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(m)[None, :].repeat(b, 0), 1)

    def out(t: NDArray[np.floating], *shape: int) -> NDArray[np.float32]:
        return np.asarray(t.reshape(b, m, *shape), dtype=np.float32)

    means = np.stack([mx, my], axis=2)  # (N, 2, 2): component, (x, y)
    covs = np.stack([np.stack([sxx, sxy], 2), np.stack([sxy, syy], 2)], 3)
    return RankingResult(
        nll=out(nll),
        peak=out(peak),
        reason=reason.reshape(b, m),
        grasp_map=out(grasp, 5),
        means=out(means, 2, 2),
        covariances=out(covs, 2, 2, 2),
        weights=out(weights, 2),
        background=out(background_weight),
        template=out(template),
        rank=rank,
        order=order,
        iterations=int(fit[:, G.ITERATIONS].max(initial=0)),
        converged=(fit[:, G.CONVERGED] > 0).reshape(b, m),
    )
