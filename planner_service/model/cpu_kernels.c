/* An action step's float32 kernels on an x86 CPU with AVX2 and FMA, loaded by cpu_kernels.py with ctypes (no Python
 * or torch headers):
 * - cpu_gemm_small_m: y = x w^T (+ bias) for a few rows x (M x K) against a large row-major weight w (N x K,
 *   nn.Linear's layout);
 * - cpu_attention_few_queries: softmax(scale q k^T) v for a few query rows against a cache's keys and values.
 *
 * Why: an action step multiplies 12 rows by each weight once. oneDNN's and MKL's small-M kernels reach
 * 75-90 GFLOP/s there on a 2-core AVX2 CPU (~45% of its float32 peak), so the step ran at 2.6x its weight-read
 * floor. This GEMM keeps a tile of 4 weight rows x 3 input rows in 12 vector accumulators (dot products along K):
 * each weight vector loaded feeds 3 FMAs, each input vector 4, and the 4-row weight tile of one K block is read
 * from memory once (prefetched while the previous block computes) and from L1 for the other input rows.
 *
 * Threads split N in 4-row tiles, or the attention's heads (OpenMP, the same runtime torch uses: the same soname
 * is already loaded). Sums run in a fixed order for a given shape, whatever the thread count, so results repeat
 * bitwise.
 */
#include <immintrin.h>
#include <math.h>
#include <stdlib.h>

/* K block: a 4-row weight tile (16 KiB) stays in L1 while up to 12 input rows (48 KiB) stay in L2. */
#define K_BLOCK 1024

static inline float hsum(__m256 a) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

/* The four sums of a0..a3, in order, in one vector: three horizontal adds instead of four reductions. */
static inline __m128 hsum4(__m256 a0, __m256 a1, __m256 a2, __m256 a3) {
    __m256 s = _mm256_hadd_ps(_mm256_hadd_ps(a0, a1), _mm256_hadd_ps(a2, a3));
    return _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
}

static inline void add4(float *y, __m128 s) { _mm_storeu_ps(y, _mm_add_ps(_mm_loadu_ps(y), s)); }

/* Lanes [0, min(r, 8)) set: a row's last r < 8 elements are read with a masked load. */
static inline __m256i tail_mask(long r) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)r), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

/* y[i, j] += sum over k in [k0, k1) of x[i, k] w[j, k], for 3 rows of x and 4 rows of w; meanwhile rows [r0, r1)
 * of the weight block read next (pf, rows ldw apart, k1 - k0 wide) are prefetched into L2, so that its read from
 * memory overlaps this block's FMAs (12 rows: 1.05-1.12x at 3072 widths, up to 1.35x at 1024, 1.45-1.7x at 256). */
static void tile_4x3(const float *x, long ldx, const float *w, long ldw, float *y, long ldy, long k0, long k1,
                     const float *pf, long r0, long r1) {
    const float *w0 = w, *w1 = w + ldw, *w2 = w + 2 * ldw, *w3 = w + 3 * ldw;
    const float *x0 = x, *x1 = x + ldx, *x2 = x + 2 * ldx;
    __m256 a00 = _mm256_setzero_ps(), a01 = a00, a02 = a00, a03 = a00;
    __m256 a10 = a00, a11 = a00, a12 = a00, a13 = a00;
    __m256 a20 = a00, a21 = a00, a22 = a00, a23 = a00;
    /* One 8-wide step of all 12 products, its vectors read by LOAD (whole, or masked at the row's end). */
#define STEP_4X3(LOAD) do { \
        __m256 v0 = LOAD(w0 + k), v1 = LOAD(w1 + k), v2 = LOAD(w2 + k), v3 = LOAD(w3 + k), u = LOAD(x0 + k); \
        a00 = _mm256_fmadd_ps(u, v0, a00); a01 = _mm256_fmadd_ps(u, v1, a01); \
        a02 = _mm256_fmadd_ps(u, v2, a02); a03 = _mm256_fmadd_ps(u, v3, a03); \
        u = LOAD(x1 + k); \
        a10 = _mm256_fmadd_ps(u, v0, a10); a11 = _mm256_fmadd_ps(u, v1, a11); \
        a12 = _mm256_fmadd_ps(u, v2, a12); a13 = _mm256_fmadd_ps(u, v3, a13); \
        u = LOAD(x2 + k); \
        a20 = _mm256_fmadd_ps(u, v0, a20); a21 = _mm256_fmadd_ps(u, v1, a21); \
        a22 = _mm256_fmadd_ps(u, v2, a22); a23 = _mm256_fmadd_ps(u, v3, a23); \
    } while (0)
