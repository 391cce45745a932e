/* 64-byte vectors of float and double (GCC vector extensions: AVX-512 registers where there are
 * some, else pairs or lanes) and their lane-wise fused multiply-add, in one instruction where the
 * CPU has one and otherwise through fmaf/fma: the same bits either way, since every lane is one
 * correctly rounded a*b+c. */
#ifndef TDLM_VECTORS_H
#define TDLM_VECTORS_H

#include <math.h>
#include <stdint.h>
#include <string.h>

typedef float vfloat __attribute__((vector_size(64), aligned(64)));
typedef double vdouble __attribute__((vector_size(64), aligned(64)));
typedef uint32_t vuint32 __attribute__((vector_size(64), aligned(64)));
typedef uint64_t vuint64 __attribute__((vector_size(64), aligned(64)));
typedef float vfloat_half __attribute__((vector_size(32)));

#if defined(__AVX512F__) || defined(__FMA__)
#include <immintrin.h>
#endif

static inline vfloat vfma_float(vfloat a, vfloat b, vfloat c) {
#if defined(__AVX512F__)
    return (vfloat)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
#elif defined(__FMA__)
    __m256 h[3][2];
    memcpy(h[0], &a, sizeof a);
    memcpy(h[1], &b, sizeof b);
    memcpy(h[2], &c, sizeof c);
    for (int w = 0; w < 2; w++) h[0][w] = _mm256_fmadd_ps(h[0][w], h[1][w], h[2][w]);
    memcpy(&a, h[0], sizeof a);
    return a;
#else
    vfloat r;
    for (int j = 0; j < 16; j++) r[j] = fmaf(a[j], b[j], c[j]);
    return r;
#endif
}

static inline vdouble vfma_double(vdouble a, vdouble b, vdouble c) {
#if defined(__AVX512F__)
    return (vdouble)_mm512_fmadd_pd((__m512d)a, (__m512d)b, (__m512d)c);
#elif defined(__FMA__)
    __m256d h[3][2];
    memcpy(h[0], &a, sizeof a);
    memcpy(h[1], &b, sizeof b);
    memcpy(h[2], &c, sizeof c);
    for (int w = 0; w < 2; w++) h[0][w] = _mm256_fmadd_pd(h[0][w], h[1][w], h[2][w]);
    memcpy(&a, h[0], sizeof a);
    return a;
#else
    vdouble r;
    for (int j = 0; j < 8; j++) r[j] = fma(a[j], b[j], c[j]);
    return r;
#endif
}

#endif
