"""The compiled kernels of :mod:`graspbag.ranking` (numba): the top-k pixel selection and the weighted
EM fit, one map at a time, each fit to its own convergence.

A batched array version pays for every iteration of the slowest fit in the batch, in many small array
operations; here a fit costs its own iterations only, one pass over its points each, and the kernels
release the GIL, so threads fit different maps at once. The arithmetic is that of the reference
two-pass EM (means, then covariances about them) rewritten as one pass of raw moments about the first
seed, in float64: the E step of one iteration accumulates the moments of the next M step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

_LOG_2PI = math.log(2 * math.pi)
_EPS = 1e-12
#: columns of a result row: the parameters of the two components (``MX0, MX1`` the means' x ...), the mean
#: weighted log-likelihood, the background's share of the mass, converged (1.0 or 0.0), iterations run
MX0, MX1, MY0, MY1, SXX0, SXX1, SYY0, SYY1, SXY0, SXY1, NK0, NK1 = range(12)
LL, BACKGROUND, CONVERGED, ITERATIONS = range(12, 16)
COLUMNS = 16

# Reassociation and contraction let the compiler vectorise the sums, and libm's exp/log may be the fast
# variants; no assumption that values are finite (the fit starts from -inf).
_FAST = {"reassoc", "contract", "arcp", "nsz", "afn"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def _fit_one(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    near2: NDArray[np.bool_],
    total: float,
    log_area: float,
    floor: float,
    tolerance: float,
    max_iterations: int,
    background: bool,
    row: NDArray[np.float64],
) -> None:
    """One map's fit from the hard split ``near2`` (points nearer the second seed); writes ``row``."""
    k = len(w)
    x0, y0 = x[0], y[0]  # the first seed: coordinates relative to it keep the raw moments small
    start_bg = 0.1 if background else 0.0
    # Raw moments of the two components (count, Σx, Σy, Σx², Σxy, Σy²) and the background's count.
    n0 = sx0 = sy0 = sxx0 = sxy0 = syy0 = 0.0
    n1 = sx1 = sy1 = sxx1 = sxy1 = syy1 = 0.0
    nb = 0.0
    for j in range(k):
        dx, dy, a = x[j] - x0, y[j] - y0, w[j] * (1 - start_bg)
        if near2[j]:
            n1 += a
            sx1 += a * dx
            sy1 += a * dy
            sxx1 += a * dx * dx
            sxy1 += a * dx * dy
            syy1 += a * dy * dy
        else:
            n0 += a
            sx0 += a * dx
            sy0 += a * dy
            sxx0 += a * dx * dx
            sxy0 += a * dx * dy
            syy0 += a * dy * dy
        nb += w[j] * start_bg
    ll_prev = -math.inf
    ll = bg_share = 0.0
    mx0 = my0 = mx1 = my1 = c_xx0 = c_yy0 = c_xy0 = c_xx1 = c_yy1 = c_xy1 = nk0 = nk1 = 0.0
    converged = False
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        # M step: weights, means, covariances (with the floor) of each component.
        nk0, nk1 = max(n0, _EPS), max(n1, _EPS)
        mx0, my0, mx1, my1 = sx0 / nk0, sy0 / nk0, sx1 / nk1, sy1 / nk1
        c_xx0 = sxx0 / nk0 - mx0 * mx0 + floor
        c_yy0 = syy0 / nk0 - my0 * my0 + floor
        c_xy0 = sxy0 / nk0 - mx0 * my0
        c_xx1 = sxx1 / nk1 - mx1 * mx1 + floor
        c_yy1 = syy1 / nk1 - my1 * my1 + floor
        c_xy1 = sxy1 / nk1 - mx1 * my1
        det0 = max(c_xx0 * c_yy0 - c_xy0 * c_xy0, _EPS)
        det1 = max(c_xx1 * c_yy1 - c_xy1 * c_xy1, _EPS)
        a0, b0, d0 = c_yy0 / det0, -c_xy0 / det0, c_xx0 / det0  # inverse covariances
        a1, b1, d1 = c_yy1 / det1, -c_xy1 / det1, c_xx1 / det1
        log0 = math.log(nk0 / total) - 0.5 * math.log(det0) - _LOG_2PI
        log1 = math.log(nk1 / total) - 0.5 * math.log(det1) - _LOG_2PI
        e_bg = math.exp(math.log(max(nb, _EPS) / total) - log_area) if background else 0.0
        # E step, and the next M step's moments in the same pass.
        ll = q_sum = 0.0
        n0 = sx0 = sy0 = sxx0 = sxy0 = syy0 = 0.0
        n1 = sx1 = sy1 = sxx1 = sxy1 = syy1 = 0.0
        for j in range(k):
            dx, dy = x[j] - x0, y[j] - y0
            u, v = dx - mx0, dy - my0
            l0 = log0 - 0.5 * (a0 * u * u + 2 * b0 * u * v + d0 * v * v)
            u, v = dx - mx1, dy - my1
            l1 = log1 - 0.5 * (a1 * u * u + 2 * b1 * u * v + d1 * v * v)
            if background:
                e0, e1 = math.exp(l0), math.exp(l1)  # the background bounds the sum from below
                norm = e0 + e1 + e_bg
                ll += w[j] * math.log(norm)
            else:
                top = max(l0, l1)
                e0, e1 = math.exp(l0 - top), math.exp(l1 - top)
                norm = e0 + e1
                ll += w[j] * (top + math.log(norm))
            q = w[j] / norm
            q_sum += q
            r0, r1 = e0 * q, e1 * q
            n0 += r0
            sx0 += r0 * dx
            sy0 += r0 * dy
            sxx0 += r0 * dx * dx
            sxy0 += r0 * dx * dy
            syy0 += r0 * dy * dy
            n1 += r1
            sx1 += r1 * dx
            sy1 += r1 * dy
            sxx1 += r1 * dx * dx
            sxy1 += r1 * dx * dy
            syy1 += r1 * dy * dy
        nb = e_bg * q_sum
        ll /= total
        bg_share = nb / total
        converged = abs(ll - ll_prev) < tolerance
        ll_prev = ll
        if converged:
            break
    row[MX0], row[MX1], row[MY0], row[MY1] = mx0 + x0, mx1 + x0, my0 + y0, my1 + y0
    row[SXX0], row[SXX1], row[SYY0], row[SYY1] = c_xx0, c_xx1, c_yy0, c_yy1
    row[SXY0], row[SXY1], row[NK0], row[NK1] = c_xy0, c_xy1, nk0, nk1
    row[LL], row[BACKGROUND] = ll, bg_share
    row[CONVERGED], row[ITERATIONS] = 1.0 if converged else 0.0, iterations


