// The force kernels' entry points, shared by the sources that call one another's.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

namespace tdlm {

// Where the layer kernel also puts the first layer's d [R N, M]: transposed, d_t [M, ld] (rows
// ld >= R N apart), and summed over the images, dsum [R N] (both or neither).
struct FirstLayerOutputs {
  std::optional<at::Tensor> d_t, dsum;
};

// Every layer's energy (energies [L, R]) and, with need_forces, forces from layer 1's fields,
// leaving the first layer's d in the fields (layer_forces.cpp).
void layer_forces(const at::Tensor& S, const at::Tensor& J_mid, const at::Tensor& J_out, const at::Tensor& labels_t,
                  const at::Tensor& fields, const at::Tensor& grad_S, const at::Tensor& grad_J_mid,
                  const at::Tensor& grad_J_out, const at::Tensor& scratch, const at::Tensor& energies,
                  bool need_forces, const FirstLayerOutputs& first);

// out [C, n_rows] = offset (times coef per row) + scale times the sums of the listed rows of
// src [n_src, ld], ld >= C a multiple of 8 (marked_pixels.cpp).
void marked_sums(const at::Tensor& offsets, const at::Tensor& members, const at::Tensor& src,
                 const at::Tensor& offset, const std::optional<at::Tensor>& coef, double scale,
                 const at::Tensor& out);

}  // namespace tdlm
