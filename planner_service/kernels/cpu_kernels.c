/* An action step's float32 kernels on an x86 CPU with AVX2 and FMA, loaded by kernels/build.py with ctypes (no Python
 * or torch headers):
 * - cpu_gemm_small_m: y = x w^T (+ bias) for a few rows x (M x K) against a large row-major weight w (N x K,
 *   nn.Linear's layout); cpu_gemm_small_m_bf16 the same against a bf16 weight in that layout;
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
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* K block: dot products run over blocks of K, a 4-row weight tile of a block staying in L1 for every 3 input rows.
 * 512 wide where K is longer than 1024 (an 8 KiB tile: 4-5% faster than 1024-wide blocks at K = 3072-14336), else
 * one block (a second block's sums cost 6% at K = 1024). */
static inline long k_block(long K) { return K <= 1024 ? 1024 : 512; }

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
 * of the weight block read next (pf, rows pf_ld bytes apart, k1 - k0 elements of pf_es bytes) are prefetched into
 * L2, so that its read from memory overlaps this block's FMAs (12 rows: 1.05-1.12x at 3072 widths, up to 1.35x at
 * 1024, 1.45-1.7x at 256). */
static void tile_4x3(const float *x, long ldx, const float *w, long ldw, float *y, long ldy, long k0, long k1,
                     const char *pf, long pf_ld, long pf_es, long r0, long r1) {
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
        if ((((k - k0) * pf_es) & 63) == 0)  /* a 64-byte line of each row */
            for (long r = r0; r < r1; r++) _mm_prefetch(pf + r * pf_ld + (k - k0) * pf_es, _MM_HINT_T1);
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

/* ---- bf16 weights, widened to float32 a tile's block at a time ----
 *
 * A bf16 checkpoint served in float32 keeps its block weights in bf16 (`kernels.hold_bf16`): half the bytes a step
 * streams, and widening is exact. Each tile's K block (its 4 rows of nn.Linear's row-major bf16 weight) is widened
 * into L1 and the float32 tiles above run on it, so the results are bitwise those on the float32 weight. */

/* rows x n bf16 values (rows ld elements apart) as float32 rows n apart into out: one zero-extension and one shift
 * per 8. */
static void widen_bf16(const uint16_t *w, long ld, long rows, long n, float *out) {
    for (long r = 0; r < rows; r++) {
        const uint16_t *wr = w + r * ld;
        float *o = out + r * n;
        long k = 0;
        for (; k + 8 <= n; k += 8) {
            __m256i u = _mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i *)(wr + k)));
            _mm256_storeu_ps(o + k, _mm256_castsi256_ps(_mm256_slli_epi32(u, 16)));
        }
        for (; k < n; k++) {
            uint32_t bits = (uint32_t)wr[k] << 16;
            memcpy(o + k, &bits, sizeof bits);
        }
    }
}

/* y[:, n0:n0 + 4] (+)= x[:, ka:kb] w[n0:n0 + 4, ka:kb]^T for the M rows of x (ldx apart); w's rows ldw elements
 * apart (float32, or bf16 where bf16 is set), y's ldy apart. From ka = 0 the tile starts at the bias
 * (or 0); a later range adds to it. */
