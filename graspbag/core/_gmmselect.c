/* The ranking's point selection (see graspbag.core.gmmfit.select_points): each map's k strongest pixels,
 * the fit's seeds and the map's statistics, in the same library as the fit (_gmm.c). */

#include "_gmm.h" /* _native.h (Python.h first, as Python asks), the columns, the helpers */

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

#define BINS 512 /* histogram bins: the top 11 bits of the float patterns, the lowest BINS below the peak's */
#define SPAN 32   /* pixels per block of the candidates' search */
#define LANES 8   /* float32 lanes of an AVX2 register: the block pass's inner width */
#define NEAR 6    /* the whole binades below the peak's bin counted in one pass for the level (a0..a5) */
_Static_assert(NEAR == 6, "the near levels' pass counts six levels (a0..a5)");

/* Each SPAN-pixel block's maximum (the bits of its mass) into block_max, and the map's energy, in one
 * vector pass: the validity a mask on the bits, the squares in float64 in SPAN / LANES chains a lane;
 * returns the energy and writes the map's maximum. */
HOT double block_pass(const int32_t *restrict raw, int64_t hw, int32_t *restrict block_max,
                      int32_t *best_out) {
    const int64_t blocks = (hw + SPAN - 1) / SPAN, whole = hw / SPAN;
    int32_t best = 0;
    double sums[SPAN / LANES][LANES] = {{0}}; /* the energy's partial sums: SPAN / LANES chains a lane */
    for (int64_t blk = 0; blk < whole; blk++) {
        const int32_t *p = raw + blk * SPAN;
        int32_t lane_max[LANES] = {0};
        for (int g = 0; g < SPAN / LANES; g++) {
            int32_t bits[LANES];
            for (int l = 0; l < LANES; l++) {
                int32_t r = p[g * LANES + l];
                bits[l] = r & -(int32_t)(r > 0 && r < 0x7f800000); /* VALID_BITS as a mask */
                lane_max[l] = bits[l] > lane_max[l] ? bits[l] : lane_max[l];
            }
            for (int l = 0; l < LANES; l++) {
                double v = (double)bits_to_float(bits[l]);
                sums[g][l] += v * v; /* in float64: a float32 square overflows from 1.8e19 */
            }
        }
        int32_t m = 0;
        for (int l = 0; l < LANES; l++) m = lane_max[l] > m ? lane_max[l] : m;
        block_max[blk] = m;
        best = m > best ? m : best;
    }
    double energy = 0.0;
    for (int g = 0; g < SPAN / LANES; g++)
        for (int l = 0; l < LANES; l++) energy += sums[g][l];
    if (whole < blocks) { /* the last block, short */
        int32_t m = 0;
        for (int64_t j = whole * SPAN; j < hw; j++) {
            int32_t b = VALID_BITS(raw[j]);
            double v = (double)bits_to_float(b);
            m = b > m ? b : m;
            energy += v * v;
        }
        block_max[whole] = m;
        best = m > best ? m : best;
    }
    *best_out = best;
    return energy;
}

/* The candidates' level: the bits of the highest level with at least k pixels at or above it, the
 * levels whole binades below the peak's bin down to 8, then 16, then 0 (every pixel); counted in the
 * blocks that reach a level (the first NEAR levels together in one pass over the blocks that reach the
 * lowest of them; a later level that too few blocks reach passed over uncounted). A level's bin is
 * above the histogram's lowest, so the bin search stops at or above it, and the chosen set is the same
 * whichever level gave the candidates. */
