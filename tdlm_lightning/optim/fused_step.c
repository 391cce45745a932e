/* One Langevin step (kick, drift, walls, thermostat) over a flat array in a single pass.
 *
 * The eager optimizer runs each operation as its own torch kernel over the whole state (about
 * ten passes through memory per step). Here every element goes through the same operations in
 * the same order, block by block in L1 cache, so memory is read and written once. Every
 * operation rounds as torch's CPU kernel does (torch's add with alpha is one fused multiply-
 * add: fma(other, alpha, self)); the caller checks at load time that the results are
 * bit-identical to the eager path on this machine and uses this kernel only then.
 * Built with -ffp-contract=off, so the compiler adds no contraction of its own.
 */
#include <math.h>
#include <stdint.h>

#include "../threads.h"
#include "philox_normal.h"

#define BLOCK 512

enum { SCHEME_BAOA = 0, SCHEME_PAPER = 1 };
/* THERMOSTAT_PHILOX: the noise is made here, block by block, from the counter-based stream of
 * philox_normal.h (values noise_first + i of step noise_counter, times noise_std), the same
 * values that stream's fill writes into a buffer for THERMOSTAT_NOISE. */
enum { THERMOSTAT_NONE = 0, THERMOSTAT_DAMP = 1, THERMOSTAT_NOISE = 2, THERMOSTAT_PHILOX = 3 };

typedef struct {
    int scheme, thermostat, walls;
    double kick;     /* -dt/m */
    double drift;    /* dt/2 (baoa) or dt (paper) */
    double damping;
    double low, high, lo_in, hi_in; /* the box and the representable values just inside it */
    double noise_std;                              /* THERMOSTAT_PHILOX only, as the four below */
    uint64_t noise_first, noise_counter;
    uint32_t noise_key0, noise_key1;
} step_params;

/* `reflect_` (walls.py) for one element that is not strictly inside the box, operation by
 * operation: fold with period 2w, flip v on an odd number of bounces, move onto the interior. */
#define DEFINE_FOLD(T, FMA, ROUND, COPYSIGN)                                                   \
    static inline void fold_##T(T *px, T *pv, T low, T high, T inv2w, T m2w, T lo_in, T hi_in) { \
        T x = *px, v = *pv;                                                                    \
        T wall = x < low ? low : (x > high ? high : x); /* a NaN stays NaN, as in torch.clamp */ \
        T u = (x - wall) * inv2w;                                                              \
        T q = u - ROUND(u);                                                                    \
        u = COPYSIGN(q, u);                                                                    \
        x = FMA(u, m2w, wall);                                                                 \
        T odd = (q * u > (T)0) ? (T)1 : (T)0;                                                  \
        *pv = v + ((T)-2 * v) * odd;                                                           \
        *px = x < lo_in ? lo_in : (x > hi_in ? hi_in : x);                                     \
    }

/* Positions drift by h*v, then everything not strictly inside (low, high) is folded back. */
#define DEFINE_DRIFT(T, FMA)                                                                   \
    static inline void drift_##T(T *x, T *v, long n, T h, const step_params *p, T low, T high, \
                                 T inv2w, T m2w, T lo_in, T hi_in) {                           \
        if (!p->walls) {                                                                       \
            for (long i = 0; i < n; i++) x[i] = FMA(v[i], h, x[i]);                            \
            return;                                                                            \
        }                                                                                      \
        int outside = 0;                                                                       \
        for (long i = 0; i < n; i++) {                                                         \
            T y = FMA(v[i], h, x[i]);                                                          \
            x[i] = y;                                                                          \
            outside |= !((y > low) & (y < high));                                              \
        }                                                                                      \
        if (!outside) return;                                                                  \
        for (long i = 0; i < n; i++)                                                           \
            if (!(x[i] > low && x[i] < high)) fold_##T(x + i, v + i, low, high, inv2w, m2w, lo_in, hi_in); \
    }

