/* The elementwise tail of one layer's force, in one pass (see hamiltonian.analytic_forces).
 *
 * For each block o (a replica, or a (layer, replica) pair) with 1/E_o in inv[o]:
 *     g = r * inv[o]                  (written over r: dE/dS of the layer's own term)
 *     d = (th^2 - 1) * g              (written over th, for the products that follow)
 * The eager path is four torch kernels, two full passes each; this is one pass with the same
 * roundings: torch's addcmul(-1, th, th) is one fused multiply-add on CPU, fma(th, th, -1), and
 * each product rounds once. The caller checks at load time that the results are bit-identical.
 * r is contiguous [O, M, N]; th has the same logical shape with strides (so, sm, 1), so the
 * first layer's tanh, laid out [M, R, N], is read in place. Built with -ffp-contract=off.
 */
#include <math.h>

#define DEFINE_TAIL(T, FMA)                                                                    \
    static void tail_##T(T *r, T *th, const T *inv, long O, long M, long N, long so, long sm) { \
        for (long o = 0; o < O; o++) {                                                         \
            const T c = inv[o];                                                                \
            if (sm == N) { /* rows back to back: one flat loop, which vectorises */              \
                T *rr = r + o * M * N, *tt = th + o * so;                                      \
                for (long i = 0; i < M * N; i++) {                                             \
                    const T g = rr[i] * c;                                                     \
                    rr[i] = g;                                                                 \
                    tt[i] = FMA(tt[i], tt[i], (T)-1) * g;                                      \
                }                                                                              \
                continue;                                                                      \
            }                                                                                  \
            for (long m = 0; m < M; m++) {                                                     \
                T *rr = r + (o * M + m) * N, *tt = th + o * so + m * sm;                       \
                for (long i = 0; i < N; i++) {                                                 \
                    const T g = rr[i] * c;                                                     \
                    rr[i] = g;                                                                 \
                    tt[i] = FMA(tt[i], tt[i], (T)-1) * g;                                      \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
    }

DEFINE_TAIL(float, fmaf)
DEFINE_TAIL(double, fma)

void tdlm_force_tail(int is_double, void *r, void *th, const void *inv, long O, long M, long N, long so,
                     long sm) {
    if (is_double)
        tail_double(r, th, inv, O, M, N, so, sm);
    else
        tail_float(r, th, inv, O, M, N, so, sm);
}
