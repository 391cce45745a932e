// Counter-based Gaussian noise: Philox4x32-10, then Box-Muller in IEEE basic operations only.
//
// Value e of the stream (key k0, k1; counter c, one per MD step) is defined as follows. Group
// g = e / 64 holds blocks j = 16 g + t (t = 0..15); block j is Philox4x32-10 of the counter words
// (j mod 2^32, j / 2^32, c mod 2^32, c / 2^32) under the key, giving four words x0..x3;
// Box-Muller turns (x0, x1) into z0, z1 and (x2, x3) into z2, z3; and e = 64 g + 16 l + t is
// z_l of block j. Any range of the stream can thus be made on its own, by any thread, in any
// order, with the same bits.
//
// Box-Muller: u = ((a >> 8) + 1) 2^-24 in (0, 1], rho = sqrt(-2 ln u), angle 2 pi (b / 2^32).
// ln u = e ln 2 + 2 atanh(s) with u = m 2^e, m in [1/sqrt 2, sqrt 2], s = (m - 1)/(m + 1), the
// series to s^9; the angle is a quarter turn (the top two bits of b) plus f in [0, pi/2) from
// the next 24 bits, with sin f, cos f as Taylor polynomials to f^11, f^12 (errors below 6e-8 and
// 7e-9). Every step is a single-precision +, -, *, / or sqrt, or exact (a conversion, an
// integer operation on the bits, a scaling by a power of two), and the build contracts nothing
// (-ffp-contract=off), so every CPU and instruction set gives the same bits. The tails end at sqrt(-2 ln 2^-24) = 5.77 standard deviations.
//
// Plain loops over the 16 blocks of a group, which the compiler turns into vector code, and on
// AVX2 the rounds in its intrinsics (integer operations only, so the same bits).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#if defined(__AVX2__)
#include <immintrin.h>
#endif

namespace tdlm::philox {

constexpr uint32_t M0 = 0xD2511F53u, M1 = 0xCD9E8D57u, W0 = 0x9E3779B9u, W1 = 0xBB67AE85u;
constexpr int LANES = 16;          // blocks per group
constexpr int GROUP = 4 * LANES;   // values per group

// Philox4x32-10 of the counter words c0..c3 of each lane under key (k0, k1), in place.
#if defined(__AVX2__)
// AVX2's vector multiply takes the low 32 bits of each 64-bit lane to a 64-bit product, so a
// vector of eight words holds four blocks in its low halves and the other four shifted there;
// a word keeps its 32 bits in the low half of its lane, and the high half (which no multiply
// reads and no exclusive or mixes into a low half) is left as it falls. Eight blocks at a time
// keep their words in registers. For the portable loop below the compiler widens and narrows
// the words with lane-crossing shuffles in every round: the same bits at twice the cost.
inline void rounds(uint32_t c0[LANES], uint32_t c1[LANES], uint32_t c2[LANES], uint32_t c3[LANES], uint32_t k0,
                   uint32_t k1) {
  constexpr int W = 8;  // words per vector
  const __m256i m0 = _mm256_set1_epi64x(M0), m1 = _mm256_set1_epi64x(M1);
  uint32_t* words[4] = {c0, c1, c2, c3};
  for (int h = 0; h < LANES; h += W) {
    __m256i w[4][2];
    for (int i = 0; i < 4; i++) {
      const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(words[i] + h));
      w[i][0] = v;
      w[i][1] = _mm256_srli_epi64(v, 32);
    }
    for (int r = 0; r < 10; r++) {
      const __m256i a = _mm256_set1_epi32(int(k0 + uint32_t(r) * W0));
      const __m256i b = _mm256_set1_epi32(int(k1 + uint32_t(r) * W1));
      for (int s = 0; s < 2; s++) {
        const __m256i p0 = _mm256_mul_epu32(w[0][s], m0), p1 = _mm256_mul_epu32(w[2][s], m1);
        w[0][s] = _mm256_xor_si256(_mm256_srli_epi64(p1, 32), _mm256_xor_si256(w[1][s], a));
        w[2][s] = _mm256_xor_si256(_mm256_srli_epi64(p0, 32), _mm256_xor_si256(w[3][s], b));
        w[1][s] = p1;
        w[3][s] = p0;
      }
    }
    for (int i = 0; i < 4; i++) {
      const __m256i v = _mm256_blend_epi32(w[i][0], _mm256_slli_epi64(w[i][1], 32), 0xAA);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(words[i] + h), v);
    }
  }
}
#else
// As the definition reads: a loop over lanes that the compiler vectorises (NEON has a widening
// multiply).
inline void rounds(uint32_t c0[LANES], uint32_t c1[LANES], uint32_t c2[LANES], uint32_t c3[LANES], uint32_t k0,
                   uint32_t k1) {
  for (int r = 0; r < 10; r++) {
    const uint32_t a = k0 + uint32_t(r) * W0, b = k1 + uint32_t(r) * W1;
    for (int t = 0; t < LANES; t++) {
      const uint64_t p0 = uint64_t(M0) * c0[t], p1 = uint64_t(M1) * c2[t];
      const uint32_t n0 = uint32_t(p1 >> 32) ^ c1[t] ^ a, n2 = uint32_t(p0 >> 32) ^ c3[t] ^ b;
      c1[t] = uint32_t(p1);
      c3[t] = uint32_t(p0);
      c0[t] = n0;
      c2[t] = n2;
    }
  }
}
#endif

