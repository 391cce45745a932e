/* The energies and forces of layers 2..L of every replica, replica by replica, in one pass per layer,
 * and the elementwise part of layer 1 from its fields (see upper_layers.py for why and
 * hamiltonian.analytic_forces for the formulas).
 *
 * Per replica and layer (input x [M, n_in], target y [M, n_out], weights J [n_out, n_in]):
 *   pass 1: h = x J^T row by row, th = tanh(h), r = y - th, E = ||r||;
 *   pass 2: g = r / E (the layer's own dE/dy), d = (th^2 - 1) g, dE/dJ = d^T x, dE/dx += d J.
 * A layer's block is 80 kB at M = 2000, N = 10, so the second pass and the next layer read it
 * from cache; the eager path instead makes about fifteen passes over all layers through memory
 * and keeps every layer's tanh. Layers go upwards, so a layer adds its down-terms to an input
 * layer whose own term is already there (g + d J, as the eager path adds them).
 *
 * Roundings (fixed by the source, the same on every build: -ffp-contract=off, no reassociation):
 * each product sum is a chain of fma in index order (over the input unit for h, over the output
 * unit for d J, over mu for dE/dJ); sum r^2 is taken in double in V lanes (element i of a
 * replica's compact layer in lane i mod V), the lanes added pairwise; tanh is tanh_poly.h's.
 * Layer 1 gets the same operations on its fields, which the first layer's products leave for all
 * replicas at once ([M, R, N]).
 * Replicas are independent: threads take them one by one, and the result does not depend on
 * how many threads run or which takes which.
 */
#include <math.h>

#include "tanh_poly.h"
#include "threads.h"

/* The squares of the V values at d, in double, added to the lanes of acc (value j to lane j). */
static inline void add_squares_float(const float *d, vdouble acc[2]) {
    for (int w = 0; w < 2; w++) {
#if defined(__AVX512F__)
        const vdouble wide = (vdouble)_mm512_cvtps_pd(_mm256_loadu_ps(d + 8 * w));
#else
        vfloat_half half;
        memcpy(&half, d + 8 * w, sizeof half);
        const vdouble wide = __builtin_convertvector(half, vdouble);
#endif
        acc[w] += wide * wide;
    }
}

static inline void add_squares_double(const double *d, vdouble acc[2]) {
    vdouble v;
    memcpy(&v, d, sizeof v);
    acc[0] += v * v;
}

#define ROWS 8
/* With AVX-512, float widths 1..16 (one vector) get code of their own, with the width a constant:
 * 1.36x faster at N = 10. Double, the reference precision, takes the general code, and so does
 * every build without AVX-512, which `upper_layers.py` leaves unused for speed (2x slower than
 * with it, and no faster than the torch kernels) but tests: the general code and the
 * specialised code do the same operations, so they give the same bits. The specialised code is
 * most of the compile time (11 s with AVX-512; 52 s for AVX2, where it would be 1.6 s without). */
#define FLOAT_WIDTHS(CASE) \
    CASE(1) CASE(2) CASE(3) CASE(4) CASE(5) CASE(6) CASE(7) CASE(8) CASE(9) CASE(10) CASE(11) CASE(12) \
    CASE(13) CASE(14) CASE(15) CASE(16)
#define NO_WIDTHS(CASE)

/* Whether this build has the AVX-512 registers the kernel is written for (else it is correct but slow). */
int tdlm_upper_vectorised(void) {
#if defined(__AVX512F__)
    return 1;
#else
    return 0;
#endif
}

typedef struct {
    const void *S, *J_mid, *J_out, *labels;
    void *grad_S, *grad_J_mid, *grad_J_out, *norms;
    long n_hidden, R, M, N, NL;
    int need_forces;
    void *fields;    /* layer 1's fields, [M, R, N] with rows field_row apart (tdlm_first_layer only) */
    long field_row;
} upper_problem;

#define TANH_ROWS 64 /* rows of layer 1's fields a thread takes at a time for their tanh */

#define T float
#define VT vfloat
#define V 16
#define VFMA vfma_float
#define NAME(x) x##_float
#define TANH tanh_poly_float
#define VTANH vtanh_poly_float
#define FMA fmaf
#if defined(__AVX512F__)
#define WIDTH_CASES FLOAT_WIDTHS
#else
#define WIDTH_CASES NO_WIDTHS
#endif
#include "upper_layers_body.h"

