/* The per-replica work of upper_layers.c for one element type, included once per type with
 *   T       the element type,          VT     its 64-byte vector (V lanes),
 *   NAME(x) x suffixed with the type,  TANH   tanh_poly_float or tanh_poly_double,
 *   FMA     fmaf or fma,               VFMA   the lane-wise FMA of VTs (vectors.h),
 *   VTANH   TANH of a VT,                WIDTH_CASES(CASE) the widths with code of their own,
 * and undefined at its end.
 * Rows go in groups of ROWS, so that ROWS independent fma chains hide the fma latency.
 */

static inline VT NAME(load)(const T *p) {
    VT v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void NAME(store)(T *p, VT v) { memcpy(p, &v, sizeof v); }

static inline VT NAME(splat)(T x) { return x - (VT){0}; /* x - 0 is x for every x, -0 included */ }

/* out rows mu..mu+rows-1 (compact, n_out each) = x rows J^T, chunks in descending order so that a
 * row's last, padded chunk is overwritten by the next row's first chunk (out has V of slack). */
static inline __attribute__((always_inline)) void NAME(field_rows)(const T *x, const VT *Jt, T *out, long mu,
                                                                    int rows, long n_in, long n_out, long nc) {
    for (long c = nc - 1; c >= 0; c--) {
        VT h[ROWS];
        for (int s = 0; s < ROWS; s++) h[s] = (VT){0};
#pragma GCC unroll 16
        for (long k = 0; k < n_in; k++) {
            const VT jt = Jt[k * nc + c];
            for (int s = 0; s < rows; s++) h[s] = VFMA(jt, NAME(splat)(x[(mu + s) * n_in + k]), h[s]);
        }
        for (int s = 0; s < rows; s++) NAME(store)(out + (mu + s) * n_out + c * V, h[s]);
    }
}

static inline __attribute__((always_inline)) void NAME(field_all_rows)(const T *x, const VT *Jt, T *out, long M,
                                                                        long n_in, long n_out, long nc) {
    long mu = 0;
    for (; mu + ROWS <= M; mu += ROWS) NAME(field_rows)(x, Jt, out, mu, ROWS, n_in, n_out, nc);
    if (mu < M) NAME(field_rows)(x, Jt, out, mu, (int)(M - mu), n_in, n_out, nc);
}

/* The lanes of a sum of squares in V lanes (element i in lane i mod V) added pairwise: lanes j
 * and j + w. */
static inline double NAME(lanes_sum)(vdouble acc[2]) {
    if (V == 16) acc[0] += acc[1];
    for (int w = 4; w > 0; w /= 2)
        for (int j = 0; j < w; j++) acc[0][j] += acc[0][j + w];
    return acc[0][0];
}

/* One layer, pass 1: th = tanh(x J^T) (compact [M, n_out]), r = y - th, and the sum of r^2 (in
 * double, element i in lane i mod V, `lanes_sum`) returned. */
static double NAME(fields)(const T *x, const T *y, const T *J, T *th, T *r, long M, long n_in, long n_out,
                           VT *Jt /* [n_in, nc] */) {
    const long nc = (n_out + V - 1) / V;
    for (long k = 0; k < n_in; k++)
        for (long c = 0; c < nc; c++)
            for (int j = 0; j < V; j++) Jt[k * nc + c][j] = c * V + j < n_out ? J[(c * V + j) * n_in + k] : (T)0;
    switch (nc == 1 ? n_in : 0) { /* a constant width: the loops over it unrolled, the weights in registers */
#define FIELD_CASE(K)                                                                             \
    case K: {                                                                                     \
        VT Jl[K];                                                                                 \
        for (int k = 0; k < K; k++) Jl[k] = Jt[k];                                                \
        NAME(field_all_rows)(x, Jl, th, M, K, n_out, 1);                                          \
        break;                                                                                    \
    }
        WIDTH_CASES(FIELD_CASE)
#undef FIELD_CASE
    default:
        NAME(field_all_rows)(x, Jt, th, M, n_in, n_out, nc);
    }
    const long n = M * n_out;
    vdouble acc[2] = {{0}, {0}};
    long i = 0;
    for (; i + V <= n; i += V) {
        const VT t = VTANH(NAME(load)(th + i));
        const VT d = NAME(load)(y + i) - t;
        NAME(store)(th + i, t);
        NAME(store)(r + i, d);
        NAME(add_squares)(r + i, acc);
    }
    for (int j = 0; i < n; i++, j++) {
        const T t = TANH(th[i]);
        const T d = y[i] - t;
        th[i] = t;
        r[i] = d;
        acc[j / 8][j % 8] += (double)d * (double)d;
    }
    return NAME(lanes_sum)(acc);
}

/* For rows mu..mu+rows-1 of d (compact, n_out each; chunks read past a row's end, into the next
 * rows or the slack, land in G's padding lanes): G[k] += d_mu x_mu,k in row order, and the rows
 * d J into p (compact, n_in each, written as `field_rows` writes). */
static inline __attribute__((always_inline)) void NAME(derive_rows)(const T *x, const T *d, const VT *Jp, VT *G,
                                                                     T *p, long mu, int rows, long n_in,
                                                                     long n_out, long nc, long nci) {
#pragma GCC unroll 16
    for (long k = 0; k < n_in; k++) {
        VT xb[ROWS];
        for (int s = 0; s < rows; s++) xb[s] = NAME(splat)(x[(mu + s) * n_in + k]);
        for (long c = 0; c < nc; c++) {
            VT g = G[k * nc + c];
            for (int s = 0; s < rows; s++) g = VFMA(NAME(load)(d + (mu + s) * n_out + c * V), xb[s], g);
            G[k * nc + c] = g;
        }
    }
    for (long c = nci - 1; c >= 0; c--) {
        VT q[ROWS];
        for (int s = 0; s < ROWS; s++) q[s] = (VT){0};
#pragma GCC unroll 16
        for (long i = 0; i < n_out; i++) {
            const VT jp = Jp[i * nci + c];
            for (int s = 0; s < rows; s++) q[s] = VFMA(NAME(splat)(d[(mu + s) * n_out + i]), jp, q[s]);
        }
        for (int s = 0; s < rows; s++) NAME(store)(p + (mu + s) * n_in + c * V, q[s]);
    }
}

static inline __attribute__((always_inline)) void NAME(derive_all_rows)(const T *x, const T *d, const VT *Jp,
                                                                         VT *G, T *p, long M, long n_in,
                                                                         long n_out, long nc, long nci) {
    long mu = 0;
    for (; mu + ROWS <= M; mu += ROWS) NAME(derive_rows)(x, d, Jp, G, p, mu, ROWS, n_in, n_out, nc, nci);
    if (mu < M) NAME(derive_rows)(x, d, Jp, G, p, mu, (int)(M - mu), n_in, n_out, nc, nci);
}

/* One layer, pass 2, with 1/E in `inv`: g = r inv over r; d = (th^2 - 1) g over th; dE/dJ = d^T x
 * into gJ; and the down-terms d J added to gx (through the buffer `p`, compact [M, n_in]). */
static void NAME(derive)(const T *x, const T *J, T *th, T *r, T *gx, T *gJ, T *p, long M, long n_in, long n_out,
                         T inv, VT *Jp /* [n_out, nci] */, VT *G /* [n_in, nc] */) {
    const long nc = (n_out + V - 1) / V, nci = (n_in + V - 1) / V;
    const long n = M * n_out;
    long i = 0;
    for (; i + V <= n; i += V) {
        const VT g = NAME(load)(r + i) * inv, t = NAME(load)(th + i);
        NAME(store)(r + i, g);
        NAME(store)(th + i, VFMA(t, t, NAME(splat)(-1)) * g);
    }
    for (; i < n; i++) {
        const T g = r[i] * inv;
        r[i] = g;
        th[i] = FMA(th[i], th[i], (T)-1) * g;
    }
    for (long i = 0; i < n_out; i++)
        for (long c = 0; c < nci; c++)
            for (int j = 0; j < V; j++) Jp[i * nci + c][j] = c * V + j < n_in ? J[i * n_in + c * V + j] : (T)0;
    for (long k = 0; k < n_in * nc; k++) G[k] = (VT){0};
    switch (nc == 1 && nci == 1 ? n_in : 0) { /* a constant width: dE/dJ's sums in registers */
#define DERIVE_CASE(K)                                                                            \
    case K: {                                                                                     \
        VT Gl[K];                                                                                 \
        for (int k = 0; k < K; k++) Gl[k] = (VT){0};                                              \
        NAME(derive_all_rows)(x, th, Jp, Gl, p, M, K, n_out, 1, 1);                               \
        for (int k = 0; k < K; k++) G[k] = Gl[k];                                                 \
        break;                                                                                    \
    }
        WIDTH_CASES(DERIVE_CASE)
#undef DERIVE_CASE
    default:
        NAME(derive_all_rows)(x, th, Jp, G, p, M, n_in, n_out, nc, nci);
    }
    for (long i = 0; i < n_out; i++)
        for (long k = 0; k < n_in; k++) gJ[i * n_in + k] = G[k * nc + i / V][i % V];
    for (i = 0; i + V <= M * n_in; i += V) NAME(store)(gx + i, NAME(load)(gx + i) + NAME(load)(p + i));
    for (; i < M * n_in; i++) gx[i] += p[i];
}

/* 1/E, and 0 where that is not finite (E = 0: a satisfied layer exerts no force; E NaN), as
 * the eager path's reciprocal().nan_to_num_(posinf=0) gives. */
static inline T NAME(inverse)(T E) {
    const T q = (T)1 / E;
    return (q == q && q - q == 0) ? q : (T)0;
}

/* Layers 2..L of replica a. Each layer writes its residual as its own dE/dS (fresh), then adds
 * its down-terms to its input layer's dE/dS, which already holds that layer's own term (layer
 * 1's from the caller). */
static void NAME(replica)(const upper_problem *q, long a, char *scratch) {
    const T *S = q->S, *J_mid = q->J_mid, *J_out = q->J_out, *labels = q->labels;
    T *gS = q->grad_S, *gJ_mid = q->grad_J_mid, *gJ_out = q->grad_J_out, *norms = q->norms;
    const long R = q->R, M = q->M, N = q->N, NL = q->NL, H = q->n_hidden;
    const long block = M * N, wide = N > NL ? N : NL, nw = (wide + V - 1) / V;
    VT *Jt = (VT *)scratch;                     /* N * nw vectors */
    VT *Jp = Jt + N * nw;                       /* wide * nw */
    VT *G = Jp + wide * nw;                     /* N * nw */
    T *th = (T *)(G + N * nw);                  /* M * wide + V */
    T *p = th + M * wide + V;                   /* M * N + V */
    T *r_out = p + M * N + V;                   /* M * NL */
    for (long m = 1; m <= H; m++) {
        const int last = m == H;
        const T *x = S + ((m - 1) * R + a) * block;
        const T *y = last ? labels : S + (m * R + a) * block;
        const T *J = last ? J_out + a * NL * N : J_mid + ((m - 1) * R + a) * N * N;
        const long n_out = last ? NL : N;
        T *r = last ? r_out : gS + (m * R + a) * block;
        const T E = (T)sqrt(NAME(fields)(x, y, J, th, r, M, N, n_out, Jt));
        norms[m * R + a] = E;
        if (!q->need_forces)
            continue;
        T *gJ = last ? gJ_out + a * NL * N : gJ_mid + ((m - 1) * R + a) * N * N;
        NAME(derive)(x, J, th, r, gS + ((m - 1) * R + a) * block, gJ, p, M, N, n_out, NAME(inverse)(E), Jp, G);
    }
}

/* out = TANH(x) over n values as the layers take it: V at a time, then lane by lane. */
static void NAME(tanh_all)(const T *x, T *out, long n) {
    long i = 0;
    for (; i + V <= n; i += V) NAME(store)(out + i, VTANH(NAME(load)(x + i)));
    for (; i < n; i++) out[i] = TANH(x[i]);
}

/* Lanes [0, n) of a vector from p, n <= V, the others 0; and the same lanes stored to p. Under a mask
 * where the CPU has masked moves, else lane by lane; either way nothing beyond them is touched. */
static inline VT NAME(load_part)(const T *p, long n) {
#if defined(__AVX512F__)
    const unsigned keep = n >= V ? ~0u : (1u << n) - 1;
    __m512i v = sizeof(T) == 4 ? _mm512_maskz_loadu_epi32((__mmask16)keep, p) : _mm512_maskz_loadu_epi64((__mmask8)keep, p);
    VT out;
    memcpy(&out, &v, sizeof out);
    return out;
#else
    VT out = {0};
    for (long j = 0; j < n && j < V; j++) out[j] = p[j];
    return out;
#endif
}

static inline void NAME(store_part)(T *p, VT v, long n) {
#if defined(__AVX512F__)
    const unsigned keep = n >= V ? ~0u : (1u << n) - 1;
    __m512i w;
    memcpy(&w, &v, sizeof w);
    if (sizeof(T) == 4)
        _mm512_mask_storeu_epi32(p, (__mmask16)keep, w);
    else
        _mm512_mask_storeu_epi64(p, (__mmask8)keep, w);
#else
    for (long j = 0; j < n && j < V; j++) p[j] = v[j];
#endif
}

/* Layer 1, step 1: tanh over run c of TANH_ROWS rows of its fields (q->fields, R N values a row,
 * rows q->field_row apart: the first layer's products for all replicas, [M, R, N]), in place. */
static void NAME(first_layer_tanh)(const upper_problem *q, long c) {
    const long mu1 = (c + 1) * TANH_ROWS < q->M ? (c + 1) * TANH_ROWS : q->M;
    for (long mu = c * TANH_ROWS; mu < mu1; mu++) {
        T *h = (T *)q->fields + mu * q->field_row;
        NAME(tanh_all)(h, h, q->R * q->N);
    }
}

/* Layer 1, step 2, for replica a, with tanh(h) in the fields (`first_layer_tanh`): r = S_1 - tanh(h)
 * into dE/dS_1 and E_1 into norms; with need_forces then g = r / E_1 over r and
 * d = (tanh(h)^2 - 1) g over the fields, which the first layer's weight gradient reads next. The
 * sum of squares runs over the compact r as `fields` runs over a compact layer, and the rest is
 * elementwise (row by row, V values at a time), so every number is as `fields` and `derive` would
 * make it. Replicas side by side share the fields' cache lines, so each replica's pass over them
 * starts at a row of its own: threads on neighbours then write apart. */
static void NAME(first_layer)(const upper_problem *q, long a) {
    const long M = q->M, N = q->N, row = q->field_row, start = a * M / q->R;
    const T *S = (const T *)q->S + a * M * N;
    T *h = (T *)q->fields + a * N, *gS = (T *)q->grad_S + a * M * N;
    for (long mu = 0; mu < M; mu++)
        for (long j = 0; j < N; j += V)
            NAME(store_part)(gS + mu * N + j, NAME(load_part)(S + mu * N + j, N - j) -
                             NAME(load_part)(h + mu * row + j, N - j), N - j);
    vdouble acc[2] = {{0}, {0}};
    long i = 0;
    for (; i + V <= M * N; i += V) NAME(add_squares)(gS + i, acc);
    for (int j = 0; i < M * N; i++, j++) acc[j / 8][j % 8] += (double)gS[i] * (double)gS[i];
    const T E = (T)sqrt(NAME(lanes_sum)(acc));
    ((T *)q->norms)[a] = E;
    if (!q->need_forces)
        return;
    const T inv = NAME(inverse)(E);
    /* g in a flat pass of its own: scaled row by row under masks, each row's load would wait on
     * the previous row's masked store to the same vector's span (0.13 against 0.05 ms alone). */
    for (i = 0; i + V <= M * N; i += V) NAME(store)(gS + i, NAME(load)(gS + i) * inv);
    for (; i < M * N; i++) gS[i] = gS[i] * inv;
    const VT minus_one = NAME(splat)(-1);
    for (long k = 0, mu = start; k < M; k++, mu = mu + 1 < M ? mu + 1 : 0) {
        for (long j = 0; j < N; j += V) {
            const VT g = NAME(load_part)(gS + mu * N + j, N - j), t = NAME(load_part)(h + mu * row + j, N - j);
            NAME(store_part)(h + mu * row + j, VFMA(t, t, minus_one) * g, N - j);
        }
    }
}

/* The parameters go, so that the next type can define them anew. */
#undef T
#undef VT
#undef V
#undef VFMA
#undef NAME
#undef TANH
#undef VTANH
#undef FMA
#undef WIDTH_CASES
