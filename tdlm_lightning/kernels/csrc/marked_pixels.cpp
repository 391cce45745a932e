// The first layer's two products for two-valued images, as sums over marked pixels.
//
// With the images' pixels taking a common value a_k where unmarked (a constant pixel's value,
// or the unmarked value u) and a_k + scale where marked (scale = m - u), so that
// S_0[mu, k] = a_k + scale B[mu, k] with B sparse 0/1:
//     h[c, mu]  = base[c] + scale sum_{k marked in mu} J[c, k]        (base = J a)
//     dE/dJ[c,k] = a_k dsum[c] + scale sum_{mu marking k} d[c, mu]    (dsum = sum_mu d[c, mu])
// Each sum is over a list of rows of a transposed matrix (rows of width C = R N, contiguous),
// taken in list order with one rounding per addition, so the result is the same on every CPU
// and for any thread count. At MNIST's density (~13% marked) it is a few times cheaper than
// the dense products.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <cstring>

#include "forces.h"

namespace tdlm {
namespace {

// A vector of 256 bits in GNU C's vector extension (GCC and Clang, any instruction set): the
// column sums below in registers. Written as a loop over columns, the compiler vectorises the
// loop over the members instead, with gathers, and keeps the sums in memory.
template <typename T>
struct Vector;
template <>
struct Vector<float> {
  typedef float type __attribute__((vector_size(32)));
};
template <>
struct Vector<double> {
  typedef double type __attribute__((vector_size(32)));
};
template <typename T>
using Vec = typename Vector<T>::type;  // (GCC drops the attribute on an alias of a dependent type)

template <typename T>
constexpr int L = int(sizeof(Vec<T>) / sizeof(T));
static_assert(L<float> == 8 && L<double> == 4);

// acc = sum_{p in members} src[p, c0 .. c0 + K L) in K vectors (src's rows ld apart), then
// out[c, row] = offset[c] a + scale acc[c - c0] for the columns c0 <= c < C among them.
template <typename T, int K>
inline void column_sums(const int32_t* members, int64_t count, const T* src, int64_t ld, int64_t c0, int64_t C,
                        const T* offset, T a, T scale, T* out, int64_t n_rows, int64_t row) {
  Vec<T> acc[K];
  for (int k = 0; k < K; k++) acc[k] = Vec<T>{};
  for (int64_t p = 0; p < count; p++) {
    const T* line = src + static_cast<int64_t>(members[p]) * ld + c0;
    for (int k = 0; k < K; k++) {
      Vec<T> v;
      std::memcpy(&v, line + k * L<T>, sizeof v);
      acc[k] += v;
    }
  }
  T sums[K * L<T>];
  std::memcpy(sums, acc, sizeof sums);
  const int64_t n = std::min<int64_t>(K * L<T>, C - c0);
  for (int64_t c = 0; c < n; c++) out[(c0 + c) * n_rows + row] = offset[c0 + c] * a + scale * sums[c];
}

// out[c, row] = offset[c] * (coef ? coef[row] : 1) + scale * sum_{p in list(row)} src[p, c]
// for rows of a CSR list (offsets [n_rows + 1], members int32); out is [C, n_rows], src [n_src,
// ld] with ld >= C a multiple of a vector (the columns past C are read, not used). The columns
// go in tiles of up to eight vectors.
template <typename T>
void list_sums(const int64_t* offsets, const int32_t* members, const T* src, int64_t ld, int64_t C, const T* offset,
               const T* coef, T scale, T* out, int64_t n_rows) {
  using Tile = void (*)(const int32_t*, int64_t, const T*, int64_t, int64_t, int64_t, const T*, T, T, T*, int64_t,
                        int64_t);
  static constexpr Tile tiles[8] = {column_sums<T, 1>, column_sums<T, 2>, column_sums<T, 3>, column_sums<T, 4>,
                                    column_sums<T, 5>, column_sums<T, 6>, column_sums<T, 7>, column_sums<T, 8>};
  at::parallel_for(0, n_rows, 64, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; row++) {
      const int32_t* list = members + offsets[row];
      const int64_t count = offsets[row + 1] - offsets[row];
      const T a = coef ? coef[row] : T(1);
      for (int64_t c0 = 0; c0 < C; c0 += 8 * L<T>) {
        const int64_t k = std::min<int64_t>(8, (C - c0 + L<T> - 1) / L<T>);
        tiles[k - 1](list, count, src, ld, c0, C, offset, a, scale, out, n_rows, row);
      }
    }
  });
}

void check(const at::Tensor& t, at::ScalarType type, const char* name) {
  TORCH_CHECK(t.is_contiguous() && t.device().is_cpu(), "marked_sums: ", name, " must be a contiguous CPU tensor");
  TORCH_CHECK(t.scalar_type() == type, "marked_sums: ", name, " has dtype ", t.scalar_type(), ", expected ", type);
}

}  // namespace

// out [C, n_rows] from src [n_src, ld] (C <= ld, ld a multiple of a vector); coef, when given,
// scales offset per row ([n_rows]).
void marked_sums(const at::Tensor& offsets, const at::Tensor& members, const at::Tensor& src,
                 const at::Tensor& offset, const std::optional<at::Tensor>& coef, double scale,
                 const at::Tensor& out) {
  check(offsets, at::kLong, "offsets");
  check(members, at::kInt, "members");
  check(src, src.scalar_type(), "src");
  check(offset, src.scalar_type(), "offset");
  check(out, src.scalar_type(), "out");
  TORCH_CHECK(src.dim() == 2 && out.dim() == 2 && out.size(0) <= src.size(1) && offset.numel() == out.size(0),
              "marked_sums: src must be [n_src, ld >= C], offset [C] and out [C, n_rows]");
  const int64_t width = src.scalar_type() == at::kDouble ? L<double> : L<float>;
  TORCH_CHECK(src.size(1) % width == 0, "marked_sums: src's rows must be whole vectors of ", width, " values");
  const int64_t n_rows = out.size(1);
  TORCH_CHECK(offsets.numel() == n_rows + 1, "marked_sums: offsets must have n_rows + 1 entries");
  if (coef) {
    check(*coef, src.scalar_type(), "coef");
    TORCH_CHECK(coef->numel() == n_rows, "marked_sums: coef must have n_rows entries");
  }
  AT_DISPATCH_FLOATING_TYPES(src.scalar_type(), "marked_sums", [&] {
    list_sums<scalar_t>(offsets.data_ptr<int64_t>(), members.data_ptr<int32_t>(), src.data_ptr<scalar_t>(),
                        src.size(1), out.size(0), offset.data_ptr<scalar_t>(),
                        coef ? coef->data_ptr<scalar_t>() : nullptr, static_cast<scalar_t>(scale),
                        out.data_ptr<scalar_t>(), n_rows);
  });
}

}  // namespace tdlm
