/* The ranking's kernels, compiled when graspbag is installed: the top-k pixel selection, the weighted
 * two-component EM fit and the decoding of a fit into a grasp, one map at a time over its own points.
 * Called through ctypes from graspbag/core/gmmfit.py and gmmdecode.py (the documentation of what each
 * computes is there); ctypes releases the GIL for the call, so threads rank different maps at once.
 *
 * Portable and fast: the entry points are cloned for x86-64-v3 (AVX2, FMA) and x86-64-v4 (AVX-512)
 * besides the baseline, the loader picking the clone for the CPU at load time. Python's min/max
 * semantics (the first argument unless the second is strictly better: NaN stays NaN when it comes
 * first) and numpy's (NaN propagates) are kept where the reference kernels used them. */

#include "_native.h" /* Python.h first, as Python asks */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>


#define EPS 1e-12
#define LOG_2PI 1.8378770664093453
#define LOG2E 1.4426950408889634
#define LN2_HI 6.93147180369123816490e-01
#define LN2_LO 1.90821492927058770002e-10
#define MANTISSA 0x000FFFFFFFFFFFFFLL
#define ONE_BITS 0x3FF0000000000000LL
#define HALF_BITS 0x3FE0000000000000LL
#define SQRT2_MANTISSA 0x6A09E667F3BCDLL

/* columns of a fit's row */
enum { MX0, MX1, MY0, MY1, SXX0, SXX1, SYY0, SYY1, SXY0, SXY1, NK0, NK1, LL, BACKGROUND, CONVERGED,
       ITERATIONS, COLUMNS };
/* columns of a map's statistics */
enum { PEAK, TOTAL, ENERGY, STATS };
/* fields of the decoding's parameter vector */
enum { FIT_REL, FLOOR_, MIN_PEAK, BINARISE_REL, MASK_MAHALANOBIS, MAX_SIGMA, MIN_WEIGHT, MIN_SEPARATION,
       MAX_OPENING, VALLEY_RATIO, MAX_BACKGROUND, HEIGHT_FROM_MASK, SIGMA_ACROSS, SIGMA_TO_H, PARAMS };
/* the no-grasp codes */
enum { VALID, EMPTY, DIFFUSE, ONE_BLOB, DEGENERATE, TOO_CLOSE, TOO_WIDE };

EXPORT const int graspbag_gmm_layout[4] = {COLUMNS, STATS, PARAMS, TOO_WIDE + 1};

static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double np_max(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b); }
static inline double np_min(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b); }
static inline double bits_to_double(int64_t b) { double d; memcpy(&d, &b, sizeof d); return d; }
static inline int64_t double_to_bits(double d) { int64_t b; memcpy(&b, &d, sizeof b); return b; }

/* 1/13!, ..., 1/1!, 1/0! and 1/23, 1/21, ..., 1/3, 1: the series of exp and of atanh (Horner's rule) */
static const double EXP_SERIES[14] = {
    1.0 / 6227020800.0, 1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0,
    1.0 / 40320.0, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 1.0 / 2.0, 1.0, 1.0};
static const double ATANH_SERIES[12] = {1.0 / 23, 1.0 / 21, 1.0 / 19, 1.0 / 17, 1.0 / 15, 1.0 / 13,
                                        1.0 / 11, 1.0 / 9,  1.0 / 7,  1.0 / 5,  1.0 / 3,  1.0};

/* v = exp(v) for v in [-708, 709] (clamped there): 2**n e**r, |r| <= ln 2 / 2, e**r by its Taylor
 * series to the 13th power. */
HOT void exp_inplace(double *restrict v, int64_t *restrict scale_bits, int64_t n) {
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) {
        double t = py_min(py_max(v[j], -708.0), 709.0);
        double k = floor(t * LOG2E + 0.5);
        double r = (t - k * LN2_HI) - k * LN2_LO;
        double p = 0.0;
        for (int c = 0; c < 14; c++) p = p * r + EXP_SERIES[c];
        v[j] = p;
        /* 2**k's bits: k + 1023 (1 .. 2046) is the low mantissa of k + 1023 + 1.5 * 2**52, shifted into
         * the exponent (no double-to-integer conversion, which AVX2 lacks for vectors) */
        scale_bits[j] = (int64_t)((uint64_t)double_to_bits(k + (1023.0 + 6755399441055744.0)) << 52);
    }
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) v[j] *= bits_to_double(scale_bits[j]);
}

