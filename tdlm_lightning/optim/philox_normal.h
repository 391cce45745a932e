/* Counter-based Gaussian noise: Philox4x32-10, then Box-Muller in IEEE basic operations only.
 *
 * Value number e of the stream (key k0, k1; counter c, one per MD step) is defined as follows.
 * Group g = e / 64 holds blocks j = 16 g + t (t = 0..15); block j is Philox4x32-10 of the
 * counter words (j mod 2^32, j / 2^32, c mod 2^32, c / 2^32) under the key, giving four words
 * x0..x3; Box-Muller turns (x0, x1) into z0, z1 and (x2, x3) into z2, z3; and e = 64 g + 16 l + t
 * is z_l of block j. Any range of the stream can thus be made on its own, by any thread, in any
 * order, with the same bits.
 *
 * Box-Muller: u = ((a >> 8) + 1) 2^-24 in (0, 1], rho = sqrt(-2 ln u), angle 2 pi (b / 2^32).
 * ln u = e ln 2 + 2 atanh(s) with u = m 2^e, m in [1/sqrt 2, sqrt 2], s = (m - 1)/(m + 1), the
 * series to s^9; the angle is a quarter turn q = b >> 30 plus f in [0, pi/2) from the next 24 bits,
 * with sin f, cos f as Taylor polynomials to f^11, f^12 (errors below 6e-8 and 7e-9). Every step
 * is an IEEE-754 single-precision +, -, *, / or sqrt, or an exact conversion, with no contraction
 * (-ffp-contract=off), so every build here, and `philox_normal_reference` in torch operations,
 * gives the same bits. The constants are float32 values written exactly (hexadecimal).
 */
#ifndef TDLM_PHILOX_NORMAL_H
#define TDLM_PHILOX_NORMAL_H

#include <stdint.h>
#include <string.h>
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#define PHILOX_M0 0xD2511F53u
#define PHILOX_M1 0xCD9E8D57u
#define PHILOX_W0 0x9E3779B9u
#define PHILOX_W1 0xBB67AE85u
#define PHILOX_GROUP 64 /* values per group: 16 blocks of four */

typedef uint32_t philox_u32x16 __attribute__((vector_size(64)));
typedef int32_t philox_i32x16 __attribute__((vector_size(64)));
typedef float philox_f32x16 __attribute__((vector_size(64)));

/* The four output words of the 16 blocks of group g, one vector per word. */
static inline __attribute__((always_inline)) void philox_group_words(uint64_t g, uint64_t counter, uint32_t k0, uint32_t k1,
                                      philox_u32x16 words[4]) {
#if defined(__AVX512F__)
    /* Only the low 32 bits of each 64-bit lane carry a word: mul_epu32 reads only those, xor
     * keeps them apart from the high bits, and the final conversion truncates. So the products'
     * low halves go on unmasked, with their high halves as junk above the word. */
    const __m512i m0 = _mm512_set1_epi64(PHILOX_M0), m1 = _mm512_set1_epi64(PHILOX_M1);
    __m512i round_keys[10][2]; /* made once for both halves */
    for (int r = 0; r < 10; r++) {
        round_keys[r][0] = _mm512_set1_epi64((uint32_t)(k0 + (uint32_t)r * PHILOX_W0));
        round_keys[r][1] = _mm512_set1_epi64((uint32_t)(k1 + (uint32_t)r * PHILOX_W1));
    }
    __m256i half[2][4];
    for (int h = 0; h < 2; h++) { /* blocks 16 g + 8 h .. + 7, one per 64-bit lane */
        __m512i c0 = _mm512_add_epi64(_mm512_set1_epi64((long long)(16 * g + 8 * h)),
                                      _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0)); /* j: low word c0 */
        __m512i c1 = _mm512_srli_epi64(c0, 32);
        __m512i c2 = _mm512_set1_epi64(counter & 0xFFFFFFFFu), c3 = _mm512_set1_epi64(counter >> 32);
        for (int r = 0; r < 10; r++) {
            __m512i p0 = _mm512_mul_epu32(c0, m0), p1 = _mm512_mul_epu32(c2, m1);
            c0 = _mm512_ternarylogic_epi64(_mm512_srli_epi64(p1, 32), c1, round_keys[r][0], 0x96);
            c2 = _mm512_ternarylogic_epi64(_mm512_srli_epi64(p0, 32), c3, round_keys[r][1], 0x96);
            c1 = p1;
            c3 = p0;
        }
        half[h][0] = _mm512_cvtepi64_epi32(c0); half[h][1] = _mm512_cvtepi64_epi32(c1);
        half[h][2] = _mm512_cvtepi64_epi32(c2); half[h][3] = _mm512_cvtepi64_epi32(c3);
    }
    for (int w = 0; w < 4; w++) {
        __m512i both = _mm512_inserti64x4(_mm512_castsi256_si512(half[0][w]), half[1][w], 1);
        memcpy(&words[w], &both, sizeof both);
    }
