"""The compiled kernels of :mod:`graspbag.core.ranking` (numba): the top-k pixel selection and the weighted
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
# variants; no assumption that values are finite (the fit starts from -inf). Every kernel divides as
# IEEE does (error_model="numpy": inf or NaN, no ZeroDivisionError): the check numba otherwise puts
# before each division is a branch that keeps a loop from vectorising. The fits guard their divisors.
_FAST = {"reassoc", "contract", "arcp", "nsz", "afn"}


# exp and log in plain arithmetic, a loop over an array each, so that the compiler vectorises them: the
# libm calls it would otherwise make (no vector maths library with numba from pip) were 2/3 of a fit.
# Both are accurate to a few units in the last place over the ranges a fit gives them. Their series are
# evaluated by Horner's rule over constant tuples, which numba unrolls.
_EXP_SERIES = tuple(1 / math.factorial(n) for n in range(13, -1, -1))  #: 1/13!, ..., 1/1!, 1/0!
_ATANH_SERIES = tuple(1 / (2 * n + 1) for n in range(11, -1, -1))  #: 1/23, 1/21, ..., 1/3, 1
_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_MANTISSA, _ONE_BITS, _HALF_BITS = 0x000FFFFFFFFFFFFF, 0x3FF0000000000000, 0x3FE0000000000000
_SQRT2_MANTISSA = 0x6A09E667F3BCD  #: the mantissa bits of sqrt(2)
#: the accuracy-preserving subset of fast-math for the elementary functions: fused multiply-adds only
_EXACT = {"contract", "nsz"}


@njit(cache=True, nogil=True, fastmath=_EXACT, error_model="numpy")
def _exp_inplace(v: NDArray[np.float64], scale_bits: NDArray[np.int64]) -> None:
    """``v = exp(v)`` for ``v`` in ``[-708, 709]`` (clamped there): ``2**n * e**r``, ``|r| <= ln 2 / 2``,
    ``e**r`` by its Taylor series to the 13th power (error below 1e-16 relative)."""
    scale = scale_bits.view(np.float64)
    for j in range(len(v)):
        t = min(max(v[j], -708.0), 709.0)
        n = math.floor(t * _LOG2E + 0.5)
        r = (t - n * _LN2_HI) - n * _LN2_LO
        p = 0.0
        for c in _EXP_SERIES:
            p = p * r + c
        v[j] = p
        scale_bits[j] = (np.int64(n) + 1023) << 52
    for j in range(len(v)):
        v[j] *= scale[j]


@njit(cache=True, nogil=True, fastmath=_EXACT, error_model="numpy")
def _log_inplace(v: NDArray[np.float64], bits: NDArray[np.int64], exponents: NDArray[np.float64]) -> None:
    """``v = log(v)`` for positive normal ``v``: ``e ln 2 + log m``, ``m`` in ``[sqrt(2)/2, sqrt(2)]``,
    ``log m = 2 atanh(s)``, ``s = (m - 1) / (m + 1)``, by its series to ``s**23`` (error below 1e-16).
    The first loop splits ``v`` in the integer domain (the exponent through int32, which converts to
    float in vector registers), the second is float arithmetic only; both vectorise."""
    mant = bits.view(np.float64)
    raw = v.view(np.int64)
    for j in range(len(v)):
        m_bits = raw[j] & _MANTISSA
        big = m_bits > _SQRT2_MANTISSA  # m > sqrt(2): halve it, one more in the exponent
        bits[j] = m_bits | (_HALF_BITS if big else _ONE_BITS)
        exponents[j] = np.float64(np.int32((raw[j] >> 52) - 1023 + big))
    for j in range(len(v)):
        e, m = exponents[j], mant[j]
        s = (m - 1.0) / (m + 1.0)
        s2 = s * s
        p = 0.0
        for c in _ATANH_SERIES:
            p = p * s2 + c
        v[j] = e * _LN2_HI + (2.0 * s * p + e * _LN2_LO)


@njit(cache=True, nogil=True, error_model="numpy")
def _quadratic(
    a: float, b: float, d: float, mx: float, my: float, log_norm: float
) -> tuple[float, float, float, float, float, float]:
    """``log_norm - (a u² + 2 b u v + d v²) / 2``, ``u = dx - mx``, ``v = dy - my``, as coefficients of
    ``1, dx, dy, dx², dxdy, dy²``."""
    return (
        log_norm - 0.5 * (a * mx * mx + 2 * b * mx * my + d * my * my),
        a * mx + b * my,
        b * mx + d * my,
        -0.5 * a,
        -b,
        -0.5 * d,
    )


@njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")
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
    """One map's fit from the hard split ``near2`` (points nearer the second seed); writes ``row``.

    An E step is flat loops over the points, each vectorised: the components' log densities, their
    exp (:func:`_exp_inplace`, both components in one pass), the responsibilities with the next M
    step's moments, and the log-likelihood's logs (:func:`_log_inplace`)."""
    k = len(w)
    x0, y0 = x[0], y[0]  # the first seed: coordinates relative to it keep the raw moments small
    dxs, dys = x - x0, y - y0
    dxx, dxy, dyy = dxs * dxs, dxs * dys, dys * dys  # the same every iteration
    es, tops, norms, exponents = np.empty(2 * k), np.zeros(k), np.empty(k), np.empty(k)
    e0s, e1s = es[:k], es[k:]  # one exp pass over both components
    bits = np.empty(2 * k, dtype=np.int64)
    start_bg = 0.1 if background else 0.0
    # Raw moments of the two components (count, Σx, Σy, Σx², Σxy, Σy²) and the background's count.
    n0 = sx0 = sy0 = sxx0 = sxy0 = syy0 = 0.0
    n1 = sx1 = sy1 = sxx1 = sxy1 = syy1 = 0.0
    nb = 0.0
    for j in range(k):
        dx, dy, a = dxs[j], dys[j], w[j] * (1 - start_bg)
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
        # E step: the log densities (each component's quadratic form expanded in the points' fixed
        # terms dx, dy, dx², dxdy, dy²), less their maximum without a background (which bounds the sum
        # from below with one), their exps, then the responsibilities and the next M step's moments.
        q0 = _quadratic(a0, b0, d0, mx0, my0, log0)
        q1 = _quadratic(a1, b1, d1, mx1, my1, log1)
        for j in range(k):
            l0 = q0[0] + q0[1] * dxs[j] + q0[2] * dys[j] + q0[3] * dxx[j] + q0[4] * dxy[j] + q0[5] * dyy[j]
            l1 = q1[0] + q1[1] * dxs[j] + q1[2] * dys[j] + q1[3] * dxx[j] + q1[4] * dxy[j] + q1[5] * dyy[j]
            top = 0.0 if background else max(l0, l1)
            e0s[j], e1s[j], tops[j] = l0 - top, l1 - top, top
        _exp_inplace(es, bits)
        q_sum = 0.0
        n0 = sx0 = sy0 = sxx0 = sxy0 = syy0 = 0.0
        n1 = sx1 = sy1 = sxx1 = sxy1 = syy1 = 0.0
        for j in range(k):
            dx, dy = dxs[j], dys[j]
            norm = e0s[j] + e1s[j] + e_bg
            norms[j] = norm
            q = w[j] / norm
            q_sum += q
            r0, r1 = e0s[j] * q, e1s[j] * q
            n0 += r0
            sx0 += r0 * dx
            sy0 += r0 * dy
            sxx0 += r0 * dxx[j]
            sxy0 += r0 * dxy[j]
            syy0 += r0 * dyy[j]
            n1 += r1
            sx1 += r1 * dx
            sy1 += r1 * dy
            sxx1 += r1 * dxx[j]
            sxy1 += r1 * dxy[j]
            syy1 += r1 * dyy[j]
        _log_inplace(norms, bits[:k], exponents)
        ll = 0.0
        for j in range(k):
            ll += w[j] * (tops[j] + norms[j])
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


@njit(cache=True, nogil=True, error_model="numpy")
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


@njit(cache=True, nogil=True, error_model="numpy")
def _strongest_pixels(
    row: NDArray[np.float32],
    k: int,
    hist: NDArray[np.int64],
    scratch: NDArray[np.int64],
    chosen: NDArray[np.int64],
) -> tuple[int, float]:
    """One map's ``k`` strongest pixels into ``chosen``, in row-major order (ties: the first pixels);
    returns the strongest (the first of equal maxima) and the map's energy (the sum of its squares).

    The values must be finite and non-negative: such float32s order like their bit patterns. One pass
    counts the pixels per bin of the top 11 bits (an eighth of an octave each) and finds the maximum and
    the energy; that gives the bin the ``k``-th strongest is in, and a second pass collects the pixels
    from that bin up. Only that bin's are keyed and partitioned: a key is the value's bits above the
    inverted pixel index, so keys are unique and the chosen set does not depend on the algorithm."""
    bits = row.view(np.int32)
    hist[:] = 0
    best, strongest, energy = -1, 0, 0.0
    for j in range(len(bits)):
        b = bits[j]
        hist[b >> 20] += 1
        if b > best:
            best, strongest = b, j
        energy += np.float64(row[j] * row[j])
    above, low = 0, 2047
    while above + hist[low] < k:
        above += hist[low]
        low -= 1
    floor = low << 20
    c = 0
    for j in range(len(bits)):
        if bits[j] >= floor:
            scratch[c] = j
            c += 1
    candidates = scratch[:c]
    keys = np.empty(hist[low], dtype=np.int64)
    m = 0
    for j in candidates:
        if bits[j] >> 20 == low:
            keys[m] = (np.int64(bits[j]) << 32) | (0xFFFFFFFF - j)
            m += 1
    r = k - above  # how many of that bin are among the k strongest (1 .. its count)
    threshold = np.partition(keys, m - r)[m - r]
    t_bits, t_pixel = threshold >> 32, 0xFFFFFFFF - (threshold & 0xFFFFFFFF)
    n = 0
    for j in candidates:
        if bits[j] > t_bits or (bits[j] == t_bits and j <= t_pixel):
            chosen[n] = j
            n += 1
    return strongest, energy


#: columns of the per-map statistics :func:`select_points` writes
PEAK, TOTAL, ENERGY = range(3)


@njit(cache=True, nogil=True, error_model="numpy")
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
    """The data points of every map's fit, from ``vals`` ``(N, H*W)`` (finite, non-negative).

    Per map, the ``k`` strongest pixels (ties: the first in row-major order): the strongest first, then
    the fitted ones (values at or above ``fit_rel`` of the peak), then the others, each in row-major
    order; ``x``, ``y`` and their values ``w_top``; ``w`` the fitted weights (the first ``counts``; 0
    after them); ``near2`` the hard split between the two seeds (the strongest pixel, and the pixel
    that maximises ``(w / peak) ** seed_power * distance²`` from it, the first of ties); ``stats`` the
    peak, the fitted mass and the map's energy (the sum of its squares)."""
    n, hw = vals.shape
    hist = np.zeros(2048, dtype=np.int64)
    scratch, chosen = np.empty(hw, dtype=np.int64), np.empty(k, dtype=np.int64)
    whole_power = seed_power == math.floor(seed_power) and seed_power <= 16  # no pow() per point
    for i in range(n):
        row = vals[i]
        strongest, energy = _strongest_pixels(row, k, hist, scratch, chosen)
        peak = np.float64(row[strongest])
        level = fit_rel * peak
        x[i, 0], y[i, 0], w[i, 0], w_top[i, 0] = strongest % width, strongest // width, peak, peak
        c, total = 1, peak
        for fitted in (True, False):
            if not fitted:
                counts[i] = c
            for px in chosen:
                v = np.float64(row[px])
                if px != strongest and (v >= level) == fitted:
                    x[i, c], y[i, c], w_top[i, c] = px % width, px // width, v
                    w[i, c] = v if fitted else 0.0
                    total += w[i, c]
                    c += 1
        x1, y1 = x[i, 0], y[i, 0]
        best, j2 = -1.0, 0
        for j in range(k):
            r = w[i, j] / max(peak, _EPS)
            if whole_power:
                rp = 1.0
                for _ in range(int(seed_power)):
                    rp *= r
            else:
                rp = r**seed_power
            far = rp * ((x[i, j] - x1) ** 2 + (y[i, j] - y1) ** 2)
            if far > best:
                best, j2 = far, j
        x2, y2 = x[i, j2], y[i, j2]
        for j in range(k):
            near2[i, j] = (x[i, j] - x2) ** 2 + (y[i, j] - y2) ** 2 < (x[i, j] - x1) ** 2 + (
                y[i, j] - y1
            ) ** 2
        stats[i, PEAK], stats[i, TOTAL], stats[i, ENERGY] = peak, max(total, _EPS), energy