#define MASKED(ptr) _mm256_maskload_ps(ptr, m)
    long k = k0;
    for (; k + 8 <= k1; k += 8) {
        if (((k - k0) & 15) == 0)
            for (long r = r0; r < r1; r++) _mm_prefetch((const char *)(pf + r * ldw + (k - k0)), _MM_HINT_T1);
        STEP_4X3(_mm256_loadu_ps);
    }
    if (k < k1) {
        __m256i m = tail_mask(k1 - k);
        STEP_4X3(MASKED);
    }
#undef MASKED
#undef STEP_4X3
    float *y0 = y, *y1 = y + ldy, *y2 = y + 2 * ldy;
    add4(y0, hsum4(a00, a01, a02, a03));
    add4(y1, hsum4(a10, a11, a12, a13));
    add4(y2, hsum4(a20, a21, a22, a23));
}

/* y[0, j] += sum over k in [k0, k1) of x[0, k] w[j, k], for 1 row of x and 4 rows of w: the rows left over by
 * the 3-row tiles (and M = 1, 2). Two accumulators per weight row keep 8 FMAs in flight. */
static void tile_4x1(const float *x, const float *w, long ldw, float *y, long k0, long k1) {
    const float *w0 = w, *w1 = w + ldw, *w2 = w + 2 * ldw, *w3 = w + 3 * ldw;
    __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0, b0 = a0, b1 = a0, b2 = a0, b3 = a0;
    long k = k0;
    for (; k + 16 <= k1; k += 16) {
        __m256 u = _mm256_loadu_ps(x + k), t = _mm256_loadu_ps(x + k + 8);
        a0 = _mm256_fmadd_ps(u, _mm256_loadu_ps(w0 + k), a0); b0 = _mm256_fmadd_ps(t, _mm256_loadu_ps(w0 + k + 8), b0);
        a1 = _mm256_fmadd_ps(u, _mm256_loadu_ps(w1 + k), a1); b1 = _mm256_fmadd_ps(t, _mm256_loadu_ps(w1 + k + 8), b1);
        a2 = _mm256_fmadd_ps(u, _mm256_loadu_ps(w2 + k), a2); b2 = _mm256_fmadd_ps(t, _mm256_loadu_ps(w2 + k + 8), b2);
        a3 = _mm256_fmadd_ps(u, _mm256_loadu_ps(w3 + k), a3); b3 = _mm256_fmadd_ps(t, _mm256_loadu_ps(w3 + k + 8), b3);
    }
    for (; k < k1; k += 8) {
        __m256i m = tail_mask(k1 - k);  /* all lanes but in the last partial vector */
        __m256 u = _mm256_maskload_ps(x + k, m);
        a0 = _mm256_fmadd_ps(u, _mm256_maskload_ps(w0 + k, m), a0);
        a1 = _mm256_fmadd_ps(u, _mm256_maskload_ps(w1 + k, m), a1);
        a2 = _mm256_fmadd_ps(u, _mm256_maskload_ps(w2 + k, m), a2);
        a3 = _mm256_fmadd_ps(u, _mm256_maskload_ps(w3 + k, m), a3);
    }
    add4(y, hsum4(_mm256_add_ps(a0, b0), _mm256_add_ps(a1, b1), _mm256_add_ps(a2, b2), _mm256_add_ps(a3, b3)));
}