#define DEFINE_STEP(T, FMA)                                                                    \
    static void thermostat_##T(T *v, const T *noise, long n, T damping, const step_params *p, uint64_t first) { \
        if (p->thermostat == THERMOSTAT_NOISE) {                                               \
            for (long i = 0; i < n; i++) v[i] = FMA(v[i], damping, noise[i]);                  \
        } else if (p->thermostat == THERMOSTAT_PHILOX) {                                       \
            float z[BLOCK];                                                                    \
            const T std = (T)p->noise_std;                                                     \
            philox_normal_range(z, n, first, p->noise_counter, p->noise_key0, p->noise_key1);  \
            for (long i = 0; i < n; i++) v[i] = FMA(v[i], damping, (T)z[i] * std);             \
        } else if (p->thermostat == THERMOSTAT_DAMP) {                                         \
            for (long i = 0; i < n; i++) v[i] = v[i] * damping;                                \
        }                                                                                      \
    }                                                                                          \
    static void step_range_##T(T *x, T *v, const T *g, const T *noise, long n, const step_params *p, \
                               uint64_t first) {                                               \
        const T kick = (T)p->kick, h = (T)p->drift, damping = (T)p->damping;                   \
        const T low = (T)p->low, high = (T)p->high, lo_in = (T)p->lo_in, hi_in = (T)p->hi_in;  \
        const T inv2w = (T)(0.5 / (p->high - p->low)), m2w = (T)(-2.0 * (p->high - p->low));   \
        for (long start = 0; start < n; start += BLOCK) {                                      \
            long m = n - start < BLOCK ? n - start : BLOCK;                                    \
            T *xb = x + start, *vb = v + start;                                                \
            const T *gb = g + start, *nb = noise ? noise + start : 0;                          \
            if (p->scheme == SCHEME_BAOA) {                                                    \
                for (long i = 0; i < m; i++) vb[i] = FMA(gb[i], kick, vb[i]);                  \
                drift_##T(xb, vb, m, h, p, low, high, inv2w, m2w, lo_in, hi_in);               \
                thermostat_##T(vb, nb, m, damping, p, first + (uint64_t)start);                \
                drift_##T(xb, vb, m, h, p, low, high, inv2w, m2w, lo_in, hi_in);               \
            } else {                                                                           \
                thermostat_##T(vb, nb, m, damping, p, first + (uint64_t)start);                \
                for (long i = 0; i < m; i++) vb[i] = FMA(gb[i], kick, vb[i]);                  \
                drift_##T(xb, vb, m, h, p, low, high, inv2w, m2w, lo_in, hi_in);               \
            }                                                                                  \
        }                                                                                      \
    }

DEFINE_FOLD(float, fmaf, nearbyintf, copysignf)
DEFINE_FOLD(double, fma, nearbyint, copysign)
DEFINE_DRIFT(float, fmaf)
DEFINE_DRIFT(double, fma)
DEFINE_STEP(float, fmaf)
DEFINE_STEP(double, fma)

/* Threads take chunks of CHUNK elements from a shared counter until none is left, so a thread
 * that is descheduled (the other core busy with the noise worker) leaves its share to the
 * others; the update is elementwise, so the result does not depend on who takes which. */
#define CHUNK (128 * BLOCK)

typedef struct {
    char *x, *v;
    const char *g, *noise;
    long n;
    const step_params *p;
    int is_double;
    long *next; /* the next chunk to take, shared by the threads */
} step_job;

static void *run_job(void *arg) {
    const step_job *j = (const step_job *)arg;
    const size_t size = j->is_double ? sizeof(double) : sizeof(float);
    for (long c; (c = __atomic_fetch_add(j->next, 1, __ATOMIC_RELAXED)) * CHUNK < j->n;) {
        const long begin = c * CHUNK, len = j->n - begin < CHUNK ? j->n - begin : CHUNK;
        const long at = begin * (long)size;
        void *x = j->x + at, *v = j->v + at;
        const void *g = j->g + at, *noise = j->noise ? j->noise + at : 0;
        const uint64_t first = j->p->noise_first + (uint64_t)begin; /* THERMOSTAT_PHILOX */
        if (j->is_double)
            step_range_double(x, v, g, noise, len, j->p, first);
        else
            step_range_float(x, v, g, noise, len, j->p, first);
    }
    return 0;
}

/* The entry point: x, v updated in place from g (dE/dx) and noise (already scaled; may be NULL
 * unless thermostat == THERMOSTAT_NOISE), on up to n_threads threads (threads.h). */
void tdlm_langevin_step(int is_double, void *x, void *v, const void *g, const void *noise, long n,
                        const step_params *p, int n_threads) {
    long next = 0;
    step_job job = {x, v, g, noise, n, p, is_double, &next};
    run_on_threads(run_job, &job, 0, n_threads);
}
