/* Products of bfloat16 rows with float32 queries, for the store's IVF scan on CPUs without
 * bfloat16 instructions (lang_splat_vdb/scan_kernel.py builds and loads this file).
 *
 *   out[i * M + j] = sum_k float(rows[row_i * ld + k]) * Q[j * D + k]
 *
 * with row_i = idx[i] when idx is given, else i. A bfloat16 is the upper half of a float32,
 * so each row element is widened exactly (a 16-bit shift) in registers and multiplied with
 * the float32 query in float32: the products of `store._widened_products`, without writing
 * the widened rows anywhere, and without gathering indexed rows into a block first.
 *
 * With AVX2 and FMA, rows go RT at a time (4 for one or two queries, 2 for three or four,
 * else 1), and for each such tile the queries MT at a time (up to 4, or 8 for single rows):
 * at most 8 accumulators of 8 lanes, in registers, each query chunk loaded once for RT rows.
 * A tile's rows stay in the L1 cache while the query groups pass over them, so memory is
 * read once for all queries. The next tile's rows are prefetched while a tile is summed:
 * without that, one thread read rows at ~3.9 GB/s on the 2-core dev machine, with it ~7.
 * Without AVX2, plain loops.
 *
 * Sums run in another order than torch's: results agree with it to float32 rounding.
 */

#include <stdint.h>

static inline float widen1(uint16_t h) {
    union { uint32_t u; float f; } v = {(uint32_t)h << 16};
    return v.f;
}

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>

static inline __m256 widen8(const uint16_t *p) {
    __m128i h = _mm_loadu_si128((const __m128i *)p);
    return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16));
}

static inline float sum8(__m256 v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    s = _mm_add_ss(s, _mm_movehdup_ps(s));
    return _mm_cvtss_f32(s);
}

/* tile_RTxMT: rows r[0..RT) x queries q[0..MT) into out (row stride M). The arrays have the
 * tile's exact size and the loops constant bounds, so the compiler unrolls them and keeps
 * the accumulators in registers (a generic [4][8] array stayed on the stack). nx: rows to
 * prefetch a cache line (32 elements) at a time, or NULL. */
#define DEFINE_TILE(RT, MT)                                                                    \
    static void tile_##RT##x##MT(const uint16_t *const *r, const uint16_t *const *nx,          \
                                 const float *q, int64_t D, float *out, int64_t M) {           \
        __m256 acc[RT][MT];                                                                    \
        for (int a = 0; a < RT; a++)                                                           \
            for (int b = 0; b < MT; b++) acc[a][b] = _mm256_setzero_ps();                      \
        int64_t k = 0;                                                                         \
        for (; k + 8 <= D; k += 8) {                                                           \
            if (nx && (k & 31) == 0)                                                           \
                for (int a = 0; a < RT; a++) _mm_prefetch((const char *)(nx[a] + k), _MM_HINT_T0); \
            __m256 x[RT];                                                                      \
            for (int a = 0; a < RT; a++) x[a] = widen8(r[a] + k);                              \
            for (int b = 0; b < MT; b++) {                                                     \
                const __m256 qb = _mm256_loadu_ps(q + b * D + k);                              \
                for (int a = 0; a < RT; a++) acc[a][b] = _mm256_fmadd_ps(x[a], qb, acc[a][b]); \
            }                                                                                  \
        }                                                                                      \
        for (int a = 0; a < RT; a++)                                                           \
            for (int b = 0; b < MT; b++) {                                                     \
                float s = sum8(acc[a][b]);                                                     \
                for (int64_t t = k; t < D; t++) s += widen1(r[a][t]) * q[b * D + t];           \
                out[a * M + b] = s;                                                            \
            }                                                                                  \
    }

DEFINE_TILE(4, 1)
DEFINE_TILE(4, 2)
DEFINE_TILE(2, 1)
DEFINE_TILE(2, 2)
DEFINE_TILE(2, 3)
DEFINE_TILE(2, 4)
DEFINE_TILE(1, 1)
DEFINE_TILE(1, 2)
DEFINE_TILE(1, 3)
DEFINE_TILE(1, 4)
DEFINE_TILE(1, 5)
DEFINE_TILE(1, 6)
DEFINE_TILE(1, 7)
DEFINE_TILE(1, 8)

typedef void (*tile_fn)(const uint16_t *const *, const uint16_t *const *, const float *, int64_t,
                        float *, int64_t);

/* TILES[RT][MT]: the shapes the loop below asks for. */
static const tile_fn TILES[5][9] = {
    [1] = {0, tile_1x1, tile_1x2, tile_1x3, tile_1x4, tile_1x5, tile_1x6, tile_1x7, tile_1x8},
    [2] = {0, tile_2x1, tile_2x2, tile_2x3, tile_2x4},
    [4] = {0, tile_4x1, tile_4x2},
};

void lsvdb_bf16_products(const uint16_t *rows, int64_t ld, const int64_t *idx, int64_t n,
                         const float *Q, int64_t M, int64_t D, float *out) {
    const int rt = M <= 2 ? 4 : M <= 4 ? 2 : 1;
    const int g = rt == 1 ? 8 : 4;
    for (int64_t i = 0; i < n; i += rt) {
        const int left = n - i < rt ? (int)(n - i) : rt;
        const uint16_t *r[4], *nx[4];
        for (int a = 0; a < left; a++) r[a] = rows + (idx ? idx[i + a] : i + a) * ld;
        for (int a = 0; a < rt; a++) {
            const int64_t t = i + rt + a < n ? i + rt + a : n - 1;
            nx[a] = rows + (idx ? idx[t] : t) * ld;
        }
        for (int64_t j = 0; j < M; j += g) {
            const int mt = M - j < g ? (int)(M - j) : g;
            const float *q = Q + j * D;
            float *o = out + i * M + j;
            if (left == rt) {
                TILES[rt][mt](r, j == 0 ? nx : 0, q, D, o, M);
            } else { /* the last rows of all, one at a time */
                for (int a = 0; a < left; a++) TILES[1][mt](r + a, 0, q, D, o + a * M, M);
            }
        }
    }
}

int lsvdb_bf16_products_simd(void) { return 8; }

#else /* portable: the compiler vectorises what it can */

void lsvdb_bf16_products(const uint16_t *rows, int64_t ld, const int64_t *idx, int64_t n,
                         const float *Q, int64_t M, int64_t D, float *out) {
    for (int64_t i = 0; i < n; i++) {
        const uint16_t *r = rows + (idx ? idx[i] : i) * ld;
        for (int64_t j = 0; j < M; j++) {
            const float *q = Q + j * D;
            float s = 0.0f;
            for (int64_t k = 0; k < D; k++) s += widen1(r[k]) * q[k];
            out[i * M + j] = s;
        }
    }
}

int lsvdb_bf16_products_simd(void) { return 1; }

#endif
