/* The ranking's kernels, compiled when graspbag is installed: the top-k pixel selection (_gmmselect.c,
 * in the same library), the weighted two-component EM fit and the decoding of a fit into a grasp, one
 * map at a time over its own points.
 * Called through ctypes from graspbag/core/gmmfit.py and gmmdecode.py (the documentation of what each
 * computes is there); ctypes releases the GIL for the call, so threads rank different maps at once.
 *
 * Portable and fast: the entry points are cloned for x86-64-v3 (AVX2, FMA) and x86-64-v4 (AVX-512)
 * besides the baseline, the loader picking the clone for the CPU at load time. Python's min/max
 * semantics (the first argument unless the second is strictly better: NaN stays NaN when it comes
 * first) and numpy's (NaN propagates) are kept where the reference kernels used them. */

#include "_gmm.h" /* _native.h (Python.h first, as Python asks), the columns, the helpers */

EXPORT const int graspbag_gmm_layout[4] = {COLUMNS, STATS, PARAMS, TOO_WIDE + 1};

/* --- float32 exp and log, for the E step ------------------------------------------------------ */

/* The maps are float32 (a network's output, often from bf16 or int8 arithmetic), and the E step's
 * responsibilities need no more than float32: it runs in float32 lanes (eight to an AVX2 register), the
 * moments of each block of points summed on into float64. exp and log are evaluated in plain arithmetic
 * so that the compiler vectorises them: exp(t) = 2**n e**r, |r| <= ln 2 / 2, e**r by its Taylor series
 * to the 7th power (relative error under 1.5e-7 with float32 rounding); log m = 2 atanh(s) for the
 * mantissa m in [sqrt(2)/2, sqrt(2)], s = (m - 1) / (m + 1), by its series to s**9. */

#define LOG2EF 1.44269504f
#define LN2F_HI 0.693359375f
#define LN2F_LO -2.12194440e-4f
#define MANTISSAF 0x007FFFFF
#define ONEF_BITS 0x3F800000
#define HALFF_BITS 0x3F000000
#define SQRT2F_MANTISSA 0x3504F3


/* e**t for t in [-87, 88] (clamped there) */
HOT float expf_poly(float t) {
    t = f_min(f_max(t, -87.0f), 88.0f);
    float k = floorf(t * LOG2EF + 0.5f);
    float r = (t - k * LN2F_HI) - k * LN2F_LO;
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    return p * bits_to_float(((int32_t)k + 127) << 23);
}

/* log v for positive normal v */
HOT float logf_poly(float v) {
    int32_t raw = float_to_bits(v);
    int32_t m_bits = raw & MANTISSAF;
    int32_t big = m_bits > SQRT2F_MANTISSA;
    float m = bits_to_float(m_bits | (big ? HALFF_BITS : ONEF_BITS));
    float e = (float)((raw >> 23) - 127 + big);
    float s = (m - 1.0f) / (m + 1.0f), s2 = s * s;
    float p = 1.0f / 9;
    p = p * s2 + 1.0f / 7;
    p = p * s2 + 1.0f / 5;
    p = p * s2 + 1.0f / 3;
    p = p * s2 + 1.0f;
    return e * LN2F_HI + (2.0f * s * p + e * LN2F_LO);
}

EXPORT CLONED void graspbag_expf_inplace(float *v, int64_t n) {
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) v[j] = expf_poly(v[j]);
}

EXPORT CLONED void graspbag_logf_inplace(float *v, int64_t n) {
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) v[j] = logf_poly(v[j]);
}

/* out = v where v is a positive finite float, else +0 (negative, -0, NaN and infinite values: none of a
 * map's mass), one vector pass */
EXPORT CLONED void graspbag_clean_maps(const float *restrict v, float *restrict out, int64_t n) {
    #pragma omp simd
    for (int64_t j = 0; j < n; j++) out[j] = (v[j] > 0.0f && v[j] < __builtin_inff()) ? v[j] : 0.0f;
}

/* --- the fit ------------------------------------------------------------------------------------ */

/* One component of the mixture in an E step: its log density at (u, v) = (dx - cx, dy - cy) about its
 * centre (cx, cy) is log_norm - (ha u^2 + b u v + hd v^2); and the sums the E step accumulates (the
 * responsibility-weighted count and moments about the centre: n, u, v, uu, uv, vv). */
typedef struct {
    double cx, cy, log_norm, ha, b, hd;
    double n, su, sv, suu, suv, svv;
} Component;

#define BLOCK 128 /* points per float32 block of sums */

