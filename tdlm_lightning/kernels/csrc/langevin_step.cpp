// One Langevin step (kick, drift, walls, thermostat) over flat x and v in a single pass.
//
// The eager step runs each operation as a torch kernel over the whole state (about ten passes
// through memory). Here every element goes through the same operations in the same order, block
// by block in L1 cache, so memory is read and written once. Each operation rounds as torch's CPU
// kernel does: torch's add with alpha is one fused multiply-add, fma(other, alpha, self), and
// everything else is a single IEEE operation (the build contracts nothing, -ffp-contract=off),
// so the numbers are those of the eager step bit for bit. The thermostat's noise comes from a
// buffer, or is made here from the counter-based stream of philox.h.
//
// Ops (namespace tdlm):
//   langevin_step_   x, v <- one step, in place
//   philox_normal_   out <- values of the stream times std (for eager steps and tests)
//   philox_words     the Philox4x32-10 words of one block (known-answer tests)
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <cmath>
#include <cstring>
#include <string_view>
#include <type_traits>

#include "philox.h"

namespace {

constexpr int64_t BLOCK = 512;         // elements per pass of the operations, in L1
constexpr int64_t CHUNK = 4 * BLOCK;   // elements per task of the thread pool: fifty tasks at 1e5 elements

enum class Thermostat { none, damp, buffer, philox };

// What one step does, in the tensors' precision.
template <typename T>
struct Step {
  bool paper = false, walls = false;
  Thermostat thermostat = Thermostat::none;
  T kick = 0, drift = 0, damping = 1, std = 0;
  T low = 0, high = 0, lo_in = 0, hi_in = 0, inv2w = 0, m2w = 0;
  uint64_t first = 0, counter = 0;
  uint32_t k0 = 0, k1 = 0;
};

// a where c, else b, as a select of bits, which vectorises: behind a plain conditional the
// compiler would move the fold's comparisons (which may raise FP flags) and keep the loop scalar.
template <typename T>
inline T pick(bool c, T a, T b) {
  using U = std::conditional_t<sizeof(T) == 8, uint64_t, uint32_t>;
  U ua, ub;
  std::memcpy(&ua, &a, sizeof a);
  std::memcpy(&ub, &b, sizeof b);
  const U mask = U(0) - U(c);
  const U r = (ua & mask) | (ub & ~mask);
  T out;
  std::memcpy(&out, &r, sizeof out);
  return out;
}

// `reflect_` (md/walls.py) of one element, operation by operation: fold with period 2w, flip v
// on an odd number of bounces, move onto the interior.
template <typename T>
inline void fold(T x, T v, const Step<T>& s, T& x_out, T& v_out) {
  const bool below = x < s.low, above = x > s.high;
  const T wall = below ? s.low : (above ? s.high : x);  // a NaN stays NaN, as in torch.clamp
  const T u = (x - wall) * s.inv2w;
  const T q = u - std::nearbyint(u);
  const T signed_q = std::copysign(q, u);
  const T y = std::fma(signed_q, s.m2w, wall);
  const T odd = (q * signed_q > T(0)) ? T(1) : T(0);  // torch.sign of a NaN is 0
  v_out = v + (T(-2) * v) * odd;
  const bool under = y < s.lo_in, over = y > s.hi_in;
  x_out = under ? s.lo_in : (over ? s.hi_in : y);
}

// x += h v, then everything not strictly inside (low, high) is folded back: where anything
// left, the block again, folding every element and keeping those that were inside.
template <typename T>
inline void drift(T* __restrict x, T* __restrict v, int64_t n, T h, const Step<T>& s) {
  if (!s.walls) {
    for (int64_t i = 0; i < n; i++) x[i] = std::fma(v[i], h, x[i]);
    return;
  }
  const Step<T> local = s;  // a copy: the loops then vectorise (s might alias x)
  int outside = 0;
  for (int64_t i = 0; i < n; i++) {
    const T y = std::fma(v[i], h, x[i]);
    x[i] = y;
    outside |= !((y > local.low) & (y < local.high));
  }
  if (!outside) return;
  for (int64_t i = 0; i < n; i++) {
    const T xi = x[i], vi = v[i];
    T xf, vf;
    fold(xi, vi, local, xf, vf);
    const bool inside = (xi > local.low) & (xi < local.high);
    x[i] = pick(inside, xi, xf);
    v[i] = pick(inside, vi, vf);
  }
}

template <typename T>
inline void thermostat(T* __restrict v, const T* __restrict noise, int64_t n, uint64_t first, const Step<T>& s) {
  switch (s.thermostat) {
    case Thermostat::buffer:
      for (int64_t i = 0; i < n; i++) v[i] = std::fma(v[i], s.damping, noise[i]);
      break;
    case Thermostat::philox: {
      float z[BLOCK];
      tdlm::philox::normal_range(z, n, first, s.counter, s.k0, s.k1);
      for (int64_t i = 0; i < n; i++) v[i] = std::fma(v[i], s.damping, T(z[i]) * s.std);
      break;
    }
    case Thermostat::damp:
      for (int64_t i = 0; i < n; i++) v[i] = v[i] * s.damping;
      break;
    case Thermostat::none:
      break;
  }
}

// Elements [begin, end) in blocks that start where the noise stream's blocks do.
template <typename T>
void step_range(T* x, T* v, const T* g, const T* noise, int64_t begin, int64_t end, const Step<T>& s) {
  for (int64_t start = begin; start < end;) {
    const uint64_t e = s.first + uint64_t(start);
    const int64_t m = std::min<int64_t>(end - start, BLOCK - int64_t(e % uint64_t(BLOCK)));
    T *xb = x + start, *vb = v + start;
    const T* gb = g + start;
    const T* nb = noise ? noise + start : nullptr;
    if (!s.paper) {
      for (int64_t i = 0; i < m; i++) vb[i] = std::fma(gb[i], s.kick, vb[i]);
      drift(xb, vb, m, s.drift, s);
      thermostat(vb, nb, m, e, s);
      drift(xb, vb, m, s.drift, s);
    } else {
      thermostat(vb, nb, m, e, s);
      for (int64_t i = 0; i < m; i++) vb[i] = std::fma(gb[i], s.kick, vb[i]);
      drift(xb, vb, m, s.drift, s);
    }
    start += m;
  }
}

void check_like(const at::Tensor& t, const at::Tensor& x, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), "langevin_step_: ", name, " must be a CPU tensor, got ", t.device());
  TORCH_CHECK(t.scalar_type() == x.scalar_type(), "langevin_step_: ", name, " has dtype ", t.scalar_type(),
              ", x has ", x.scalar_type());
  TORCH_CHECK(t.numel() == x.numel(), "langevin_step_: ", name, " has ", t.numel(), " elements, x has ", x.numel());
  TORCH_CHECK(t.is_contiguous(), "langevin_step_: ", name, " must be contiguous");
}

