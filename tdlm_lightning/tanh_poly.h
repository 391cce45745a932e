/* tanh in IEEE basic operations only, one lane at a time or 64 bytes at a time with the same
 * operations, so that every build (AVX-512, AVX2, plain C) and both forms give the same bits.
 *
 * tanh(x) = sign(x) em / (em + 2) with em = expm1(2|x|), and expm1(y) = 2^n expm1(r) + (2^n - 1)
 * for y = n ln2 + r, |r| <= ln2 / 2 (ln2 in two parts, Cody-Waite, so n ln2_hi is exact);
 * expm1(r) is its Taylor series, to r^7 in float (truncation < 6e-9 relative) and to r^13 in
 * double (< 5e-18). n is rounded by adding and subtracting 1.5 2^p, and 2^n built from the bits
 * of that sum. 2|x| is capped at 40, where tanh is 1 in both precisions; a NaN stays NaN.
 * Measured error against a float64/long-double tanh: tests/test_upper_layers.py.
 */
#ifndef TDLM_TANH_POLY_H
#define TDLM_TANH_POLY_H

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "vectors.h"

#define TANH_F_LN2_HI 0.693145751953125f
#define TANH_F_LN2_LO 1.428606820309417232e-06f
#define TANH_F_INV_LN2 1.44269504088896341f
#define TANH_F_SHIFT 0x1.8p23f
#define TANH_F_SHIFT_BITS 0x4B400000u
/* expm1(r) to r^7, in Horner form: the same expression for a lane and for a vector. */
#define TANH_F_EXPM1(r)                                                                                \
    ((r) * (1.0f + (r) * (0.5f + (r) * (1.0f / 6 + (r) * (1.0f / 24 + (r) * (1.0f / 120                   \
    + (r) * (1.0f / 720 + (r) * (1.0f / 5040))))))))

#define TANH_D_LN2_HI 6.93147180369123816490e-01
#define TANH_D_LN2_LO 1.90821492927058770002e-10
#define TANH_D_INV_LN2 1.44269504088896338700e+00
#define TANH_D_SHIFT 0x1.8p52
#define TANH_D_SHIFT_BITS 0x4338000000000000ull
/* expm1(r) to r^13, in Horner form. */
#define TANH_D_EXPM1(r) ((r) * (1.0 + (r) * (0.5 + (r) * (1.0 / 6 + (r) * (1.0 / 24 + (r) * (1.0 \
    / 120 + (r) * (1.0 / 720 + (r) * (1.0 / 5040 + (r) * (1.0 / 40320 + (r) * (1.0 / 362880 + \
    (r) * (1.0 / 3628800 + (r) * (1.0 / 39916800 + (r) * (1.0 / 479001600 + (r) * (1.0 / \
    6227020800))))))))))))))

static inline float tanh_poly_float(float x) {
    float y = 2 * fabsf(x);
    y = y > 40.0f ? 40.0f : y; /* NaN > 40 is false: a NaN goes on */
    const float u = y * TANH_F_INV_LN2 + TANH_F_SHIFT;
    const float n = u - TANH_F_SHIFT;
    const float r = (y - n * TANH_F_LN2_HI) - n * TANH_F_LN2_LO;
    const float p = TANH_F_EXPM1(r);
    uint32_t bits;
    memcpy(&bits, &u, sizeof bits);
    bits = (bits - TANH_F_SHIFT_BITS + 127u) << 23;
    float s;
    memcpy(&s, &bits, sizeof s);
    const float em = s * p + (s - 1.0f);
    return copysignf(em / (em + 2.0f), x);
}

static inline vfloat vtanh_poly_float(vfloat x) {
    const vuint32 sign_bit = (vuint32){0} + 0x80000000u, xb = (vuint32)x;
    vfloat y = (vfloat)(xb & ~sign_bit);
    y = y + y;
    const vuint32 big = y > 40.0f;
    y = (vfloat)((big & (vuint32)(40.0f - (vfloat){0})) | (~big & (vuint32)y));
    const vfloat u = y * TANH_F_INV_LN2 + TANH_F_SHIFT;
    const vfloat n = u - TANH_F_SHIFT;
    const vfloat r = (y - n * TANH_F_LN2_HI) - n * TANH_F_LN2_LO;
    const vfloat p = TANH_F_EXPM1(r);
    const vfloat s = (vfloat)(((vuint32)u - TANH_F_SHIFT_BITS + 127u) << 23);
    const vfloat em = s * p + (s - 1.0f);
    return (vfloat)((vuint32)(em / (em + 2.0f)) | (xb & sign_bit));
}

static inline double tanh_poly_double(double x) {
    double y = 2 * fabs(x);
    y = y > 40.0 ? 40.0 : y;
    const double u = y * TANH_D_INV_LN2 + TANH_D_SHIFT;
    const double n = u - TANH_D_SHIFT;
    const double r = (y - n * TANH_D_LN2_HI) - n * TANH_D_LN2_LO;
    const double p = TANH_D_EXPM1(r);
    uint64_t bits;
    memcpy(&bits, &u, sizeof bits);
    bits = (bits - TANH_D_SHIFT_BITS + 1023u) << 52;
    double s;
    memcpy(&s, &bits, sizeof s);
    const double em = s * p + (s - 1.0);
    return copysign(em / (em + 2.0), x);
}

static inline vdouble vtanh_poly_double(vdouble x) {
    const vuint64 sign_bit = (vuint64){0} + 0x8000000000000000ull, xb = (vuint64)x;
    vdouble y = (vdouble)(xb & ~sign_bit);
    y = y + y;
    const vuint64 big = y > 40.0;
    y = (vdouble)((big & (vuint64)(40.0 - (vdouble){0})) | (~big & (vuint64)y));
    const vdouble u = y * TANH_D_INV_LN2 + TANH_D_SHIFT;
    const vdouble n = u - TANH_D_SHIFT;
    const vdouble r = (y - n * TANH_D_LN2_HI) - n * TANH_D_LN2_LO;
    const vdouble p = TANH_D_EXPM1(r);
    const vdouble s = (vdouble)(((vuint64)u - TANH_D_SHIFT_BITS + 1023u) << 52);
    const vdouble em = s * p + (s - 1.0);
    return (vdouble)((vuint64)(em / (em + 2.0)) | (xb & sign_bit));
}

#endif