/* v = log(v) for positive normal v: e ln 2 + log m, m in [sqrt(2)/2, sqrt(2)], log m = 2 atanh(s),
 * s = (m - 1) / (m + 1), by its series to s**23. */
HOT void log_inplace(double *restrict v, int64_t *restrict bits, double *restrict exponents,
                               int64_t n) {
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) {
        int64_t raw = double_to_bits(v[j]);
        int64_t m_bits = raw & MANTISSA;
        int big = m_bits > SQRT2_MANTISSA;
        bits[j] = m_bits | (big ? HALF_BITS : ONE_BITS);
        exponents[j] = (double)(int32_t)((raw >> 52) - 1023 + big);
    }
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) {
        double e = exponents[j], m = bits_to_double(bits[j]);
        double s = (m - 1.0) / (m + 1.0), s2 = s * s, p = 0.0;
        for (int c = 0; c < 12; c++) p = p * s2 + ATANH_SERIES[c];
        v[j] = e * LN2_HI + (2.0 * s * p + e * LN2_LO);
    }
}

EXPORT CLONED void graspbag_exp_inplace(double *v, int64_t *scale_bits, int64_t n) {
    exp_inplace(v, scale_bits, n);
}

EXPORT CLONED void graspbag_log_inplace(double *v, int64_t *bits, double *exponents, int64_t n) {
    log_inplace(v, bits, exponents, n);
}

/* --- the fit ------------------------------------------------------------------------------------ */

typedef struct { double c[6]; } Quadratic;

/* log_norm - (a u^2 + 2 b u v + d v^2) / 2, u = dx - mx, v = dy - my, as coefficients of
 * 1, dx, dy, dx^2, dxdy, dy^2 */
HOT Quadratic quadratic(double a, double b, double d, double mx, double my, double log_norm) {
    Quadratic q = {{log_norm - 0.5 * (a * mx * mx + 2 * b * mx * my + d * my * my), a * mx + b * my,
                    b * mx + d * my, -0.5 * a, -b, -0.5 * d}};
    return q;
}

typedef struct {
    double *dxs, *dys, *dxx, *dxy, *dyy, *es, *tops, *norms, *exponents;
    int64_t *bits;
} Scratch;

static int scratch_alloc(Scratch *s, int64_t k) {
    /* one block: nine arrays of k doubles, es twice as long, and 2k bit patterns */
    double *block = malloc(sizeof(double) * (size_t)(11 * k) + sizeof(int64_t) * (size_t)(2 * k));
    if (block == NULL) return -1;
    s->dxs = block;
    s->dys = s->dxs + k;
    s->dxx = s->dys + k;
    s->dxy = s->dxx + k;
    s->dyy = s->dxy + k;
    s->es = s->dyy + k; /* 2k */
    s->tops = s->es + 2 * k;
    s->norms = s->tops + k;
    s->exponents = s->norms + k;
    s->bits = (int64_t *)(s->exponents + k);
    return 0;
}