#define T double
#define VT vdouble
#define V 8
#define VFMA vfma_double
#define NAME(x) x##_double
#define TANH tanh_poly_double
#define VTANH vtanh_poly_double
#define FMA fma
#define WIDTH_CASES NO_WIDTHS
#include "upper_layers_body.h"

/* Bytes of scratch one thread needs (see `replica`), a multiple of 64. */
long tdlm_upper_scratch(int is_double, long M, long N, long NL) {
    const long size = is_double ? sizeof(double) : sizeof(float), lanes = 64 / size;
    const long wide = N > NL ? N : NL, vectors = (wide + lanes - 1) / lanes * (2 * N + wide);
    return (vectors * 64 + (M * wide + lanes + M * N + lanes + M * NL) * size + 63) / 64 * 64;
}

enum { UPPER_LAYERS, FIRST_LAYER, FIRST_LAYER_TANH }; /* what a job's items are */

typedef struct {
    const upper_problem *q;
    int is_double, kind;
    long items; /* replicas, or for FIRST_LAYER_TANH runs of TANH_ROWS rows */
    long *next; /* the next item to take, shared by the threads */
    char *scratch;
} upper_job;

/* Items taken one at a time from the shared counter until none is left: a thread that is
 * descheduled (the other core busy with the noise worker) leaves its share to the others. */
static void *run_job(void *arg) {
    const upper_job *j = (const upper_job *)arg;
    for (long a; (a = __atomic_fetch_add(j->next, 1, __ATOMIC_RELAXED)) < j->items;) {
        switch (j->kind * 2 + j->is_double) {
        case 2 * UPPER_LAYERS: replica_float(j->q, a, j->scratch); break;
        case 2 * UPPER_LAYERS + 1: replica_double(j->q, a, j->scratch); break;
        case 2 * FIRST_LAYER: first_layer_float(j->q, a); break;
        case 2 * FIRST_LAYER + 1: first_layer_double(j->q, a); break;
        case 2 * FIRST_LAYER_TANH: first_layer_tanh_float(j->q, a); break;
        default: first_layer_tanh_double(j->q, a);
        }
    }
    return 0;
}

/* A job's items on up to n_threads threads (threads.h), with scratch parts `stride` bytes apart. */
static void run_items(int is_double, int kind, long items, const upper_problem *q, char *scratch, long stride,
                      int n_threads) {
    if (n_threads < 1) n_threads = 1;
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;
    if (n_threads > items) n_threads = (int)items;
    long next = 0;
    upper_job jobs[MAX_THREADS];
    for (int t = 0; t < n_threads; t++)
        jobs[t] = (upper_job){q, is_double, kind, items, &next, scratch ? scratch + t * stride : 0};
    run_on_threads(run_job, jobs, sizeof jobs[0], n_threads);
}

/* Layer 1 of every replica (`first_layer_tanh`, then `first_layer`): norms row 0 written, and with
 * need_forces dE/dS_1's own term in grad_S[0] and d_1 over the fields. */
void tdlm_first_layer(int is_double, const upper_problem *q, int n_threads) {
    run_items(is_double, FIRST_LAYER_TANH, (q->M + TANH_ROWS - 1) / TANH_ROWS, q, 0, 0, n_threads);
    run_items(is_double, FIRST_LAYER, q->R, q, 0, 0, n_threads);
}

/* Layers 2..L. norms is [n_hidden + 1, R], rows 1.. written; grad_S[0] holds layer 1's own term on
 * entry (when need_forces); scratch holds n_threads * tdlm_upper_scratch(...) bytes, 64-byte
 * aligned, one part per thread. */
void tdlm_upper_layers(int is_double, const upper_problem *q, void *scratch, int n_threads) {
    run_items(is_double, UPPER_LAYERS, q->R, q, scratch, tdlm_upper_scratch(is_double, q->M, q->N, q->NL), n_threads);
}

/* out = tanh(x) over n values as the layers compute it (vectors of 64 bytes, then lane by lane), for
 * the tests of its accuracy. */
void tdlm_tanh_poly(int is_double, const void *x, void *out, long n) {
    if (is_double)
        tanh_all_double(x, out, n);
    else
        tanh_all_float(x, out, n);
}
