"""The compiled decoding of :mod:`graspbag.core.ranking` (numba): each map's fit → a grasp, the reason when
there is none, and the template misfit, one map at a time over its own points.

The arithmetic follows the array formulation that came before it, value for value (NaN where a value
cannot be had, so that the checks behave as they did; divisions as IEEE and numpy do them, never an
exception); only the order of the sums over a map's points differs. The rules themselves are
documented in :mod:`graspbag.core.ranking`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from graspbag.core import gmmfit as G

_EPS = 1e-12
#: fields of the parameter vector (:func:`params`)
(
    FIT_REL,
    FLOOR,
    MIN_PEAK,
    BINARISE_REL,
    MASK_MAHALANOBIS,
    MAX_SIGMA,
    MIN_WEIGHT,
    MIN_SEPARATION,
    MAX_OPENING,
    VALLEY_RATIO,
    MAX_BACKGROUND,
    HEIGHT_FROM_MASK,
    SIGMA_ACROSS,
    SIGMA_TO_H,
) = range(14)
PARAMS = 14  #: the parameter vector's length
#: the no-grasp codes (graspbag.core.ranking.NoGrasp)
VALID, EMPTY, DIFFUSE, ONE_BLOB, DEGENERATE, TOO_CLOSE, TOO_WIDE = range(7)


@njit(cache=True, nogil=True, error_model="numpy")
def _bilinear(vals: NDArray[np.float32], width: int, px: float, py: float) -> float:
    """The map at a point in pixel coordinates, clamped to the map."""
    height = len(vals) // width
    xc = min(max(px, 0.0), width - 1.0)
    yc = min(max(py, 0.0), height - 1.0)
    x0 = int(min(math.floor(xc), width - 2.0))
    y0 = int(min(math.floor(yc), height - 2.0))
    fx, fy = xc - x0, yc - y0
    top = np.float64(vals[y0 * width + x0]) * (1 - fx) + np.float64(vals[y0 * width + x0 + 1]) * fx
    bottom = (
        np.float64(vals[(y0 + 1) * width + x0]) * (1 - fx) + np.float64(vals[(y0 + 1) * width + x0 + 1]) * fx
    )
    return float(top * (1 - fy) + bottom * fy)


@njit(cache=True, nogil=True, error_model="numpy")
def _mask_length(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    level: float,
    mid: tuple[float, float],
    u: tuple[float, float],
    blob: tuple[float, float, float, float, float],
    first: bool,
    mahalanobis2: float,
) -> float:
    """The length along the plate of one blob's mask: the points of weight at or above ``level`` on
    the blob's side of the bisector (``first``: the side the opening direction ``u`` points to) and
    within ``mahalanobis`` of its mean, as ``4 * sqrt`` of their second moment (+ 1/12 px²)."""
    midx, midy = mid
    ux, uy = u
    mx, my, sxx, syy, sxy = blob
    det = np.maximum(sxx * syy - sxy**2, _EPS)
    m0 = m1 = m2 = 0.0
    for j in range(len(w)):
        side = (x[j] - midx) * ux + (y[j] - midy) * uy
        ddx, ddy = x[j] - mx, y[j] - my
        mahal = (syy * ddx**2 - 2 * sxy * ddx * ddy + sxx * ddy**2) / det
        on_side = side > 0 if first else side <= 0  # (NaN is on neither side)
        if w[j] >= level and on_side and mahal <= mahalanobis2:
            t = (x[j] - midx) * -uy + (y[j] - midy) * ux
            m0 += 1.0
            m1 += t
            m2 += t * t
    m0 = max(m0, _EPS)
    m1, m2 = m1 / m0, m2 / m0
    return float(4 * np.sqrt(np.maximum(m2 - m1**2, 0.0) + 1 / 12))


@njit(cache=True, nogil=True, error_model="numpy")
def _template_misfit(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    values: NDArray[np.float64],
    energy: float,
    grasp: tuple[float, float, float, float, float],
    s_across: float,
    sigma_to_h: float,
) -> float:
    """``1 - cos²`` between the map (its strongest pixels ``values``; ``energy`` over the whole map) and
    the belief map the grasp renders to; see :func:`graspbag.core.ranking.rank_maps`."""
    cx, cy, theta, h, w = grasp
    ux, uy = math.cos(theta), math.sin(theta)
    s_along = max(h / sigma_to_h, 0.3)
    dot = 0.0
    for sign in (1.0, -1.0):
        px, py = cx + sign * ux * w / 2, cy + sign * uy * w / 2
        for j in range(len(values)):
            dx, dy = x[j] - px, y[j] - py
            along = (-dx * uy + dy * ux) / s_along
            across = (dx * ux + dy * uy) / s_across
            dot += values[j] * math.exp(-0.5 * (along**2 + across**2))
    t_energy = 2 * math.pi * s_along * s_across * (1 + math.exp(-(w**2) / (4 * s_across**2)))
    return max(1 - dot**2 / max(energy * t_energy, 1e-12), 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def decode_fits(
    fit: NDArray[np.float64],
    vals: NDArray[np.float32],
    width: int,
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    w_top: NDArray[np.float64],
    stats: NDArray[np.float64],
    p: NDArray[np.float64],
    reason: NDArray[np.int64],
    grasp: NDArray[np.float64],
    blobs: NDArray[np.float64],
    template: NDArray[np.float64],
) -> None:
    """Decode every fit (rows of ``fit``, :mod:`graspbag.core.gmmfit` columns) of the maps ``vals`` with
    their points (:func:`graspbag.core.gmmfit.select_points`) under the parameters ``p`` (:func:`params`).

    Writes ``reason`` (N,), ``grasp`` (N, 5: x, y, theta, h, w; NaN where invalid), ``template`` (N,)
    and ``blobs`` (N, 2, 6): per component, in canonical order (leftmost, then topmost, first), its
    mean x, mean y, covariance xx, yy, xy (the truncation undone) and mixture weight."""
    for i in range(len(fit)):
        f, st = fit[i], stats[i]
        peak, total, energy = st[G.PEAK], st[G.TOTAL], st[G.ENERGY]
        a, b = 0, 1
        if f[G.MX1] < f[G.MX0] or (f[G.MX1] == f[G.MX0] and f[G.MY1] < f[G.MY0]):
            a, b = 1, 0  # canonical order: results do not depend on which seed a blob got
        mx = (f[G.MX0 + a], f[G.MX0 + b])
        my = (f[G.MY0 + a], f[G.MY0 + b])
        sxx = [f[G.SXX0 + a], f[G.SXX0 + b]]
        syy = [f[G.SYY0 + a], f[G.SYY0 + b]]
        sxy = [f[G.SXY0 + a], f[G.SXY0 + b]]
        nk = (f[G.NK0 + a], f[G.NK0 + b])
        weights = (nk[0] / (nk[0] + nk[1]), nk[1] / (nk[0] + nk[1]))
        midx, midy = (mx[0] + mx[1]) / 2, (my[0] + my[1]) / 2
        row = vals[i]
        samples = (
            _bilinear(row, width, mx[0], my[0]),
            _bilinear(row, width, mx[1], my[1]),
            _bilinear(row, width, midx, midy),
        )
        fit_level = p[FIT_REL] * peak
        if p[FIT_REL] > 0:
            # A Gaussian seen above the level at Mahalanobis radius r0 has its covariance shrunk by
            # c = (1 - e^-q (1 + q)) / (1 - e^-q), q = r0² / 2: undone; NaN where the mean is not above it.
            for c in range(2):
                ratio = samples[c] / np.maximum(fit_level, _EPS)
                q = np.log(np.maximum(ratio, 1 + 1e-6))
                shrink = (-np.expm1(-q) - q * np.exp(-q) if ratio > 1 + 1e-6 else math.nan) / -np.expm1(-q)
                sxx[c], syy[c], sxy[c] = sxx[c] / shrink, syy[c] / shrink, sxy[c] / shrink
        eig_min, eig_max = [0.0, 0.0], [0.0, 0.0]
        for c in range(2):
            half_trace = (sxx[c] + syy[c]) / 2
            root = np.sqrt(((sxx[c] - syy[c]) / 2) ** 2 + sxy[c] ** 2)
            eig_max[c], eig_min[c] = half_trace + root, half_trace - root
        ox, oy = mx[0] - mx[1], my[0] - my[1]
        sep = np.sqrt(ox**2 + oy**2)
        ux, uy = ox / np.maximum(sep, _EPS), oy / np.maximum(sep, _EPS)
        nx, ny = -uy, ux  # along the plates
        xi, yi, wi = x[i], y[i], w[i]
        level = p[BINARISE_REL] * peak
        h_parts = (
            _mask_length(
                xi, yi, wi, level, (midx, midy), (ux, uy), (mx[0], my[0], sxx[0], syy[0], sxy[0]), True,
                p[MASK_MAHALANOBIS] ** 2,
            ),
            _mask_length(
                xi, yi, wi, level, (midx, midy), (ux, uy), (mx[1], my[1], sxx[1], syy[1], sxy[1]), False,
                p[MASK_MAHALANOBIS] ** 2,
            ),
        )  # fmt: skip
        if p[HEIGHT_FROM_MASK] > 0:
            h = (h_parts[0] + h_parts[1]) / 2
        else:
            # The fitted blob binarised analytically: a Gaussian of amplitude A crosses the level at
            # sqrt(2 ln(A / level)) sigmas along the plate.
            h = 0.0
            for c in range(2):
                var_along = sxx[c] * nx**2 + 2 * sxy[c] * nx * ny + syy[c] * ny**2
                ratio = np.maximum(samples[c] / np.maximum(level, _EPS), 1.0)
                h += 2 * np.sqrt(np.maximum(var_along, 0.0) * 2 * np.log(ratio))
            h /= 2
        nll = -f[G.LL]
        # The checks, in the order of ranking._reasons: a later failure wins.
        code = VALID
        if sep > p[MAX_OPENING]:
            code = TOO_WIDE
        if sep < p[MIN_SEPARATION]:
            code = TOO_CLOSE
        if samples[2] > p[VALLEY_RATIO] * np.minimum(samples[0], samples[1]):
            code = ONE_BLOB
        if (
            np.minimum(weights[0], weights[1]) < p[MIN_WEIGHT]
            or np.minimum(eig_min[0], eig_min[1]) <= 1.5 * p[FLOOR]
            or h_parts[0] <= 0
            or h_parts[1] <= 0
            or not np.isfinite(h)
            or not np.isfinite(sep)
            or h <= 0
        ):
            code = DEGENERATE
        if np.sqrt(np.maximum(eig_max[0], eig_max[1])) > p[MAX_SIGMA] or f[G.BACKGROUND] > p[MAX_BACKGROUND]:
            code = DIFFUSE
        if peak < max(p[MIN_PEAK], 1e-9) or total <= _EPS or not np.isfinite(nll):
            code = EMPTY
        reason[i] = code
        theta = math.atan2(uy, ux)
        theta = (theta + math.pi / 2) % math.pi - math.pi / 2
        g = (midx, midy, theta, h, sep)
        for c in range(5):
            grasp[i, c] = g[c] if code == VALID else math.nan
        for c in range(2):
            blobs[i, c, 0], blobs[i, c, 1] = mx[c], my[c]
            blobs[i, c, 2], blobs[i, c, 3], blobs[i, c, 4] = sxx[c], syy[c], sxy[c]
            blobs[i, c, 5] = weights[c]
        template[i] = (
            _template_misfit(xi, yi, w_top[i], energy, g, p[SIGMA_ACROSS], p[SIGMA_TO_H])
            if code == VALID
            else math.inf
        )