/* The M step of one component from its sums: mean, covariance (with the floor), the inverse and the
 * log density's normaliser; then the sums are reset about the new mean. Returns the mixture weight. */
HOT void m_step(Component *c, double total, double floor_, double *mean_x, double *mean_y, double *cxx,
                double *cyy, double *cxy, double *nk) {
    double n = py_max(c->n, EPS), ux = c->su / n, uy = c->sv / n;
    double mx = c->cx + ux, my = c->cy + uy;
    double sxx = c->suu / n - ux * ux + floor_, syy = c->svv / n - uy * uy + floor_, sxy = c->suv / n - ux * uy;
    double det = py_max(sxx * syy - sxy * sxy, EPS);
    c->cx = mx; c->cy = my;
    c->ha = 0.5 * syy / det; c->b = -sxy / det; c->hd = 0.5 * sxx / det;
    c->log_norm = log(n / total) - 0.5 * log(det) - LOG_2PI;
    c->n = c->su = c->sv = c->suu = c->suv = c->svv = 0.0;
    *mean_x = mx; *mean_y = my; *cxx = sxx; *cyy = syy; *cxy = sxy; *nk = n;
}

/* One E step over points [j0, j1) in float32; adds the block's sums to c0, c1, and returns the block's
 * sum of w / norm (through q_out) and of w * log density of the mixture (the return value). */
HOT double e_block(const float *restrict dxs, const float *restrict dys, const float *restrict ws, int64_t j0,
                   int64_t j1, Component *c0, Component *c1, float e_bg, int background, double *q_out) {
    const float cx0 = (float)c0->cx, cy0 = (float)c0->cy, k0 = (float)c0->log_norm, ha0 = (float)c0->ha,
                b0 = (float)c0->b, hd0 = (float)c0->hd;
    const float cx1 = (float)c1->cx, cy1 = (float)c1->cy, k1 = (float)c1->log_norm, ha1 = (float)c1->ha,
                b1 = (float)c1->b, hd1 = (float)c1->hd;
    float n0 = 0, su0 = 0, sv0 = 0, suu0 = 0, suv0 = 0, svv0 = 0;
    float n1 = 0, su1 = 0, sv1 = 0, suu1 = 0, suv1 = 0, svv1 = 0, q_sum = 0, ll = 0;
    const float keep_top = background ? 0.0f : 1.0f; /* without a background: densities less their maximum */
#pragma omp simd reduction(+ : n0, su0, sv0, suu0, suv0, svv0, n1, su1, sv1, suu1, suv1, svv1, q_sum, ll)
    for (int64_t j = j0; j < j1; j++) {
        float u0 = dxs[j] - cx0, v0 = dys[j] - cy0, u1 = dxs[j] - cx1, v1 = dys[j] - cy1;
        float l0 = k0 - (ha0 * u0 * u0 + b0 * u0 * v0 + hd0 * v0 * v0);
        float l1 = k1 - (ha1 * u1 * u1 + b1 * u1 * v1 + hd1 * v1 * v1);
        float top = keep_top * (l1 > l0 ? l1 : l0);
        float e0 = expf_poly(l0 - top), e1 = expf_poly(l1 - top);
        float norm = e0 + e1 + e_bg;
        float q = ws[j] / norm;
        q_sum += q;
        float r0 = e0 * q, r1 = e1 * q;
        n0 += r0; su0 += r0 * u0; sv0 += r0 * v0;
        suu0 += r0 * u0 * u0; suv0 += r0 * u0 * v0; svv0 += r0 * v0 * v0;
        n1 += r1; su1 += r1 * u1; sv1 += r1 * v1;
        suu1 += r1 * u1 * u1; suv1 += r1 * u1 * v1; svv1 += r1 * v1 * v1;
        ll += ws[j] * (top + logf_poly(norm));
    }
    c0->n += n0; c0->su += su0; c0->sv += sv0; c0->suu += suu0; c0->suv += suv0; c0->svv += svv0;
    c1->n += n1; c1->su += su1; c1->sv += sv1; c1->suu += suu1; c1->suv += suv1; c1->svv += svv1;
    *q_out += q_sum;
    return ll;
}

/* Weighted EM of two Gaussians (and a uniform background) over k points, from the hard split near2;
 * coordinates relative to the first point in float32, the parameters in float64. */