#elif defined(__AVX2__)
    const __m256i low = _mm256_set1_epi64x(0xFFFFFFFFu), m0 = _mm256_set1_epi64x(PHILOX_M0),
                  m1 = _mm256_set1_epi64x(PHILOX_M1), evens = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
    __m256i packed[4][2];
    for (int q = 0; q < 4; q++) { /* blocks 16 g + 4 q .. + 3, one per 64-bit lane */
        __m256i j = _mm256_add_epi64(_mm256_set1_epi64x((long long)(16 * g + 4 * q)), _mm256_set_epi64x(3, 2, 1, 0));
        __m256i c[4] = {_mm256_and_si256(j, low), _mm256_srli_epi64(j, 32),
                        _mm256_set1_epi64x(counter & 0xFFFFFFFFu), _mm256_set1_epi64x(counter >> 32)};
        uint32_t a = k0, b = k1;
        for (int r = 0; r < 10; r++) {
            if (r) { a += PHILOX_W0; b += PHILOX_W1; }
            __m256i p0 = _mm256_mul_epu32(c[0], m0), p1 = _mm256_mul_epu32(c[2], m1);
            c[0] = _mm256_xor_si256(_mm256_xor_si256(_mm256_srli_epi64(p1, 32), c[1]), _mm256_set1_epi64x(a));
            c[2] = _mm256_xor_si256(_mm256_xor_si256(_mm256_srli_epi64(p0, 32), c[3]), _mm256_set1_epi64x(b));
            c[1] = _mm256_and_si256(p1, low);
            c[3] = _mm256_and_si256(p0, low);
        }
        for (int w = 0; w < 4; w++) { /* the low words of the four lanes into half of a 256-bit vector */
            __m256i lows = _mm256_permutevar8x32_epi32(c[w], evens);
            packed[w][q / 2] = q % 2 ? _mm256_blend_epi32(packed[w][q / 2], lows, 0xF0) : lows;
        }
    }
    for (int w = 0; w < 4; w++) memcpy(&words[w], packed[w], sizeof packed[w]);
#else
    uint32_t out[4][16];
    for (int t = 0; t < 16; t++) {
        uint64_t j = 16 * g + t;
        uint32_t c0 = (uint32_t)j, c1 = (uint32_t)(j >> 32), c2 = (uint32_t)counter, c3 = (uint32_t)(counter >> 32);
        uint32_t a = k0, b = k1;
        for (int r = 0; r < 10; r++) {
            if (r) { a += PHILOX_W0; b += PHILOX_W1; }
            uint64_t p0 = (uint64_t)PHILOX_M0 * c0, p1 = (uint64_t)PHILOX_M1 * c2;
            uint32_t n0 = (uint32_t)(p1 >> 32) ^ c1 ^ a, n2 = (uint32_t)(p0 >> 32) ^ c3 ^ b;
            c1 = (uint32_t)p1;
            c3 = (uint32_t)p0;
            c0 = n0;
            c2 = n2;
        }
        out[0][t] = c0; out[1][t] = c1; out[2][t] = c2; out[3][t] = c3;
    }
    memcpy(words, out, sizeof out);
#endif
}

static inline __attribute__((always_inline)) philox_f32x16 philox_select(philox_i32x16 mask, philox_f32x16 yes, philox_f32x16 no) {
    philox_i32x16 y, n;
    memcpy(&y, &yes, sizeof y);
    memcpy(&n, &no, sizeof n);
    philox_i32x16 r = (mask & y) | (~mask & n);
    philox_f32x16 out;
    memcpy(&out, &r, sizeof out);
    return out;
}

static inline __attribute__((always_inline)) philox_f32x16 philox_negate(philox_f32x16 x) { /* flips the sign bit, as torch.neg */
    philox_u32x16 bits;
    memcpy(&bits, &x, sizeof bits);
    bits ^= 0x80000000u;
    memcpy(&x, &bits, sizeof x);
    return x;
}