template <typename T>
Step<T> describe(std::string_view scheme, double kick, double drift_h, double damping,
                 const std::optional<at::Tensor>& noise, at::OptionalIntArrayRef philox, double noise_std,
                 std::optional<c10::ArrayRef<double>> bounds) {
  Step<T> s;
  TORCH_CHECK(scheme == "baoa" || scheme == "paper", "langevin_step_: scheme must be 'baoa' or 'paper', got '",
              std::string(scheme), "'");
  s.paper = scheme == "paper";
  s.kick = T(kick);
  s.drift = T(drift_h);
  s.damping = T(damping);
  TORCH_CHECK(!(noise.has_value() && philox.has_value()), "langevin_step_: give noise or philox, not both");
  if (philox.has_value()) {
    const auto p = *philox;
    TORCH_CHECK(p.size() == 4, "langevin_step_: philox must be [key0, key1, counter, first], got ", p.size(),
                " values");
    TORCH_CHECK(p[0] >= 0 && p[0] <= 0xFFFFFFFFLL && p[1] >= 0 && p[1] <= 0xFFFFFFFFLL,
                "langevin_step_: philox key words must be 32-bit, got ", p[0], ", ", p[1]);
    TORCH_CHECK(p[2] >= 0 && p[3] >= 0, "langevin_step_: philox counter and first must be >= 0");
    TORCH_CHECK(std::isfinite(noise_std) && noise_std >= 0, "langevin_step_: noise_std must be finite and >= 0");
    s.thermostat = Thermostat::philox;
    s.k0 = uint32_t(p[0]);
    s.k1 = uint32_t(p[1]);
    s.counter = uint64_t(p[2]);
    s.first = uint64_t(p[3]);
    s.std = T(noise_std);
  } else if (noise.has_value()) {
    s.thermostat = Thermostat::buffer;
  } else if (damping != 1.0) {
    s.thermostat = Thermostat::damp;
  }
  if (bounds.has_value()) {
    const auto b = *bounds;
    TORCH_CHECK(b.size() == 2 && std::isfinite(b[0]) && std::isfinite(b[1]) && b[0] < b[1],
                "langevin_step_: bounds must be [low, high], finite with low < high");
    s.walls = true;
    s.low = T(b[0]);
    s.high = T(b[1]);
    s.lo_in = std::nextafter(s.low, s.high);  // the representable values just inside the box
    s.hi_in = std::nextafter(s.high, s.low);
    s.inv2w = T(0.5 / (b[1] - b[0]));
    s.m2w = T(-2.0 * (b[1] - b[0]));
  }
  return s;
}