static void gemm_tile(const float *x, long ldx, const void *w, long ldw, int bf16, const float *bias, float *y,
                      long ldy, long M, long N, long ka, long kb, long kblk, long n0) {
    long rows = N - n0 < 4 ? N - n0 : 4;
    float widened[bf16 ? 4 * kblk : 1];  /* a bf16 block as float32 (16 KiB at most), L1-resident */
    if (ka == 0) {  /* one 4-float store per row where the tile is whole: its first add4 then forwards from it */
        __m128 b4 = rows == 4 ? (bias ? _mm_loadu_ps(bias + n0) : _mm_setzero_ps()) : _mm_setzero_ps();
        for (long i = 0; i < M; i++)
            if (rows == 4) _mm_storeu_ps(y + i * ldy + n0, b4);
            else for (long j = 0; j < rows; j++) y[i * ldy + n0 + j] = bias ? bias[n0 + j] : 0.0f;
    }
    for (long k0 = ka; k0 < kb; k0 += kblk) {
        long len = k0 + kblk < kb ? kblk : kb - k0, i = 0;
        /* This block: x's columns, the tile's weights as float32 rows ld apart (w's own, or the bf16 block
         * widened), and the block read next (pf, rows pf_ld bytes apart), for the prefetches. */
        const float *xb = x + k0, *wf = (const float *)w + n0 * ldw + k0;
        long ld = ldw, pf_ld = 4 * ldw;
        const char *pf;
        if (bf16) {
            const uint16_t *wb = (const uint16_t *)w + n0 * ldw + k0;
            widen_bf16(wb, ldw, rows, len, widened);
            wf = widened, ld = len, pf_ld = 2 * ldw;
            pf = (const char *)(k0 + len < kb ? wb + len : n0 + 8 <= N ? wb + 4 * ldw + ka - k0 : wb);
        } else {  /* this tile's next K block, else the next tile's first (or, at the end, this one) */
            pf = (const char *)(k0 + len < kb ? wf + len : n0 + 8 <= N ? wf + 4 * ldw + ka - k0 : wf);
        }
        if (rows < 4) {
            for (; i < M; i++) tile_nx1(xb + i * ldx, wf, ld, rows, y + i * ldy + n0, 0, len);
            continue;
        }
        long groups = M / 3;
        for (long g = 0; i + 3 <= M; i += 3, g++)
            tile_4x3(xb + i * ldx, ldx, wf, ld, y + i * ldy + n0, ldy, 0, len, pf, pf_ld, bf16 ? 2 : 4,
                     4 * g / groups, 4 * (g + 1) / groups);  /* its 4 rows' prefetches spread over the 3-row groups */
        for (; i < M; i++) tile_4x1(xb + i * ldx, wf, ld, y + i * ldy + n0, 0, len);
    }
}

/* K columns of x per pass over a thread's tiles: the pass's M x K_chunk slice of x (at most X_CHUNK_BYTES) stays in
 * L2 for all of them. Without it a long K (the FFN's 14336) streamed all of x from L3 once per 4 weight rows. */
#ifndef X_CHUNK_BYTES
#define X_CHUNK_BYTES (256 * 1024)
#endif

static long k_chunk(long M, long kblk) {
    long blocks = X_CHUNK_BYTES / ((long)sizeof(float) * M * kblk);
    return blocks > 1 ? blocks * kblk : kblk;
}

static void gelu_span(float *y, long n);

/* y = x w^T (+ bias), then GELU(tanh) in place where gelu is set. x: M rows at a stride of ldx floats; w: N x K
 * contiguous; bias: N floats or NULL; y: M x N contiguous. Each thread takes a contiguous range of 4-row tiles and
 * runs it chunk of K by chunk; every y element sums its K blocks in ascending order, so the result does not depend on
 * the thread count. */
static void gemm_small_m(const float *x, long ldx, const void *w, int bf16, const float *bias, float *y,
                         long M, long N, long K, int threads, int gelu) {
    long tiles = (N + 3) / 4, kblk = k_block(K), chunk = k_chunk(M, kblk);

    #pragma omp parallel num_threads(threads) if (threads > 1)
    {
        long id = omp_get_thread_num(), nt = omp_get_num_threads();
        long t0 = tiles * id / nt, t1 = tiles * (id + 1) / nt;
        for (long ka = 0; ka < K; ka += chunk) {
            long kb = ka + chunk < K ? ka + chunk : K;
            for (long t = t0; t < t1; t++) gemm_tile(x, ldx, w, K, bf16, bias, y, N, M, N, ka, kb, kblk, 4 * t);
        }
        long c0 = 4 * t0, c1 = 4 * t1 < N ? 4 * t1 : N;  /* this thread's columns, still in its cache */
        if (gelu && c1 > c0)
            for (long i = 0; i < M; i++) gelu_span(y + i * N + c0, c1 - c0);
    }
}

void cpu_gemm_small_m(const float *x, long ldx, const float *w, const float *bias, float *y,
                      long M, long N, long K, int threads) {
    gemm_small_m(x, ldx, w, 0, bias, y, M, N, K, threads, 0);
}

