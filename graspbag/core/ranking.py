"""Batched GMM ranking and belief-map decoding (paper Sec. 3.4), in compiled kernels over each map.

For every predicted map of a ``(B, M, H, W)`` batch a two-component Gaussian mixture is fitted by
weighted EM: the ``top_k`` strongest pixels are the data points, weighted by their clamped map values.
Each map is one pass of compiled code (C, built at install) per step, over its own points only: the selection and
the seeding and each fit to its own convergence in :mod:`graspbag.core.gmmfit`, the decoding below in
:mod:`graspbag.core.gmmdecode`; this module holds the rules, the configuration and the ranking over the
batch. Ranking runs on the CPU whatever device made the maps: they are needed there anyway (the
heatmaps), and the work is small and sequential, which a GPU only launches slower; the kernels
release the GIL, so stage threads rank different frames at once.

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
import threading
from dataclasses import asdict, dataclass, fields, replace
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graspbag.core.beliefmaps import SIGMA_ACROSS_PX
from graspbag.core.grasp import Grasp
from graspbag.core.learned import LearnedRanker
from graspbag.core.transforms import Affine
from graspbag.errors import ConfigError


class Score(StrEnum):
    """How hypotheses are ranked."""

    NLL = "nll"  #: mean weighted negative log-likelihood of the 2-component GMM fit (the paper's)
    PEAK = "peak"  #: the map's peak amplitude, highest first
    TEMPLATE = "template"  #: misfit to the training parametrisation: 1 - cos² between the map and the
    #: belief map re-rendered from the decoded grasp (sigma along from h, sigma across as in training)
    CONSENSUS = "consensus"  #: the mean misfit of a hypothesis and those that match it under the
    #: rectangle metric (the test-time transforms' agreement: :mod:`graspbag.core.consensus`)
    LEARNED = "learned"  #: the log-odds that the hypothesis is right, learned on synthetic scenes from
    #: its fit's statistics and the others' agreement (:mod:`graspbag.core.learned`; the model carries it)
    LOCAL = "local"  #: the template misfit with the map's energy counted over the pixels the fit uses
    #: (its ``top_k`` strongest) rather than the whole map: faint mass elsewhere is not held against it


_LOG_2PI = math.log(2 * math.pi)
NO_LEARNED_RANKING = (
    "the learned score needs a model that carries a learned ranking (graspbag models says which do; "
    "graspbag export CKPT -o OUT --learn-ranking SYNTH_DIR adds one)"
)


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
    template_sigma_across_px: float = SIGMA_ACROSS_PX
    score: Score = Score.TEMPLATE
    consensus_candidates: int = 10  #: the best by misfit that the consensus score scores
    learned: LearnedRanker | None = None  #: the learned score's regression (the model's, when it has one)
    #: a frame whose every hypothesis decoded to "no grasp": each map fitted again inside a disc about
    #: its peak, of the widest opening's radius (``max_opening_px``; half the map without a gate), so
    #: that a map holding more than one grasp is not one two-blob fit spread over all of them; None:
    #: the model's own choice (:meth:`Checkpoint.ranking`), off where there is no model
    refit_no_grasp: bool | None = None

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
            (self.consensus_candidates >= 1, "consensus_candidates must be >= 1"),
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
        d.pop("learned")  # asdict's copy of a record with tuples; the record itself when there is one
        if self.learned is not None:
            d["learned"] = self.learned.as_dict()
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
    #: (B, M) the template misfit over the fitted pixels only (:attr:`Score.LOCAL`); None where the
    #: maps were not fitted (a quality-map model's own decoding)
    template_local: NDArray[np.float32] | None = None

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
        f = slice(frame, frame + 1)
        arrays: dict[str, Any] = {k: v[f] for k, v in _fields(self).items() if isinstance(v, np.ndarray)}
        part = replace(self, **arrays)
        return part.all_hypotheses([map_to_image or Affine.identity()])[0]

    def all_hypotheses(self, map_to_image: list[Affine]) -> list[list[Hypothesis]]:
        """The hypotheses of every frame, best first, grasps through each frame's transform to image
        pixels (one array pass for the batch; Python values, not numpy scalars, in the objects)."""
        g = _grasps_through(self.grasp_map, self.means, self.valid, map_to_image).tolist()
        reasons = [list(map(NoGrasp, row)) for row in self.reason.tolist()]
        rank, nll, peak = self.rank.tolist(), self.nll.tolist(), self.peak.tolist()
        template = self.template.tolist()
        out = []
        for b, order in enumerate(self.order.tolist()):
            out.append(
                [
                    Hypothesis(
                        i,
                        rank[b][i],
                        nll[b][i],
                        peak[b][i],
                        template[b][i],
                        reasons[b][i],
                        Grasp(*g[b][i]) if reasons[b][i] is NoGrasp.VALID else None,
                    )
                    for i in order
                ]
            )
        return out


def _fields(result: RankingResult) -> dict[str, Any]:
    return {f.name: getattr(result, f.name) for f in fields(result)}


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


def _decode_params(config: RankingConfig) -> NDArray[np.float64]:
    """The parameters of :func:`graspbag.core.gmmdecode.decode_fits`, as its vector."""
    from graspbag.core import gmmdecode as D
    from graspbag.core.beliefmaps import SIGMA_TO_H

    p = np.empty(D.PARAMS)
    p[D.FIT_REL], p[D.FLOOR], p[D.MIN_PEAK] = config.fit_rel, config.covariance_floor_px2, config.min_peak
    p[D.BINARISE_REL], p[D.MASK_MAHALANOBIS] = config.binarise_rel, config.mask_mahalanobis
    p[D.MAX_SIGMA], p[D.MIN_WEIGHT] = config.max_sigma_px, config.min_component_weight
    p[D.MIN_SEPARATION], p[D.MAX_OPENING] = config.min_separation_px, config.max_opening_px or math.inf
    p[D.VALLEY_RATIO], p[D.MAX_BACKGROUND] = config.valley_ratio, config.max_background_weight
    p[D.HEIGHT_FROM_MASK] = float(config.height_from is HeightFrom.MASK)
    p[D.SIGMA_ACROSS], p[D.SIGMA_TO_H] = config.template_sigma_across_px, SIGMA_TO_H
    return p


def score_values(
    score: Score, fits: RankingResult, config: RankingConfig = RankingConfig()
) -> NDArray[np.float64]:
    """``(B, M)`` values of a ranking score over one batch of fits, lower is better, +inf where a
    hypothesis is invalid: the one place a score is defined (ranking and evaluation's per-score top-1
    both use it)."""
    valid = fits.valid
    if score is Score.CONSENSUS:
        from graspbag.core.consensus import consensus_scores

        return consensus_scores(fits.grasp_map, valid, fits.template, config.consensus_candidates)
    value: Any
    if score is Score.LOCAL:
        if fits.template_local is None:
            raise ConfigError("the local score needs belief maps fitted by the GMM ranking")
        value = fits.template_local
    elif score is Score.LEARNED:
        if config.learned is None:
            raise ConfigError(NO_LEARNED_RANKING)
        value = -config.learned.logit(learned_features(fits))
    else:
        value = {Score.NLL: fits.nll, Score.PEAK: -np.asarray(fits.peak), Score.TEMPLATE: fits.template}
        value = value[score]
    out: NDArray[np.float64] = np.where(valid & np.isfinite(value), value, math.inf).astype(np.float64)
    return out


def learned_features(fits: RankingResult) -> NDArray[np.float64]:
    """``(B, M, F)`` the learned score's features of a batch of fits (:func:`graspbag.core.learned.features`)."""
    from graspbag.core.learned import features

    return features(
        fits.nll,
        fits.peak,
        fits.template,
        fits.grasp_map,
        fits.background,
        fits.weights,
        fits.valid,
    )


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
    from graspbag.core import gmmfit as G

    n = b * m
    # the kernels read NaN, negative and infinite values as 0 (no cleaned copy)
    vals32 = np.ascontiguousarray(arr).reshape(n, height * width)
    arrays = _fit_and_decode(vals32, height, width, config)
    if config.refit_no_grasp:
        reasons = arrays["reason"].reshape(b, m)
        # no valid hypothesis, and some map not empty (a disc cannot raise a map's peak above min_peak)
        empty = (reasons != NoGrasp.VALID).all(axis=1) & (reasons != NoGrasp.EMPTY).any(axis=1)
        if empty.any():
            rows = np.flatnonzero(np.repeat(empty, m))
            radius = config.max_opening_px or min(height, width) / 2
            again = _fit_and_decode(
                _about_peak(G.clean_maps(vals32[rows]), height, width, radius), height, width, config
            )
            # a frame the refit gives a grasp takes all its refitted hypotheses; one it does not keeps
            # its own fits, and with them its reasons (a too-wide grasp stays "too wide")
            found = np.repeat((again["reason"].reshape(-1, m) == NoGrasp.VALID).any(axis=1), m)
            for key, values in again.items():
                arrays[key][rows[found]] = values[found]
    shapes = {"grasp_map": (5,), "means": (2, 2), "covariances": (2, 2, 2), "weights": (2,)}
    common: dict[str, Any] = {
        "reason": arrays.pop("reason").reshape(b, m),
        "iterations": int(arrays.pop("iterations").max(initial=0)),
        "converged": arrays.pop("converged").reshape(b, m),
    }
    shaped: dict[str, Any] = {k: v.reshape(b, m, *shapes.get(k, ())) for k, v in arrays.items()}
    heads = np.arange(m)[None, :].repeat(b, 0)
    # Scored at the fits' own precision; the result holds float32 arrays.
    exact = RankingResult(**shaped, rank=heads, order=heads, **common)
    # Stable sort on a score with invalid hypotheses at +inf: ties keep the head order.
    order = np.argsort(score_values(config.score, exact, config), axis=1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, heads, 1)
    single: dict[str, Any] = {k: np.asarray(t, np.float32) for k, t in shaped.items()}
    return RankingResult(
        **single,
        rank=rank,
        order=order,
        **common,
    )


