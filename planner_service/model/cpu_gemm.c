/* y = x w^T (+ bias) for a few float32 rows x (M x K) against a large row-major weight w (N x K, nn.Linear's
 * layout), on an x86 CPU with AVX2 and FMA. Loaded by cpu_gemm.py with ctypes; no Python or torch headers.
 *
 * Why: an action step multiplies 12 rows by each weight once. oneDNN's and MKL's small-M kernels reach
 * 75-90 GFLOP/s there on a 2-core AVX2 CPU (~45% of its float32 peak), so the step ran at 2.6x its weight-read
 * floor. This one keeps a tile of 4 weight rows x 3 input rows in 12 vector accumulators (dot products along K):
 * each weight vector loaded feeds 3 FMAs, each input vector 4, and the 4-row weight tile of one K block is read
 * from memory once and from L1 for the other input rows.
 *
 * Threads split N in 4-row tiles (OpenMP, the same runtime torch uses: the same soname is already loaded).
 * Sums run in a fixed order for a given shape and thread count, so results repeat bitwise.
 */
#include <immintrin.h>

/* K block: a 4-row weight tile (16 KiB) stays in L1 while up to 12 input rows (48 KiB) stay in L2. */
#define K_BLOCK 1024

static inline float hsum(__m256 a) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

/* Lanes [0, min(r, 8)) set: a row's last r < 8 elements are read with a masked load. */
static inline __m256i tail_mask(long r) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)r), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

/* y[i, j] += sum over k in [k0, k1) of x[i, k] w[j, k], for 3 rows of x and 4 rows of w; meanwhile rows [r0, r1)
 * of the weight block read next (pf, rows K apart, k1 - k0 wide) are prefetched into L2, so that its read from
 * memory overlaps this block's FMAs (1.1-1.4x at 1024 widths and below, even at 3072). */
static void tile_4x3(const float *x, long ldx, const float *w, long K, float *y, long ldy, long k0, long k1,
                     const float *pf, long r0, long r1) {
    const float *w0 = w, *w1 = w + K, *w2 = w + 2 * K, *w3 = w + 3 * K;
    const float *x0 = x, *x1 = x + ldx, *x2 = x + 2 * ldx;
    __m256 a00 = _mm256_setzero_ps(), a01 = a00, a02 = a00, a03 = a00;
    __m256 a10 = a00, a11 = a00, a12 = a00, a13 = a00;
    __m256 a20 = a00, a21 = a00, a22 = a00, a23 = a00;
    long k = k0;
    for (; k + 8 <= k1; k += 8) {
        if (((k - k0) & 15) == 0)
            for (long r = r0; r < r1; r++) _mm_prefetch((const char *)(pf + r * K + (k - k0)), _MM_HINT_T1);
        __m256 v0 = _mm256_loadu_ps(w0 + k), v1 = _mm256_loadu_ps(w1 + k);
        __m256 v2 = _mm256_loadu_ps(w2 + k), v3 = _mm256_loadu_ps(w3 + k);
        __m256 u = _mm256_loadu_ps(x0 + k);
        a00 = _mm256_fmadd_ps(u, v0, a00); a01 = _mm256_fmadd_ps(u, v1, a01);
        a02 = _mm256_fmadd_ps(u, v2, a02); a03 = _mm256_fmadd_ps(u, v3, a03);
        u = _mm256_loadu_ps(x1 + k);
        a10 = _mm256_fmadd_ps(u, v0, a10); a11 = _mm256_fmadd_ps(u, v1, a11);
        a12 = _mm256_fmadd_ps(u, v2, a12); a13 = _mm256_fmadd_ps(u, v3, a13);
        u = _mm256_loadu_ps(x2 + k);
        a20 = _mm256_fmadd_ps(u, v0, a20); a21 = _mm256_fmadd_ps(u, v1, a21);
        a22 = _mm256_fmadd_ps(u, v2, a22); a23 = _mm256_fmadd_ps(u, v3, a23);
    }
    if (k < k1) {
        __m256i m = tail_mask(k1 - k);
        __m256 v0 = _mm256_maskload_ps(w0 + k, m), v1 = _mm256_maskload_ps(w1 + k, m);
        __m256 v2 = _mm256_maskload_ps(w2 + k, m), v3 = _mm256_maskload_ps(w3 + k, m);
        __m256 u = _mm256_maskload_ps(x0 + k, m);
        a00 = _mm256_fmadd_ps(u, v0, a00); a01 = _mm256_fmadd_ps(u, v1, a01);
        a02 = _mm256_fmadd_ps(u, v2, a02); a03 = _mm256_fmadd_ps(u, v3, a03);
        u = _mm256_maskload_ps(x1 + k, m);
        a10 = _mm256_fmadd_ps(u, v0, a10); a11 = _mm256_fmadd_ps(u, v1, a11);
        a12 = _mm256_fmadd_ps(u, v2, a12); a13 = _mm256_fmadd_ps(u, v3, a13);
        u = _mm256_maskload_ps(x2 + k, m);
        a20 = _mm256_fmadd_ps(u, v0, a20); a21 = _mm256_fmadd_ps(u, v1, a21);
        a22 = _mm256_fmadd_ps(u, v2, a22); a23 = _mm256_fmadd_ps(u, v3, a23);
    }
    float *y0 = y, *y1 = y + ldy, *y2 = y + 2 * ldy;
    y0[0] += hsum(a00); y0[1] += hsum(a01); y0[2] += hsum(a02); y0[3] += hsum(a03);
    y1[0] += hsum(a10); y1[1] += hsum(a11); y1[2] += hsum(a12); y1[3] += hsum(a13);
    y2[0] += hsum(a20); y2[1] += hsum(a21); y2[2] += hsum(a22); y2[3] += hsum(a23);
}

