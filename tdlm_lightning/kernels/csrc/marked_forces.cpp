// The TDLM's energies and forces for two-valued images in one call: the first layer's products
// as sums over marked pixels (marked_pixels.cpp) around every layer's kernel (layer_forces.cpp).
//
// One op instead of the eight torch calls that would join them (two transposes, a product with
// the pixel base, a row sum, the energies' transpose): the per-call cost of torch's dispatcher
// is a good part of a small machine's step. The layer kernel writes the first layer's d
// transposed and summed itself; J_1's transpose runs on torch's thread pool, and every sum in a
// fixed order, so, as the kernels it joins, the result depends neither on the thread count nor
// on the CPU.
//
// Op (namespace tdlm):
//   marked_forces   energies [R, L] (returned) and, with need_forces, dE/dx into the gradients
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include "forces.h"

namespace tdlm {
namespace {

// J^T [n_pixels, ld] (rows ld >= C apart) from J [C, n_pixels], pixel by pixel (each of J^T's
// rows written whole, from C rows of J that stay in cache), on torch's thread pool.
template <typename T>
void transpose_weights(const T* J, int64_t C, int64_t n_pixels, int64_t ld, T* J_t) {
  at::parallel_for(0, n_pixels, 128, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; k++)
      for (int64_t c = 0; c < C; c++) J_t[k * ld + c] = J[c * n_pixels + k];
  });
}

// base = J a, each sum in V lanes, then the lanes in order.
template <typename T>
void pixel_base_fields(const T* J, const T* a, int64_t C, int64_t n_pixels, T* base) {
  constexpr int64_t V = 8;
  for (int64_t r = 0; r < C; r++) {
    const T* row = J + r * n_pixels;
    T acc[V] = {};
    int64_t k = 0;
    for (; k + V <= n_pixels; k += V) {
#pragma omp simd
      for (int64_t t = 0; t < V; t++) acc[t] = std::fma(row[k + t], a[k + t], acc[t]);
    }
    for (int64_t t = 0; k + t < n_pixels; t++) acc[t] = std::fma(row[k + t], a[k + t], acc[t]);
    T total = 0;
    for (int64_t t = 0; t < V; t++) total += acc[t];
    base[r] = total;
  }
}

at::Tensor marked_forces(const at::Tensor& S, const at::Tensor& J_in, const at::Tensor& J_mid, const at::Tensor& J_out,
                         const at::Tensor& labels_t, const at::Tensor& image_offsets, const at::Tensor& image_pixels,
                         const at::Tensor& pixel_offsets, const at::Tensor& pixel_images,
                         const at::Tensor& pixel_base, double scale, const at::Tensor& weights_t,
                         const at::Tensor& fields, const at::Tensor& d_t, const at::Tensor& scratch,
                         const at::Tensor& norms, const at::Tensor& grad_S, const at::Tensor& grad_J_in,
                         const at::Tensor& grad_J_mid, const at::Tensor& grad_J_out, bool need_forces) {
  TORCH_CHECK(J_in.dim() == 3 && S.dim() == 4, "marked_forces: J_in must be [R, N, N0] and S [L-1, R, N, M]");
  const int64_t C = J_in.size(0) * J_in.size(1), n_pixels = J_in.size(2), M = S.size(3);
  for (const auto& [t, name] : {std::pair{&J_in, "J_in"}, {&pixel_base, "pixel_base"}, {&weights_t, "weights_t"},
                                {&d_t, "d_t"}, {&grad_J_in, "grad_J_in"}}) {
    TORCH_CHECK(t->is_contiguous() && t->device().is_cpu() && t->scalar_type() == S.scalar_type(), "marked_forces: ",
                name, " must be a contiguous CPU tensor of S's dtype");
  }
  TORCH_CHECK(pixel_base.numel() == n_pixels && weights_t.dim() == 2 && weights_t.size(0) == n_pixels &&
                  weights_t.size(1) >= C && d_t.dim() == 2 && d_t.size(0) == M && grad_J_in.numel() == J_in.numel(),
              "marked_forces: pixel_base must be [N0], weights_t [N0, >= R N], d_t [M, >= R N], grad_J_in J_in's "
              "shape");
  const at::Tensor base = at::empty({C}, S.options()), dsum = at::empty({C}, S.options());
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "marked_forces", [&] {
    transpose_weights<scalar_t>(J_in.const_data_ptr<scalar_t>(), C, n_pixels, weights_t.size(1),
                                weights_t.mutable_data_ptr<scalar_t>());
    pixel_base_fields<scalar_t>(J_in.const_data_ptr<scalar_t>(), pixel_base.const_data_ptr<scalar_t>(), C, n_pixels,
                                base.mutable_data_ptr<scalar_t>());
  });
  marked_sums(image_offsets, image_pixels, weights_t, base, std::nullopt, scale, fields.view({C, M}));
  layer_forces(S, J_mid, J_out, labels_t, fields, grad_S, grad_J_mid, grad_J_out, scratch, norms, need_forces,
               {d_t, dsum});
  if (need_forces) marked_sums(pixel_offsets, pixel_images, d_t, dsum, pixel_base, scale, grad_J_in.view({C, n_pixels}));
  const int64_t L = norms.size(0), R = norms.size(1);  // [L, R] to [R, L], by hand (an aten call costs more)
  at::Tensor energies = at::empty({R, L}, norms.options());
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "marked_forces", [&] {
    const scalar_t* from = norms.const_data_ptr<scalar_t>();
    scalar_t* to = energies.mutable_data_ptr<scalar_t>();
    for (int64_t r = 0; r < R; r++)
      for (int64_t l = 0; l < L; l++) to[r * L + l] = from[l * R + r];
  });
  return energies;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(tdlm, m) {
  m.def("marked_forces(Tensor S, Tensor J_in, Tensor J_mid, Tensor J_out, Tensor labels_t, Tensor image_offsets, "
        "Tensor image_pixels, Tensor pixel_offsets, Tensor pixel_images, Tensor pixel_base, float scale, "
        "Tensor(a!) weights_t, Tensor(b!) fields, Tensor(c!) d_t, Tensor(d!) scratch, Tensor(e!) norms, "
        "Tensor(f!) grad_S, Tensor(g!) grad_J_in, Tensor(h!) grad_J_mid, Tensor(i!) grad_J_out, bool need_forces) "
        "-> Tensor");
}

TORCH_LIBRARY_IMPL(tdlm, CPU, m) { m.impl("marked_forces", &marked_forces); }

}  // namespace tdlm