/* y[0, j] += sum over k in [k0, k1) of x[0, k] w[j, k], for 1 row of x and `rows` < 4 rows of w (N's tail). */
static void tile_nx1(const float *x, const float *w, long ldw, long rows, float *y, long k0, long k1) {
    for (long j = 0; j < rows; j++) {
        const float *wj = w + j * ldw;
        __m256 a = _mm256_setzero_ps();
        for (long k = k0; k < k1; k += 8) {
            __m256i m = tail_mask(k1 - k);
            a = _mm256_fmadd_ps(_mm256_maskload_ps(x + k, m), _mm256_maskload_ps(wj + k, m), a);
        }
        y[j] += hsum(a);
    }
}

/* y[:, n0:n0 + 4] = x w[n0:n0 + 4]^T (+ bias) over all K, for the M rows of x (ldx apart); w's rows ldw apart,
 * y's ldy apart. */
static void gemm_tile(const float *x, long ldx, const float *w, long ldw, const float *bias, float *y, long ldy,
                      long M, long N, long K, long n0) {
    long rows = N - n0 < 4 ? N - n0 : 4;
    const float *wt = w + n0 * ldw;
    for (long i = 0; i < M; i++)
        for (long j = 0; j < rows; j++) y[i * ldy + n0 + j] = bias ? bias[n0 + j] : 0.0f;
    for (long k0 = 0; k0 < K; k0 += K_BLOCK) {
        long k1 = k0 + K_BLOCK < K ? k0 + K_BLOCK : K, i = 0;
        if (rows < 4) {
            for (; i < M; i++) tile_nx1(x + i * ldx, wt, ldw, rows, y + i * ldy + n0, k0, k1);
            continue;
        }
        /* The block read next: this tile's next K block, else the next tile's first (or, at the end, this one). */
        const float *pf = k1 < K ? wt + k1 : (n0 + 8 <= N ? wt + 4 * ldw : wt + k0);
        long groups = M / 3;
        for (long g = 0; i + 3 <= M; i += 3, g++)
            tile_4x3(x + i * ldx, ldx, wt, ldw, y + i * ldy + n0, ldy, k0, k1, pf, 4 * g / groups,
                     4 * (g + 1) / groups);  /* its 4 rows spread over the 3-row groups */
        for (; i < M; i++) tile_4x1(x + i * ldx, wt, ldw, y + i * ldy + n0, k0, k1);
    }
}

/* y = x w^T (+ bias). x: M rows at a stride of ldx floats; w: N x K contiguous; bias: N floats or NULL; y: M x N
 * contiguous. */
void cpu_gemm_small_m(const float *x, long ldx, const float *w, const float *bias, float *y,
                      long M, long N, long K, int threads) {
    long tiles = (N + 3) / 4;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (long t = 0; t < tiles; t++) gemm_tile(x, ldx, w, K, bias, y, N, M, N, K, 4 * t);
}

/* exp(x) for x <= 0 (a softmax's shifted scores), Cephes' expf: x = n ln2 + r, |r| <= ln2 / 2, a degree-5
 * polynomial in r, then 2^n in the exponent bits. Below -87 (where expf leaves the normal range) it returns
 * exp(-87), ~1.6e-38, so nothing turns into a denormal. */
static inline __m256 exp_nonpositive(__m256 x) {
    x = _mm256_max_ps(x, _mm256_set1_ps(-87.0f));
    __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                               _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
    r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
    __m256 p = _mm256_set1_ps(1.9875691500e-4f);
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507e-3f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073e-3f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894e-2f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459e-1f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201e-1f));
    p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
    __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}