HOT int32_t candidate_level(const int32_t *restrict raw, int64_t hw, const int32_t *restrict block_max,
                            int32_t best, int64_t k) {
    const int64_t blocks = (hw + SPAN - 1) / SPAN;
    int32_t level = 0, drop = 8;
    if ((best >> 20) - 8 * NEAR > 0) { /* the near levels counted together, in one pass */
        int32_t at[NEAR];
        int64_t count[NEAR] = {0};
        for (int d = 0; d < NEAR; d++) at[d] = ((best >> 20) - 8 * (d + 1)) << 20;
        const int32_t a0 = at[0], a1 = at[1], a2 = at[2], a3 = at[3], a4 = at[4], a5 = at[5];
        for (int64_t blk = 0; blk < blocks; blk++) {
            if (block_max[blk] < a5) continue;
            const int64_t j0 = blk * SPAN, j1 = j0 + SPAN < hw ? j0 + SPAN : hw;
            int32_t n0 = 0, n1 = 0, n2 = 0, n3 = 0, n4 = 0, n5 = 0; /* int32 lanes: no widening */
#pragma omp simd reduction(+ : n0, n1, n2, n3, n4, n5)
            for (int64_t j = j0; j < j1; j++) {
                const int32_t b = VALID_BITS(raw[j]);
                n0 += b >= a0; n1 += b >= a1; n2 += b >= a2; n3 += b >= a3; n4 += b >= a4; n5 += b >= a5;
            }
            count[0] += n0; count[1] += n1; count[2] += n2; count[3] += n3; count[4] += n4; count[5] += n5;
        }
        for (int d = 0; d < NEAR && level == 0; d++)
            if (count[d] >= k) level = at[d];
        drop = 8 * (NEAR + 1);
    }
    for (; level == 0 && drop < BINS - 1 && (best >> 20) - drop > 0; drop += drop < 64 ? 8 : 64) {
        const int32_t at = ((best >> 20) - drop) << 20;
        int64_t reach = 0;
        for (int64_t blk = 0; blk < blocks; blk++) reach += block_max[blk] >= at;
        if (reach * SPAN < k) continue;
        int64_t count = 0;
        for (int64_t blk = 0; blk < blocks && count < k; blk++) {
            if (block_max[blk] < at) continue;
            const int64_t j0 = blk * SPAN, j1 = j0 + SPAN < hw ? j0 + SPAN : hw;
            int64_t in = 0;
#pragma omp simd reduction(+ : in)
            for (int64_t j = j0; j < j1; j++) in += VALID_BITS(raw[j]) >= at;
            count += in;
        }
        if (count >= k) level = at;
    }
    return level;
}

/* One map's k strongest pixels into chosen, in row-major order (ties: the first pixels); returns the
 * strongest (the first of equal maxima) and writes the map's energy. A value that is not positive and
 * finite counts as +0 (none of the map's mass), read so wherever the map is read. */
HOT int64_t strongest_pixels(const float *restrict row, int64_t hw, int64_t k, int32_t *restrict hist,
                                int64_t *restrict scratch, int64_t *restrict keys, int64_t *restrict chosen,
                                int32_t *restrict block_max, double *energy_out) {
    const int32_t *raw = (const int32_t *)row;
    const int64_t blocks = (hw + SPAN - 1) / SPAN;
    int32_t best;
    const double energy = block_pass(raw, hw, block_max, &best);
    /* the first pixel at the maximum, in the first block that reaches it */
    int64_t strongest = 0;
    while (block_max[strongest / SPAN] != best) strongest += SPAN;
    while (VALID_BITS(raw[strongest]) != best) strongest++;
    /* bins of the top 11 bits (pixels more than BINS bins below the peak's bin share the lowest: 64
     * binades down, the k-th strongest is almost never there, and where it is the keys still order it
     * exactly) */
    const int32_t base = (best >> 20) - (BINS - 1);
#define BIN(b) (((b >> 20) - base) & ~(((b >> 20) - base) >> 31)) /* max(., 0) without a branch */
    /* the candidates: the pixels at or above the level, in row-major order */
    const int32_t level = candidate_level(raw, hw, block_max, best, k);
    int64_t c = 0;
    for (int64_t blk = 0; blk < blocks; blk++) {
        if (block_max[blk] < level) continue;
        const int64_t j1 = (blk + 1) * SPAN < hw ? (blk + 1) * SPAN : hw;
        for (int64_t j = blk * SPAN; j < j1; j++) { /* without a branch: few pixels of a block pass */
            scratch[c] = j;
            c += VALID_BITS(raw[j]) >= level;
        }
    }
    /* four histograms in turn: neighbouring pixels often fall in one bin, and one histogram would make
     * each count wait for the last */
    memset(hist, 0, 4 * BINS * sizeof(int32_t));
    int64_t t = 0;
    for (; t + 4 <= c; t += 4) {
        hist[BIN(VALID_BITS(raw[scratch[t]]))] += 1;
        hist[BINS + BIN(VALID_BITS(raw[scratch[t + 1]]))] += 1;
        hist[2 * BINS + BIN(VALID_BITS(raw[scratch[t + 2]]))] += 1;
        hist[3 * BINS + BIN(VALID_BITS(raw[scratch[t + 3]]))] += 1;
    }
    for (; t < c; t++) hist[BIN(VALID_BITS(raw[scratch[t]]))] += 1;
    for (int b = 0; b < BINS; b++) hist[b] += hist[BINS + b] + hist[2 * BINS + b] + hist[3 * BINS + b];
    int64_t above = 0, low = BINS - 1;
    while (low > 0 && above + hist[low] < k) { above += hist[low]; low -= 1; }
    /* the candidates in the lowest bin that is needed or above it (in place), that bin's keyed */
    int64_t kept = 0, m = 0;
    for (int64_t t = 0; t < c; t++) {
        int64_t j = scratch[t];
        int32_t b = VALID_BITS(raw[j]), bin = BIN(b);
        scratch[kept] = j;
        kept += bin >= low;
        if (bin == low) keys[m++] = ((int64_t)b << 32) | (0xFFFFFFFFLL - j);
    }
#undef BIN
    int64_t r = k - above;
    int64_t threshold = select_rth(keys, m, m - r);
    int64_t t_bits = threshold >> 32, t_pixel = 0xFFFFFFFFLL - (threshold & 0xFFFFFFFFLL);
    int64_t n = 0;
    for (int64_t t = 0; t < kept; t++) {
        int64_t j = scratch[t];
        int32_t b = VALID_BITS(raw[j]);
        if (b > t_bits || (b == t_bits && j <= t_pixel)) chosen[n++] = j;
    }
    *energy_out = energy;
    return strongest;
}