HOT void fit_one(const double *restrict x, const double *restrict y, const double *restrict w,
                           const uint8_t *restrict near2, int64_t k, double total, double log_area,
                           double floor_, double tolerance, int64_t max_iterations, int background,
                           float *restrict scratch, double *restrict row) {
    double x0 = x[0], y0 = y[0];
    /* weights of 2**16 and more (no network's map, but a map is any float32) are brought below 1 by a
     * power of two: exact, and every sum scales with it, so the fit is the same; float32 sums of them
     * would overflow */
    double w_max = 0.0;
    for (int64_t j = 0; j < k; j++) w_max = py_max(w_max, w[j]);
    int exponent = 0;
    frexp(w_max, &exponent);
    const double scale = exponent > 16 ? ldexp(1.0, -exponent) : 1.0;
    total *= scale;
    float *restrict dxs = scratch, *restrict dys = scratch + k, *restrict ws = scratch + 2 * k;
    for (int64_t j = 0; j < k; j++) {
        dxs[j] = (float)(x[j] - x0);
        dys[j] = (float)(y[j] - y0);
        ws[j] = (float)(w[j] * scale);
    }
    double start_bg = background ? 0.1 : 0.0, nb = 0.0;
    Component comp[2];
    memset(comp, 0, sizeof comp); /* the hard split's sums, about the first point */
    for (int64_t j = 0; j < k; j++) {
        double dx = x[j] - x0, dy = y[j] - y0, a = w[j] * scale * (1 - start_bg);
        Component *c = &comp[near2[j] ? 1 : 0];
        c->n += a; c->su += a * dx; c->sv += a * dy;
        c->suu += a * dx * dx; c->suv += a * dx * dy; c->svv += a * dy * dy;
        nb += w[j] * scale * start_bg;
    }
    double ll_prev = -INFINITY, ll = 0.0, bg_share = 0.0;
    double mx[2] = {0, 0}, my[2] = {0, 0}, cxx[2] = {0, 0}, cyy[2] = {0, 0}, cxy[2] = {0, 0}, nk[2] = {0, 0};
    int converged = 0;
    int64_t iterations = 0;
    while (iterations < max_iterations) {
        iterations++;
        for (int c = 0; c < 2; c++) m_step(&comp[c], total, floor_, &mx[c], &my[c], &cxx[c], &cyy[c], &cxy[c], &nk[c]);
        double e_bg = background ? exp(log(py_max(nb, EPS) / total) - log_area) : 0.0;
        double q_sum = 0.0;
        ll = 0.0;
        for (int64_t j0 = 0; j0 < k; j0 += BLOCK)
            ll += e_block(dxs, dys, ws, j0, j0 + BLOCK < k ? j0 + BLOCK : k, &comp[0], &comp[1], (float)e_bg,
                          background, &q_sum);
        nb = e_bg * q_sum;
        ll /= total;
        bg_share = nb / total;
        converged = fabs(ll - ll_prev) < tolerance;
        ll_prev = ll;
        if (converged) break;
    }
    row[MX0] = mx[0] + x0; row[MX1] = mx[1] + x0; row[MY0] = my[0] + y0; row[MY1] = my[1] + y0;
    row[SXX0] = cxx[0]; row[SXX1] = cxx[1]; row[SYY0] = cyy[0]; row[SYY1] = cyy[1];
    row[SXY0] = cxy[0]; row[SXY1] = cxy[1]; row[NK0] = nk[0] / scale; row[NK1] = nk[1] / scale;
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
    if (n == 0) return 0;
    float *scratch = malloc(sizeof(float) * (size_t)(3 * (kmax < 1 ? 1 : kmax)));
    if (scratch == NULL) return -1;
    for (int64_t i = 0; i < n; i++) {
        int64_t k = counts[i] < 1 ? 1 : (counts[i] > kmax ? kmax : counts[i]);
        const int64_t o = i * kmax;
        fit_one(x + o, y + o, w + o, near2 + o, k, total[i], log_area, floor_, tolerance, max_iterations,
                background, scratch, out + i * COLUMNS);
    }
    free(scratch);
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
    const float *r0 = vals + y0 * width + x0, *r1 = r0 + width;
    double top = (double)mass_at(r0, 0) * (1 - fx) + (double)mass_at(r0, 1) * fx;
    double bottom = (double)mass_at(r1, 0) * (1 - fx) + (double)mass_at(r1, 1) * fx;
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
        double inv_along = 1.0 / s_along, inv_across = 1.0 / s_across;
#pragma omp simd reduction(+ : dot)
        for (int64_t j = 0; j < k; j++) { /* the template's values in float32, as the maps are */
            double dx = x[j] - px, dy = y[j] - py;
            double along = (-dx * uy + dy * ux) * inv_along, across = (dx * ux + dy * uy) * inv_across;
            dot += values[j] * (double)expf_poly((float)(-0.5 * (along * along + across * across)));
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
