/* Scaled values of the counter-based Gaussian stream of philox_normal.h into a flat array:
 * out[i] = (T) z(first + i) * (T) std, for the Langevin noise buffers (optim/philox.py). */
#include "philox_normal.h"

#define CHUNK 4096 /* values made at a time, in L1, before they are scaled into out */

#define DEFINE_FILL(T)                                                                         \
    static void fill_##T(T *out, long n, uint64_t first, uint64_t counter, uint32_t k0, uint32_t k1, T std) { \
        float z[CHUNK];                                                                        \
        for (long start = 0; start < n; start += CHUNK) {                                      \
            long m = n - start < CHUNK ? n - start : CHUNK;                                    \
            philox_normal_range(z, m, first + (uint64_t)start, counter, k0, k1);               \
            for (long i = 0; i < m; i++) out[start + i] = (T)z[i] * std;                       \
        }                                                                                      \
    }

DEFINE_FILL(float)
DEFINE_FILL(double)

void tdlm_philox_normal(int is_double, void *out, long n, uint64_t first, uint64_t counter, uint32_t k0,
                        uint32_t k1, double std) {
    if (is_double)
        fill_double(out, n, first, counter, k0, k1, std);
    else
        fill_float(out, n, first, counter, k0, k1, (float)std);
}