/* cpu_gemm_small_m on a row-major bf16 weight: the same bits as on its float32 widening. */
void cpu_gemm_small_m_bf16(const float *x, long ldx, const uint16_t *w, const float *bias, float *y,
                           long M, long N, long K, int threads) {
    gemm_small_m(x, ldx, w, 1, bias, y, M, N, K, threads, 0);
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

/* 1 / a as rcpps + one Newton step: within 2 float32 ulps of a division, at a fraction of its cost. */
static inline __m256 reciprocal(__m256 a) {
    __m256 r = _mm256_rcp_ps(a);
    return _mm256_mul_ps(r, _mm256_fnmadd_ps(a, r, _mm256_set1_ps(2.0f)));  /* r (2 - a r) */
}

/* sigmoid(z) from e = exp(-|z|), which never overflows: 1 / (1 + e) for z >= 0, e / (1 + e) below. */
static inline __m256 sigmoid8(__m256 z) {
    __m256 e = exp_nonpositive(_mm256_or_ps(z, _mm256_set1_ps(-0.0f)));
    __m256 r = reciprocal(_mm256_add_ps(_mm256_set1_ps(1.0f), e));
    return _mm256_blendv_ps(r, _mm256_mul_ps(e, r), z);  /* z's sign bit picks */
}

/* GELU(tanh) as h sigmoid(2u), 2u = K (h + 0.044715 h^3), K = 2 sqrt(2 / pi) (`gelu_tanh_`'s form); c0 = K,
 * c1 = 0.044715 K. */
static inline __m256 gelu8(__m256 h, __m256 c0, __m256 c1) {
    return _mm256_mul_ps(h, sigmoid8(_mm256_mul_ps(_mm256_fmadd_ps(_mm256_mul_ps(h, h), c1, c0), h)));
}

static inline __m256 silu8(__m256 y) { return _mm256_mul_ps(y, sigmoid8(y)); }

static void gelu_span(float *y, long n) {
    const double k = 2.0 * 0.79788456080286535588;  /* 2 sqrt(2 / pi) */
    const __m256 c0 = _mm256_set1_ps((float)k), c1 = _mm256_set1_ps((float)(0.044715 * k));
    long j = 0;
    for (; j + 8 <= n; j += 8) _mm256_storeu_ps(y + j, gelu8(_mm256_loadu_ps(y + j), c0, c1));
    if (j < n) {  /* masked only at the end: AMD CPUs run a masked store as slow microcode */
        __m256i m = tail_mask(n - j);
        _mm256_maskstore_ps(y + j, m, gelu8(_mm256_maskload_ps(y + j, m), c0, c1));
    }
}

/* A row of L scores in place: exp(scale * s + b - max(scale * s + b)), b a key's bias (0 where bias is NULL); returns
 * 1 / their sum. */
static float softmax_row(float *s, long L, float scale, const float *bias) {
    if (bias) {  /* the biased scores first, then the same pass at scale 1 */
        for (long l = 0; l < L; l++) s[l] = s[l] * scale + bias[l];
        scale = 1.0f;
    }
    __m256 vmax = _mm256_set1_ps(-INFINITY);
    long l = 0;
    for (; l + 8 <= L; l += 8) vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(s + l));
    float mx = -INFINITY, lanes[8];
    _mm256_storeu_ps(lanes, vmax);
    for (int j = 0; j < 8; j++) mx = lanes[j] > mx ? lanes[j] : mx;
    for (long j = l; j < L; j++) mx = s[j] > mx ? s[j] : mx;
    __m256 vs = _mm256_set1_ps(scale), vm = _mm256_set1_ps(scale * mx), sum = _mm256_setzero_ps();
    for (l = 0; l + 8 <= L; l += 8) {  /* whole vectors: AMD CPUs run a masked store as slow microcode */
        __m256 p = exp_nonpositive(_mm256_fmsub_ps(_mm256_loadu_ps(s + l), vs, vm));
        _mm256_storeu_ps(s + l, p);
        sum = _mm256_add_ps(sum, p);
    }
    if (l < L) {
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
/* How many blocks ahead p v prefetches its values (2 and 3 ran alike). */
#define V_AHEAD 2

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

/* Keys [from, min(to, end)) of v (rows ldv apart, D floats each) into L2. */
static inline void prefetch_values(const float *v, long ldv, long D, long from, long to, long end) {
    for (long l = from; l < to && l < end; l++)
        for (long d = 0; d < D; d += 16) _mm_prefetch((const char *)(v + l * ldv + d), _MM_HINT_T1);
}

/* o = softmax(scale q k^T + bias) v for a few query rows, every key visible (an action step's self-attention against
 * the prefix cache, and its cross-attention to the prompt); bias: L floats added to every row's scores (merged prompt
 * keys' log multiplicities, `dit.distinct_rows`), or NULL. Per (batch, head), threads taking whole heads: the
 * scores (M x L, in L2) by the GEMM tiles above with the keys as the weight, a row softmax, then p v with 3 query
 * rows x 32 channels in 12 accumulators. Strides in floats: q (b, h, row), k and v (b, h, key), o (b, h, row); every
 * row contiguous; D % 32 == 0. Returns -1 where the scores buffer cannot be allocated (o is then unspecified). */
int cpu_attention_few_queries(const float *q, long q_sb, long q_sh, long q_sm,
                              const float *k, long k_sb, long k_sh, long k_sl,
                              const float *v, long v_sb, long v_sh, long v_sl,
                              float *o, long o_sb, long o_sh, long o_sm, const float *bias,
                              long B, long H, long M, long L, long D, float scale, int threads) {
    int failed = 0;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (long bh = 0; bh < B * H; bh++) {
        long b = bh / H, h = bh % H;
        const float *qh = q + b * q_sb + h * q_sh, *kh = k + b * k_sb + h * k_sh, *vh = v + b * v_sb + h * v_sh;
        float *oh = o + b * o_sb + h * o_sh;
        float *s = malloc(sizeof(float) * (M * L + M + M * D));
        if (!s) {
            failed = 1;  /* a benign race: every writer writes 1 */
            continue;
        }
        float *inv = s + M * L, *qp = inv + M;
        /* The head's query rows, contiguous: in place they lie a model width apart (a multiple of 4 KiB), so all of
         * them map to the same L1 sets, 12 rows against 8 ways (1.01-1.07x at 8-24 heads x 512-1192 keys). */
        for (long i = 0; i < M; i++)
            for (long d = 0; d < D; d++) qp[i * D + d] = qh[i * q_sm + d];
        for (long n0 = 0; n0 < L; n0 += 4) gemm_tile(qp, D, kh, k_sl, 0, NULL, s, L, M, L, 0, D, D, n0);
        for (long i = 0; i < M; i++) inv[i] = softmax_row(s + i * L, L, scale, bias);
        for (long i = 0; i < M; i++)
            for (long d = 0; d < D; d++) oh[i * o_sm + d] = 0.0f;
        /* The values V_AHEAD blocks on, into L2, a few keys before each of a block's (D / 32) x (M / 3 + M % 3)
         * kernel calls: one burst of 256 prefetches at each block's start (the next block's) left p v reading its
         * values at ~10 GB/s; spread and further ahead, an attention ran in 0.82-0.86x the time. */
        long calls = D / 32 * (M / 3 + M % 3), per_call = (V_BLOCK + calls - 1) / calls;
        for (long l0 = 0; l0 < L; l0 += V_BLOCK) {
            long n = L - l0 < V_BLOCK ? L - l0 : V_BLOCK, ahead = l0 + V_AHEAD * V_BLOCK, c = 0;
            long n_ahead = L - ahead < V_BLOCK ? L - ahead : V_BLOCK;  /* keys in that block (<= 0: none) */
            const float *vb = vh + l0 * v_sl;
            for (long d0 = 0; d0 < D; d0 += 32) {
                long i = 0;
                for (; i + 3 <= M; i += 3, c++) {
                    prefetch_values(vh, v_sl, D, ahead + c * per_call, ahead + (c + 1) * per_call, ahead + n_ahead);
                    pv_3x32(s + i * L + l0, L, vb + d0, v_sl, n, oh + i * o_sm + d0, o_sm);
                }
                for (; i < M; i++, c++) {
                    prefetch_values(vh, v_sl, D, ahead + c * per_call, ahead + (c + 1) * per_call, ahead + n_ahead);
                    pv_1x32(s + i * L + l0, vb + d0, v_sl, n, oh + i * o_sm + d0);
                }
            }
        }
        for (long i = 0; i < M; i++)
            for (long d = 0; d < D; d++) oh[i * o_sm + d] *= inv[i];
        free(s);
    }
    return failed ? -1 : 0;
}

/* ---- One transformer block of an action step, in one call ----
 *
 * A step's block is ~10 GEMMs and attentions around ~30 small ops on 12 rows (norms, modulation, gates, copies into
 * the cache); run one by one from Python, the small ops and the calls cost ~1 ms a block at the small preset's
 * widths, a fifth of a step. Here they run in C between the same kernels, the same arithmetic as `dit.Block.forward`
 * in float32 (the GELU in `kernels.linear.gelu_tanh_`'s sigmoid form). */

static inline float sum_span(const float *x, long n) {  /* n % 8 == 0 */
    __m256 a = _mm256_setzero_ps();
    for (long j = 0; j < n; j += 8) a = _mm256_add_ps(a, _mm256_loadu_ps(x + j));
    return hsum(a);
}

/* y[r] = LayerNorm(x[r]) a + c over D floats (D % 8 == 0), r < R. With modulated, a = 1 + scale and c = shift of the
 * row's batch (b = r / M; scale, shift `sb` floats apart per batch); else a, c are the norm's weight and bias. */
static void norm_rows(const float *x, float *y, long R, long M, long D, float eps, const float *scale,
                      const float *shift, long sb, int modulated) {
    const __m256 one = _mm256_set1_ps(1.0f);
    for (long r = 0; r < R; r++) {
        const float *xr = x + r * D, *a = scale + (r / M) * sb, *c = shift + (r / M) * sb;
        float *yr = y + r * D;
        __m256 mean = _mm256_set1_ps(sum_span(xr, D) / D), var = _mm256_setzero_ps();
        for (long j = 0; j < D; j += 8) {
            __m256 d = _mm256_sub_ps(_mm256_loadu_ps(xr + j), mean);
            var = _mm256_fmadd_ps(d, d, var);
        }
        __m256 inv = _mm256_set1_ps(1.0f / sqrtf(hsum(var) / D + eps));
        for (long j = 0; j < D; j += 8) {
            __m256 n = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(xr + j), mean), inv), aj = _mm256_loadu_ps(a + j);
            if (modulated) aj = _mm256_add_ps(aj, one);
            _mm256_storeu_ps(yr + j, _mm256_fmadd_ps(n, aj, _mm256_loadu_ps(c + j)));
        }
    }
}