/* A row of L scores in place: exp(scale * (s - max s)); returns 1 / their sum. */
static float softmax_row(float *s, long L, float scale) {
    __m256 vmax = _mm256_set1_ps(-INFINITY);
    long l = 0;
    for (; l + 8 <= L; l += 8) vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(s + l));
    float mx = -INFINITY, lanes[8];
    _mm256_storeu_ps(lanes, vmax);
    for (int j = 0; j < 8; j++) mx = lanes[j] > mx ? lanes[j] : mx;
    for (long j = l; j < L; j++) mx = s[j] > mx ? s[j] : mx;
    __m256 vs = _mm256_set1_ps(scale), vm = _mm256_set1_ps(scale * mx), sum = _mm256_setzero_ps();
    for (l = 0; l < L; l += 8) {
        __m256i m = tail_mask(L - l);
        __m256 p = exp_nonpositive(_mm256_fmsub_ps(_mm256_maskload_ps(s + l, m), vs, vm));
        p = _mm256_and_ps(p, _mm256_castsi256_ps(m));  /* lanes past L add nothing */
        _mm256_maskstore_ps(s + l, m, p);
        sum = _mm256_add_ps(sum, p);
    }
    return 1.0f / hsum(sum);
}

/* Keys per block of p v: the block's values (32 x D floats, 16 KiB at D = 128) stay in L1 for every 3-row group and
 * 32-channel chunk, so the values are read from memory once. */
#define V_BLOCK 32

/* o[i, 0:32] += sum over l in [0, n) of p[i, l] v[l, 0:32], for 3 rows of p (ldp apart) and of o (ldo apart). */
static void pv_3x32(const float *p, long ldp, const float *v, long ldv, long n, float *o, long ldo) {
    float *o1 = o + ldo, *o2 = o + 2 * ldo;
    __m256 a00 = _mm256_loadu_ps(o), a01 = _mm256_loadu_ps(o + 8), a02 = _mm256_loadu_ps(o + 16);
    __m256 a03 = _mm256_loadu_ps(o + 24), a10 = _mm256_loadu_ps(o1), a11 = _mm256_loadu_ps(o1 + 8);
    __m256 a12 = _mm256_loadu_ps(o1 + 16), a13 = _mm256_loadu_ps(o1 + 24), a20 = _mm256_loadu_ps(o2);
    __m256 a21 = _mm256_loadu_ps(o2 + 8), a22 = _mm256_loadu_ps(o2 + 16), a23 = _mm256_loadu_ps(o2 + 24);
    for (long l = 0; l < n; l++) {
        const float *vl = v + l * ldv;
        __m256 v0 = _mm256_loadu_ps(vl), v1 = _mm256_loadu_ps(vl + 8);
        __m256 v2 = _mm256_loadu_ps(vl + 16), v3 = _mm256_loadu_ps(vl + 24);
        __m256 u = _mm256_broadcast_ss(p + l);
        a00 = _mm256_fmadd_ps(u, v0, a00); a01 = _mm256_fmadd_ps(u, v1, a01);
        a02 = _mm256_fmadd_ps(u, v2, a02); a03 = _mm256_fmadd_ps(u, v3, a03);
        u = _mm256_broadcast_ss(p + ldp + l);
        a10 = _mm256_fmadd_ps(u, v0, a10); a11 = _mm256_fmadd_ps(u, v1, a11);
        a12 = _mm256_fmadd_ps(u, v2, a12); a13 = _mm256_fmadd_ps(u, v3, a13);
        u = _mm256_broadcast_ss(p + 2 * ldp + l);
        a20 = _mm256_fmadd_ps(u, v0, a20); a21 = _mm256_fmadd_ps(u, v1, a21);
        a22 = _mm256_fmadd_ps(u, v2, a22); a23 = _mm256_fmadd_ps(u, v3, a23);
    }
    _mm256_storeu_ps(o, a00); _mm256_storeu_ps(o + 8, a01); _mm256_storeu_ps(o + 16, a02);
    _mm256_storeu_ps(o + 24, a03); _mm256_storeu_ps(o1, a10); _mm256_storeu_ps(o1 + 8, a11);
    _mm256_storeu_ps(o1 + 16, a12); _mm256_storeu_ps(o1 + 24, a13); _mm256_storeu_ps(o2, a20);
    _mm256_storeu_ps(o2 + 8, a21); _mm256_storeu_ps(o2 + 16, a22); _mm256_storeu_ps(o2 + 24, a23);
}