HOT void fit_one(const double *restrict x, const double *restrict y, const double *restrict w,
                           const uint8_t *restrict near2, int64_t k, double total, double log_area,
                           double floor_, double tolerance, int64_t max_iterations, int background,
                           Scratch *s, double *restrict row) {
    double x0 = x[0], y0 = y[0];
    double *restrict dxs = s->dxs, *restrict dys = s->dys, *restrict dxx = s->dxx, *restrict dxy = s->dxy,
           *restrict dyy = s->dyy, *restrict tops = s->tops, *restrict norms = s->norms;
    double *restrict e0s = s->es, *restrict e1s = s->es + k;
    for (int64_t j = 0; j < k; j++) {
        dxs[j] = x[j] - x0;
        dys[j] = y[j] - y0;
        dxx[j] = dxs[j] * dxs[j];
        dxy[j] = dxs[j] * dys[j];
        dyy[j] = dys[j] * dys[j];
        tops[j] = 0.0;
    }
    double start_bg = background ? 0.1 : 0.0;
    double n0 = 0, sx0 = 0, sy0 = 0, sxx0 = 0, sxy0 = 0, syy0 = 0;
    double n1 = 0, sx1 = 0, sy1 = 0, sxx1 = 0, sxy1 = 0, syy1 = 0, nb = 0;
    for (int64_t j = 0; j < k; j++) {
        double dx = dxs[j], dy = dys[j], a = w[j] * (1 - start_bg);
        if (near2[j]) {
            n1 += a; sx1 += a * dx; sy1 += a * dy;
            sxx1 += a * dx * dx; sxy1 += a * dx * dy; syy1 += a * dy * dy;
        } else {
            n0 += a; sx0 += a * dx; sy0 += a * dy;
            sxx0 += a * dx * dx; sxy0 += a * dx * dy; syy0 += a * dy * dy;
        }
        nb += w[j] * start_bg;
    }
    double ll_prev = -INFINITY, ll = 0.0, bg_share = 0.0;
    double mx0 = 0, my0 = 0, mx1 = 0, my1 = 0, c_xx0 = 0, c_yy0 = 0, c_xy0 = 0, c_xx1 = 0, c_yy1 = 0,
           c_xy1 = 0, nk0 = 0, nk1 = 0;
    int converged = 0;
    int64_t iterations = 0;
    while (iterations < max_iterations) {
        iterations++;
        nk0 = py_max(n0, EPS);
        nk1 = py_max(n1, EPS);
        mx0 = sx0 / nk0; my0 = sy0 / nk0; mx1 = sx1 / nk1; my1 = sy1 / nk1;
        c_xx0 = sxx0 / nk0 - mx0 * mx0 + floor_;
        c_yy0 = syy0 / nk0 - my0 * my0 + floor_;
        c_xy0 = sxy0 / nk0 - mx0 * my0;
        c_xx1 = sxx1 / nk1 - mx1 * mx1 + floor_;
        c_yy1 = syy1 / nk1 - my1 * my1 + floor_;
        c_xy1 = sxy1 / nk1 - mx1 * my1;
        double det0 = py_max(c_xx0 * c_yy0 - c_xy0 * c_xy0, EPS);
        double det1 = py_max(c_xx1 * c_yy1 - c_xy1 * c_xy1, EPS);
        double a0 = c_yy0 / det0, b0 = -c_xy0 / det0, d0 = c_xx0 / det0;
        double a1 = c_yy1 / det1, b1 = -c_xy1 / det1, d1 = c_xx1 / det1;
        double log0 = log(nk0 / total) - 0.5 * log(det0) - LOG_2PI;
        double log1 = log(nk1 / total) - 0.5 * log(det1) - LOG_2PI;
        double e_bg = background ? exp(log(py_max(nb, EPS) / total) - log_area) : 0.0;
        Quadratic q0 = quadratic(a0, b0, d0, mx0, my0, log0);
        Quadratic q1 = quadratic(a1, b1, d1, mx1, my1, log1);
        /* the log densities less their maximum without a background (a loop each way: no branch in it) */
        const double a00 = q0.c[0], a01 = q0.c[1], a02 = q0.c[2], a03 = q0.c[3], a04 = q0.c[4], a05 = q0.c[5];
        const double a10 = q1.c[0], a11 = q1.c[1], a12 = q1.c[2], a13 = q1.c[3], a14 = q1.c[4], a15 = q1.c[5];
        if (background) {
            #pragma omp simd
            for (int64_t j = 0; j < k; j++) {
                e0s[j] = a00 + a01 * dxs[j] + a02 * dys[j] + a03 * dxx[j] + a04 * dxy[j] + a05 * dyy[j];
                e1s[j] = a10 + a11 * dxs[j] + a12 * dys[j] + a13 * dxx[j] + a14 * dxy[j] + a15 * dyy[j];
            }
        } else {
            #pragma omp simd
            for (int64_t j = 0; j < k; j++) {
                double l0 = a00 + a01 * dxs[j] + a02 * dys[j] + a03 * dxx[j] + a04 * dxy[j] + a05 * dyy[j];
                double l1 = a10 + a11 * dxs[j] + a12 * dys[j] + a13 * dxx[j] + a14 * dxy[j] + a15 * dyy[j];
                double top = l1 > l0 ? l1 : l0;
                e0s[j] = l0 - top;
                e1s[j] = l1 - top;
                tops[j] = top;
            }
        }
        exp_inplace(s->es, s->bits, 2 * k);
        double q_sum = 0.0;
        n0 = sx0 = sy0 = sxx0 = sxy0 = syy0 = 0.0;
        n1 = sx1 = sy1 = sxx1 = sxy1 = syy1 = 0.0;
#pragma omp simd reduction(+ : q_sum, n0, sx0, sy0, sxx0, sxy0, syy0, n1, sx1, sy1, sxx1, sxy1, syy1)
        for (int64_t j = 0; j < k; j++) {
            double dx = dxs[j], dy = dys[j];
            double norm = e0s[j] + e1s[j] + e_bg;
            norms[j] = norm;
            double q = w[j] / norm;
            q_sum += q;
            double r0 = e0s[j] * q, r1 = e1s[j] * q;
            n0 += r0; sx0 += r0 * dx; sy0 += r0 * dy;
            sxx0 += r0 * dxx[j]; sxy0 += r0 * dxy[j]; syy0 += r0 * dyy[j];
            n1 += r1; sx1 += r1 * dx; sy1 += r1 * dy;
            sxx1 += r1 * dxx[j]; sxy1 += r1 * dxy[j]; syy1 += r1 * dyy[j];
        }
        log_inplace(norms, s->bits, s->exponents, k);
        ll = 0.0;
#pragma omp simd reduction(+ : ll)
        for (int64_t j = 0; j < k; j++) ll += w[j] * (tops[j] + norms[j]);
        nb = e_bg * q_sum;
        ll /= total;
        bg_share = nb / total;
        converged = fabs(ll - ll_prev) < tolerance;
        ll_prev = ll;
        if (converged) break;
    }
    row[MX0] = mx0 + x0; row[MX1] = mx1 + x0; row[MY0] = my0 + y0; row[MY1] = my1 + y0;
    row[SXX0] = c_xx0; row[SXX1] = c_xx1; row[SYY0] = c_yy0; row[SYY1] = c_yy1;
    row[SXY0] = c_xy0; row[SXY1] = c_xy1; row[NK0] = nk0; row[NK1] = nk1;
    row[LL] = ll; row[BACKGROUND] = bg_share;
    row[CONVERGED] = converged ? 1.0 : 0.0;
    row[ITERATIONS] = (double)iterations;
}