/* x[r] = RMSNorm(x[r]) w in place over D floats (D % 8 == 0), r < R. */
static void rms_rows(float *x, long R, long D, float eps, const float *w) {
    for (long r = 0; r < R; r++) {
        float *xr = x + r * D;
        __m256 ss = _mm256_setzero_ps();
        for (long j = 0; j < D; j += 8) {
            __m256 v = _mm256_loadu_ps(xr + j);
            ss = _mm256_fmadd_ps(v, v, ss);
        }
        __m256 inv = _mm256_set1_ps(1.0f / sqrtf(hsum(ss) / D + eps));
        for (long j = 0; j < D; j += 8) {
            __m256 v = _mm256_mul_ps(_mm256_loadu_ps(xr + j), inv);
            _mm256_storeu_ps(xr + j, _mm256_mul_ps(v, _mm256_loadu_ps(w + j)));
        }
    }
}

/* x[r] += g y[r], g the row's batch's gate (`sb` floats apart per batch), or 1 where gate is NULL. */
static void add_rows(float *x, const float *y, long R, long M, long D, const float *gate, long sb) {
    for (long r = 0; r < R; r++) {
        float *xr = x + r * D;
        const float *yr = y + r * D, *g = gate ? gate + (r / M) * sb : NULL;
        for (long j = 0; j < D; j += 8) {
            __m256 v = _mm256_loadu_ps(yr + j), xv = _mm256_loadu_ps(xr + j);
            _mm256_storeu_ps(xr + j, g ? _mm256_fmadd_ps(_mm256_loadu_ps(g + j), v, xv) : _mm256_add_ps(xv, v));
        }
    }
}

