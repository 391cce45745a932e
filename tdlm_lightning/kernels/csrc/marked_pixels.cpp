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

#include <vector>

namespace tdlm {
namespace {

// out[c, row] = offset[c] * (coef ? coef[row] : 1) + scale * sum_{p in list(row)} src[p, c]
// for rows of a CSR list (offsets [n_rows + 1], members int32); out is [C, n_rows].
template <typename T>
void list_sums(const int64_t* offsets, const int32_t* members, const T* src, int64_t C, const T* offset,
               const T* coef, T scale, T* out, int64_t n_rows) {
  at::parallel_for(0, n_rows, 64, [&](int64_t begin, int64_t end) {
    std::vector<T> acc(C);
    for (int64_t row = begin; row < end; row++) {
      for (int64_t c = 0; c < C; c++) acc[c] = T(0);
      for (int64_t p = offsets[row]; p < offsets[row + 1]; p++) {
        const T* line = src + static_cast<int64_t>(members[p]) * C;
        for (int64_t c = 0; c < C; c++) acc[c] += line[c];
      }
      const T a = coef ? coef[row] : T(1);
      for (int64_t c = 0; c < C; c++) out[c * n_rows + row] = offset[c] * a + scale * acc[c];
    }
  });
}

void check(const at::Tensor& t, at::ScalarType type, const char* name) {
  TORCH_CHECK(t.is_contiguous() && t.device().is_cpu(), "marked_sums: ", name, " must be a contiguous CPU tensor");
  TORCH_CHECK(t.scalar_type() == type, "marked_sums: ", name, " has dtype ", t.scalar_type(), ", expected ", type);
}

// out [C, n_rows] from src [n_src, C]; coef, when given, scales offset per row ([n_rows]).
void marked_sums(const at::Tensor& offsets, const at::Tensor& members, const at::Tensor& src,
                 const at::Tensor& offset, const c10::optional<at::Tensor>& coef, double scale,
                 const at::Tensor& out) {
  check(offsets, at::kLong, "offsets");
  check(members, at::kInt, "members");
  check(src, src.scalar_type(), "src");
  check(offset, src.scalar_type(), "offset");
  check(out, src.scalar_type(), "out");
  TORCH_CHECK(src.dim() == 2 && out.dim() == 2 && out.size(0) == src.size(1) && offset.numel() == src.size(1),
              "marked_sums: src must be [n_src, C], offset [C] and out [C, n_rows]");
  const int64_t n_rows = out.size(1);
  TORCH_CHECK(offsets.numel() == n_rows + 1, "marked_sums: offsets must have n_rows + 1 entries");
  if (coef) {
    check(*coef, src.scalar_type(), "coef");
    TORCH_CHECK(coef->numel() == n_rows, "marked_sums: coef must have n_rows entries");
  }
  AT_DISPATCH_FLOATING_TYPES(src.scalar_type(), "marked_sums", [&] {
    list_sums<scalar_t>(offsets.data_ptr<int64_t>(), members.data_ptr<int32_t>(), src.data_ptr<scalar_t>(),
                        src.size(1), offset.data_ptr<scalar_t>(), coef ? coef->data_ptr<scalar_t>() : nullptr,
                        static_cast<scalar_t>(scale), out.data_ptr<scalar_t>(), n_rows);
  });
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(tdlm, m) {
  m.def("marked_sums(Tensor offsets, Tensor members, Tensor src, Tensor offset, Tensor? coef, float scale, "
        "Tensor(a!) out) -> ()");
}

TORCH_LIBRARY_IMPL(tdlm, CPU, m) { m.impl("marked_sums", &marked_sums); }

}  // namespace tdlm
