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

/* tanh_poly_T (one lane) and vtanh_poly_T (a VT of lanes of unsigned type VU) for one element
 * type: P names its constants (TANH_F_..., TANH_D_...), U is the unsigned integer of T's size,
 * BIAS and MANT T's exponent bias and mantissa bits. Both forms are the same operations. */
#define DEFINE_TANH_POLY(T, VT, U, VU, P, ABS, COPYSIGN, BIAS, MANT)                                   \
    static inline T tanh_poly_##T(T x) {                                                             \
        T y = 2 * ABS(x);                                                                            \
        y = y > (T)40 ? (T)40 : y; /* NaN > 40 is false: a NaN goes on */                            \
        const T u = y * TANH_##P##_INV_LN2 + TANH_##P##_SHIFT;                                       \
        const T n = u - TANH_##P##_SHIFT;                                                            \
        const T r = (y - n * TANH_##P##_LN2_HI) - n * TANH_##P##_LN2_LO;                             \
        const T p = TANH_##P##_EXPM1(r);                                                             \
        U bits;                                                                                      \
        memcpy(&bits, &u, sizeof bits);                                                              \
        bits = (bits - TANH_##P##_SHIFT_BITS + BIAS) << MANT;                                        \
        T s;                                                                                         \
        memcpy(&s, &bits, sizeof s);                                                                 \
        const T em = s * p + (s - (T)1);                                                             \
        return COPYSIGN(em / (em + (T)2), x);                                                        \
    }                                                                                                \
    static inline VT vtanh_poly_##T(VT x) {                                                          \
        const VU sign_bit = (VU){0} + ((U)1 << (8 * sizeof(U) - 1)), xb = (VU)x;                     \
        VT y = (VT)(xb & ~sign_bit);                                                                 \
        y = y + y;                                                                                   \
        const VU big = y > (T)40;                                                                    \
        y = (VT)((big & (VU)((T)40 - (VT){0})) | (~big & (VU)y));                                    \
        const VT u = y * TANH_##P##_INV_LN2 + TANH_##P##_SHIFT;                                      \
        const VT n = u - TANH_##P##_SHIFT;                                                           \
        const VT r = (y - n * TANH_##P##_LN2_HI) - n * TANH_##P##_LN2_LO;                            \
        const VT p = TANH_##P##_EXPM1(r);                                                            \
        const VT s = (VT)(((VU)u - TANH_##P##_SHIFT_BITS + BIAS) << MANT);                           \
        const VT em = s * p + (s - (T)1);                                                            \
        return (VT)((VU)(em / (em + (T)2)) | (xb & sign_bit));                                       \
    }

DEFINE_TANH_POLY(float, vfloat, uint32_t, vuint32, F, fabsf, copysignf, 127u, 23)
DEFINE_TANH_POLY(double, vdouble, uint64_t, vuint64, D, fabs, copysign, 1023u, 52)

#endif