/* The block's tensors, in the order `kernels.block.block_tensors` lists them. */
enum { MODULATION, SA_WQ, SA_BQ, SA_WK, SA_BK, SA_WV, SA_BV, SA_WO, SA_BO, SA_NORM_Q, SA_NORM_K, NORM3_W, NORM3_B,
       CA_WQ, CA_BQ, CA_WO, CA_BO, CA_NORM_Q, FFN_W1, FFN_B1, FFN_W2, FFN_B2, BLOCK_TENSORS };

/* x (B x M rows of D, in place) = one block's forward for M action rows per batch (`dit.Block.forward` with a cache):
 * e0 (B x 6 x D, e0_sb floats apart per batch; 0 broadcasts one) its time projection; this layer's cache k_c, v_c
 * (B, H, T, Dh) take the rows' keys/values at [start, start + M) and the self-attention reads [0, start + M); the
 * prompt's keys/values t_k, t_v (B, H, Lt, Dh; a batch stride of 0 broadcasts one) and t_bias their Lt score biases
 * (merged keys' log multiplicities) or NULL. Where bf16 is set the eight GEMM
 * weights (SA_W*, CA_WQ, CA_WO, FFN_W*) are bf16, row-major. Strides in floats. Returns -1
 * where its scratch memory cannot be allocated (x is then unspecified). */