template <typename T>
void run_step(at::Tensor& x, at::Tensor& v, const at::Tensor& grad, const std::optional<at::Tensor>& noise,
              const Step<T>& s) {
  T* xp = x.mutable_data_ptr<T>();
  T* vp = v.mutable_data_ptr<T>();
  const T* gp = grad.const_data_ptr<T>();
  const T* np = noise.has_value() ? noise->const_data_ptr<T>() : nullptr;
  const int64_t n = x.numel(), chunks = (n + CHUNK - 1) / CHUNK;
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    step_range(xp, vp, gp, np, c0 * CHUNK, std::min(n, c1 * CHUNK), s);
  });
}

void langevin_step_(at::Tensor& x, at::Tensor& v, const at::Tensor& grad, std::string_view scheme, double kick,
                    double drift_h, double damping, const std::optional<at::Tensor>& noise,
                    at::OptionalIntArrayRef philox, double noise_std, std::optional<c10::ArrayRef<double>> bounds) {
  const bool is_double = x.scalar_type() == at::kDouble;
  TORCH_CHECK(is_double || x.scalar_type() == at::kFloat, "langevin_step_: x must be float32 or float64, got ",
              x.scalar_type());
  check_like(x, x, "x");
  check_like(v, x, "v");
  check_like(grad, x, "grad");
  if (noise.has_value()) check_like(*noise, x, "noise");
  TORCH_CHECK(x.numel() == 0 || x.data_ptr() != v.data_ptr(), "langevin_step_: x and v must not share memory");
  if (is_double)
    run_step(x, v, grad, noise, describe<double>(scheme, kick, drift_h, damping, noise, philox, noise_std, bounds));
  else
    run_step(x, v, grad, noise, describe<float>(scheme, kick, drift_h, damping, noise, philox, noise_std, bounds));
}

template <typename T>
void fill_normal(at::Tensor& out, uint64_t first, uint64_t counter, uint32_t k0, uint32_t k1, T std_) {
  T* p = out.mutable_data_ptr<T>();
  const int64_t n = out.numel(), chunks = (n + CHUNK - 1) / CHUNK;
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    float z[BLOCK];
    for (int64_t start = c0 * CHUNK, end = std::min(n, c1 * CHUNK); start < end; start += BLOCK) {
      const int64_t m = std::min(BLOCK, end - start);
      tdlm::philox::normal_range(z, m, first + uint64_t(start), counter, k0, k1);
      for (int64_t i = 0; i < m; i++) p[start + i] = T(z[i]) * std_;
    }
  });
}

at::Tensor& philox_normal_(at::Tensor& out, int64_t first, int64_t counter, int64_t key0, int64_t key1,
                           double std_) {
  TORCH_CHECK(out.device().is_cpu() && out.is_contiguous(), "philox_normal_: out must be a contiguous CPU tensor");
  TORCH_CHECK(first >= 0 && counter >= 0, "philox_normal_: first and counter must be >= 0");
  TORCH_CHECK(key0 >= 0 && key0 <= 0xFFFFFFFFLL && key1 >= 0 && key1 <= 0xFFFFFFFFLL,
              "philox_normal_: key words must be 32-bit");
  TORCH_CHECK(out.scalar_type() == at::kFloat || out.scalar_type() == at::kDouble,
              "philox_normal_: out must be float32 or float64, got ", out.scalar_type());
  if (out.scalar_type() == at::kDouble)
    fill_normal<double>(out, uint64_t(first), uint64_t(counter), uint32_t(key0), uint32_t(key1), std_);
  else
    fill_normal<float>(out, uint64_t(first), uint64_t(counter), uint32_t(key0), uint32_t(key1), float(std_));
  return out;
}

std::vector<int64_t> philox_words(int64_t block, int64_t counter, int64_t key0, int64_t key1) {
  using tdlm::philox::LANES;
  const uint64_t j = uint64_t(block), k = uint64_t(counter);
  uint32_t c0[LANES] = {uint32_t(j)}, c1[LANES] = {uint32_t(j >> 32)}, c2[LANES] = {uint32_t(k)},
           c3[LANES] = {uint32_t(k >> 32)};
  tdlm::philox::rounds(c0, c1, c2, c3, uint32_t(key0), uint32_t(key1));
  return {int64_t(c0[0]), int64_t(c1[0]), int64_t(c2[0]), int64_t(c3[0])};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(tdlm, m) {
  m.def("langevin_step_(Tensor(a!) x, Tensor(b!) v, Tensor grad, *, str scheme, float kick, float drift, "
        "float damping, Tensor? noise=None, int[]? philox=None, float noise_std=0., float[]? bounds=None) -> ()");
  m.def("philox_normal_(Tensor(a!) out, int first, int counter, int key0, int key1, float std=1.) -> Tensor(a!)");
  m.def("philox_words(int block, int counter, int key0, int key1) -> int[]", &philox_words);
}

TORCH_LIBRARY_IMPL(tdlm, CPU, m) {
  m.impl("langevin_step_", &langevin_step_);
  m.impl("philox_normal_", &philox_normal_);
}