/* Box-Muller of 16 pairs of words (a, b): z0 = rho cos(angle), z1 = rho sin(angle). */
static inline __attribute__((always_inline)) void philox_box_muller(philox_u32x16 a, philox_u32x16 b, philox_f32x16 *z0, philox_f32x16 *z1) {
    const philox_f32x16 one = (philox_f32x16){} + 1.0f;
    philox_f32x16 u = __builtin_convertvector((philox_i32x16)((a >> 8) + 1u), philox_f32x16) * 0x1p-24f;
    philox_u32x16 ub;
    memcpy(&ub, &u, sizeof ub);
    philox_f32x16 e = __builtin_convertvector((philox_i32x16)(ub >> 23) - 127, philox_f32x16);
    philox_u32x16 mb = (ub & 0x7FFFFFu) | 0x3F800000u;
    philox_f32x16 m;
    memcpy(&m, &mb, sizeof m);
    /* m in [1, 2): fold (sqrt 2, 2) onto (1/sqrt 2, 1). The masks are integer arithmetic (m > sqrt 2
     * as bit patterns, which order as the positive floats do), which vectorises on every ISA. */
    philox_i32x16 big = (philox_i32x16)(0x3FB504F3u - mb) >> 31;
    m = philox_select(big, m * 0.5f, m);
    e = philox_select(big, e + 1.0f, e);
    philox_f32x16 s = (m - one) / (m + one), s2 = s * s;
    philox_f32x16 p = s2 * 0x1.c71c72p-4f + 0x1.24924ap-3f; /* 1/9 s^2 + 1/7 */
    p = p * s2 + 0x1.99999ap-3f;                           /* + 1/5 */
    p = p * s2 + 0x1.555556p-2f;                           /* + 1/3 */
    p = p * s2 + one;
    philox_f32x16 ln = e * 0x1.62e430p-1f + (s * 2.0f) * p;
    philox_f32x16 r2 = ln * -2.0f, rho;
    for (int i = 0; i < 16; i++) rho[i] = __builtin_sqrtf(r2[i]);
    philox_f32x16 f = __builtin_convertvector((philox_i32x16)((b >> 6) & 0xFFFFFFu), philox_f32x16) * 0x1p-24f;
    f = f * 0x1.921fb6p+0f; /* pi/2 */
    philox_f32x16 f2 = f * f;
    philox_f32x16 sn = 0x1.71de3ap-19f - f2 * 0x1.ae6456p-26f; /* 1/9! - f2/11! */
    sn = sn * f2 - 0x1.a01a02p-13f; /* - 1/7! */
    sn = sn * f2 + 0x1.111112p-7f;  /* + 1/5! */
    sn = sn * f2 - 0x1.555556p-3f;  /* - 1/3! */
    sn = (sn * f2) * f + f;
    philox_f32x16 cs = f2 * 0x1.1eed8ep-29f - 0x1.27e4fcp-22f; /* 1/12! f2 - 1/10! */
    cs = cs * f2 + 0x1.a01a02p-16f; /* + 1/8! */
    cs = cs * f2 - 0x1.6c16c2p-10f; /* - 1/6! */
    cs = cs * f2 + 0x1.555556p-5f;  /* + 1/4! */
    cs = cs * f2 - 0.5f;
    cs = cs * f2 + one;
    philox_i32x16 odd = (philox_i32x16)(b << 1) >> 31, turn = (philox_i32x16)b >> 31; /* bits 30, 31 */
    philox_f32x16 c = philox_select(odd, philox_negate(sn), cs), sv = philox_select(odd, cs, sn);
    c = philox_select(turn, philox_negate(c), c);
    sv = philox_select(turn, philox_negate(sv), sv);
    *z0 = rho * c;
    *z1 = rho * sv;
}

/* Groups made at a time. Two give the vector units independent work while each group waits on
 * its chains of dependent operations (Philox's ten rounds, the division and the square root):
 * 1.3x faster than one at a time with AVX-512, 1.07x with AVX2, and a third or fourth group adds
 * nothing. The scalar rounds of other builds run 1.08x slower so, and take one at a time. */
#if defined(__AVX512F__) || defined(__AVX2__)
#define PHILOX_AT_ONCE 2
#else
#define PHILOX_AT_ONCE 1
#endif

/* The values of groups g .. g + count - 1 (count at most PHILOX_AT_ONCE), in stream order. */
static inline __attribute__((always_inline)) void philox_normal_groups(uint64_t g, int count, uint64_t counter,
                                                                      uint32_t k0, uint32_t k1, float *out) {
    philox_u32x16 words[PHILOX_AT_ONCE][4];
    philox_f32x16 z[PHILOX_AT_ONCE][4];
    for (int i = 0; i < count; i++) philox_group_words(g + (uint64_t)i, counter, k0, k1, words[i]);
    for (int i = 0; i < count; i++) {
        philox_box_muller(words[i][0], words[i][1], &z[i][0], &z[i][1]);
        philox_box_muller(words[i][2], words[i][3], &z[i][2], &z[i][3]);
    }
    memcpy(out, z, (size_t)count * sizeof z[0]);
}

/* Values first .. first + n - 1 of the stream into out (float32, unscaled). */
static inline void philox_normal_range(float *out, long n, uint64_t first, uint64_t counter, uint32_t k0, uint32_t k1) {
    float group[PHILOX_GROUP];
    long done = 0;
    while (done < n) {
        uint64_t e = first + (uint64_t)done, g = e / PHILOX_GROUP;
        long skip = (long)(e - g * PHILOX_GROUP), take = PHILOX_GROUP - skip;
        if (skip == 0 && n - done >= PHILOX_AT_ONCE * PHILOX_GROUP) {
            philox_normal_groups(g, PHILOX_AT_ONCE, counter, k0, k1, out + done);
            take = PHILOX_AT_ONCE * PHILOX_GROUP;
        } else if (skip == 0 && n - done >= PHILOX_GROUP) {
            philox_normal_groups(g, 1, counter, k0, k1, out + done);
        } else {
            if (take > n - done) take = n - done;
            philox_normal_groups(g, 1, counter, k0, k1, group);
            memcpy(out + done, group + skip, (size_t)take * sizeof(float));
        }
        done += take;
    }
}

#endif
