"""The decoding of :mod:`graspbag.core.ranking` (C, :mod:`graspbag.core.native`): each map's fit → a
grasp, the reason when there is none, and the template misfit, one map at a time over its own points.

The arithmetic follows the array formulation that came before it, value for value (NaN where a value
cannot be had, so that the checks behave as they did; divisions as IEEE and numpy do them, never an
exception); only the order of the sums over a map's points differs. The rules themselves are
documented in :mod:`graspbag.core.ranking`.
"""

from __future__ import annotations

import ctypes

import numpy as np
from numpy.typing import NDArray

from graspbag.core import gmmfit as G
from graspbag.core.native import I64, array, bind, library

#: fields of the parameter vector (:func:`graspbag.core.ranking._decode_params`)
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

_layout = (ctypes.c_int * 4).in_dll(library("graspbag.core._gmm"), "graspbag_gmm_layout")
if tuple(_layout) != (G.COLUMNS, 3, PARAMS, TOO_WIDE + 1):
    raise ImportError(
        f"graspbag's compiled kernels were built from other sources (layout {tuple(_layout)}): "
        "rebuild them with pip install -e ."
    )
_F64_2 = array(np.float64, 2)
_c_decode = bind(
    "graspbag.core._gmm", "graspbag_decode_fits", None,
    _F64_2, array(np.float32, 2), I64, I64, I64, I64, _F64_2, _F64_2, _F64_2, _F64_2, _F64_2,
    array(np.float64, 1), array(np.int64, 1, True), array(np.float64, 2, True), array(np.float64, 3, True),
    array(np.float64, 1, True),
)  # fmt: skip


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
    their points (:func:`graspbag.core.gmmfit.select_points`) under the parameters ``p``.

    Writes ``reason`` (N,), ``grasp`` (N, 5: x, y, theta, h, w; NaN where invalid), ``template`` (N,)
    and ``blobs`` (N, 2, 6): per component, in canonical order (leftmost, then topmost, first), its
    mean x, mean y, covariance xx, yy, xy (the truncation undone) and mixture weight.

    A blob's covariance, fitted to the pixels above ``FIT_REL`` of the peak only, is shrunk by
    ``c = (1 - e^-q (1 + q)) / (1 - e^-q)``, ``q = r0² / 2`` (``r0`` the Mahalanobis radius where the
    Gaussian crosses the level): undone, NaN where the mean is not above the level. The height along the
    plate is the binarised mask's (``HEIGHT_FROM_MASK``) or the fitted blob's, binarised analytically (a
    Gaussian of amplitude A crosses the level at ``sqrt(2 ln(A / level))`` sigmas). The checks run in
    the order of ``ranking._reasons``: a later failure wins. A map point that is not finite reads the
    map's corner pixel (its checks then fail); the maps are read as :func:`gmmfit.select_points` reads
    them (a value that is not positive and finite as +0)."""
    n, hw = vals.shape
    k = w.shape[1] if w.ndim == 2 else -1
    if width < 1 or hw % width or hw // width < 2 or width < 2:
        raise ValueError(f"maps must be at least 2x2 with width dividing {hw}, got width {width}")
    for name, a, shape in (
        ("fit", fit, (n, G.COLUMNS)), ("x", x, (n, k)), ("y", y, (n, k)), ("w", w, (n, k)),
        ("w_top", w_top, (n, k)), ("stats", stats, (n, 3)), ("p", p, (PARAMS,)), ("reason", reason, (n,)),
        ("grasp", grasp, (n, 5)), ("blobs", blobs, (n, 2, 6)), ("template", template, (n,)),
    ):  # fmt: skip
        if a.shape != shape:
            raise ValueError(f"{name} must be shaped {shape}, got {a.shape}")
    _c_decode(fit, vals, n, hw, width, k, x, y, w, w_top, stats, p, reason, grasp, blobs, template)