/* The data points of every map's fit from vals (n, hw), any float32 (see mass_at): see
 * graspbag.core.gmmfit.select_points. Returns 0, or -1 when scratch memory cannot be had. */
EXPORT CLONED int graspbag_select_points(const float *vals, int64_t n, int64_t hw, int64_t width, int64_t k,
                                         double fit_rel, double seed_power, double *x, double *y, double *w,
                                         double *w_top, uint8_t *near2, int64_t *counts, double *stats) {
    if (n == 0) return 0;
    const int64_t blocks = (hw + SPAN - 1) / SPAN;
    int64_t *block = malloc(sizeof(int64_t) * (size_t)(2 * BINS + 2 * hw + k + 1 + (blocks + 1) / 2));
    if (block == NULL) return -1;
    int32_t *hist = (int32_t *)block;
    int64_t *scratch = block + 2 * BINS, *keys = scratch + hw + 1, *chosen = keys + hw;
    int32_t *block_max = (int32_t *)(chosen + k);
    int whole_power = seed_power == floor(seed_power) && seed_power <= 16;
    const double inv_width = 1.0 / (double)width; /* (px + 0.5) / width is 0.5 / width from a whole number */
    for (int64_t i = 0; i < n; i++) {
        const float *row = vals + i * hw;
        double *xi = x + i * k, *yi = y + i * k, *wi = w + i * k, *ti = w_top + i * k;
        double energy;
        int64_t strongest = strongest_pixels(row, hw, k, hist, scratch, keys, chosen, block_max, &energy);
        double peak = (double)mass_at(row, strongest), level = fit_rel * peak;
        xi[0] = (double)(strongest % width);
        yi[0] = (double)(strongest / width);
        wi[0] = ti[0] = peak;
        /* the fitted points after the strongest, then the others, each in row-major order */
        int64_t fitted = 1;
        for (int64_t t = 0; t < k; t++) {
            int64_t px = chosen[t];
            fitted += px != strongest && (double)mass_at(row, px) >= level;
        }
        counts[i] = fitted;
        int64_t c_fit = 1, c_rest = fitted;
        double total = peak;
        for (int64_t t = 0; t < k; t++) {
            int64_t px = chosen[t];
            if (px == strongest) continue;
            double v = (double)mass_at(row, px);
            int is_fitted = v >= level;
            int64_t c = is_fitted ? c_fit++ : c_rest++;
            double py = floor(((double)px + 0.5) * inv_width);
            yi[c] = py;
            xi[c] = (double)px - py * (double)width;
            ti[c] = v;
            wi[c] = is_fitted ? v : 0.0;
            total += wi[c];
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