@njit(cache=True, nogil=True)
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
    """Fit rows ``0..N`` of ``(N, K)`` points (each row's ``counts`` weighted points first) into ``out``
    ``(N, COLUMNS)``."""
    for i in range(len(w)):
        k = max(1, counts[i])
        _fit_one(
            x[i, :k],
            y[i, :k],
            w[i, :k],
            near2[i, :k],
            total[i],
            log_area,
            floor,
            tolerance,
            max_iterations,
            background,
            out[i],
        )


@njit(cache=True, nogil=True)
def strongest(vals: NDArray[np.float32], k: int, out: NDArray[np.int64]) -> None:
    """Each row's ``k`` strongest pixels into ``out`` ``(N, k)``, strongest first, ties in pixel order.

    ``vals`` must be finite and non-negative: such float32s order like their bit patterns. One pass
    counts the pixels per bin of the top 11 bits (an eighth of an octave each), which gives the lowest
    bin the ``k`` strongest reach; only pixels from that bin up are keyed and partitioned. A key is the
    value's bits above the inverted pixel index: keys are unique, so the chosen set and its order do
    not depend on the selection algorithm."""
    n, hw = vals.shape
    hist = np.zeros(2048, dtype=np.int64)
    for i in range(n):
        bits = vals[i].view(np.int32)
        hist[:] = 0
        for j in range(hw):
            hist[bits[j] >> 20] += 1
        count, low = 0, 2047
        while low > 0:
            count += hist[low]
            if count >= k:
                break
            low -= 1
        if low == 0:
            count = hw
        floor = low << 20
        keys = np.empty(count, dtype=np.int64)
        c = 0
        for j in range(hw):
            if bits[j] >= floor:
                keys[c] = (np.int64(bits[j]) << 32) | (0xFFFFFFFF - j)
                c += 1
        if count > k:
            keys = np.partition(keys, count - k)[count - k :]  # the k largest keys
        keys = np.sort(keys)[::-1]
        for j in range(k):
            out[i, j] = 0xFFFFFFFF - (keys[j] & 0xFFFFFFFF)
