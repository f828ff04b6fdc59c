"""The consensus score: a hypothesis scored with the hypotheses that agree with it.

With test-time transforms a frame has M x N hypotheses, and a grasp the network finds in several turned
copies of the image is likelier than one it finds once. The consensus score of a hypothesis is the mean
template misfit of it and every other valid hypothesis that matches it under the rectangle metric (IoU
above the threshold and angles within the limit, computed on the decoded rectangles, which are in one
frame: the plain crop's map), lower is better; a hypothesis nothing agrees with keeps its own misfit.
Only the ``candidates`` best by misfit are scored so (the IoU is exact polygon clipping, K x candidates
pairs at most, most refused by their angle or distance first); the others rank after them by misfit.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from graspbag.core.grasp import Grasp
from graspbag.core.metric import MetricConfig, polygon_iou

#: what a consensus score can never reach: the others rank after every candidate, still by misfit
NOT_A_CANDIDATE = 10.0


def consensus_scores(
    grasps: NDArray[np.floating],
    valid: NDArray[np.bool_],
    template: NDArray[np.floating],
    candidates: int = 10,
    metric: MetricConfig = MetricConfig(),
) -> NDArray[np.float64]:
    """``(B, K)`` consensus scores (lower is better; +inf where invalid) of ``(B, K, 5)`` decoded grasps
    ``(x, y, theta, h, w)`` with their validity and template misfit."""
    b, k = valid.shape
    out = np.full((b, k), math.inf)
    limit = math.radians(metric.angle_threshold_deg)
    for f in range(b):
        idx = np.flatnonzero(valid[f] & np.isfinite(template[f]))
        if idx.size == 0:
            continue
        g, t = grasps[f].astype(np.float64), template[f].astype(np.float64)
        order = idx[np.argsort(t[idx], kind="stable")]
        out[f, order[candidates:]] = t[order[candidates:]] + NOT_A_CANDIDATE
        reach = np.hypot(g[:, 3], g[:, 4]) / 2  #: half diagonals: rectangles further apart cannot overlap
        corners = {int(j): Grasp(*g[j]).corners() for j in idx}
        for i in order[:candidates]:
            d = np.abs(g[idx, 2] - g[i, 2]) % math.pi
            near = (
                (np.minimum(d, math.pi - d) <= limit)
                & (np.hypot(g[idx, 0] - g[i, 0], g[idx, 1] - g[i, 1]) < reach[idx] + reach[i])
                & (idx != i)
            )
            agree = [
                int(j)
                for j in idx[near]
                if polygon_iou(corners[int(i)], corners[int(j)]) > metric.iou_threshold
            ]
            out[f, i] = float(np.mean(t[[int(i), *agree]]))
    return out
