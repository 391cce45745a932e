// The TDLM's energies E_l and forces for every layer once layer 1's fields are known, one
// replica per task of torch's thread pool.
//
// For one layer, with x = S_{l-1} [n_in, M], y = S_l [n_out, M] (S_L = the labels), h = J x,
// th = tanh(h), r = y - th and E = ||r||:
//     dE/dS_l = g = r / E,   d = g (th^2 - 1),   dE/dJ_l = d x^T,   dE/dS_{l-1} += J^T d,
// with g = 0 where E = 0 (a satisfied layer exerts no force). The spins are neuron-major, so
// every loop runs along the images and vectorises for any width N. A layer is two sweeps over
// its images (E must be known before g), each in chunks of images whose rows of x, y, th and
// r stay in L1 while the chunk's products, tanh, residual and sums run over it. Within a
// replica the layers go in order 1..L, so layer l's down-term J^T d adds onto the g_{l-1}
// already in dE/dS_{l-1}. Every sum is taken in a fixed order (lanes of V images, then the
// lanes in order; chunk after chunk), so a result depends neither on the thread count nor on
// the CPU.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <cmath>

#include "forces.h"
#include "tanh.h"

namespace tdlm {
namespace {

template <typename T>
constexpr int64_t V = 32 / sizeof(T);  // images per vector of 256 bits, and partial sums per reduction
// The products' register blocks: B rows by BW images (ten vectors of sums; each weight loaded
// and broadcast once per two vectors of images, which halves the broadcasts of a block one
// vector wide).
constexpr int64_t B = 5;
template <typename T>
constexpr int64_t BW = 2 * V<T>;
constexpr int64_t CHUNK_VALUES = 2048;  // values per chunk of one of a layer's arrays: its four arrays fill L1
constexpr int64_t MIN_CHUNK = 128;      // images per chunk at least (wide layers: L2), so the loops are long

// Images per chunk for arrays of `rows` rows: a multiple of V.
template <typename T>
inline int64_t chunk_images(int64_t rows) {
  return std::max<int64_t>(MIN_CHUNK, CHUNK_VALUES / std::max<int64_t>(rows, 1) / V<T> * V<T>);
}

template <typename T, typename Acc>
inline Acc lanes_total(const Acc* acc) {
  Acc total = 0;
  for (int64_t t = 0; t < V<T>; t++) total += acc[t];
  return total;
}

// dst[i, mu + t] (+)= sum_k A[(i0 + i) * a_row + k * a_col] src[k * M + mu + t], k in order, for
// the nb <= B rows from i0 and the n <= BW images from mu (dst's rows M apart from row i0): J x
// (a_row = n_in, a_col = 1) and J^T d (a_row = 1, a_col = n_in). A full block (Full: nb = B and
// n = BW) has constant loop bounds, so its sums stay in vector registers until they are stored.
template <typename T, bool Add, bool Full>
inline void block_products(const T* A, int64_t a_row, int64_t a_col, const T* src, int64_t M, int64_t n_k,
                           int64_t i0, int64_t nb, int64_t mu, int64_t n, T* __restrict dst) {
  const int64_t rows = Full ? B : nb, len = Full ? BW<T> : n;
  T acc[B][BW<T>];
  for (int64_t i = 0; i < B; i++)
    for (int64_t t = 0; t < BW<T>; t++) acc[i][t] = T(0);
  for (int64_t k = 0; k < n_k; k++) {
    const T* s = src + k * M + mu;
    for (int64_t i = 0; i < rows; i++) {
      const T w = A[(i0 + i) * a_row + k * a_col];
#pragma omp simd
      for (int64_t t = 0; t < len; t++) acc[i][t] = std::fma(w, s[t], acc[i][t]);
    }
  }
  for (int64_t i = 0; i < rows; i++) {
#pragma omp simd
    for (int64_t t = 0; t < len; t++) dst[i * M + mu + t] = Add ? dst[i * M + mu + t] + acc[i][t] : acc[i][t];
  }
}

// dst[i, mu] (+)= sum_k A[i * a_row + k * a_col] src[k, mu] for the n_rows rows of dst and the
// images mu0 <= mu < mu0 + count, block by block: J x into the fields (Add = false), J^T d onto
// dE/dS (Add = true).
template <typename T, bool Add>
void products(const T* A, int64_t a_row, int64_t a_col, const T* src, int64_t M, int64_t n_k, int64_t n_rows,
              T* __restrict dst, int64_t mu0, int64_t count) {
  constexpr int64_t W = BW<T>;
  for (int64_t mu = mu0; mu < mu0 + count; mu += W) {
    const int64_t n = std::min(W, mu0 + count - mu);
    for (int64_t i0 = 0; i0 < n_rows; i0 += B) {
      const int64_t nb = std::min(B, n_rows - i0);
      if (nb == B && n == W) {
        block_products<T, Add, true>(A, a_row, a_col, src, M, n_k, i0, nb, mu, n, dst + i0 * M);
      } else {
        block_products<T, Add, false>(A, a_row, a_col, src, M, n_k, i0, nb, mu, n, dst + i0 * M);
      }
    }
  }
}

// sq[t] += r[j + t]^2 in double over j = 0, V, ... < n (a fixed order for every n).
template <typename T>
inline void add_squares(const T* r, int64_t n, double* sq) {
  constexpr int64_t W = V<T>;
  double acc[W];  // in registers for the loop (sq itself would be stored and loaded in every block)
  for (int64_t t = 0; t < W; t++) acc[t] = sq[t];
  int64_t j = 0;
  for (; j + W <= n; j += W) {
#pragma omp simd
    for (int64_t t = 0; t < W; t++) acc[t] = std::fma(double(r[j + t]), double(r[j + t]), acc[t]);
  }
  for (int64_t t = 0; j + t < n; t++) acc[t] = std::fma(double(r[j + t]), double(r[j + t]), acc[t]);
  for (int64_t t = 0; t < W; t++) sq[t] = acc[t];
}

// Sweep 1: th = tanh(J x) (or of the fields already in th) and r = y - th; returns E = ||r||.
template <typename T, bool FromFields>
double forward_layer(const T* J, const T* x, const T* __restrict y, T* __restrict th, T* __restrict res, int64_t M,
                     int64_t n_in, int64_t n_out) {
  const T cap = tanh_cap<T>();
  const int64_t chunk = chunk_images<T>(std::max(n_in, n_out));
  double sq[V<T>] = {0};
  for (int64_t mu = 0; mu < M; mu += chunk) {
    const int64_t n = std::min(chunk, M - mu);
    if (!FromFields) products<T, false>(J, n_in, 1, x, M, n_in, n_out, th, mu, n);
    for (int64_t o = 0; o < n_out; o++) {
      T* h = th + o * M + mu;
      const T* target = y + o * M + mu;
      T* r = res + o * M + mu;
#pragma omp simd
      for (int64_t j = 0; j < n; j++) {
        const T value = tanh_ieee(h[j], cap);
        h[j] = value;
        r[j] = target[j] - value;
      }
      add_squares(r, n, sq);
    }
  }
  return std::sqrt(lanes_total<T>(sq));
}

// 1/E, and 0 where E = 0 or 1/E overflows (no NaN from a satisfied layer).
template <typename T>
inline T inverse_norm(double E) {
  const T inv = T(1) / static_cast<T>(E);
  return std::isfinite(inv) ? inv : T(0);
}

// grad_J[a, b] (+)= sum_mu d[a, mu] x[b, mu] over n images for the OT x KT outputs from (o0,
// k0): OT KT partial sums of V lanes, in vector registers (first: set grad_J, else add onto it).
template <typename T, int OT, int KT>
void weight_tile(const T* d, const T* x, int64_t M, int64_t n, T* grad_J, int64_t n_in, bool first) {
  constexpr int64_t W = V<T>;
  T acc[OT][KT][W] = {};
  int64_t j = 0;
  for (; j + W <= n; j += W)
    for (int a = 0; a < OT; a++)
      for (int b = 0; b < KT; b++) {
#pragma omp simd
        for (int64_t t = 0; t < W; t++) acc[a][b][t] = std::fma(d[a * M + j + t], x[b * M + j + t], acc[a][b][t]);
      }
  for (int a = 0; a < OT; a++)
    for (int b = 0; b < KT; b++) {
      for (int64_t t = 0; j + t < n; t++) acc[a][b][t] = std::fma(d[a * M + j + t], x[b * M + j + t], acc[a][b][t]);
      T& out = grad_J[a * n_in + b];
      const T total = lanes_total<T>(acc[a][b]);
      out = first ? total : out + total;
    }
}

// dE/dJ (+)= d x^T over n images, in tiles of up to 2 rows of d by 4 rows of x.
template <typename T>
void weight_gradient(const T* d, const T* x, int64_t M, int64_t n, int64_t n_out, int64_t n_in, T* grad_J,
                     bool first) {
  using Tile = void (*)(const T*, const T*, int64_t, int64_t, T*, int64_t, bool);
  static constexpr Tile tiles[2][4] = {
      {weight_tile<T, 1, 1>, weight_tile<T, 1, 2>, weight_tile<T, 1, 3>, weight_tile<T, 1, 4>},
      {weight_tile<T, 2, 1>, weight_tile<T, 2, 2>, weight_tile<T, 2, 3>, weight_tile<T, 2, 4>}};
  for (int64_t o = 0; o < n_out; o += 2) {
    const int64_t ot = std::min<int64_t>(2, n_out - o);
    for (int64_t k = 0; k < n_in; k += 4) {
      const int64_t kt = std::min<int64_t>(4, n_in - k);
      tiles[ot - 1][kt - 1](d + o * M, x + k * M, M, n, grad_J + o * n_in + k, n_in, first);
    }
  }
}

// Sweep 2: g = r / E in res, d = g (th^2 - 1) in th, and with x grad_x += J^T d, chunk by chunk
// while the chunk's d is in L1; then grad_J = d x^T over all the images (its tiles' sums run the
// whole length: per chunk, a wide layer's many tiles would each cover a few vectors).
template <typename T>
void backward_layer(const T* J, const T* x, T* th, T* res, T* grad_J, T* grad_x, int64_t M, int64_t n_in,
                    int64_t n_out, double E) {
  const T inv = inverse_norm<T>(E);
  const int64_t chunk = chunk_images<T>(std::max(n_in, n_out));
  for (int64_t mu = 0; mu < M; mu += chunk) {
    const int64_t n = std::min(chunk, M - mu);
    for (int64_t o = 0; o < n_out; o++) {
      T* r = res + o * M + mu;
      T* h = th + o * M + mu;
#pragma omp simd
      for (int64_t j = 0; j < n; j++) {
        const T g = r[j] * inv;
        const T t = h[j];
        r[j] = g;
        h[j] = g * (t * t - T(1));
      }
    }
    if (x != nullptr) products<T, true>(J, 1, n_in, th, M, n_out, n_in, grad_x, mu, n);
  }
  if (x != nullptr) weight_gradient<T>(th, x, M, M, n_out, n_in, grad_J, true);
}

// The first layer's d [N, M] of replica r also as columns r N .. of d_t [M, ld] and as its row
// sums dsum[r N + o] (each in V lanes, then the lanes in order): what the sums over marked
// pixels take, made while d is in cache.
template <typename T>
void first_layer_outputs(const T* d, int64_t N, int64_t M, int64_t ld, int64_t r, T* __restrict d_t,
                         T* __restrict dsum) {
  for (int64_t mu = 0; mu < M; mu++)
    for (int64_t o = 0; o < N; o++) d_t[mu * ld + r * N + o] = d[o * M + mu];
  for (int64_t o = 0; o < N; o++) {
    const T* row = d + o * M;
    T acc[V<T>] = {};
    int64_t j = 0;
    for (; j + V<T> <= M; j += V<T>) {
#pragma omp simd
      for (int64_t t = 0; t < V<T>; t++) acc[t] += row[j + t];
    }
    for (int64_t t = 0; j + t < M; t++) acc[t] += row[j + t];
    dsum[r * N + o] = lanes_total<T>(acc);
  }
}

template <typename T>
void replica_forces(const at::Tensor& S, const at::Tensor& J_mid, const at::Tensor& J_out, const at::Tensor& labels_t,
                    const at::Tensor& fields, const at::Tensor& grad_S, const at::Tensor& grad_J_mid,
                    const at::Tensor& grad_J_out, const at::Tensor& scratch, const at::Tensor& energies,
                    const FirstLayerOutputs& first, bool need_forces, int64_t r) {
  const int64_t n_hidden = S.size(0), R = S.size(1), N = S.size(2), M = S.size(3), N_L = J_out.size(1);
  const int64_t layer = N * M;  // one layer of one replica
  const T* s = S.data_ptr<T>() + r * layer;
  T* gs = grad_S.data_ptr<T>() + r * layer;
  T* h1 = fields.data_ptr<T>() + r * layer;
  const int64_t rows = std::max(N, N_L);  // the tanh buffer holds any layer's fields
  T* th = scratch.data_ptr<T>() + r * (rows + N_L) * M;
  T* last_res = th + rows * M;
  T* E = energies.data_ptr<T>();
  const int64_t stride = R * layer;  // from one layer to the next, same replica
  // Layer 1, from its fields: tanh in place, d_1 left there for dE/dJ_1.
  double norm = forward_layer<T, true>(nullptr, nullptr, s, h1, gs, M, 0, N);
  E[r] = static_cast<T>(norm);
  if (need_forces) {
    backward_layer<T>(nullptr, nullptr, h1, gs, nullptr, nullptr, M, 0, N, norm);
    if (first.d_t.has_value())
      first_layer_outputs<T>(h1, N, M, first.d_t->size(1), r, first.d_t->data_ptr<T>(), first.dsum->data_ptr<T>());
  }
  // Layers 2..L.
  for (int64_t l = 2; l <= n_hidden + 1; l++) {
    const bool top = l == n_hidden + 1;
    const int64_t n_out = top ? N_L : N;
    const T* J = top ? J_out.data_ptr<T>() + r * N_L * N : J_mid.data_ptr<T>() + ((l - 2) * R + r) * N * N;
    const T* x = s + (l - 2) * stride;
    const T* y = top ? labels_t.data_ptr<T>() : s + (l - 1) * stride;
    T* res = top ? last_res : gs + (l - 1) * stride;
    norm = forward_layer<T, false>(J, x, y, th, res, M, N, n_out);
    E[(l - 1) * R + r] = static_cast<T>(norm);
    if (need_forces) {
      T* grad_J = top ? grad_J_out.data_ptr<T>() + r * N_L * N : grad_J_mid.data_ptr<T>() + ((l - 2) * R + r) * N * N;
      backward_layer<T>(J, x, th, res, grad_J, gs + (l - 2) * stride, M, N, n_out, norm);
    }
  }
}

void check_same(const at::Tensor& t, const at::Tensor& like, const char* name) {
  TORCH_CHECK(t.is_contiguous(), "layer_forces: ", name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == like.scalar_type(), "layer_forces: ", name, " has dtype ", t.scalar_type(),
              ", expected ", like.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), "layer_forces: ", name, " must be on the CPU");
}

}  // namespace