/* The same for 1 row of p (M's rows left over by the 3-row groups). */
static void pv_1x32(const float *p, const float *v, long ldv, long n, float *o) {
    __m256 a0 = _mm256_loadu_ps(o), a1 = _mm256_loadu_ps(o + 8), a2 = _mm256_loadu_ps(o + 16);
    __m256 a3 = _mm256_loadu_ps(o + 24);
    for (long l = 0; l < n; l++) {
        const float *vl = v + l * ldv;
        __m256 u = _mm256_broadcast_ss(p + l);
        a0 = _mm256_fmadd_ps(u, _mm256_loadu_ps(vl), a0); a1 = _mm256_fmadd_ps(u, _mm256_loadu_ps(vl + 8), a1);
        a2 = _mm256_fmadd_ps(u, _mm256_loadu_ps(vl + 16), a2); a3 = _mm256_fmadd_ps(u, _mm256_loadu_ps(vl + 24), a3);
    }
    _mm256_storeu_ps(o, a0); _mm256_storeu_ps(o + 8, a1); _mm256_storeu_ps(o + 16, a2); _mm256_storeu_ps(o + 24, a3);
}

/* o = softmax(scale q k^T) v for a few query rows, every key visible (an action step's self-attention against the
 * prefix cache, and its cross-attention to the prompt). Per (batch, head), threads taking whole heads: the scores
 * (M x L, in L2) by the GEMM tiles above with the keys as the weight, a row softmax, then p v with 3 query rows x
 * 32 channels in 12 accumulators. Strides in floats: q (b, h, row), k and v (b, h, key), o (b, h, row); every
 * row contiguous; D % 32 == 0. Returns -1 where the scores buffer cannot be allocated (o is then unspecified). */
int cpu_attention_few_queries(const float *q, long q_sb, long q_sh, long q_sm,
                              const float *k, long k_sb, long k_sh, long k_sl,
                              const float *v, long v_sb, long v_sh, long v_sl,
                              float *o, long o_sb, long o_sh, long o_sm,
                              long B, long H, long M, long L, long D, float scale, int threads) {
    int failed = 0;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (long bh = 0; bh < B * H; bh++) {
        long b = bh / H, h = bh % H;
        const float *qh = q + b * q_sb + h * q_sh, *kh = k + b * k_sb + h * k_sh, *vh = v + b * v_sb + h * v_sh;
        float *oh = o + b * o_sb + h * o_sh;
        float *s = malloc(sizeof(float) * (M * L + M));
        if (!s) {
            failed = 1;  /* a benign race: every writer writes 1 */
            continue;
        }
        float *inv = s + M * L;
        for (long n0 = 0; n0 < L; n0 += 4) gemm_tile(qh, q_sm, kh, k_sl, NULL, s, L, M, L, D, n0);
        for (long i = 0; i < M; i++) inv[i] = softmax_row(s + i * L, L, scale);
        for (long i = 0; i < M; i++)
            for (long d = 0; d < D; d++) oh[i * o_sm + d] = 0.0f;
        for (long l0 = 0; l0 < L; l0 += V_BLOCK) {
            long n = L - l0 < V_BLOCK ? L - l0 : V_BLOCK;
            const float *vb = vh + l0 * v_sl;
            long next = L - l0 - V_BLOCK < V_BLOCK ? L - l0 - V_BLOCK : V_BLOCK;  /* keys in the next block */
            for (long l = 0; l < next; l++)  /* its values, into L2 meanwhile */
                for (long d = 0; d < D; d += 16)
                    _mm_prefetch((const char *)(vb + (V_BLOCK + l) * v_sl + d), _MM_HINT_T1);
            for (long d0 = 0; d0 < D; d0 += 32) {
                long i = 0;
                for (; i + 3 <= M; i += 3) pv_3x32(s + i * L + l0, L, vb + d0, v_sl, n, oh + i * o_sm + d0, o_sm);
                for (; i < M; i++) pv_1x32(s + i * L + l0, vb + d0, v_sl, n, oh + i * o_sm + d0);
            }
        }
        for (long i = 0; i < M; i++)
            for (long d = 0; d < D; d++) oh[i * o_sm + d] *= inv[i];
        free(s);
    }
    return failed ? -1 : 0;
}
