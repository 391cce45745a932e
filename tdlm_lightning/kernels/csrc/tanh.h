// tanh from IEEE basic operations and fused multiply-adds, written as one scalar function that
// the compiler vectorises inside loops: the same operations, so the same bits, on every CPU and
// vector width.
//
// tanh(x) = sign(x) em / (em + 2) with em = expm1(2|x|), and expm1(y) = 2^n expm1(r) + (2^n - 1)
// for y = n ln2 + r, |r| <= ln2 / 2 (ln2 in two parts, Cody-Waite, so n ln2_hi is exact);
// expm1(r) is its Taylor series, to r^7 in float (truncation < 6e-9 relative) and to r^13 in
// double (< 5e-18), in Horner's form with one fma a term (half the operations of a product and
// a sum, and half the latency, which bounds the loop). n is rounded by adding and subtracting
// 1.5 2^p, and 2^n is built from the bits of that sum. 2|x| is capped at `cap` = 40, where tanh
// is 1 in both precisions; NaN stays NaN. Callers take the cap from `tanh_cap()`, a value the
// optimiser cannot see: knowing it, GCC branches to the constant 1 for large |x|, and a loop
// with a branch is not vectorised.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace tdlm {

template <typename T>
struct TanhConstants;

template <>
struct TanhConstants<float> {
  using Bits = uint32_t;
  static constexpr float ln2_hi = 0.693145751953125f, ln2_lo = 1.428606820309417232e-06f;
  static constexpr float inv_ln2 = 1.44269504088896341f, shift = 0x1.8p23f;
  static constexpr Bits shift_bits = 0x4B400000u, bias = 127u, sign = 0x80000000u;
  static constexpr int mantissa = 23;
  static constexpr int terms = 7;
  static constexpr float inverse_factorial[terms] = {1.0f,       1.0f / 2,   1.0f / 6,   1.0f / 24,
                                                     1.0f / 120, 1.0f / 720, 1.0f / 5040};
};

template <>
struct TanhConstants<double> {
  using Bits = uint64_t;
  static constexpr double ln2_hi = 6.93147180369123816490e-01, ln2_lo = 1.90821492927058770002e-10;
  static constexpr double inv_ln2 = 1.44269504088896338700e+00, shift = 0x1.8p52;
  static constexpr Bits shift_bits = 0x4338000000000000ull, bias = 1023u, sign = 0x8000000000000000ull;
  static constexpr int mantissa = 52;
  static constexpr int terms = 13;
  static constexpr double inverse_factorial[terms] = {
      1.0,         1.0 / 2,      1.0 / 6,        1.0 / 24,        1.0 / 120,        1.0 / 720,       1.0 / 5040,
      1.0 / 40320, 1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800, 1.0 / 479001600, 1.0 / 6227020800};
};

#if defined(__clang__)
#define TDLM_OPAQUE __attribute__((noinline))
#else
#define TDLM_OPAQUE __attribute__((noipa))
#endif

// expm1(r) = r (1 + r/2! + r^2/3! + ...), Horner's form with fma.
template <typename T>
inline T expm1_series(T r) {
  using C = TanhConstants<T>;
  T p = C::inverse_factorial[C::terms - 1];
#pragma GCC unroll 16  // unrolled, the calling loop vectorises (a loop inside it would keep it scalar)
  for (int k = C::terms - 2; k >= 0; k--) p = std::fma(r, p, C::inverse_factorial[k]);
  return r * p;
}

template <typename T>
TDLM_OPAQUE T tanh_cap() {
  return T(40);
}

template <typename T>
inline T tanh_ieee(T x, T cap) {
  using C = TanhConstants<T>;
  using Bits = typename C::Bits;
  const Bits xb = __builtin_bit_cast(Bits, x);
  T y = __builtin_bit_cast(T, static_cast<Bits>(xb & ~C::sign));
  y = y + y;
  y = std::min(y, cap);  // cap < NaN is false: a NaN goes on
  const T u = std::fma(y, C::inv_ln2, C::shift);  // n + 1.5 2^p: y / ln2 rounded to an integer
  const T n = u - C::shift;
  const T r = std::fma(-n, C::ln2_lo, std::fma(-n, C::ln2_hi, y));
  const T p = expm1_series(r);
  const T s = __builtin_bit_cast(T, static_cast<Bits>((__builtin_bit_cast(Bits, u) - C::shift_bits + C::bias)
                                                      << C::mantissa));
  const T em = std::fma(s, p, s - T(1));
  return __builtin_bit_cast(T, static_cast<Bits>(__builtin_bit_cast(Bits, em / (em + T(2))) | (xb & C::sign)));
}

}  // namespace tdlm