int cpu_block_step(const float *const *t, int bf16, long D, long F, long H, float eps, float *x, long B, long M,
                   const float *e0, long e0_sb,
                   float *k_c, long kc_sb, long kc_sh, long kc_sl, float *v_c, long vc_sb, long vc_sh, long vc_sl,
                   long start, const float *t_k, long tk_sb, long tk_sh, long tk_sl,
                   const float *t_v, long tv_sb, long tv_sh, long tv_sl, const float *t_bias, long Lt,
                   int threads) {
    long R = B * M, Dh = D / H, S = 6 * D;
    float scale = (float)(1.0 / sqrt((double)Dh));
    float *buf = malloc(sizeof(float) * (B * S + R * (5 * D + F)));
    if (!buf) return -1;
    float *mod = buf, *h = mod + B * S, *q = h + R * D, *k = q + R * D, *v = k + R * D, *o = v + R * D, *f = o + R * D;
    for (long b = 0; b < B; b++)  /* (B, 6, D): shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff */
        for (long j = 0; j < S; j++) mod[b * S + j] = t[MODULATION][j] + e0[b * e0_sb + j];
    int failed = 0;

    /* self-attention against the cache */
    norm_rows(x, h, R, M, D, eps, mod + D, mod, S, 1);
    gemm_small_m(h, D, t[SA_WQ], bf16, t[SA_BQ], q, R, D, D, threads, 0);
    gemm_small_m(h, D, t[SA_WK], bf16, t[SA_BK], k, R, D, D, threads, 0);
    gemm_small_m(h, D, t[SA_WV], bf16, t[SA_BV], v, R, D, D, threads, 0);
    rms_rows(q, R, D, eps, t[SA_NORM_Q]);
    rms_rows(k, R, D, eps, t[SA_NORM_K]);
    for (long b = 0; b < B; b++)
        for (long i = 0; i < M; i++)
            for (long hd = 0; hd < H; hd++) {
                const float *kr = k + (b * M + i) * D + hd * Dh, *vr = v + (b * M + i) * D + hd * Dh;
                float *kd = k_c + b * kc_sb + hd * kc_sh + (start + i) * kc_sl;
                float *vd = v_c + b * vc_sb + hd * vc_sh + (start + i) * vc_sl;
                for (long d = 0; d < Dh; d++) kd[d] = kr[d], vd[d] = vr[d];
            }
    failed |= cpu_attention_few_queries(q, M * D, Dh, D, k_c, kc_sb, kc_sh, kc_sl, v_c, vc_sb, vc_sh, vc_sl,
                                        o, M * D, Dh, D, NULL, B, H, M, start + M, Dh, scale, threads);
    gemm_small_m(o, D, t[SA_WO], bf16, t[SA_BO], h, R, D, D, threads, 0);
    add_rows(x, h, R, M, D, mod + 2 * D, S);

    /* cross-attention to the prompt (affine LayerNorm, no modulation, no gate) */
    norm_rows(x, h, R, M, D, eps, t[NORM3_W], t[NORM3_B], 0, 0);
    gemm_small_m(h, D, t[CA_WQ], bf16, t[CA_BQ], q, R, D, D, threads, 0);
    rms_rows(q, R, D, eps, t[CA_NORM_Q]);
    failed |= cpu_attention_few_queries(q, M * D, Dh, D, t_k, tk_sb, tk_sh, tk_sl, t_v, tv_sb, tv_sh, tv_sl,
                                        o, M * D, Dh, D, t_bias, B, H, M, Lt, Dh, scale, threads);
    gemm_small_m(o, D, t[CA_WO], bf16, t[CA_BO], h, R, D, D, threads, 0);
    add_rows(x, h, R, M, D, NULL, 0);

    /* modulated FFN */
    norm_rows(x, h, R, M, D, eps, mod + 4 * D, mod + 3 * D, S, 1);
    gemm_small_m(h, D, t[FFN_W1], bf16, t[FFN_B1], f, R, F, D, threads, 1);
    gemm_small_m(f, F, t[FFN_W2], bf16, t[FFN_B2], h, R, D, F, threads, 0);
    add_rows(x, h, R, M, D, mod + 5 * D, S);
    free(buf);
    return failed ? -1 : 0;
}