_SCRATCH = threading.local()
#: points up to which a thread keeps its selection's arrays for its next call (4 float64 arrays: 32 MB)
_SCRATCH_POINTS = 1 << 20


def _points_scratch(n: int, k: int) -> tuple[NDArray[Any], ...]:
    """``x, y, w, w_top`` (float64) and ``near2`` (bool), ``(n, k)``: the selection's arrays, which no
    result keeps, reused by this thread's next ranking of as many points (fresh megabytes each call
    cost their page faults: a tenth of the ranking at x8)."""
    held = getattr(_SCRATCH, "points", None)
    if held is not None and held[0].shape[1] == k and len(held[0]) >= n:
        return tuple(a[:n] for a in held)
    arrays = (*(np.empty((n, k)) for _ in range(4)), np.empty((n, k), dtype=np.bool_))
    if n * k <= _SCRATCH_POINTS:
        _SCRATCH.points = arrays
    return arrays


def _fit_and_decode(
    vals32: NDArray[np.float32], height: int, width: int, config: RankingConfig
) -> dict[str, NDArray[Any]]:
    """The fits and decodings of ``(N, H * W)`` maps (C-ordered float32), one row per map: what :func:`rank_maps`
    ranks (``reason``, ``converged`` and ``iterations`` besides the result's arrays)."""
    from graspbag.core import gmmdecode as D
    from graspbag.core import gmmfit as G

    n = len(vals32)
    k = height * width if config.top_k == 0 else min(config.top_k, height * width)
    x, y, w, w_top, near2 = _points_scratch(n, k)
    counts = np.empty(n, dtype=np.int64)
    stats = np.empty((n, 3))
    points = (x, y, w, w_top, near2, counts, stats)
    G.select_points(vals32, width, k, config.fit_rel, config.seed_power, *points)
    fit = np.empty((n, G.COLUMNS))
    G.fit_maps(
        x,
        y,
        w,
        counts,
        near2,
        np.ascontiguousarray(stats[:, G.TOTAL]),
        math.log(height * width),
        config.covariance_floor_px2,
        config.tolerance,
        config.max_iterations,
        config.background,
        fit,
    )
    reason = np.empty(n, dtype=np.int64)
    grasp, blobs, template = np.empty((n, 5)), np.empty((n, 2, 6)), np.empty(n)
    D.decode_fits(
        fit, vals32, width, x, y, w, w_top, stats, _decode_params(config), reason, grasp, blobs, template
    )
    # the misfit is 1 - dot² / (energy · template energy): over the fitted pixels' energy instead
    fitted = np.einsum("nk,nk->n", w_top, w_top)
    local, scored = np.full(n, math.inf), np.isfinite(template)  # an invalid hypothesis's stays inf
    local[scored] = np.maximum(
        1 - (1 - template[scored]) * stats[scored, G.ENERGY] / np.maximum(fitted[scored], 1e-300), 0.0
    )
    sxx, syy, sxy = blobs[..., 2], blobs[..., 3], blobs[..., 4]
    return {
        "nll": -fit[:, G.LL],
        "peak": stats[:, G.PEAK],
        "grasp_map": grasp,
        "means": blobs[..., :2],
        "covariances": np.stack([np.stack([sxx, sxy], 2), np.stack([sxy, syy], 2)], 3),  # (N, 2, 2, 2)
        "weights": blobs[..., 5],
        "background": fit[:, G.BACKGROUND],
        "template": template,
        "template_local": local,
        "reason": reason,
        "converged": fit[:, G.CONVERGED] > 0,
        "iterations": fit[:, G.ITERATIONS],
    }


def _about_peak(vals32: NDArray[np.float32], height: int, width: int, radius: float) -> NDArray[np.float32]:
    """``(N, H * W)`` maps with every pixel further than ``radius`` from the map's peak set to 0."""
    peaks = np.argmax(vals32, axis=1)
    py, px = np.divmod(peaks, width)
    yy, xx = np.divmod(np.arange(height * width), width)
    far = (yy[None] - py[:, None]) ** 2 + (xx[None] - px[:, None]) ** 2 > radius * radius
    out: NDArray[np.float32] = np.where(far, np.float32(0), vals32).astype(np.float32)
    return out


def decode_map(
    belief_map: NDArray[np.floating], transform: Affine, config: RankingConfig | None = None
) -> Hypothesis:
    """Decode one ``(H, W)`` map into a grasp in image pixels (``transform`` is image → map).

    The result's ``grasp`` is ``None`` and its ``reason`` says why when no rectangle can honestly be
    extracted. For batches use :func:`rank_maps`.
    """
    maps = np.asarray(belief_map, dtype=np.float32)[None, None]
    result = rank_maps(maps, config or RankingConfig())
    return result.hypotheses(0, transform.inverse())[0]
