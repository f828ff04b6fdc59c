/* The heatmap's per-pixel kernels, compiled when graspbag is installed (called through ctypes from
 * graspbag/run/heatmap.py, which documents the blend; ctypes releases the GIL, so stage threads blend
 * frames at once). The loops are plain byte loops the compiler vectorises; the entry points are cloned
 * for AVX2 and AVX-512 besides the baseline, the loader picking one for the CPU. */

#include "../core/_native.h" /* Python.h first, as Python asks */

#include <stdint.h>
#include <string.h>


#define KEEP_OFF_MAP 191u

/* tint (h*w*3) and keep (h*w) of the pixelwise maximum of the chosen maps (n_maps, h*w), normalised to
 * its peak, from the palette colours (256, 4); negative and NaN values count as 0; m is h*w scratch.
 * Returns -1 (nothing written) when a chosen index is not a map. */
EXPORT CLONED int graspbag_tint_keep(const float *maps, int64_t n_maps, int64_t hw, const int64_t *chosen,
                                     int64_t n_chosen, const uint8_t *colours, uint8_t *tint, uint8_t *keep,
                                     float *m) {
    for (int64_t c = 0; c < n_chosen; c++)
        if (chosen[c] < 0 || chosen[c] >= n_maps) return -1;
    for (int64_t j = 0; j < hw; j++) m[j] = 0.0f;
    for (int64_t c = 0; c < n_chosen; c++) {
        const float *row = maps + chosen[c] * hw;
        for (int64_t j = 0; j < hw; j++) m[j] = row[j] > m[j] ? row[j] : m[j]; /* NaN is never greater */
    }
    float peak = 0.0f;
    for (int64_t j = 0; j < hw; j++) peak = m[j] > peak ? m[j] : peak;
    float scale = (peak > 1e-6f && peak < __builtin_inff()) ? 255.0f / peak : 0.0f; /* inf: all level 0 */
    for (int64_t j = 0; j < hw; j++) {
        float u = m[j] * scale;
        int level = (u >= 0.0f && u <= 255.0f) ? (int)u : 0; /* (inf * 0 is NaN) */
        tint[3 * j] = colours[4 * level];
        tint[3 * j + 1] = colours[4 * level + 1];
        tint[3 * j + 2] = colours[4 * level + 2];
        keep[j] = colours[4 * level + 3];
    }
    return 0;
}

/* round(v * k / 255) without a division, for bytes v and k */
static inline uint8_t scaled(uint32_t v, uint32_t k) {
    uint32_t t = v * k + 128u;
    return (uint8_t)((t + (t >> 8)) >> 8);
}

static inline void dim(const uint8_t *restrict image, uint8_t *restrict out, int64_t n) {
    for (int64_t i = 0; i < n; i++) out[i] = scaled(image[i], KEEP_OFF_MAP);
}

static inline void blend(const uint8_t *restrict image, uint8_t *restrict out, const uint8_t *restrict tint,
                         const uint8_t *restrict keep, int64_t n) {
    for (int64_t i = 0; i < n; i++) out[i] = (uint8_t)(tint[i] + scaled(image[i], keep[i]));
}

/* out = tint + keep * image / 255 over the box (x0, y0, bw, bh) that tint and keep (bw*bh*3 each)
 * cover, the image at 75 % elsewhere; image and out rows * width * 3 bytes. Returns -1 (nothing
 * written) when the box is not inside the image. */
EXPORT CLONED int graspbag_compose(const uint8_t *image, uint8_t *out, int64_t rows, int64_t width,
                                   const uint8_t *tint, const uint8_t *keep, int64_t x0, int64_t y0, int64_t bw,
                                   int64_t bh) {
    if (bw < 0 || bh < 0 || x0 < 0 || y0 < 0 || (bw > 0 && bh > 0 && (x0 + bw > width || y0 + bh > rows)))
        return -1;
    const int64_t row = 3 * width;
    for (int64_t y = 0; y < rows; y++) {
        const int64_t start = y * row;
        if (bw > 0 && y >= y0 && y < y0 + bh) {
            const int64_t o = start + 3 * x0, t = (y - y0) * 3 * bw;
            dim(image + start, out + start, 3 * x0);
            blend(image + o, out + o, tint + t, keep + t, 3 * bw);
            dim(image + o + 3 * bw, out + o + 3 * bw, row - 3 * (x0 + bw));
        } else {
            dim(image + start, out + start, row);
        }
    }
    return 0;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_heatmap", "graspbag's heatmap kernels (C).", -1,
                                    NULL};

PyMODINIT_FUNC PyInit__heatmap(void) { return PyModule_Create(&module); }
