"""The learned score: how likely a hypothesis is to be right, from what its fit and the others say.

Every hand-made score (template misfit, NLL, peak, consensus) looks at one property of a hypothesis; a
hypothesis that is right tends to be good on several at once, and to be found by several heads and
test-time transforms. The learned score is a logistic regression over :data:`FEATURES`, each computed
from the fits of one frame (vectorised over the batch: well under a millisecond a frame at M x N = 40):

- the fit's own statistics: template misfit, NLL, peak, the background's share of the mass, the weaker
  plate's weight;
- the frame's context: the misfit above the frame's best, the peak below the frame's highest;
- agreement: how many of the frame's other valid hypotheses land on the same grasp (a soft count: a
  Gaussian in the centre distance at a quarter of the openings, times cos² of the angle between them,
  zero past 30 degrees, over the other valid hypotheses), the vectorised stand-in for the rectangle
  metric the consensus score computes exactly.

Only how reliable a fit looks, never what the grasp is: no opening, plate length or blob size, which
would teach it the sizes of the objects it was learned on (the first version had them and learned that
synthetic grasps are narrow: 51 % top-1 on the real sample's folds against 60 % for the template score,
``docs/real-model.md``).

It is learned where labels cost nothing (graspbag's synthetic scenes, every hypothesis judged under the
rectangle metric, :func:`fit`) for what the ranking does with it: per frame, the softmax of the logits
should put its mass on the frame's right hypotheses (a listwise fit; a plain logistic regression is the
other choice). It travels in the checkpoint (:meth:`LearnedRanker.as_dict`) and ranks by ``-logit``:
lower is better, like every score. Features are standardised with the training set's mean
and spread, so the weights say which feature counts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graspbag.errors import ConfigError

FEATURES = (
    "template",
    "nll",
    "log_peak",
    "background",
    "weaker_weight",
    "template_gap",
    "peak_gap",
    "agreement",
)
_AGREE_ANGLE_RAD = math.radians(30.0)
_AGREE_DISTANCE = 0.25  #: the centre-distance scale of agreement, a fraction of the mean opening


def features(
    nll: NDArray[np.floating],
    peak: NDArray[np.floating],
    template: NDArray[np.floating],
    grasp_map: NDArray[np.floating],
    background: NDArray[np.floating],
    weights: NDArray[np.floating],
    valid: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """``(B, K, F)`` features of every hypothesis (zeros where invalid: those never rank by them)."""
    v = valid.astype(bool)
    k = v.shape[1]
    g = np.where(v[..., None], grasp_map, 0.0).astype(np.float64)
    t = np.where(v, template, 0.0).astype(np.float64)
    log_peak = np.log(np.maximum(np.asarray(peak, np.float64), 1e-6))
    best_t = np.min(np.where(v, t, np.inf), axis=1, keepdims=True)
    best_t = np.where(np.isfinite(best_t), best_t, 0.0)
    top_p = np.max(np.where(v, log_peak, -np.inf), axis=1, keepdims=True)
    top_p = np.where(np.isfinite(top_p), top_p, 0.0)
    out = np.stack(
        [
            t,
            np.where(v, nll, 0.0),
            np.where(v, log_peak, 0.0),
            np.where(v, background, 0.0),
            np.where(v, np.min(weights, axis=-1), 0.0),
            np.where(v, t - best_t, 0.0),
            np.where(v, top_p - log_peak, 0.0),
            _agreement(g, v) / max(k - 1, 1),
        ],
        axis=-1,
    )
    out[~np.isfinite(out)] = 0.0
    return out


def _agreement(g: NDArray[np.float64], v: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``(B, K)`` soft count of the other valid hypotheses on the same grasp (see the module doc)."""
    dx = g[:, :, None, 0] - g[:, None, :, 0]
    dy = g[:, :, None, 1] - g[:, None, :, 1]
    scale = _AGREE_DISTANCE * (g[:, :, None, 4] + g[:, None, :, 4]) / 2 + 1e-6
    dtheta = np.abs(g[:, :, None, 2] - g[:, None, :, 2]) % math.pi
    dtheta = np.minimum(dtheta, math.pi - dtheta)
    near = np.exp(-((dx**2 + dy**2) / scale**2)) * np.cos(dtheta) ** 2 * (dtheta <= _AGREE_ANGLE_RAD)
    pair = v[:, :, None] & v[:, None, :]
    np.einsum("bii->bi", pair)[...] = False  # a hypothesis does not agree with itself
    out: NDArray[np.float64] = np.where(pair, near, 0.0).sum(axis=2)
    return out