/* y[0, j] += sum over k in [k0, k1) of x[0, k] w[j, k], for 1 row of x and 4 rows of w: the rows left over by
 * the 3-row tiles (and M = 1, 2). Two accumulators per weight row keep 8 FMAs in flight. */
static void tile_4x1(const float *x, const float *w, long K, float *y, long k0, long k1) {
    const float *w0 = w, *w1 = w + K, *w2 = w + 2 * K, *w3 = w + 3 * K;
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
    y[0] += hsum(_mm256_add_ps(a0, b0)); y[1] += hsum(_mm256_add_ps(a1, b1));
    y[2] += hsum(_mm256_add_ps(a2, b2)); y[3] += hsum(_mm256_add_ps(a3, b3));
}

/* y[0, j] += sum over k in [k0, k1) of x[0, k] w[j, k], for 1 row of x and `rows` < 4 rows of w (N's tail). */
static void tile_nx1(const float *x, const float *w, long K, long rows, float *y, long k0, long k1) {
    for (long j = 0; j < rows; j++) {
        const float *wj = w + j * K;
        __m256 a = _mm256_setzero_ps();
        for (long k = k0; k < k1; k += 8) {
            __m256i m = tail_mask(k1 - k);
            a = _mm256_fmadd_ps(_mm256_maskload_ps(x + k, m), _mm256_maskload_ps(wj + k, m), a);
        }
        y[j] += hsum(a);
    }
}

/* x: M rows at a stride of ldx floats; w: N x K contiguous; bias: N floats or NULL; y: M x N contiguous. */
void cpu_gemm_small_m(const float *x, long ldx, const float *w, const float *bias, float *y,
                      long M, long N, long K, int threads) {
    long tiles = (N + 3) / 4;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (long t = 0; t < tiles; t++) {
        long n0 = 4 * t, rows = N - n0 < 4 ? N - n0 : 4;
        for (long i = 0; i < M; i++)
            for (long j = 0; j < rows; j++) y[i * N + n0 + j] = bias ? bias[n0 + j] : 0.0f;
        for (long k0 = 0; k0 < K; k0 += K_BLOCK) {
            long k1 = k0 + K_BLOCK < K ? k0 + K_BLOCK : K, i = 0;
            if (rows < 4) {
                for (; i < M; i++) tile_nx1(x + i * ldx, w + n0 * K, K, rows, y + i * N + n0, k0, k1);
                continue;
            }
            /* The block read next: this tile's next K block, else the next tile's first (or, at the end, this one). */
            const float *pf = k1 < K ? w + n0 * K + k1 : (n0 + 8 <= N ? w + (n0 + 4) * K : w + n0 * K + k0);
            long groups = M / 3;
            for (long g = 0; i + 3 <= M; i += 3, g++)
                tile_4x3(x + i * ldx, ldx, w + n0 * K, K, y + i * N + n0, N, k0, k1, pf, 4 * g / groups,
                         4 * (g + 1) / groups);  /* its 4 rows spread over the 3-row groups */
            for (; i < M; i++) tile_4x1(x + i * ldx, w + n0 * K, K, y + i * N + n0, k0, k1);
        }
    }
}
