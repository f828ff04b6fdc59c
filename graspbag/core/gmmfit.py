"""The ranking's kernels (C, :mod:`graspbag.core.native`): the top-k pixel selection and the weighted EM
fit, one map at a time, each fit to its own convergence.

A batched array version pays for every iteration of the slowest fit in the batch, in many small array
operations; here a fit costs its own iterations only, one pass over its points each, and the kernels
release the GIL, so threads fit different maps at once. The arithmetic is that of the reference
two-pass EM (means, then covariances about them) rewritten as one pass of moments about each component's
current mean: the E step of one iteration accumulates the moments of the next M step. The maps are
float32 (a network's output, often of bf16 or int8 arithmetic), and so is the E step: responsibilities,
log densities and the sums of each block of 128 points in float32 lanes (eight to an AVX2 register),
the blocks' sums and every parameter in float64. exp and log are evaluated in plain arithmetic over
arrays (``2**n e**r`` by the Taylor series of ``e**r`` to the 7th power; ``log m = 2 atanh(s)`` by its
series to ``s**9``, both within a few float32 units in the last place), so that the compiler vectorises
them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from graspbag.core.native import F64, I64, INT, array, bind

_GMM = "graspbag.core._gmm"
#: columns of a result row: the parameters of the two components (``MX0, MX1`` the means' x ...), the mean
#: weighted log-likelihood, the background's share of the mass, converged (1.0 or 0.0), iterations run
MX0, MX1, MY0, MY1, SXX0, SXX1, SYY0, SYY1, SXY0, SXY1, NK0, NK1 = range(12)
LL, BACKGROUND, CONVERGED, ITERATIONS = range(12, 16)
COLUMNS = 16
#: columns of the per-map statistics :func:`select_points` writes
PEAK, TOTAL, ENERGY = range(3)

_F32_1, _F64_2 = array(np.float32, 1, True), array(np.float64, 2, True)
_c_exp = bind(_GMM, "graspbag_expf_inplace", None, _F32_1, I64)
_c_log = bind(_GMM, "graspbag_logf_inplace", None, _F32_1, I64)
_c_fit = bind(
    _GMM, "graspbag_fit_maps", INT,
    array(np.float64, 2), array(np.float64, 2), array(np.float64, 2), array(np.int64, 1),
    array(np.bool_, 2), array(np.float64, 1), I64, I64, F64, F64, F64, I64, INT, _F64_2,
)  # fmt: skip
_c_clean = bind(_GMM, "graspbag_clean_maps", None, array(np.float32, 1), _F32_1, I64)
_c_select = bind(
    _GMM, "graspbag_select_points", INT,
    array(np.float32, 2), I64, I64, I64, I64, F64, F64, _F64_2, _F64_2, _F64_2, _F64_2,
    array(np.bool_, 2, True), array(np.int64, 1, True), _F64_2,
)  # fmt: skip


def _shape(name: str, a: NDArray[np.generic], shape: tuple[int, ...]) -> None:
    if a.shape != shape:
        raise ValueError(f"{name} must be shaped {shape}, got {a.shape}")


def _exp_inplace(v: NDArray[np.float32]) -> None:
    """``v = exp(v)`` for ``v`` in ``[-87, 88]`` (clamped there): the E step's exp."""
    _c_exp(v, len(v))


def _log_inplace(v: NDArray[np.float32]) -> None:
    """``v = log(v)`` for positive normal ``v``: the E step's log."""
    _c_log(v, len(v))


def clean_maps(maps: NDArray[np.float32]) -> NDArray[np.float32]:
    """A float32 copy of ``maps`` (any shape) in which every value that is not positive and finite
    (negative, -0.0, NaN, infinite) is +0.0, in one vector pass: the maps as the kernels read them."""
    src = np.ascontiguousarray(maps, dtype=np.float32).reshape(-1)
    out = np.empty_like(src)
    _c_clean(src, out, len(src))
    return out.reshape(np.shape(maps))


def fit_maps(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    counts: NDArray[np.int64],
    near2: NDArray[np.bool_],
    total: NDArray[np.float64],
    log_area: float,
    floor: float,
    tolerance: float,
    max_iterations: int,
    background: bool,
    out: NDArray[np.float64],
) -> None:
    """Fit rows ``0..N`` of ``(N, K)`` points (each row's ``counts`` weighted points first, the hard
    split ``near2`` between the two seeds) into ``out`` ``(N, COLUMNS)``."""
    n, k = w.shape
    for name, a in (("x", x), ("y", y), ("near2", near2)):
        _shape(name, a, (n, k))
    _shape("counts", counts, (n,))
    _shape("total", total, (n,))
    _shape("out", out, (n, COLUMNS))
    if _c_fit(
        x, y, w, counts, near2, total, n, k, log_area, floor, tolerance, max_iterations, background, out
    ):
        raise MemoryError(f"no memory for the fits' scratch ({k} points)")


def select_points(
    vals: NDArray[np.float32],
    width: int,
    k: int,
    fit_rel: float,
    seed_power: float,
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    w_top: NDArray[np.float64],
    near2: NDArray[np.bool_],
    counts: NDArray[np.int64],
    stats: NDArray[np.float64],
) -> None:
    """The data points of every map's fit, from ``vals`` ``(N, H*W)``, any float32: a value that is not
    positive and finite (negative, -0.0, NaN, infinite) is read as +0.0, as :func:`clean_maps` writes
    it, without the copy.

    Per map, the ``k`` strongest pixels (ties: the first in row-major order): the strongest first, then
    the fitted ones (values at or above ``fit_rel`` of the peak), then the others, each in row-major
    order; ``x``, ``y`` and their values ``w_top``; ``w`` the fitted weights (the first ``counts``; 0
    after them); ``near2`` the hard split between the two seeds (the strongest pixel, and the pixel
    that maximises ``(w / peak) ** seed_power * distance²`` from it, the first of ties); ``stats`` the
    peak, the fitted mass and the map's energy (the sum of its squares).

    The selection takes each block of 32 pixels' maximum and the energy in one vector pass; finds the
    highest level (whole binades below the peak) that at least ``k`` pixels reach, counting in the blocks
    that reach it only (a network's map is bright in a tenth of its blocks); counts those candidates per
    bin of the top 11 bits of their float32 patterns (such floats order like their bits), finds the bin
    the ``k``-th strongest is in, and keys only that bin's pixels (the value's bits above the inverted
    pixel index: unique keys, so the chosen set depends on neither the level nor the algorithm)."""
    n, hw = vals.shape
    if width < 1 or hw % width or not 1 <= k <= hw:
        raise ValueError(f"need width dividing {hw} and 1 <= k <= {hw}, got width {width}, k {k}")
    for name, a in (("x", x), ("y", y), ("w", w), ("w_top", w_top), ("near2", near2)):
        _shape(name, a, (n, k))
    _shape("counts", counts, (n,))
    _shape("stats", stats, (n, 3))
    if _c_select(vals, n, hw, width, k, fit_rel, seed_power, x, y, w, w_top, near2, counts, stats):
        raise MemoryError(f"no memory for the selection's scratch ({hw} pixels)")