@dataclass(frozen=True, slots=True)
class LearnedRanker:
    """A linear score over :data:`FEATURES`: ``logit = bias + weights . (x - mean) / scale``."""

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    trained_on: str = ""  #: what it was learned from, for ``graspbag models`` and the metadata
    examples: int = 0  #: hypotheses it was learned from
    features: tuple[str, ...] = FEATURES

    def __post_init__(self) -> None:
        n = len(self.features)
        if tuple(self.features) != FEATURES:
            raise ConfigError(
                f"learned ranking: features {list(self.features)} are not this graspbag's {list(FEATURES)}; "
                "learn it again (graspbag export --learn-ranking)"
            )
        if not (len(self.mean) == len(self.scale) == len(self.weights) == n):
            raise ConfigError(f"learned ranking: mean, scale and weights must each have {n} values")
        values = [*self.mean, *self.scale, *self.weights, self.bias]
        if not all(math.isfinite(x) for x in values) or min(self.scale) <= 0:
            raise ConfigError("learned ranking: its values must be finite and its scales positive")

    def logit(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(..., F)`` features → each hypothesis's logit (higher: likelier the right one)."""
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale)
        out: NDArray[np.float64] = z @ np.asarray(self.weights) + self.bias
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "features": list(self.features),
            "mean": [round(x, 6) for x in self.mean],
            "scale": [round(x, 6) for x in self.scale],
            "weights": [round(x, 6) for x in self.weights],
            "bias": round(self.bias, 6),
            "trained_on": self.trained_on,
            "examples": self.examples,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> LearnedRanker:
        try:
            return LearnedRanker(
                mean=tuple(float(x) for x in d["mean"]),
                scale=tuple(float(x) for x in d["scale"]),
                weights=tuple(float(x) for x in d["weights"]),
                bias=float(d["bias"]),
                trained_on=str(d.get("trained_on", "")),
                examples=int(d.get("examples", 0)),
                features=tuple(str(x) for x in d.get("features", FEATURES)),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"learned ranking: not a learned ranking record ({err})") from err


def fit(
    x: NDArray[np.float64],
    y: NDArray[np.bool_],
    frames: NDArray[np.int64] | None = None,
    l2: float = 1e-2,
    trained_on: str = "",
) -> LearnedRanker:
    """The regression of ``y`` (right or not) on ``(N, F)`` features ``x`` of valid hypotheses.

    With ``frames`` (each example's frame) it is fitted for what the ranking does with it, picking one
    hypothesis per frame: the loss is the negative log of the softmax mass the frame's logits put on its
    right hypotheses (frames with no right hypothesis, or only right ones, teach nothing and are left
    out); without, a plain logistic regression with the classes weighted alike. Both with an L2 penalty
    ``l2`` on the standardised weights, fitted by L-BFGS."""
    from scipy.optimize import minimize

    x = np.asarray(x, np.float64)
    y = np.asarray(y, bool)
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(x) != len(y):
        raise ConfigError(f"learned ranking: features must be (N, {len(FEATURES)}) with N labels")
    if y.all() or not y.any():
        raise ConfigError("learned ranking: the examples must hold right and wrong hypotheses both")
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = (x - mean) / scale
    n = len(FEATURES)
    loss = _pointwise(z, y, l2) if frames is None else _listwise(z, y, np.asarray(frames, np.int64), l2)
    beta = minimize(loss, np.zeros(n + 1), jac=True, method="L-BFGS-B").x
    return LearnedRanker(
        tuple(mean.tolist()),
        tuple(scale.tolist()),
        tuple(beta[:n].tolist()),
        float(beta[n]),
        trained_on,
        len(x),
    )


def _pointwise(z: NDArray[np.float64], y: NDArray[np.bool_], l2: float) -> Any:
    w = np.where(y, 0.5 / y.mean(), 0.5 / (1 - y.mean())) / len(y)

    def loss(beta: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        s = z @ beta[:-1] + beta[-1]
        p = 1 / (1 + np.exp(-np.clip(s, -30, 30)))
        value = -np.sum(w * np.where(y, np.log(p + 1e-12), np.log(1 - p + 1e-12)))
        grad = np.append(z.T @ (w * (p - y)), np.sum(w * (p - y)))
        return _penalised(value, grad, beta, l2)

    return loss


def _listwise(z: NDArray[np.float64], y: NDArray[np.bool_], frames: NDArray[np.int64], l2: float) -> Any:
    _, frame = np.unique(frames, return_inverse=True)
    count = np.bincount(frame)
    right = np.bincount(frame, weights=y.astype(float))
    useful = (right > 0) & (right < count)
    keep = useful[frame]
    z, y, frame = z[keep], y[keep], np.unique(frame[keep], return_inverse=True)[1]
    m = int(frame.max()) + 1 if len(frame) else 0
    if m == 0:
        raise ConfigError("learned ranking: no frame has both a right and a wrong hypothesis")

    def loss(beta: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        s = z @ beta[:-1]
        top = np.full(m, -np.inf)
        np.maximum.at(top, frame, s)
        e = np.exp(s - top[frame])
        every, good = np.bincount(frame, e, m), np.bincount(frame, e * y, m)
        value = float(np.sum(np.log(every) - np.log(good))) / m
        # d/ds of log(sum e) - log(sum_right e): softmax over all minus softmax over the right ones
        ds = (e / every[frame] - y * e / good[frame]) / m
        grad = np.append(z.T @ ds, 0.0)  # a frame's shared offset does not change its ranking
        return _penalised(value, grad, beta, l2)

    return loss


def _penalised(
    value: float, grad: NDArray[np.float64], beta: NDArray[np.float64], l2: float
) -> tuple[float, NDArray[np.float64]]:
    w = beta[:-1]
    return value + 0.5 * l2 * float(w @ w), grad + np.append(l2 * w, 0.0)


def examples(
    feats: Sequence[NDArray[np.float64]], valid: Sequence[NDArray[np.bool_]], right: Sequence[Sequence[bool]]
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.int64]]:
    """Per frame ``(K, F)`` features, validity and each hypothesis's verdict → the valid ones stacked,
    with the frame each came from."""
    xs = [f[v] for f, v in zip(feats, valid, strict=True)]
    ys = [np.asarray(r, bool)[v] for r, v in zip(right, valid, strict=True)]
    frames = [np.full(int(np.sum(v)), i, dtype=np.int64) for i, v in enumerate(valid)]
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(frames)