inline float from_bits(uint32_t bits) {
  float f;
  std::memcpy(&f, &bits, sizeof f);
  return f;
}

inline uint32_t to_bits(float f) {
  uint32_t bits;
  std::memcpy(&bits, &f, sizeof bits);
  return bits;
}

// a where mask is all ones, else b (mask is 0 or ~0): a select that vectorises on every ISA.
inline float select(uint32_t mask, float a, float b) { return from_bits((mask & to_bits(a)) | (~mask & to_bits(b))); }

// Box-Muller of the word pairs (a, b) of each lane: z0 = rho cos(angle), z1 = rho sin(angle).
inline void box_muller(const uint32_t a[LANES], const uint32_t b[LANES], float z0[LANES], float z1[LANES]) {
  for (int t = 0; t < LANES; t++) {
    const float u = float(int32_t((a[t] >> 8) + 1u)) * 0x1p-24f;
    const uint32_t ub = to_bits(u), mb = (ub & 0x7FFFFFu) | 0x3F800000u;
    // m > sqrt 2 (as bit patterns, which order as positive floats do): fold (sqrt 2, 2) onto (1/sqrt 2, 1),
    // halving m and adding 1 to e exactly, on the bits and on the integer exponent
    const uint32_t big = uint32_t(int32_t(0x3FB504F3u - mb) >> 31);
    const float m = from_bits(mb - (big & 0x800000u)), e = float(int32_t(ub >> 23) - 127 - int32_t(big));
    const float s = (m - 1.0f) / (m + 1.0f), s2 = s * s;
    float p = s2 * 0x1.c71c72p-4f + 0x1.24924ap-3f;  // 1/9 s^2 + 1/7
    p = p * s2 + 0x1.99999ap-3f;                     // + 1/5
    p = p * s2 + 0x1.555556p-2f;                     // + 1/3
    p = p * s2 + 1.0f;
    const float ln = e * 0x1.62e430p-1f + (s * 2.0f) * p;
    const float rho = std::sqrt(ln * -2.0f);
    const float f = float(int32_t((b[t] >> 6) & 0xFFFFFFu)) * 0x1.921fb6p-24f;  // times pi/2 2^-24 (exact scaling)
    const float f2 = f * f;
    float sn = 0x1.71de3ap-19f - f2 * 0x1.ae6456p-26f;  // 1/9! - f2/11!
    sn = sn * f2 - 0x1.a01a02p-13f;                     // - 1/7!
    sn = sn * f2 + 0x1.111112p-7f;                      // + 1/5!
    sn = sn * f2 - 0x1.555556p-3f;                      // - 1/3!
    sn = (sn * f2) * f + f;
    float cs = f2 * 0x1.1eed8ep-29f - 0x1.27e4fcp-22f;  // 1/12! f2 - 1/10!
    cs = cs * f2 + 0x1.a01a02p-16f;                     // + 1/8!
    cs = cs * f2 - 0x1.6c16c2p-10f;                     // - 1/6!
    cs = cs * f2 + 0x1.555556p-5f;                      // + 1/4!
    cs = cs * f2 - 0.5f;
    cs = cs * f2 + 1.0f;
    // The quarter turn, bits 31 and 30 of b: odd quarters swap cos and sin, the second half negates.
    const uint32_t odd = uint32_t(int32_t(b[t] << 1) >> 31), turn = b[t] & 0x80000000u;
    const float c1 = select(odd, -sn, cs), s1 = select(odd, cs, sn);
    z0[t] = rho * from_bits(to_bits(c1) ^ turn);
    z1[t] = rho * from_bits(to_bits(s1) ^ turn);
  }
}

// The 64 values of group g of step `counter`, in stream order.
inline void group(uint64_t g, uint64_t counter, uint32_t k0, uint32_t k1, float out[GROUP]) {
  uint32_t c0[LANES], c1[LANES], c2[LANES], c3[LANES];
  for (int t = 0; t < LANES; t++) {
    const uint64_t j = LANES * g + uint64_t(t);
    c0[t] = uint32_t(j);
    c1[t] = uint32_t(j >> 32);
    c2[t] = uint32_t(counter);
    c3[t] = uint32_t(counter >> 32);
  }
  rounds(c0, c1, c2, c3, k0, k1);
  box_muller(c0, c1, out, out + LANES);
  box_muller(c2, c3, out + 2 * LANES, out + 3 * LANES);
}

// Values first .. first + n - 1 of step `counter` (unscaled, float32).
inline void normal_range(float* out, int64_t n, uint64_t first, uint64_t counter, uint32_t k0, uint32_t k1) {
  float part[GROUP];
  int64_t done = 0;
  while (done < n) {
    const uint64_t e = first + uint64_t(done), g = e / GROUP;
    const int64_t skip = int64_t(e - g * GROUP);
    int64_t take = GROUP - skip;
    if (skip == 0 && n - done >= GROUP) {
      group(g, counter, k0, k1, out + done);
    } else {
      if (take > n - done) take = n - done;
      group(g, counter, k0, k1, part);
      std::memcpy(out + done, part + skip, size_t(take) * sizeof(float));
    }
    done += take;
  }
}

}  // namespace tdlm::philox