/* ---- The VAE's RMS_norm (+ SiLU) over channels-last pixel rows ----
 *
 * y[r] = x[r] / max(||x[r]||, 1e-12) g, then SiLU where silu is set, for R rows of C channels (C % 8 == 0): one pass
 * through memory. torch's ops for it (norm, clamp, divide, scale, SiLU) run at ~3 GB/s at the demo encoder's 8
 * channels, each a call over a block of rows; here a row is one or a few vectors. */

/* The sums of s[0..7] in one vector, in order. */
static inline __m256 hsum8(const __m256 *s) {
    __m256 ab = _mm256_hadd_ps(_mm256_hadd_ps(s[0], s[1]), _mm256_hadd_ps(s[2], s[3]));
    __m256 cd = _mm256_hadd_ps(_mm256_hadd_ps(s[4], s[5]), _mm256_hadd_ps(s[6], s[7]));
    return _mm256_add_ps(_mm256_permute2f128_ps(ab, cd, 0x20), _mm256_permute2f128_ps(ab, cd, 0x31));
}

/* Rows [r0, r0 + n) of cpu_rms_norm_rows, n <= 8: their norms reduced together, one square root and reciprocal
 * for all of them. */
static void rms_norm_8_rows(const float *x, float *y, long r0, long n, long C, const float *g, int silu) {
    __m256 ss[8];
    for (long i = 0; i < 8; i++) {
        ss[i] = _mm256_setzero_ps();
        for (long j = 0; i < n && j < C; j += 8) {
            __m256 v = _mm256_loadu_ps(x + (r0 + i) * C + j);
            ss[i] = _mm256_fmadd_ps(v, v, ss[i]);
        }
    }
    __m256 inv = reciprocal(_mm256_max_ps(_mm256_sqrt_ps(hsum8(ss)), _mm256_set1_ps(1e-12f)));
    for (long i = 0; i < n; i++) {
        __m256 s = _mm256_permutevar8x32_ps(inv, _mm256_set1_epi32((int)i));
        for (long j = 0; j < C; j += 8) {
            __m256 v = _mm256_mul_ps(_mm256_mul_ps(_mm256_loadu_ps(x + (r0 + i) * C + j), s), _mm256_loadu_ps(g + j));
            _mm256_storeu_ps(y + (r0 + i) * C + j, silu ? silu8(v) : v);
        }
    }
}

void cpu_rms_norm_rows(const float *x, float *y, long R, long C, const float *g, int silu, int threads) {
    long groups = (R + 7) / 8;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1 && R * C >= 1L << 16)
    for (long k = 0; k < groups; k++) rms_norm_8_rows(x, y, 8 * k, R - 8 * k < 8 ? R - 8 * k : 8, C, g, silu);
}