void layer_forces(const at::Tensor& S, const at::Tensor& J_mid, const at::Tensor& J_out, const at::Tensor& labels_t,
                  const at::Tensor& fields, const at::Tensor& grad_S, const at::Tensor& grad_J_mid,
                  const at::Tensor& grad_J_out, const at::Tensor& scratch, const at::Tensor& energies,
                  bool need_forces, const FirstLayerOutputs& first) {
  TORCH_CHECK(S.dim() == 4, "layer_forces: S must be [L-1, R, N, M]");
  const int64_t n_hidden = S.size(0), R = S.size(1), N = S.size(2), M = S.size(3), N_L = J_out.size(1);
  const std::pair<const at::Tensor*, const char*> all[] = {
      {&S, "S"}, {&J_mid, "J_mid"}, {&J_out, "J_out"}, {&labels_t, "labels_t"}, {&fields, "fields"},
      {&grad_S, "grad_S"}, {&grad_J_mid, "grad_J_mid"}, {&grad_J_out, "grad_J_out"}, {&scratch, "scratch"},
      {&energies, "energies"}};
  for (const auto& [t, name] : all) check_same(*t, S, name);
  TORCH_CHECK(J_mid.numel() == (n_hidden - 1) * R * N * N, "layer_forces: J_mid must be [L-2, R, N, N]");
  TORCH_CHECK(J_out.numel() == R * N_L * N, "layer_forces: J_out must be [R, N_L, N]");
  TORCH_CHECK(labels_t.numel() == N_L * M, "layer_forces: labels_t must be [N_L, M]");
  TORCH_CHECK(fields.numel() == R * N * M, "layer_forces: fields must be [R, N, M]");
  TORCH_CHECK(grad_S.numel() == S.numel() && grad_J_mid.numel() == J_mid.numel() &&
                  grad_J_out.numel() == J_out.numel(),
              "layer_forces: every gradient must have its variable's shape");
  TORCH_CHECK(scratch.numel() >= R * (std::max(N, N_L) + N_L) * M,
              "layer_forces: scratch must hold [R, max(N, N_L) + N_L, M]");
  TORCH_CHECK(energies.numel() == (n_hidden + 1) * R, "layer_forces: energies must be [L, R]");
  TORCH_CHECK(first.d_t.has_value() == first.dsum.has_value(), "layer_forces: give d_t and dsum together");
  if (first.d_t.has_value()) {
    check_same(*first.d_t, S, "d_t");
    check_same(*first.dsum, S, "dsum");
    TORCH_CHECK(first.d_t->dim() == 2 && first.d_t->size(0) == M && first.d_t->size(1) >= R * N &&
                    first.dsum->numel() == R * N,
                "layer_forces: d_t must be [M, >= R N] and dsum [R N]");
  }
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "layer_forces", [&] {
    at::parallel_for(0, R, 1, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; r++) {
        replica_forces<scalar_t>(S, J_mid, J_out, labels_t, fields, grad_S, grad_J_mid, grad_J_out, scratch,
                                 energies, first, need_forces, r);
      }
    });
  });
}

TORCH_LIBRARY_FRAGMENT(tdlm, m) {
  m.def("layer_forces(Tensor S, Tensor J_mid, Tensor J_out, Tensor labels_t, Tensor(a!) fields, Tensor(b!) grad_S, "
        "Tensor(c!) grad_J_mid, Tensor(d!) grad_J_out, Tensor(e!) scratch, Tensor(f!) energies, bool need_forces) -> ()");
}

// The op: the first layer's d left in the fields only.
void layer_forces_op(const at::Tensor& S, const at::Tensor& J_mid, const at::Tensor& J_out, const at::Tensor& labels_t,
                     const at::Tensor& fields, const at::Tensor& grad_S, const at::Tensor& grad_J_mid,
                     const at::Tensor& grad_J_out, const at::Tensor& scratch, const at::Tensor& energies,
                     bool need_forces) {
  layer_forces(S, J_mid, J_out, labels_t, fields, grad_S, grad_J_mid, grad_J_out, scratch, energies, need_forces, {});
}

TORCH_LIBRARY_IMPL(tdlm, CPU, m) { m.impl("layer_forces", &layer_forces_op); }

}  // namespace tdlm
