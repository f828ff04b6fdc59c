/* What the ranking's kernels share (_gmm.c: exp and log, the fit, the decoding; _gmmselect.c: the
 * point selection): the columns of their arrays and the scalar helpers, each inlined where it is used. */

#ifndef GRASPBAG_GMM_H
#define GRASPBAG_GMM_H

#include "_native.h" /* Python.h first, as Python asks */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define EPS 1e-12
#define LOG_2PI 1.8378770664093453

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

static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double np_max(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b); }
static inline double np_min(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b); }

static inline float f_max(float a, float b) { return b > a ? b : a; }
static inline float f_min(float a, float b) { return b < a ? b : a; }
static inline float bits_to_float(int32_t b) { float f; memcpy(&f, &b, sizeof f); return f; }
static inline int32_t float_to_bits(float f) { int32_t b; memcpy(&b, &f, sizeof b); return b; }

#define VALID_BITS(b) ((b) > 0 && (b) < 0x7f800000 ? (b) : 0) /* a float's bits; +0 for the others */

/* a map's value at pixel j as its mass: v where v is a positive finite float, else +0 */
HOT float mass_at(const float *row, int64_t j) {
    int32_t b;
    memcpy(&b, row + j, sizeof b);
    return bits_to_float(VALID_BITS(b));
}

#endif
