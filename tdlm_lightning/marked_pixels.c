/* Sums of gathered rows, in a fixed order: the first layer's products over marked pixels.
 *
 * For each output row o, listed in a group of GROUP rows that share a padded list length:
 *     out[o, t] = fma(scale, sum_p src[idx[o][p], t], offset[t])        for t < W,
 * the sum taken over p in increasing order from +0, one rounding per addition. The lists are
 * padded with the index of a zero row of src, and adding +0 leaves every sum as it was (a sum
 * started at +0 is never -0), so the padding changes no bit. Rows are independent, so neither
 * the grouping nor the vector width changes a number: a result is the same on every CPU.
 * Eight rows are summed at once, each over a tile of one vector, so that eight additions are in
 * flight (one row alone waits on each addition's latency); the last tile of a row is a half
 * vector when that covers it.
 *
 * Memory: each src row that a list names must be followed by at least one vector's worth of
 * readable elements past column W (the last tile is loaded whole and only W columns are kept);
 * the caller allocates src with that room. out is written at out + o * orow + t * ocol.
 * Built with -ffp-contract=off: the only fused multiply-add is the explicit one, as torch's
 * add(offset, sums, alpha=scale) rounds on CPU (checked at load time).
 */
#include <math.h>
#include <string.h>

#include "threads.h"

#define GROUP 8
#define VECTOR_BYTES 64

/* One tile of LANES columns from t0 for the GROUP rows of a group, with vector type V. */
#define SUM_TILE(T, V, U, LANES, FMA)                                                             \
    {                                                                                            \
        V acc[GROUP];                                                                            \
        for (int r = 0; r < GROUP; r++)                                                          \
            acc[r] = (V){0};                                                                     \
        for (long p = 0; p < length; p++) {                                                      \
            _Pragma("GCC unroll 8") for (int r = 0; r < GROUP; r++) acc[r] +=                    \
                *(const U *)(src + (long)list[GROUP * p + r] * srow + t0);                       \
        }                                                                                        \
        const long width = W - t0 < (LANES) ? W - t0 : (LANES);                                  \
        for (int r = 0; r < GROUP; r++) {                                                        \
            const long o = rows[GROUP * g + r];                                                  \
            if (o < 0)                                                                           \
                continue; /* an empty slot of the last group */                                  \
            T sum[LANES];                                                                        \
            memcpy(sum, &acc[r], sizeof sum);                                                    \
            for (long t = 0; t < width; t++)                                                     \
                out[o * orow + (t0 + t) * ocol] = FMA(scale, sum[t], offset[t0 + t]);            \
        }                                                                                        \
    }

#define DEFINE_SUMS(T, FMA)                                                                       \
    typedef T full_##T __attribute__((vector_size(VECTOR_BYTES)));                               \
    typedef T full_unaligned_##T __attribute__((vector_size(VECTOR_BYTES), aligned(sizeof(T)), may_alias)); \
    typedef T half_##T __attribute__((vector_size(VECTOR_BYTES / 2)));                           \
    typedef T half_unaligned_##T __attribute__((vector_size(VECTOR_BYTES / 2), aligned(sizeof(T)), may_alias)); \
    enum { LANES_##T = VECTOR_BYTES / sizeof(T) };                                                \
    static void sums_##T(const long *start, const int *idx, const int *rows, long n_groups,      \
                         const T *src, long srow, long W, const T *offset, T scale, T *out,        \
                         long orow, long ocol) {                                                  \
        for (long g = 0; g < n_groups; g++) {                                                     \
            const int *list = idx + start[g] * GROUP;                                             \
            const long length = start[g + 1] - start[g];                                          \
            for (long t0 = 0; t0 < W; t0 += LANES_##T) {                                          \
                if (W - t0 > LANES_##T / 2)                                                       \
                    SUM_TILE(T, full_##T, full_unaligned_##T, LANES_##T, FMA)                     \
                else                                                                              \
                    SUM_TILE(T, half_##T, half_unaligned_##T, LANES_##T / 2, FMA)                 \
            }                                                                                     \
        }                                                                                         \
    }

DEFINE_SUMS(float, fmaf)
DEFINE_SUMS(double, fma)

int tdlm_marked_group(void) { return GROUP; }

long tdlm_marked_lanes(int is_double) { return is_double ? LANES_double : LANES_float; }

/* Threads take runs of CHUNK_GROUPS groups from a shared counter until none is left, so a
 * thread that is descheduled (the other core busy with the noise worker) leaves its share to
 * the others; rows are independent, so the result does not depend on who takes which. */
#define CHUNK_GROUPS 16

typedef struct {
    int is_double;
    const long *start;
    const int *idx, *rows;
    long n_groups;
    const void *src;
    long srow, W;
    const void *offset;
    double scale;
    void *out;
    long orow, ocol;
    long *next; /* the next run to take, shared by the threads */
} sums_job;

static void *run_sums(void *arg) {
    const sums_job *j = (const sums_job *)arg;
    for (long c; (c = __atomic_fetch_add(j->next, 1, __ATOMIC_RELAXED)) * CHUNK_GROUPS < j->n_groups;) {
        const long g0 = c * CHUNK_GROUPS, n = j->n_groups - g0 < CHUNK_GROUPS ? j->n_groups - g0 : CHUNK_GROUPS;
        if (j->is_double)
            sums_double(j->start + g0, j->idx, j->rows + GROUP * g0, n, j->src, j->srow, j->W, j->offset,
                        j->scale, j->out, j->orow, j->ocol);
        else
            sums_float(j->start + g0, j->idx, j->rows + GROUP * g0, n, j->src, j->srow, j->W, j->offset,
                       (float)j->scale, j->out, j->orow, j->ocol);
    }
    return 0;
}

/* The entry point, on up to n_threads threads (threads.h). */
void tdlm_marked_sums(int is_double, const long *start, const int *idx, const int *rows, long n_groups,
                      const void *src, long srow, long W, const void *offset, double scale, void *out,
                      long orow, long ocol, int n_threads) {
    long next = 0;
    sums_job job = {is_double, start, idx, rows, n_groups, src, srow, W, offset, scale, out, orow, ocol, &next};
    run_on_threads(run_sums, &job, 0, n_threads);
}