/* Fit rows 0..n of (n, kmax) points (each row's counts[i] weighted points first) into out (n, COLUMNS).
 * Returns 0, or -1 when scratch memory cannot be had. */
EXPORT CLONED int graspbag_fit_maps(const double *x, const double *y, const double *w, const int64_t *counts,
                                    const uint8_t *near2, const double *total, int64_t n, int64_t kmax,
                                    double log_area, double floor_, double tolerance, int64_t max_iterations,
                                    int background, double *out) {
    Scratch s;
    if (n == 0) return 0;
    if (scratch_alloc(&s, kmax < 1 ? 1 : kmax) != 0) return -1;
    for (int64_t i = 0; i < n; i++) {
        int64_t k = counts[i] < 1 ? 1 : (counts[i] > kmax ? kmax : counts[i]);
        const int64_t o = i * kmax;
        fit_one(x + o, y + o, w + o, near2 + o, k, total[i], log_area, floor_, tolerance, max_iterations,
                background, &s, out + i * COLUMNS);
    }
    free(s.dxs);
    return 0;
}

/* --- the selection ------------------------------------------------------------------------------ */

static inline void swap64(int64_t *a, int64_t *b) { int64_t t = *a; *a = *b; *b = t; }

static int cmp64(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

/* the r-th smallest of keys[0..m) (unique keys: the answer does not depend on the algorithm);
 * quickselect on a median of three, a sort when it recurses too deep */
static int64_t select_rth(int64_t *keys, int64_t m, int64_t r) {
    int64_t lo = 0, hi = m - 1, depth = 0;
    while (hi > lo) {
        if (++depth > 64) {
            qsort(keys + lo, (size_t)(hi - lo + 1), sizeof(int64_t), cmp64);
            return keys[r];
        }
        int64_t mid = lo + (hi - lo) / 2;
        if (keys[mid] < keys[lo]) swap64(&keys[mid], &keys[lo]);
        if (keys[hi] < keys[lo]) swap64(&keys[hi], &keys[lo]);
        if (keys[hi] < keys[mid]) swap64(&keys[hi], &keys[mid]);
        int64_t pivot = keys[mid], i = lo, j = hi;
        while (i <= j) {
            while (keys[i] < pivot) i++;
            while (keys[j] > pivot) j--;
            if (i <= j) swap64(&keys[i++], &keys[j--]);
        }
        if (r <= j) hi = j;
        else if (r >= i) lo = i;
        else return keys[r];
    }
    return keys[r];
}

/* One map's k strongest pixels into chosen, in row-major order (ties: the first pixels); returns the
 * strongest (the first of equal maxima) and writes the map's energy. */
HOT int64_t strongest_pixels(const float *restrict row, int64_t hw, int64_t k, int64_t *restrict hist,
                                int64_t *restrict scratch, int64_t *restrict keys, int64_t *restrict chosen,
                                double *energy_out) {
    const int32_t *bits = (const int32_t *)row;
    memset(hist, 0, 4 * 2048 * sizeof(int64_t));
    /* the maximum and the energy in vector passes, then the first pixel at the maximum and the
     * histogram (a scatter: scalar) */
    int32_t best = -1;
    double energy = 0.0;
#pragma omp simd reduction(max : best) reduction(+ : energy)
    for (int64_t j = 0; j < hw; j++) {
        best = bits[j] > best ? bits[j] : best;
        energy += (double)(row[j] * row[j]);
    }
    int64_t strongest = 0;
    while (strongest < hw - 1 && bits[strongest] != best) strongest++;
    /* four histograms in turn: neighbouring pixels often fall in one bin, and one histogram would
     * make each count wait for the last */
    int64_t j = 0;
    for (; j + 4 <= hw; j += 4) {
        hist[bits[j] >> 20] += 1;
        hist[2048 + (bits[j + 1] >> 20)] += 1;
        hist[4096 + (bits[j + 2] >> 20)] += 1;
        hist[6144 + (bits[j + 3] >> 20)] += 1;
    }
    for (; j < hw; j++) hist[bits[j] >> 20] += 1;
    for (int b = 0; b < 2048; b++) hist[b] += hist[2048 + b] + hist[4096 + b] + hist[6144 + b];
    int64_t above = 0, low = 2047;
    while (above + hist[low] < k) { above += hist[low]; low -= 1; }
    int32_t floor_bits = (int32_t)(low << 20);
    int64_t c = 0;
    for (int64_t j = 0; j < hw; j++) { /* without a branch: most pixels are not candidates */
        scratch[c] = j;
        c += bits[j] >= floor_bits;
    }
    int64_t m = 0;
    for (int64_t t = 0; t < c; t++) {
        int64_t j = scratch[t];
        if (bits[j] >> 20 == low) keys[m++] = ((int64_t)bits[j] << 32) | (0xFFFFFFFFLL - j);
    }
    int64_t r = k - above;
    int64_t threshold = select_rth(keys, m, m - r);
    int64_t t_bits = threshold >> 32, t_pixel = 0xFFFFFFFFLL - (threshold & 0xFFFFFFFFLL);
    int64_t n = 0;
    for (int64_t t = 0; t < c; t++) {
        int64_t j = scratch[t];
        if (bits[j] > t_bits || (bits[j] == t_bits && j <= t_pixel)) chosen[n++] = j;
    }
    *energy_out = energy;
    return strongest;
}

/* The data points of every map's fit from vals (n, hw), finite and non-negative: see
 * graspbag.core.gmmfit.select_points. Returns 0, or -1 when scratch memory cannot be had. */
EXPORT CLONED int graspbag_select_points(const float *vals, int64_t n, int64_t hw, int64_t width, int64_t k,
                                         double fit_rel, double seed_power, double *x, double *y, double *w,
                                         double *w_top, uint8_t *near2, int64_t *counts, double *stats) {
    if (n == 0) return 0;
    int64_t *block = malloc(sizeof(int64_t) * (size_t)(4 * 2048 + 2 * hw + k + 1));
    if (block == NULL) return -1;
    int64_t *hist = block, *scratch = block + 4 * 2048, *keys = scratch + hw + 1, *chosen = keys + hw;
    int whole_power = seed_power == floor(seed_power) && seed_power <= 16;
    for (int64_t i = 0; i < n; i++) {
        const float *row = vals + i * hw;
        double *xi = x + i * k, *yi = y + i * k, *wi = w + i * k, *ti = w_top + i * k;
        double energy;
        int64_t strongest = strongest_pixels(row, hw, k, hist, scratch, keys, chosen, &energy);
        double peak = (double)row[strongest], level = fit_rel * peak;
        xi[0] = (double)(strongest % width);
        yi[0] = (double)(strongest / width);
        wi[0] = ti[0] = peak;
        int64_t c = 1;
        double total = peak;
        for (int fitted = 1; fitted >= 0; fitted--) {
            if (!fitted) counts[i] = c;
            for (int64_t t = 0; t < k; t++) {
                int64_t px = chosen[t];
                double v = (double)row[px];
                if (px != strongest && (v >= level) == fitted) {
                    xi[c] = (double)(px % width);
                    yi[c] = (double)(px / width);
                    ti[c] = v;
                    wi[c] = fitted ? v : 0.0;
                    total += wi[c];
                    c++;
                }
            }
        }
        double x1 = xi[0], y1 = yi[0], best = -1.0;
        int64_t j2 = 0;
        for (int64_t j = 0; j < k; j++) {
            double r = wi[j] / py_max(peak, EPS), rp;
            if (whole_power) {
                rp = 1.0;
                for (int p = 0; p < (int)seed_power; p++) rp *= r;
            } else {
                rp = pow(r, seed_power);
            }
            double far = rp * ((xi[j] - x1) * (xi[j] - x1) + (yi[j] - y1) * (yi[j] - y1));
            if (far > best) { best = far; j2 = j; }
        }
        double x2 = xi[j2], y2 = yi[j2];
        for (int64_t j = 0; j < k; j++)
            near2[i * k + j] = (xi[j] - x2) * (xi[j] - x2) + (yi[j] - y2) * (yi[j] - y2) <
                               (xi[j] - x1) * (xi[j] - x1) + (yi[j] - y1) * (yi[j] - y1);
        stats[i * STATS + PEAK] = peak;
        stats[i * STATS + TOTAL] = py_max(total, EPS);
        stats[i * STATS + ENERGY] = energy;
    }
    free(block);
    return 0;
}

/* --- the decoding ------------------------------------------------------------------------------- */

/* the map at a point in pixel coordinates, clamped to the map (a point that is not finite: its corner) */
HOT double bilinear(const float *vals, int64_t hw, int64_t width, double px, double py) {
    int64_t height = hw / width;
    double xc = py_min(py_max(px, 0.0), width - 1.0);
    double yc = py_min(py_max(py, 0.0), height - 1.0);
    if (!isfinite(xc)) xc = 0.0;
    if (!isfinite(yc)) yc = 0.0;
    int64_t x0 = (int64_t)py_min(floor(xc), width - 2.0);
    int64_t y0 = (int64_t)py_min(floor(yc), height - 2.0);
    double fx = xc - x0, fy = yc - y0;
    double top = (double)vals[y0 * width + x0] * (1 - fx) + (double)vals[y0 * width + x0 + 1] * fx;
    double bottom = (double)vals[(y0 + 1) * width + x0] * (1 - fx) + (double)vals[(y0 + 1) * width + x0 + 1] * fx;
    return top * (1 - fy) + bottom * fy;
}

/* the length along the plate of one blob's mask: see graspbag.core.gmmdecode */
HOT double mask_length(const double *x, const double *y, const double *w, int64_t k, double level,
                          double midx, double midy, double ux, double uy, double mx, double my, double sxx,
                          double syy, double sxy, int first, double mahalanobis2) {
    double det = np_max(sxx * syy - sxy * sxy, EPS);
    double m0 = 0.0, m1 = 0.0, m2 = 0.0;
    for (int64_t j = 0; j < k; j++) {
        double side = (x[j] - midx) * ux + (y[j] - midy) * uy;
        double ddx = x[j] - mx, ddy = y[j] - my;
        double mahal = (syy * ddx * ddx - 2 * sxy * ddx * ddy + sxx * ddy * ddy) / det;
        int on_side = first ? side > 0 : side <= 0;
        if (w[j] >= level && on_side && mahal <= mahalanobis2) {
            double t = (x[j] - midx) * -uy + (y[j] - midy) * ux;
            m0 += 1.0;
            m1 += t;
            m2 += t * t;
        }
    }
    m0 = py_max(m0, EPS);
    m1 /= m0;
    m2 /= m0;
    return 4 * sqrt(np_max(m2 - m1 * m1, 0.0) + 1.0 / 12);
}

/* 1 - cos^2 between the map (its strongest pixels) and the belief map the grasp renders to */
HOT double template_misfit(const double *x, const double *y, const double *values, int64_t k,
                              double energy, const double g[5], double s_across, double sigma_to_h) {
    double cx = g[0], cy = g[1], theta = g[2], h = g[3], w = g[4];
    double ux = cos(theta), uy = sin(theta), s_along = py_max(h / sigma_to_h, 0.3), dot = 0.0;
    for (int sgn = 0; sgn < 2; sgn++) {
        double sign = sgn == 0 ? 1.0 : -1.0;
        double px = cx + sign * ux * w / 2, py = cy + sign * uy * w / 2;
        for (int64_t j = 0; j < k; j++) {
            double dx = x[j] - px, dy = y[j] - py;
            double along = (-dx * uy + dy * ux) / s_along, across = (dx * ux + dy * uy) / s_across;
            dot += values[j] * exp(-0.5 * (along * along + across * across));
        }
    }
    double t_energy = 2 * M_PI * s_along * s_across * (1 + exp(-(w * w) / (4 * s_across * s_across)));
    return py_max(1 - dot * dot / py_max(energy * t_energy, 1e-12), 0.0);
}

static inline double py_mod(double a, double b) {
    double r = fmod(a, b);
    if (r != 0 && ((r < 0) != (b < 0))) r += b;
    return r;
}

/* Decode every fit of the maps vals (n, hw) with their points (n, k): see
 * graspbag.core.gmmdecode.decode_fits. */
EXPORT CLONED void graspbag_decode_fits(const double *fit, const float *vals, int64_t n, int64_t hw,
                                        int64_t width, int64_t k, const double *x, const double *y,
                                        const double *w, const double *w_top, const double *stats,
                                        const double *p, int64_t *reason, double *grasp, double *blobs,
                                        double *template_) {
    for (int64_t i = 0; i < n; i++) {
        const double *f = fit + i * COLUMNS, *st = stats + i * STATS;
        double peak = st[PEAK], total = st[TOTAL], energy = st[ENERGY];
        int a = 0, b = 1;
        if (f[MX1] < f[MX0] || (f[MX1] == f[MX0] && f[MY1] < f[MY0])) { a = 1; b = 0; }
        double mx[2] = {f[MX0 + a], f[MX0 + b]}, my[2] = {f[MY0 + a], f[MY0 + b]};
        double sxx[2] = {f[SXX0 + a], f[SXX0 + b]}, syy[2] = {f[SYY0 + a], f[SYY0 + b]};
        double sxy[2] = {f[SXY0 + a], f[SXY0 + b]}, nk[2] = {f[NK0 + a], f[NK0 + b]};
        double weights[2] = {nk[0] / (nk[0] + nk[1]), nk[1] / (nk[0] + nk[1])};
        double midx = (mx[0] + mx[1]) / 2, midy = (my[0] + my[1]) / 2;
        const float *row = vals + i * hw;
        double samples[3] = {bilinear(row, hw, width, mx[0], my[0]), bilinear(row, hw, width, mx[1], my[1]),
                             bilinear(row, hw, width, midx, midy)};
        double fit_level = p[FIT_REL] * peak;
        if (p[FIT_REL] > 0) {
            for (int c = 0; c < 2; c++) {
                double ratio = samples[c] / np_max(fit_level, EPS);
                double q = log(np_max(ratio, 1 + 1e-6));
                double shrink = (ratio > 1 + 1e-6 ? -expm1(-q) - q * exp(-q) : NAN) / -expm1(-q);
                sxx[c] /= shrink;
                syy[c] /= shrink;
                sxy[c] /= shrink;
            }
        }
        double eig_min[2], eig_max[2];
        for (int c = 0; c < 2; c++) {
            double half_trace = (sxx[c] + syy[c]) / 2, d = (sxx[c] - syy[c]) / 2;
            double root = sqrt(d * d + sxy[c] * sxy[c]);
            eig_max[c] = half_trace + root;
            eig_min[c] = half_trace - root;
        }
        double ox = mx[0] - mx[1], oy = my[0] - my[1], sep = sqrt(ox * ox + oy * oy);
        double ux = ox / np_max(sep, EPS), uy = oy / np_max(sep, EPS), nx = -uy, ny = ux;
        const double *xi = x + i * k, *yi = y + i * k, *wi = w + i * k;
        double level = p[BINARISE_REL] * peak, mahal2 = p[MASK_MAHALANOBIS] * p[MASK_MAHALANOBIS];
        double h_parts[2] = {
            mask_length(xi, yi, wi, k, level, midx, midy, ux, uy, mx[0], my[0], sxx[0], syy[0], sxy[0], 1, mahal2),
            mask_length(xi, yi, wi, k, level, midx, midy, ux, uy, mx[1], my[1], sxx[1], syy[1], sxy[1], 0, mahal2)};
        double h;
        if (p[HEIGHT_FROM_MASK] > 0) {
            h = (h_parts[0] + h_parts[1]) / 2;
        } else {
            h = 0.0;
            for (int c = 0; c < 2; c++) {
                double var_along = sxx[c] * nx * nx + 2 * sxy[c] * nx * ny + syy[c] * ny * ny;
                double ratio = np_max(samples[c] / np_max(level, EPS), 1.0);
                h += 2 * sqrt(np_max(var_along, 0.0) * 2 * log(ratio));
            }
            h /= 2;
        }
        double nll = -f[LL];
        int64_t code = VALID; /* the checks in the order of ranking._reasons: a later failure wins */
        if (sep > p[MAX_OPENING]) code = TOO_WIDE;
        if (sep < p[MIN_SEPARATION]) code = TOO_CLOSE;
        if (samples[2] > p[VALLEY_RATIO] * np_min(samples[0], samples[1])) code = ONE_BLOB;
        if (np_min(weights[0], weights[1]) < p[MIN_WEIGHT] || np_min(eig_min[0], eig_min[1]) <= 1.5 * p[FLOOR_] ||
            h_parts[0] <= 0 || h_parts[1] <= 0 || !isfinite(h) || !isfinite(sep) || h <= 0)
            code = DEGENERATE;
        if (sqrt(np_max(eig_max[0], eig_max[1])) > p[MAX_SIGMA] || f[BACKGROUND] > p[MAX_BACKGROUND])
            code = DIFFUSE;
        if (peak < py_max(p[MIN_PEAK], 1e-9) || total <= EPS || !isfinite(nll)) code = EMPTY;
        reason[i] = code;
        double theta = py_mod(atan2(uy, ux) + M_PI / 2, M_PI) - M_PI / 2;
        double g[5] = {midx, midy, theta, h, sep};
        for (int c = 0; c < 5; c++) grasp[i * 5 + c] = code == VALID ? g[c] : NAN;
        for (int c = 0; c < 2; c++) {
            double *bl = blobs + (i * 2 + c) * 6;
            bl[0] = mx[c]; bl[1] = my[c]; bl[2] = sxx[c]; bl[3] = syy[c]; bl[4] = sxy[c]; bl[5] = weights[c];
        }
        template_[i] = code == VALID ? template_misfit(xi, yi, w_top + i * k, k, energy, g, p[SIGMA_ACROSS], p[SIGMA_TO_H])
                                     : INFINITY;
    }
}

/* An importable module, so that the build backend builds and installs this file; the functions above
 * are called through ctypes. */
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_gmm", "graspbag's ranking kernels (C).", -1, NULL};

PyMODINIT_FUNC PyInit__gmm(void) { return PyModule_Create(&module); }
