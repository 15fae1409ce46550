/*
 * The Q-network's im2col backend, compiled: its whole forward and backward pass for K members
 * (the Python side, csweep_mj/agents/qnet.py, builds the geometry tables and calls in once per
 * pass).
 *
 * Layers (per member, per sample; activations channels-last, a map is (cells, channels)):
 *
 *   conv1: bias + products of the patches of the zero-padded observation (read in place
 *          through offset tables), channel by channel with shortcuts for a repeated obstacle
 *          grid and a one-hot channel (conv1_forward) -> max-pool -> ReLU
 *   conv2, conv3: patches -> product + bias -> ReLU
 *   fc1, fc2: product + bias -> ReLU
 *   deconv3, deconv2: product -> overlap sums onto the output cells + bias -> ReLU
 *   deconv1: product on the pooled cells -> upsampled overlap sums + bias (the Q-values)
 *
 * All other data movement is one loop, gather_rows: every output row is a bias plus the sum
 * of a fixed list of input rows (a precomputed table padded with -1). It covers the later
 * convolutions' patches, a transposed convolution's overlap sums, the upsampling folded into
 * the last one (over a task's samples at once, on transposed products), and all their
 * gradients (the same tables built the other way round). The matrix products are one
 * register-blocked kernel (gemm) with AVX2/FMA when the CPU has it (checked at import;
 * CSWEEP_QNET_PORTABLE=1 in the environment keeps the plain C), plain C otherwise; so are
 * conv1's sparse channels, max-pool, transposes, the sparse products below and the masked
 * argmax. Both give the same bits.
 *
 * Work is split into tasks of one member and a chunk of its samples (chunk_size); threads take
 * tasks from a shared counter. Every task writes its own outputs (and, backward, its own
 * gradient buffer, reduced in task order afterwards), so results are bit-identical from run to
 * run and for any number of threads. A TD pass (td) runs, in each task and on that task's
 * samples only: the double-DQN targets where asked, forward, the TD errors and their loss
 * gradient, and backward. Its loss gradient is one cell's per sample, so the last two layers'
 * backward add only the products that are not by zero (the same sums in the same order:
 * q_layer_backward_one_cell, sparse_backward).
 *
 * Each entry point starts a job: the pass's other threads start taking tasks at once and the
 * call returns, so that the caller can do other work (Python stepping the worlds); finish then
 * has the calling thread take the tasks left and waits for all. The other threads are kept
 * from pass to pass (pool_take). Pointers arrive as integers
 * (torch's data_ptr()); the Python side checks dtypes, shapes and contiguity before calling
 * and keeps every buffer alive until finish.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define HAVE_X86 1
#else
#define HAVE_X86 0
#endif

#define MIN_CHUNK 16 /* samples per task, at least (unless the pass has fewer) */
#define MAX_CHUNK 64 /* and at most */
#define MIN_TASKS 4  /* tasks a pass is split into where MIN_CHUNK allows */
#define MAX_THREADS 64

typedef ptrdiff_t idx;

/* -- matrix products ------------------------------------------------------------------------ */

/*
 * The left operand of a product: element (i, k) is base[row(i) + col(k)] with row(i) =
 * row_off[i] or i * rs and col(k) = col_off[k] or k * cs. A plain matrix has rs = K, cs = 1; a
 * transposed one rs = 1, cs = lda; offset tables read a matrix that is never stored, such as
 * the first layer's patches of a zero-padded observation.
 */
typedef struct {
    const float *base;
    idx rs, cs;
    const idx *row_off, *col_off;
} Operand;

static Operand matrix(const float *base, idx rs, idx cs) {
    Operand a = {base, rs, cs, NULL, NULL};
    return a;
}

static inline idx row_of(const Operand *a, idx i) {
    return a->row_off != NULL ? a->row_off[i] : i * a->rs;
}

static inline idx col_of(const Operand *a, idx k) {
    return a->col_off != NULL ? a->col_off[k] : k * a->cs;
}

/*
 * C (M x N) = init + A (M x K) . B (K x N), then ReLU if asked. B and C are row-major with
 * leading dimensions ldb and ldc. init is C itself (accumulate), else the bias row (length N),
 * else zero. Every element is its init plus the products in increasing k, one fused
 * multiply-add each, whichever path computes it.
 */
typedef void (*gemm_fn)(idx M, idx N, idx K, Operand a, const float *B, idx ldb, float *C,
                        idx ldc, const float *bias, int accumulate, int relu);

static void gemm_columns_plain(idx M, idx j0, idx N, idx K, const Operand *a, const float *B,
                               idx ldb, float *C, idx ldc, const float *bias, int accumulate,
                               int relu) {
    for (idx i = 0; i < M; i++) {
        const float *row = a->base + row_of(a, i);
        for (idx j = j0; j < N; j++) {
            float s = accumulate ? C[i * ldc + j] : bias != NULL ? bias[j] : 0.0f;
            for (idx k = 0; k < K; k++) {
                s = fmaf(row[col_of(a, k)], B[k * ldb + j], s);
            }
            C[i * ldc + j] = relu && !(s > 0.0f) ? 0.0f : s;
        }
    }
}

static void gemm_plain(idx M, idx N, idx K, Operand a, const float *B, idx ldb, float *C,
                       idx ldc, const float *bias, int accumulate, int relu) {
    gemm_columns_plain(M, 0, N, K, &a, B, ldb, C, ldc, bias, accumulate, relu);
}

#if HAVE_X86
#define MR 6 /* rows per register block: 12 accumulators of 8 floats, 16 columns */

/* Rows [i0, i0 + rows) and 16 columns of C (B and C already offset to the columns). */
__attribute__((target("avx2,fma"), always_inline)) static inline void block_avx2(
    const int rows, idx i0, idx K, const Operand *a, const float *B, idx ldb, float *C,
    idx ldc, const float *bias, int accumulate, int relu) {
    __m256 c[MR][2];
    const float *row[MR];
    for (int r = 0; r < rows; r++) {
        row[r] = a->base + row_of(a, i0 + r);
        const float *init = accumulate ? C + r * ldc : bias;
        c[r][0] = init != NULL ? _mm256_loadu_ps(init) : _mm256_setzero_ps();
        c[r][1] = init != NULL ? _mm256_loadu_ps(init + 8) : _mm256_setzero_ps();
    }
    for (idx k = 0; k < K; k++) {
        const idx col = col_of(a, k);
        const __m256 b0 = _mm256_loadu_ps(B + k * ldb);
        const __m256 b1 = _mm256_loadu_ps(B + k * ldb + 8);
        for (int r = 0; r < rows; r++) {
            const __m256 x = _mm256_broadcast_ss(row[r] + col);
            c[r][0] = _mm256_fmadd_ps(x, b0, c[r][0]);
            c[r][1] = _mm256_fmadd_ps(x, b1, c[r][1]);
        }
    }
    for (int r = 0; r < rows; r++) {
        if (relu) {
            c[r][0] = _mm256_max_ps(c[r][0], _mm256_setzero_ps());
            c[r][1] = _mm256_max_ps(c[r][1], _mm256_setzero_ps());
        }
        _mm256_storeu_ps(C + r * ldc, c[r][0]);
        _mm256_storeu_ps(C + r * ldc + 8, c[r][1]);
    }
}

__attribute__((target("avx2,fma"))) static void gemm_avx2(idx M, idx N, idx K, Operand a,
                                                         const float *B, idx ldb, float *C,
                                                         idx ldc, const float *bias,
                                                         int accumulate, int relu) {
    idx j = 0;
    for (; j + 16 <= N; j += 16) {
        const float *bias_j = bias != NULL ? bias + j : NULL;
        idx i = 0;
        for (; i + MR <= M; i += MR) {
            block_avx2(MR, i, K, &a, B + j, ldb, C + i * ldc + j, ldc, bias_j, accumulate, relu);
        }
        float *c = C + i * ldc + j;
        switch (M - i) {
#define TAIL(rows) \
    case rows: block_avx2(rows, i, K, &a, B + j, ldb, c, ldc, bias_j, accumulate, relu); break;
            TAIL(5) TAIL(4) TAIL(3) TAIL(2) TAIL(1)
#undef TAIL
            default: break;
        }
    }
    if (j < N) {
        gemm_columns_plain(M, j, N, K, &a, B, ldb, C, ldc, bias, accumulate, relu);
    }
}
#endif

static gemm_fn gemm = gemm_plain;

/* -- data movement -------------------------------------------------------------------------- */

/*
 * Copies and clears of a few dozen floats (a map row, an image row), inline: a library call
 * for each of them cost more than the copy (blocks of constant size compile to moves).
 */
static inline void copy_floats(float *dst, const float *src, idx n) {
    idx i = 0;
    for (; i + 8 <= n; i += 8) {
        memcpy(dst + i, src + i, 8 * sizeof(float));
    }
    for (; i < n; i++) {
        dst[i] = src[i];
    }
}

static inline void zero_floats(float *dst, idx n) {
    static const float zeros[8] = {0.0f};
    idx i = 0;
    for (; i + 8 <= n; i += 8) {
        memcpy(dst + i, zeros, 8 * sizeof(float));
    }
    for (; i < n; i++) {
        dst[i] = 0.0f;
    }
}

/* Whether x[0 .. n) are all zero (either sign), without a branch per value. */
static inline int all_zero(const float *x, idx n) {
    uint32_t bits = 0;
    for (idx i = 0; i < n; i++) {
        uint32_t u;
        memcpy(&u, x + i, sizeof(u));
        bits |= u & 0x7fffffffu;
    }
    return bits == 0;
}

typedef struct {
    const int32_t *entries; /* (rows, width), padded with -1 */
    idx width;
} Table;

/*
 * One map: dst[j, :] = bias + sum over the table's entries e of row j of src[e, :], skipping
 * padding (no bias: bias == NULL), then ReLU if asked. Rows have row_len values.
 */
static void gather_rows(float *dst, const float *src, Table table, idx n_rows, idx row_len,
                        const float *bias, int relu) {
    const idx width = table.width;
    if (row_len == 1) {
        for (idx j = 0; j < n_rows; j++) {
            const int32_t *e = table.entries + j * width;
            float total = bias != NULL ? bias[0] : 0.0f;
            for (idx i = 0; i < width; i++) {
                if (e[i] >= 0) {
                    total += src[e[i]];
                }
            }
            dst[j] = relu && !(total > 0.0f) ? 0.0f : total;
        }
        return;
    }
    for (idx j = 0; j < n_rows; j++) {
        const int32_t *e = table.entries + j * width;
        float *out = dst + j * row_len;
        if (width == 1 && bias == NULL && !relu) {
            /* A plain gather of one row (a convolution's patches). */
            if (e[0] >= 0) {
                copy_floats(out, src + (idx)e[0] * row_len, row_len);
            } else {
                zero_floats(out, row_len);
            }
            continue;
        }
        if (bias != NULL) {
            copy_floats(out, bias, row_len);
        } else {
            zero_floats(out, row_len);
        }
        for (idx i = 0; i < width; i++) {
            if (e[i] < 0) {
                continue;
            }
            const float *row = src + (idx)e[i] * row_len;
            for (idx c = 0; c < row_len; c++) {
                out[c] += row[c];
            }
        }
        if (relu) {
            for (idx c = 0; c < row_len; c++) {
                out[c] = out[c] > 0.0f ? out[c] : 0.0f;
            }
        }
    }
}

/*
 * Kernel = stride pooling of one (height, width, channels) map into dst, keeping the position
 * (cell * channels + channel) of each maximum: the first in row-major window order; NaN wins,
 * as in torch.
 */
typedef void (*maxpool_fn)(float *dst, int32_t *argmax, const float *src, idx height,
                           idx width, idx channels, idx pool);

static void maxpool_plain(float *dst, int32_t *argmax, const float *src, idx height, idx width,
                          idx channels, idx pool) {
    const idx h_out = height / pool, w_out = width / pool;
    for (idx oy = 0; oy < h_out; oy++) {
        for (idx ox = 0; ox < w_out; ox++) {
            const idx first = (oy * pool * width + ox * pool) * channels;
            for (idx c = 0; c < channels; c++) {
                dst[c] = src[first + c];
                argmax[c] = (int32_t)(first + c);
            }
            for (idx dy = 0; dy < pool; dy++) {
                for (idx dx = (dy == 0); dx < pool; dx++) {
                    const idx cell = (oy * pool + dy) * width + ox * pool + dx;
                    const float *row = src + cell * channels;
                    for (idx c = 0; c < channels; c++) {
                        /* !(v <= best): larger values win, and so does NaN. */
                        const int wins = !(row[c] <= dst[c]);
                        dst[c] = wins ? row[c] : dst[c];
                        argmax[c] = wins ? (int32_t)(cell * channels + c) : argmax[c];
                    }
                }
            }
            dst += channels;
            argmax += channels;
        }
    }
}

#if HAVE_X86
/* The same, eight channels at a time where the channels come in eights. */
__attribute__((target("avx2,fma"))) static void maxpool_avx2(float *dst, int32_t *argmax,
                                                            const float *src, idx height,
                                                            idx width, idx channels, idx pool) {
    if (channels % 8 != 0) {
        maxpool_plain(dst, argmax, src, height, width, channels, pool);
        return;
    }
    const idx h_out = height / pool, w_out = width / pool;
    const __m256i lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for (idx oy = 0; oy < h_out; oy++) {
        for (idx ox = 0; ox < w_out; ox++) {
            const idx first = (oy * pool * width + ox * pool) * channels;
            for (idx c = 0; c < channels; c += 8) {
                __m256 best = _mm256_loadu_ps(src + first + c);
                __m256i at = _mm256_add_epi32(_mm256_set1_epi32((int32_t)(first + c)), lanes);
                for (idx dy = 0; dy < pool; dy++) {
                    for (idx dx = (dy == 0); dx < pool; dx++) {
                        const idx cell = (oy * pool + dy) * width + ox * pool + dx;
                        const __m256 v = _mm256_loadu_ps(src + cell * channels + c);
                        const __m256 wins = _mm256_cmp_ps(v, best, _CMP_NLE_UQ);
                        const __m256i here = _mm256_add_epi32(
                            _mm256_set1_epi32((int32_t)(cell * channels + c)), lanes);
                        best = _mm256_blendv_ps(best, v, wins);
                        at = _mm256_castps_si256(_mm256_blendv_ps(
                            _mm256_castsi256_ps(at), _mm256_castsi256_ps(here), wins));
                    }
                }
                _mm256_storeu_ps(dst + c, best);
                _mm256_storeu_si256((__m256i *)(argmax + c), at);
            }
            dst += channels;
            argmax += channels;
        }
    }
}
#endif

static maxpool_fn maxpool = maxpool_plain;

static void relu_grad(float *grad, const float *activation, idx n) {
    for (idx i = 0; i < n; i++) {
        grad[i] = activation[i] > 0.0f ? grad[i] : 0.0f;
    }
}

/*
 * out (cols) = the sum over rows of m (rows x cols), in row order; a single column in eight
 * interleaved partial sums (a fixed order too), which do not wait on each other.
 */
static void column_sums(float *out, const float *m, idx rows, idx cols) {
    if (cols == 1) {
        float part[8] = {0.0f};
        idx i = 0;
        for (; i + 8 <= rows; i += 8) {
            for (int r = 0; r < 8; r++) {
                part[r] += m[i + r];
            }
        }
        float total = 0.0f;
        for (int r = 0; r < 8; r++) {
            total += part[r];
        }
        for (; i < rows; i++) {
            total += m[i];
        }
        out[0] = total;
        return;
    }
    memset(out, 0, (size_t)cols * sizeof(float));
    for (idx i = 0; i < rows; i++) {
        for (idx j = 0; j < cols; j++) {
            out[j] += m[i * cols + j];
        }
    }
}

/* dst (cols x rows) = src (rows x cols) transposed. */
typedef void (*transpose_fn)(float *dst, const float *src, idx rows, idx cols);

/* Rows [i0, rows) and columns [j0, cols), and columns [0, j0) of rows [i0, rows). */
static void transpose_rest(float *dst, const float *src, idx rows, idx cols, idx i0, idx j0) {
    for (idx i = 0; i < rows; i++) {
        for (idx j = i < i0 ? j0 : 0; j < cols; j++) {
            dst[j * rows + i] = src[i * cols + j];
        }
    }
}

static void transpose_plain(float *dst, const float *src, idx rows, idx cols) {
    transpose_rest(dst, src, rows, cols, 0, 0);
}

#if HAVE_X86
/* Blocks of 8 x 8 in registers, the edges element by element. */
__attribute__((target("avx2,fma"))) static void transpose_avx2(float *dst, const float *src,
                                                              idx rows, idx cols) {
    const idx rows8 = rows - rows % 8, cols8 = cols - cols % 8;
    for (idx i = 0; i < rows8; i += 8) {
        for (idx j = 0; j < cols8; j += 8) {
            __m256 r[8], t[8];
            for (int k = 0; k < 8; k++) {
                r[k] = _mm256_loadu_ps(src + (i + k) * cols + j);
            }
            for (int k = 0; k < 8; k += 2) {
                t[k] = _mm256_unpacklo_ps(r[k], r[k + 1]);
                t[k + 1] = _mm256_unpackhi_ps(r[k], r[k + 1]);
            }
            for (int k = 0; k < 8; k += 4) {
                r[k] = _mm256_shuffle_ps(t[k], t[k + 2], _MM_SHUFFLE(1, 0, 1, 0));
                r[k + 1] = _mm256_shuffle_ps(t[k], t[k + 2], _MM_SHUFFLE(3, 2, 3, 2));
                r[k + 2] = _mm256_shuffle_ps(t[k + 1], t[k + 3], _MM_SHUFFLE(1, 0, 1, 0));
                r[k + 3] = _mm256_shuffle_ps(t[k + 1], t[k + 3], _MM_SHUFFLE(3, 2, 3, 2));
            }
            for (int k = 0; k < 4; k++) {
                _mm256_storeu_ps(dst + (j + k) * rows + i,
                                 _mm256_permute2f128_ps(r[k], r[k + 4], 0x20));
                _mm256_storeu_ps(dst + (j + k + 4) * rows + i,
                                 _mm256_permute2f128_ps(r[k], r[k + 4], 0x31));
            }
        }
    }
    transpose_rest(dst, src, rows, cols, rows8, cols8);
}
#endif

static transpose_fn transpose = transpose_plain;

/* -- the network ---------------------------------------------------------------------------- */

enum {
    W1, B1, W2, B2, W3, B3, WF1, BF1, WF2, BF2, WD3, BD3, WD2, BD2, WD1, BD1, N_SLOTS
};

enum { T_G2, T_S2, T_G3, T_S3, T_G1D, T_S1D, N_TABLES };

/*
 * One convolution's geometry. Its patches are (out_cells * taps) rows of c_in values; the
 * transposed convolution that mirrors it maps (out_cells, c_out) maps back to (in_cells, c_in).
 */
typedef struct {
    idx in_cells, c_in;    /* its input map */
    idx out_cells, c_out;  /* its output map */
    idx taps;              /* k * k */
    Table gather;          /* per patch row: the input cell it reads */
    Table scatter;         /* per input cell: the patch rows that read it */
} Conv;

/* Spare floats for deconv_forward's sums over the samples at once (one output channel). */
static idx deconv_spare(const Conv *c, idx ns) {
    return ns * (c->out_cells * c->taps + c->in_cells + 1);
}

#define N_DIMS 22

typedef struct {
    idx c0, c1, c2, c3, fc;     /* channels in, after conv1, conv2, conv3; fc units */
    idx n0, n1, n2, n3, n4;     /* cells: input, conv1 out, pooled, conv2 out, conv3 out */
    idx h1, w1, pool;           /* conv1's output side and the pool */
    idx t1, t2, t3;             /* taps (k * k) of conv1, conv2, conv3 */
    idx n_params;
    idx h0, w0, k1, s1, p1;     /* the input's side; conv1's kernel, stride and padding */
    idx hp, wp;                 /* the input's side with conv1's zero padding */
    idx *tap_off;               /* (c0 * t1): offset of each conv1 patch entry in a padded image,
                                   channel by channel */
    idx *cell_off;              /* (n1): offset of each conv1 output cell's first tap */
    Table spread;               /* per padded-image cell (hp * wp): the (output cell, tap) pairs
                                   of conv1 that read it, as (cell * c1, tap * c0 * c1) */
    idx offset[N_SLOTS];
    Conv conv2, conv3;          /* deconv2 and deconv3 run them the other way round */
    Conv up1;                   /* deconv1 the other way round: grid (1 channel) -> pooled cells */
} Net;

/* Saved activations of one sample, in floats (an int32 argmax counts as one float). */
enum {
    S_IMAGE, S_ARGMAX1, S_H1, S_PATCHES2, S_H2, S_PATCHES3, S_H3, S_F1, S_F2, S_H6, S_H7,
    N_SAVED
};

static void saved_sizes(const Net *n, idx sizes[N_SAVED]) {
    sizes[S_IMAGE] = n->c0 * n->hp * n->wp;
    sizes[S_ARGMAX1] = n->n2 * n->c1;
    sizes[S_H1] = n->n2 * n->c1;
    sizes[S_PATCHES2] = n->n3 * n->t2 * n->c1;
    sizes[S_H2] = n->n3 * n->c2;
    sizes[S_PATCHES3] = n->n4 * n->t3 * n->c2;
    sizes[S_H3] = n->n4 * n->c3;
    sizes[S_F1] = n->fc;
    sizes[S_F2] = n->n4 * n->c3;
    sizes[S_H6] = n->n3 * n->c2;
    sizes[S_H7] = n->n2 * n->c1;
}

static idx saved_per_sample(const Net *n) {
    idx sizes[N_SAVED], total = 0;
    saved_sizes(n, sizes);
    for (int i = 0; i < N_SAVED; i++) {
        total += sizes[i];
    }
    return total;
}

/* Per-sample temporaries of a pass (floats): the largest of the forward and backward sets. */
static idx scratch_per_sample(const Net *n) {
    const idx forward = n->n1 * n->c1 + n->n4 * n->t3 * n->c2 + n->n3 * n->t2 * n->c1 +
                        n->n2 * n->t1 + deconv_spare(&n->up1, 1);
    const idx backward = n->n2 * n->t1 + 2 * n->n2 * n->c1 + n->n3 * n->t2 * n->c1 +
                         2 * n->n3 * n->c2 + n->n4 * n->t3 * n->c2 + 2 * n->n4 * n->c3 +
                         n->fc + n->n1 * n->c1;
    return forward > backward ? forward : backward;
}

/* The weights the backward pass multiplies by transposed, in the order they are stored. */
enum { X_WD1, X_WD2, X_WD3, X_WF2, X_WF1, X_W3, X_W2, N_TRANSPOSED };

/* Transposed weight i: its parameter slot and the (rows, cols) of the weight itself. */
static void transposed_shape(const Net *n, int i, int *slot, idx *rows, idx *cols) {
    const idx flat = n->n4 * n->c3;
    const int slots[N_TRANSPOSED] = {WD1, WD2, WD3, WF2, WF1, W3, W2};
    const idx r[N_TRANSPOSED] = {n->c1, n->c2, n->c3, n->fc, flat, n->t3 * n->c2, n->t2 * n->c1};
    const idx c[N_TRANSPOSED] = {n->t1, n->t2 * n->c1, n->t3 * n->c2, flat, n->fc, n->c3, n->c2};
    *slot = slots[i];
    *rows = r[i];
    *cols = c[i];
}

/* Floats of all transposed weights. */
static idx transposed_size(const Net *n) {
    idx total = 0;
    for (int i = 0; i < N_TRANSPOSED; i++) {
        int slot;
        idx rows, cols;
        transposed_shape(n, i, &slot, &rows, &cols);
        total += rows * cols;
    }
    return total;
}

/* Each transposed weight of member parameters p into wt, and where each one starts (at). */
static void transpose_weights(const Net *n, const float *p, float *wt,
                              const float *at[N_TRANSPOSED]) {
    for (int i = 0; i < N_TRANSPOSED; i++) {
        int slot;
        idx rows, cols;
        transposed_shape(n, i, &slot, &rows, &cols);
        transpose(wt, p + n->offset[slot], rows, cols);
        at[i] = wt;
        wt += rows * cols;
    }
}

typedef struct {
    float *at[N_SAVED];
} SavedView;

/* The saved activations of samples [s0, ...) of one member's block of n_samples samples. */
static SavedView saved_view(const Net *n, float *block, idx n_samples, idx s0) {
    idx sizes[N_SAVED];
    saved_sizes(n, sizes);
    SavedView v;
    float *p = block;
    for (int i = 0; i < N_SAVED; i++) {
        v.at[i] = p + s0 * sizes[i];
        p += n_samples * sizes[i];
    }
    return v;
}

/*
 * One step of Adam on the K members' parameters (torch.optim.Adam with fused=True, without
 * weight decay, amsgrad or maximize), with its rounding: that kernel takes the flattened
 * (K, P) parameters eight at a time from the first and the last K*P mod 8 one by one, and the
 * two ways round the second moment's sum differently. Scalars are its (float) roundings of
 * the double coefficients.
 */
typedef struct {
    float *exp_avg, *exp_avg_sq; /* (K, P), updated in place */
    float lerp_weight;           /* 1 - beta1 */
    float beta2, one_minus_beta2;
    float bias_correction2_sqrt; /* sqrt(1 - beta2^t) */
    float eps;
    float step_size;             /* lr / (1 - beta1^t) */
    idx vector_end;              /* K*P rounded down to a multiple of 8 */
} Adam;

typedef void (*adam_fn)(const Adam *a, float *param, const float *grad, idx first, idx count);

/* The first moment: exp_avg.lerp_(grad, 1 - beta1), torch's two-sided form. */
static inline float adam_lerp(const Adam *a, float m, float g) {
    return fabsf(a->lerp_weight) < 0.5f ? fmaf(a->lerp_weight, g - m, m)
                                        : fmaf(a->lerp_weight - 1.0f, g - m, g);
}

/* Elements [first, first + count) of the flattened parameters (param, grad at first). */
static void adam_plain(const Adam *a, float *param, const float *grad, idx first, idx count) {
    for (idx i = 0; i < count; i++) {
        const idx at = first + i;
        const float g = grad[i];
        const float m = adam_lerp(a, a->exp_avg[at], g);
        const float v = at < a->vector_end
                            ? fmaf(a->one_minus_beta2 * g, g, a->exp_avg_sq[at] * a->beta2)
                            : fmaf(a->exp_avg_sq[at], a->beta2, a->one_minus_beta2 * g * g);
        a->exp_avg[at] = m;
        a->exp_avg_sq[at] = v;
        const float denom = sqrtf(v) / a->bias_correction2_sqrt + a->eps;
        param[i] = param[i] + (-a->step_size * m) / denom;
    }
}

#if HAVE_X86
/* The same values, eight at a time where the kernel takes eight. */
__attribute__((target("avx2,fma"))) static void adam_avx2(const Adam *a, float *param,
                                                         const float *grad, idx first,
                                                         idx count) {
    const __m256 weight = _mm256_set1_ps(a->lerp_weight), beta2 = _mm256_set1_ps(a->beta2);
    const __m256 one_minus_beta2 = _mm256_set1_ps(a->one_minus_beta2);
    const __m256 correction = _mm256_set1_ps(a->bias_correction2_sqrt);
    const __m256 eps = _mm256_set1_ps(a->eps), step = _mm256_set1_ps(-a->step_size);
    idx i = 0;
    if (fabsf(a->lerp_weight) < 0.5f) {
        for (; i + 8 <= count && first + i + 8 <= a->vector_end; i += 8) {
            float *m_at = a->exp_avg + first + i, *v_at = a->exp_avg_sq + first + i;
            const __m256 g = _mm256_loadu_ps(grad + i), m0 = _mm256_loadu_ps(m_at);
            const __m256 m = _mm256_fmadd_ps(weight, _mm256_sub_ps(g, m0), m0);
            const __m256 v = _mm256_fmadd_ps(_mm256_mul_ps(one_minus_beta2, g), g,
                                             _mm256_mul_ps(_mm256_loadu_ps(v_at), beta2));
            _mm256_storeu_ps(m_at, m);
            _mm256_storeu_ps(v_at, v);
            const __m256 denom = _mm256_add_ps(_mm256_div_ps(_mm256_sqrt_ps(v), correction), eps);
            const __m256 change = _mm256_div_ps(_mm256_mul_ps(step, m), denom);
            _mm256_storeu_ps(param + i, _mm256_add_ps(_mm256_loadu_ps(param + i), change));
        }
    }
    adam_plain(a, param + i, grad + i, first + i, count - i);
}
#endif

static adam_fn adam_step = adam_plain;

/*
 * The first cell with the highest value among a row's free cells (NaN counts as -inf; with
 * every free value -inf, the first free cell), or -1 when no cell is free.
 */
typedef idx (*row_argmax_fn)(const float *row, const uint8_t *free_row, idx cells);

static idx row_argmax_plain(const float *row, const uint8_t *free_row, idx cells) {
    idx best = -1;
    float best_value = -INFINITY;
    for (idx c = 0; c < cells; c++) {
        if (!free_row[c]) {
            continue;
        }
        const float value = isnan(row[c]) ? -INFINITY : row[c];
        if (best < 0 || value > best_value) {
            best = c;
            best_value = value;
        }
    }
    return best;
}

#if HAVE_X86
/* Eight cells' values with NaN and occupied cells made -inf, and which of them are free. */
__attribute__((target("avx2,fma"), always_inline)) static inline __m256 usable8(
    const float *row, const uint8_t *free_row, __m256 *free8) {
    int64_t bytes;
    memcpy(&bytes, free_row, sizeof(bytes));
    const __m256i flags = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(bytes));
    *free8 = _mm256_castsi256_ps(_mm256_cmpgt_epi32(flags, _mm256_setzero_si256()));
    const __m256 v = _mm256_loadu_ps(row);
    const __m256 usable = _mm256_and_ps(*free8, _mm256_cmp_ps(v, v, _CMP_ORD_Q));
    return _mm256_blendv_ps(_mm256_set1_ps(-INFINITY), v, usable);
}

/* The same in two passes, eight cells at a time: the highest free value, then its first cell. */
__attribute__((target("avx2,fma"))) static idx row_argmax_avx2(const float *row,
                                                             const uint8_t *free_row,
                                                             idx cells) {
    const idx whole = cells - cells % 8;
    __m256 best8 = _mm256_set1_ps(-INFINITY), free8, any8 = _mm256_setzero_ps();
    for (idx c = 0; c < whole; c += 8) {
        best8 = _mm256_max_ps(best8, usable8(row + c, free_row + c, &free8));
        any8 = _mm256_or_ps(any8, free8);
    }
    float lanes[8];
    _mm256_storeu_ps(lanes, best8);
    float best_value = -INFINITY;
    int any_free = _mm256_movemask_ps(any8) != 0;
    for (int i = 0; i < 8; i++) {
        best_value = lanes[i] > best_value ? lanes[i] : best_value;
    }
    for (idx c = whole; c < cells; c++) {
        if (free_row[c]) {
            any_free = 1;
            best_value = row[c] > best_value ? row[c] : best_value; /* NaN compares false */
        }
    }
    if (!any_free) {
        return -1;
    }
    const __m256 target = _mm256_set1_ps(best_value);
    for (idx c = 0; c < whole; c += 8) {
        const __m256 v = usable8(row + c, free_row + c, &free8);
        const __m256 equal = _mm256_cmp_ps(v, target, _CMP_EQ_OQ);
        const int hits = _mm256_movemask_ps(_mm256_and_ps(free8, equal));
        if (hits != 0) {
            return c + __builtin_ctz((unsigned)hits);
        }
    }
    for (idx c = whole; c < cells; c++) {
        const float value = isnan(row[c]) ? -INFINITY : row[c];
        if (free_row[c] && value == best_value) {
            return c;
        }
    }
    return -1; /* not reached: some free cell holds the highest value */
}
#endif

static row_argmax_fn row_argmax = row_argmax_plain;

/*
 * A TD pass's targets left to the pass (double DQN): y = offset + Q(s', b; theta^-) with b the
 * first best free cell of Q(s', .; theta) (row_argmax). Member k's row j of the values is at
 * k * member_stride + j * n0 floats.
 */
typedef struct {
    const float *offset;          /* (K, N) */
    const float *online, *target; /* Q(s', .; theta), Q(s', .; theta^-) */
    idx online_stride, target_stride;
    const uint8_t *free;          /* (K, N, n0) free cells of s' */
} Bootstrap;

typedef struct {
    const Net *net;
    const float **params;  /* K members' P parameters each */
    const float *obs;      /* (G, N, c0, n0) */
    float *q;              /* (K, N, n0) */
    float *saved;          /* K blocks of N samples, or NULL */
    float *grad_q;         /* (K, N, n0): read by backward, written first by a TD pass */
    float *grad;           /* (K, P) */
    float *partial;        /* (tasks, P): gradients of every task but each member's first */
    /* A TD pass (td): its batch's actions and targets and its TD errors. */
    const int64_t *actions; /* (K, N) */
    const float *targets;   /* (K, N), or NULL: */
    Bootstrap bootstrap;    /* the targets to compute */
    float *td;              /* (K, N) */
    Adam *adam;             /* a TD pass's parameter step, or NULL */
    idx members, groups, samples, chunk, chunks;
    int backward;
    int td_pass;
    int n_threads;
    float *workspace;      /* n_threads slices of thread_floats, then the partial gradients */
    int next_task;         /* the shared counter */
} Pass;

typedef struct {
    Pass *pass;
    float *scratch;        /* this thread's slice of the workspace */
} Worker;

/* out = relu(patches . w + bias) of ns input maps, the patches gathered into patches. */
static void conv_forward(const Conv *c, idx ns, const float *in, const float *w,
                         const float *bias, float *patches, float *out) {
    const idx k = c->taps * c->c_in;
    for (idx b = 0; b < ns; b++) {
        gather_rows(patches + b * c->out_cells * k, in + b * c->in_cells * c->c_in, c->gather,
                    c->out_cells * c->taps, c->c_in, NULL, 0);
    }
    gemm(ns * c->out_cells, c->c_out, k, matrix(patches, k, 1), w, c->c_out, out, c->c_out, bias,
         0, 1);
}

/*
 * The transposed convolution mirroring c on ns (out_cells, c_out) maps h: the products h . w
 * (into prod), then each input cell the bias plus the products that land on it, ReLU if asked.
 *
 * With one output channel (the Q-values) and spare space (deconv_spare floats), the sums run
 * over the ns samples at once, on the products transposed to (out_cells * k, ns): each a
 * row of the samples' values, in the same order as one sample at a time (a scalar sum per
 * cell was a tenth of a forward pass).
 */
static void deconv_forward(const Conv *c, idx ns, const float *h, const float *w,
                           const float *bias, int relu, float *prod, float *out, float *spare) {
    const idx k = c->taps * c->c_in;
    gemm(ns * c->out_cells, k, c->c_out, matrix(h, c->c_out, 1), w, k, prod, k, NULL, 0, 0);
    if (c->c_in == 1 && spare != NULL) {
        float *prod_t = spare, *out_t = prod_t + ns * c->out_cells * k;
        float *bias_t = out_t + ns * c->in_cells;
        transpose(prod_t, prod, ns, c->out_cells * k);
        for (idx b = 0; b < ns; b++) {
            bias_t[b] = bias != NULL ? bias[0] : 0.0f;
        }
        gather_rows(out_t, prod_t, c->scatter, c->in_cells, ns, bias_t, relu);
        transpose(out, out_t, c->in_cells, ns);
        return;
    }
    for (idx b = 0; b < ns; b++) {
        gather_rows(out + b * c->in_cells * c->c_in, prod + b * c->out_cells * k, c->scatter,
                    c->in_cells, c->c_in, bias, relu);
    }
}

/*
 * The gradients of a product layer out = relu(in . w + b) over rows rows: grad (of out, made
 * the gradient before the ReLU in place; no ReLU when out is NULL), then the bias (if g_b),
 * the weight and the input: grad_in = grad . w^T with w_t = w^T.
 */
static void dense_backward(idx rows, idx k, idx n_out, const float *in, const float *out,
                           float *grad, const float *w_t, float *g_w, float *g_b,
                           float *grad_in) {
    if (out != NULL) {
        relu_grad(grad, out, rows * n_out);
    }
    if (g_b != NULL) {
        column_sums(g_b, grad, rows, n_out);
    }
    gemm(k, n_out, rows, matrix(in, 1, k), grad, n_out, g_w, n_out, NULL, 0, 0);
    gemm(rows, k, n_out, matrix(grad, n_out, 1), w_t, k, grad_in, k, NULL, 0, 0);
}

/* conv_forward's gradients: grad (of out) -> bias, weight, and grad_in (of in) via gpatch. */
static void conv_backward(const Conv *c, idx ns, const float *patches, const float *out,
                          float *grad, const float *w_t, float *g_w, float *g_b, float *gpatch,
                          float *grad_in) {
    const idx k = c->taps * c->c_in;
    dense_backward(ns * c->out_cells, k, c->c_out, patches, out, grad, w_t, g_w, g_b, gpatch);
    for (idx b = 0; b < ns; b++) {
        gather_rows(grad_in + b * c->in_cells * c->c_in, gpatch + b * c->out_cells * k,
                    c->scatter, c->in_cells, c->c_in, NULL, 0);
    }
}

/*
 * dense_backward's two products (no ReLU, no bias) for a gradient made mostly of zero blocks
 * of `block` values: g_w (k x n_out) = in^T . grad and grad_in = grad . w^T over the blocks
 * that are not all zero, each value's products in the dense order (by row, by column),
 * leaving out only products by zero. A TD pass's second-to-last layer: its gradient comes
 * from one cell per sample.
 */
typedef void (*sparse_backward_fn)(idx rows, idx k, idx n_out, idx block, const float *in,
                                   const float *grad, const float *w_t, float *g_w,
                                   float *grad_in);

#define SPARSE_BACKWARD_LOOP                                                                \
    zero_floats(g_w, k * n_out);                                                            \
    for (idx r = 0; r < rows; r++) {                                                        \
        const float *x = in + r * k, *gr = grad + r * n_out;                                \
        float *gi = grad_in + r * k;                                                        \
        zero_floats(gi, k);                                                                 \
        for (idx j0 = 0; j0 < n_out; j0 += block) {                                         \
            if (all_zero(gr + j0, block)) {                                                 \
                continue;                                                                   \
            }                                                                               \
            for (idx i = 0; i < k; i++) {                                                   \
                float *to = g_w + i * n_out + j0;                                           \
                for (idx j = 0; j < block; j++) {                                           \
                    to[j] = fmaf(x[i], gr[j0 + j], to[j]);                                  \
                }                                                                           \
            }                                                                               \
            for (idx j = j0; j < j0 + block; j++) {                                         \
                const float *w = w_t + j * k;                                               \
                for (idx i = 0; i < k; i++) {                                               \
                    gi[i] = fmaf(gr[j], w[i], gi[i]);                                       \
                }                                                                           \
            }                                                                               \
        }                                                                                   \
    }

static void sparse_backward_plain(idx rows, idx k, idx n_out, idx block, const float *in,
                                  const float *grad, const float *w_t, float *g_w,
                                  float *grad_in) {
    SPARSE_BACKWARD_LOOP
}

#if HAVE_X86
/* The same loops, which the compiler vectorises with fused multiply-adds (the same bits). */
__attribute__((target("avx2,fma"))) static void sparse_backward_avx2(
    idx rows, idx k, idx n_out, idx block, const float *in, const float *grad, const float *w_t,
    float *g_w, float *grad_in) {
    SPARSE_BACKWARD_LOOP
}
#endif
#undef SPARSE_BACKWARD_LOOP

static sparse_backward_fn sparse_backward = sparse_backward_plain;

/*
 * deconv_forward's gradients, from grad (of its output, after any ReLU's gradient): bias,
 * weight, and grad_h (of h) via the gathered product gradients gprod; `sparse` where grad is
 * mostly zero (sparse_backward).
 */
static void deconv_backward(const Conv *c, idx ns, const float *h, const float *grad,
                            const float *w_t, float *g_w, float *g_b, float *gprod,
                            float *grad_h, int sparse) {
    const idx k = c->taps * c->c_in;
    column_sums(g_b, grad, ns * c->in_cells, c->c_in);
    for (idx b = 0; b < ns; b++) {
        gather_rows(gprod + b * c->out_cells * k, grad + b * c->in_cells * c->c_in, c->gather,
                    c->out_cells * c->taps, c->c_in, NULL, 0);
    }
    if (sparse) {
        sparse_backward(ns * c->out_cells, c->c_out, k, c->c_in, h, gprod, w_t, g_w, grad_h);
    } else {
        dense_backward(ns * c->out_cells, c->c_out, k, h, NULL, gprod, w_t, g_w, NULL, grad_h);
    }
}

/*
 * deconv_backward of the Q-value layer (n->up1) where each sample's Q-value gradient is zero
 * but at one cell (a TD pass: its action). Only the products that reach that cell have a
 * gradient, each the cell's own; the weight and feature gradients add those alone, in the
 * order of the dense products (by sample, then pooled cell, then tap), leaving out only
 * products by zero. Values as deconv_backward's for finite features and weights.
 */
static void q_layer_backward_one_cell(const Net *n, idx ns, const float *h, const float *grad_q,
                                      const int64_t *cells, const float *w_t, float *g_w,
                                      float *g_b, float *grad_h) {
    const Conv *c = &n->up1;
    const idx k = c->taps, channels = c->c_out, width = c->scatter.width;
    column_sums(g_b, grad_q, ns * c->in_cells, 1);
    zero_floats(g_w, channels * k);
    zero_floats(grad_h, ns * c->out_cells * channels);
    for (idx b = 0; b < ns; b++) {
        const idx cell = (idx)cells[b];
        /* The gathered gradient of each product on the cell: 0 + that cell's, as the sum. */
        const float value = 0.0f + grad_q[b * c->in_cells + cell];
        const int32_t *e = c->scatter.entries + cell * width;
        for (idx i = 0; i < width && e[i] >= 0; i++) {
            const idx row = b * c->out_cells + e[i] / k, tap = e[i] % k;
            const float *features = h + row * channels;
            const float *weights = w_t + tap * channels;
            float *to = grad_h + row * channels;
            for (idx ch = 0; ch < channels; ch++) {
                g_w[ch * k + tap] = fmaf(features[ch], value, g_w[ch * k + tap]);
                to[ch] = fmaf(value, weights[ch], to[ch]);
            }
        }
    }
}

/*
 * conv1 works channel by channel, in channel order, each adding its products to the bias:
 *
 * - the first channel (the obstacle grid) is usually the same in every sample of a member, and
 *   a sample whose first channel equals the previous sample's copies its partial sums;
 * - a channel with at most t1 non-zero cells in every sample (the robot's one-hot cell) adds
 *   the products of its non-zero cells only, each to the conv1 cells that read it;
 * - any other channel is one product over the patches of the zero-padded images.
 *
 * Every way adds, to each output value, the same fused multiply-adds in the same order (an
 * increasing image cell is an increasing tap), leaving out only products by zero, so no value
 * depends on the way a channel went nor on the other samples of the chunk.
 */
static int few_nonzero(const Net *n, const float *images, idx ns, idx c) {
    const idx padded = n->hp * n->wp;
    for (idx b = 0; b < ns; b++) {
        const float *x = images + (b * n->c0 + c) * padded;
        idx nonzero = 0;
        for (idx i = 0; i < padded; i++) {
            nonzero += x[i] != 0.0f;
        }
        if (nonzero > n->t1) {
            return 0;
        }
    }
    return 1;
}

/* Whether padded image b's channel c equals image b - 1's. */
static int same_channel_as_previous(const Net *n, const float *images, idx b, idx c) {
    const idx padded = n->hp * n->wp;
    const float *x = images + (b * n->c0 + c) * padded;
    return memcmp(x, x - n->c0 * padded, (size_t)padded * sizeof(float)) == 0;
}

/*
 * For every non-zero cell of channel c of ns padded images (in image order) and every
 * (output cell, tap) pair of conv1 that reads it: dst row += value * src row (c1 values, one
 * fused multiply-add each). Forward (weight_to_cells): src is the weight, by row tap * c0 + c,
 * and dst the output, by row b * n1 + cell; backward the other way round, from the output
 * gradient to the weight gradient.
 */
typedef void (*spread_fn)(const Net *n, const float *images, idx ns, idx c, const float *src,
                          float *dst, int weight_to_cells);

#define SPREAD_LOOP(AXPY)                                                                  \
    const idx padded = n->hp * n->wp, width = n->spread.width, c1 = n->c1;                 \
    for (idx b = 0; b < ns; b++) {                                                         \
        const float *x = images + (b * n->c0 + c) * padded;                                \
        const idx cell_base = b * n->n1 * c1, tap_base = c * c1;                            \
        for (idx i0 = 0; i0 < padded; i0 += 8) {                                           \
            const idx end = i0 + 8 < padded ? i0 + 8 : padded;                             \
            if (all_zero(x + i0, end - i0)) {                                              \
                continue;                                                                  \
            }                                                                              \
            for (idx i = i0; i < end; i++) {                                               \
                if (x[i] == 0.0f) {                                                        \
                    continue;                                                              \
                }                                                                          \
                const int32_t *e = n->spread.entries + 2 * i * width;                      \
                for (idx j = 0; j < width && e[2 * j] >= 0; j++) {                         \
                    const idx cell_row = cell_base + e[2 * j];                             \
                    const idx tap_row = tap_base + e[2 * j + 1];                           \
                    const float *from = src + (weight_to_cells ? tap_row : cell_row);     \
                    float *to = dst + (weight_to_cells ? cell_row : tap_row);             \
                    AXPY                                                                   \
                }                                                                          \
            }                                                                              \
        }                                                                                  \
    }

static void spread_plain(const Net *n, const float *images, idx ns, idx c, const float *src,
                         float *dst, int weight_to_cells) {
    SPREAD_LOOP(for (idx k = 0; k < c1; k++) { to[k] = fmaf(x[i], from[k], to[k]); })
}

#if HAVE_X86
__attribute__((target("avx2,fma"))) static void spread_avx2(const Net *n, const float *images,
                                                           idx ns, idx c, const float *src,
                                                           float *dst, int weight_to_cells) {
    SPREAD_LOOP({
        const __m256 v = _mm256_set1_ps(x[i]);
        idx k = 0;
        for (; k + 8 <= c1; k += 8) {
            _mm256_storeu_ps(to + k, _mm256_fmadd_ps(v, _mm256_loadu_ps(from + k),
                                                     _mm256_loadu_ps(to + k)));
        }
        for (; k < c1; k++) {
            to[k] = fmaf(x[i], from[k], to[k]);
        }
    })
}
#endif
#undef SPREAD_LOOP

static spread_fn conv1_spread = spread_plain;

/* z1 (ns * n1, c1) = conv1 of ns padded images before the ReLU. */
static void conv1_forward(const Net *n, idx ns, const float *images, const idx *cell_rows,
                          const float *w, const float *bias, float *z1) {
    const idx map = n->n1 * n->c1;
    for (idx b = 0; b < ns; b++) {
        if (b > 0 && same_channel_as_previous(n, images, b, 0)) {
            memcpy(z1 + b * map, z1 + (b - 1) * map, (size_t)map * sizeof(float));
        } else {
            const Operand patches = {images, 0, 0, cell_rows + b * n->n1, n->tap_off};
            gemm(n->n1, n->c1, n->t1, patches, w, n->c0 * n->c1, z1 + b * map, n->c1, bias, 0,
                 0);
        }
    }
    for (idx c = 1; c < n->c0; c++) {
        if (few_nonzero(n, images, ns, c)) {
            conv1_spread(n, images, ns, c, w, z1, 1);
        } else {
            const Operand patches = {images, 0, 0, cell_rows, n->tap_off + c * n->t1};
            gemm(ns * n->n1, n->c1, n->t1, patches, w + c * n->c1, n->c0 * n->c1, z1, n->c1,
                 NULL, 1, 0);
        }
    }
}

/* Channel c's rows of conv1's weight gradient g_w from grad_z1 (ns * n1, c1). */
static void conv1_channel_backward(const Net *n, idx ns, const float *images,
                                   const idx *cell_rows, const float *grad_z1, float *g_w,
                                   idx c) {
    if (few_nonzero(n, images, ns, c)) {
        for (idx t = 0; t < n->t1; t++) {
            zero_floats(g_w + (t * n->c0 + c) * n->c1, n->c1);
        }
        conv1_spread(n, images, ns, c, grad_z1, g_w, 0);
    } else {
        const Operand patches_t = {images, 0, 0, n->tap_off + c * n->t1, cell_rows};
        gemm(n->t1, n->c1, ns * n->n1, patches_t, grad_z1, n->c1, g_w + c * n->c1,
             n->c0 * n->c1, NULL, 0, 0);
    }
}

/*
 * g_w (t1 * c0, c1) = conv1's weight gradient from grad_z1 (ns * n1, c1). Where every sample's
 * first channel is the same, that channel's gradient is one product with the sum of the
 * samples' gradients, summed in sample order into grad_z1's first sample (so it goes last).
 */
static void conv1_backward(const Net *n, idx ns, const float *images, const idx *cell_rows,
                           float *grad_z1, float *g_w) {
    for (idx c = 1; c < n->c0; c++) {
        conv1_channel_backward(n, ns, images, cell_rows, grad_z1, g_w, c);
    }
    idx same = 1;
    while (same < ns && same_channel_as_previous(n, images, same, 0)) {
        same++;
    }
    if (same < ns) {
        conv1_channel_backward(n, ns, images, cell_rows, grad_z1, g_w, 0);
        return;
    }
    const idx map = n->n1 * n->c1;
    for (idx b = 1; b < ns; b++) {
        for (idx i = 0; i < map; i++) {
            grad_z1[i] += grad_z1[b * map + i];
        }
    }
    const Operand patches_t = {images, 0, 0, n->tap_off, cell_rows};
    gemm(n->t1, n->c1, n->n1, patches_t, grad_z1, n->c1, g_w, n->c0 * n->c1, NULL, 0, 0);
}

/* rows[b * n1 + cell]: where conv1's patch row of cell starts in ns stored padded images (the
 * same for every task of a pass: each reads its images from its first). */
static void image_rows(const Net *n, idx *rows, idx ns) {
    for (idx b = 0; b < ns; b++) {
        for (idx cell = 0; cell < n->n1; cell++) {
            rows[b * n->n1 + cell] = b * n->c0 * n->hp * n->wp + n->cell_off[cell];
        }
    }
}

static void forward_task(Pass *pass, idx member, idx s0, idx ns, float *scratch,
                         const idx *cell_rows) {
    const Net *n = pass->net;
    const float *p = pass->params[member];
    const idx *off = n->offset;
    const idx N = pass->samples;
    idx sizes[N_SAVED];
    saved_sizes(n, sizes);
    SavedView v;
    float *s = scratch;
    if (pass->saved != NULL) {
        v = saved_view(n, pass->saved + member * N * saved_per_sample(n), N, s0);
    } else {
        for (int i = 0; i < N_SAVED; i++) {
            v.at[i] = s;
            s += ns * sizes[i];
        }
    }
    float *z1 = s;
    float *prod3 = z1 + ns * n->n1 * n->c1;
    float *prod2 = prod3 + ns * n->n4 * n->t3 * n->c2;
    float *prod1 = prod2 + ns * n->n3 * n->t2 * n->c1;
    const float *obs = pass->obs + ((member % pass->groups) * N + s0) * n->c0 * n->n0;
    int32_t *argmax1 = (int32_t *)v.at[S_ARGMAX1];

    /* conv1 reads its patches straight from the zero-padded observations. */
    for (idx b = 0; b < ns; b++) {
        float *image = v.at[S_IMAGE] + b * sizes[S_IMAGE];
        memset(image, 0, (size_t)sizes[S_IMAGE] * sizeof(float));
        for (idx c = 0; c < n->c0; c++) {
            for (idx y = 0; y < n->h0; y++) {
                copy_floats(image + (c * n->hp + y + n->p1) * n->wp + n->p1,
                            obs + (b * n->c0 + c) * n->n0 + y * n->w0, n->w0);
            }
        }
    }
    conv1_forward(n, ns, v.at[S_IMAGE], cell_rows, p + off[W1], p + off[B1], z1);
    for (idx b = 0; b < ns; b++) {
        /* Pooled before the ReLU: max(relu(z)) = relu(max(z)). */
        maxpool(v.at[S_H1] + b * sizes[S_H1], argmax1 + b * sizes[S_ARGMAX1],
                z1 + b * n->n1 * n->c1, n->h1, n->w1, n->c1, n->pool);
    }
    for (idx i = 0; i < ns * sizes[S_H1]; i++) {
        v.at[S_H1][i] = v.at[S_H1][i] > 0.0f ? v.at[S_H1][i] : 0.0f;
    }
    conv_forward(&n->conv2, ns, v.at[S_H1], p + off[W2], p + off[B2], v.at[S_PATCHES2],
                 v.at[S_H2]);
    conv_forward(&n->conv3, ns, v.at[S_H2], p + off[W3], p + off[B3], v.at[S_PATCHES3],
                 v.at[S_H3]);
    const idx flat = n->n4 * n->c3;
    gemm(ns, n->fc, flat, matrix(v.at[S_H3], flat, 1), p + off[WF1], n->fc, v.at[S_F1], n->fc,
         p + off[BF1], 0, 1);
    gemm(ns, flat, n->fc, matrix(v.at[S_F1], n->fc, 1), p + off[WF2], flat, v.at[S_F2], flat,
         p + off[BF2], 0, 1);
    deconv_forward(&n->conv3, ns, v.at[S_F2], p + off[WD3], p + off[BD3], 1, prod3, v.at[S_H6],
                   NULL);
    deconv_forward(&n->conv2, ns, v.at[S_H6], p + off[WD2], p + off[BD2], 1, prod2, v.at[S_H7],
                   NULL);
    deconv_forward(&n->up1, ns, v.at[S_H7], p + off[WD1], p + off[BD1], 0, prod1,
                   pass->q + (member * N + s0) * n->n0, prod1 + ns * n->n2 * n->t1);
}

/*
 * The gradient of one member's parameters from samples [s0, s0 + ns) into g (P floats, every
 * value written), given the transposed weights wt of that member (by X_ index).
 */
static void backward_task(Pass *pass, idx member, idx s0, idx ns, float *g, float *scratch,
                          const float *const wt[N_TRANSPOSED], const idx *cell_rows) {
    const Net *n = pass->net;
    const idx *off = n->offset;
    const idx N = pass->samples;
    const idx flat = n->n4 * n->c3;
    idx sizes[N_SAVED];
    saved_sizes(n, sizes);
    SavedView v = saved_view(n, pass->saved + member * N * saved_per_sample(n), N, s0);
    const float *gq = pass->grad_q + (member * N + s0) * n->n0;
    /* Temporaries. */
    float *gprod1 = scratch;
    float *grad_h7 = gprod1 + ns * n->n2 * n->t1;
    float *gprod2 = grad_h7 + ns * n->n2 * n->c1;
    float *grad_h6 = gprod2 + ns * n->n3 * n->t2 * n->c1;
    float *gprod3 = grad_h6 + ns * n->n3 * n->c2;
    float *grad_f2 = gprod3 + ns * n->n4 * n->t3 * n->c2;
    float *grad_f1 = grad_f2 + ns * flat;
    float *grad_h3 = grad_f1 + ns * n->fc;
    float *grad_h2 = grad_h3 + ns * flat;
    float *grad_h1 = grad_h2 + ns * n->n3 * n->c2;
    float *grad_z1 = grad_h1 + ns * n->n2 * n->c1;
    /* The patch gradients of conv3 and conv2 reuse the deconvolutions' product buffers. */
    float *gpatch3 = gprod3;
    float *gpatch2 = gprod2;

    /* The transposed convolutions (the last one without a ReLU), fc2 and fc1, conv3, conv2. */
    if (pass->td_pass) {
        q_layer_backward_one_cell(n, ns, v.at[S_H7], gq, pass->actions + member * N + s0,
                                  wt[X_WD1], g + off[WD1], g + off[BD1], grad_h7);
    } else {
        deconv_backward(&n->up1, ns, v.at[S_H7], gq, wt[X_WD1], g + off[WD1], g + off[BD1],
                        gprod1, grad_h7, 0);
    }
    relu_grad(grad_h7, v.at[S_H7], ns * sizes[S_H7]);
    deconv_backward(&n->conv2, ns, v.at[S_H6], grad_h7, wt[X_WD2], g + off[WD2], g + off[BD2],
                    gprod2, grad_h6, pass->td_pass);
    relu_grad(grad_h6, v.at[S_H6], ns * sizes[S_H6]);
    deconv_backward(&n->conv3, ns, v.at[S_F2], grad_h6, wt[X_WD3], g + off[WD3], g + off[BD3],
                    gprod3, grad_f2, 0);
    dense_backward(ns, n->fc, flat, v.at[S_F1], v.at[S_F2], grad_f2, wt[X_WF2], g + off[WF2],
                   g + off[BF2], grad_f1);
    dense_backward(ns, flat, n->fc, v.at[S_H3], v.at[S_F1], grad_f1, wt[X_WF1], g + off[WF1],
                   g + off[BF1], grad_h3);
    conv_backward(&n->conv3, ns, v.at[S_PATCHES3], v.at[S_H3], grad_h3, wt[X_W3], g + off[W3],
                  g + off[B3], gpatch3, grad_h2);
    conv_backward(&n->conv2, ns, v.at[S_PATCHES2], v.at[S_H2], grad_h2, wt[X_W2], g + off[W2],
                  g + off[B2], gpatch2, grad_h1);
    /* conv1: ReLU, max-pool, bias, weight (the observations need no gradient). */
    relu_grad(grad_h1, v.at[S_H1], ns * sizes[S_H1]);
    memset(grad_z1, 0, (size_t)(ns * n->n1 * n->c1) * sizeof(float));
    const int32_t *argmax1 = (const int32_t *)v.at[S_ARGMAX1];
    for (idx b = 0; b < ns; b++) {
        float *gz = grad_z1 + b * n->n1 * n->c1;
        for (idx j = 0; j < sizes[S_ARGMAX1]; j++) {
            gz[argmax1[b * sizes[S_ARGMAX1] + j]] += grad_h1[b * sizes[S_H1] + j];
        }
    }
    column_sums(g + off[B1], grad_z1, ns * n->n1, n->c1);
    conv1_backward(n, ns, v.at[S_IMAGE], cell_rows, grad_z1, g + off[W1]);
}

/*
 * Samples per task of a pass over members x samples: all of a member's samples where there are
 * MIN_TASKS members or more, else as many as give MIN_TASKS tasks, within [MIN_CHUNK,
 * MAX_CHUNK]. Longer tasks make longer products (a batch-32 group of 8 members runs about 6%
 * faster in one task per member than in tasks of 16), and there are still tasks enough for
 * two threads. It depends on the pass's shape only, not on the number of threads.
 */
static idx chunk_size(idx members, idx samples) {
    const idx splits = members >= MIN_TASKS ? 1 : (MIN_TASKS + members - 1) / members;
    const idx chunk = (samples + splits - 1) / splits;
    return chunk < MIN_CHUNK ? MIN_CHUNK : chunk > MAX_CHUNK ? MAX_CHUNK : chunk;
}

/*
 * Floats of one thread's workspace for tasks of chunk samples: temporaries and (forward without
 * saving) activations, the transposed weights, and conv1's row offsets (idx, two floats each).
 */
static idx thread_floats(const Net *n, idx chunk) {
    /* Even, so that the row offsets stay aligned in every thread's slice. */
    return chunk * (scratch_per_sample(n) + saved_per_sample(n)) + transposed_size(n) +
           (transposed_size(n) & 1) + 2 * chunk * n->n1;
}

static int threads_used(int threads, idx tasks) {
    int used = threads < 1 ? 1 : threads > MAX_THREADS ? MAX_THREADS : threads;
    return used > tasks ? (int)tasks : used;
}

/*
 * A TD pass's loss gradient for samples [s0, s0 + ns) of a member, from its Q-values: the TD
 * error Delta_j = y_j - Q(s_j, a_j) and d/dQ of the mean squared error, -2 Delta_j / N at a_j
 * and 0 at every other cell.
 */
static void td_rows(Pass *pass, idx member, idx s0, idx ns) {
    const idx cells = pass->net->n0;
    const float scale = (float)(-2.0 / (double)pass->samples);
    const Bootstrap *b = &pass->bootstrap;
    for (idx j = s0; j < s0 + ns; j++) {
        const idx row = member * pass->samples + j;
        const idx action = (idx)pass->actions[row];
        float target;
        if (pass->targets != NULL) {
            target = pass->targets[row];
        } else {
            /* Every row has a free cell (checked when the pass started). */
            const idx best = row_argmax(b->online + member * b->online_stride + j * cells,
                                        b->free + row * cells, cells);
            target = b->offset[row] + b->target[member * b->target_stride + j * cells + best];
        }
        const float delta = target - pass->q[row * cells + action];
        float *g = pass->grad_q + row * cells;
        pass->td[row] = delta;
        zero_floats(g, cells);
        g[action] = delta * scale;
    }
}

/* The Adam step of one member of a TD pass, from its summed gradient. */
static void adam_member(const Pass *pass, idx member) {
    const idx size = pass->net->n_params;
    adam_step(pass->adam, (float *)pass->params[member], pass->grad + member * size,
              member * size, size);
}

static void *worker(void *arg) {
    Pass *pass = ((Worker *)arg)->pass;
    float *scratch = ((Worker *)arg)->scratch;
    const Net *n = pass->net;
    const idx tasks = pass->members * pass->chunks;
    float *transposed = scratch + pass->chunk * (scratch_per_sample(n) + saved_per_sample(n));
    idx *cell_rows = (idx *)(transposed + transposed_size(n) + (transposed_size(n) & 1));
    const float *wt[N_TRANSPOSED];
    idx wt_member = -1;
    image_rows(n, cell_rows, pass->chunk); /* every task's samples start at its first image */
    for (;;) {
        const idx task = __atomic_fetch_add(&pass->next_task, 1, __ATOMIC_SEQ_CST);
        if (task >= tasks) {
            break;
        }
        const idx member = task / pass->chunks, chunk = task % pass->chunks;
        const idx s0 = chunk * pass->chunk;
        const idx ns = (s0 + pass->chunk <= pass->samples ? pass->chunk : pass->samples - s0);
        if (!pass->backward) {
            forward_task(pass, member, s0, ns, scratch, cell_rows);
            continue;
        }
        if (pass->td_pass) {
            /* The task's own samples only: their gradient needs no other task's values. */
            forward_task(pass, member, s0, ns, scratch, cell_rows);
            td_rows(pass, member, s0, ns);
        }
        if (wt_member != member) {
            transpose_weights(n, pass->params[member], transposed, wt);
            wt_member = member;
        }
        float *g = chunk == 0 ? pass->grad + member * n->n_params
                              : pass->partial + task * n->n_params;
        backward_task(pass, member, s0, ns, g, scratch, wt, cell_rows);
        if (pass->adam != NULL && pass->chunks == 1) {
            /* The member's whole gradient: its parameters step now (else after the sums). */
            adam_member(pass, member);
        }
    }
    return NULL;
}

/*
 * Threads kept from pass to pass: starting a pass's threads anew cost tens of microseconds a
 * pass, twice a training step. One pass at a time has them; a pass that finds them taken
 * (another network's, on another Python thread) starts threads of its own. A forked child
 * starts without any (pool_forget).
 */
static struct {
    pthread_mutex_t lock;
    pthread_cond_t wake, done;
    Worker *next[MAX_THREADS]; /* what pool thread i runs next, or NULL */
    int started;               /* pool threads running */
    int pending;               /* of the pass's workers given to the pool, those not done */
    int taken;                 /* a pass has the pool */
} pool = {PTHREAD_MUTEX_INITIALIZER, PTHREAD_COND_INITIALIZER, PTHREAD_COND_INITIALIZER};

static void *pool_thread(void *arg) {
    const int i = (int)(intptr_t)arg;
    pthread_mutex_lock(&pool.lock);
    for (;;) {
        while (pool.next[i] == NULL) {
            pthread_cond_wait(&pool.wake, &pool.lock);
        }
        Worker *w = pool.next[i];
        pthread_mutex_unlock(&pool.lock);
        worker(w);
        pthread_mutex_lock(&pool.lock);
        pool.next[i] = NULL;
        if (--pool.pending == 0) {
            pthread_cond_signal(&pool.done);
        }
    }
    return NULL;
}

/* In a forked child: the parent's pool threads are not there. */
static void pool_forget(void) {
    pthread_mutex_init(&pool.lock, NULL);
    pthread_cond_init(&pool.wake, NULL);
    pthread_cond_init(&pool.done, NULL);
    memset(pool.next, 0, sizeof(pool.next));
    pool.started = pool.pending = pool.taken = 0;
}

/* Takes the pool for up to `wanted` workers and returns how many threads it has for them
 * (starting the missing ones), or 0 where another pass has it. */
static int pool_take(int wanted) {
    pthread_mutex_lock(&pool.lock);
    if (pool.taken) {
        pthread_mutex_unlock(&pool.lock);
        return 0;
    }
    while (pool.started < wanted) {
        pthread_t thread;
        if (pthread_create(&thread, NULL, pool_thread, (void *)(intptr_t)pool.started) != 0) {
            break;
        }
        pthread_detach(thread);
        pool.started++;
    }
    const int got = pool.started < wanted ? pool.started : wanted;
    pool.taken = got > 0;
    pthread_mutex_unlock(&pool.lock);
    return got;
}

/* A pass's threads: all but the calling one run from start_threads to join_threads. */
typedef struct {
    pthread_t threads[MAX_THREADS];
    Worker workers[MAX_THREADS];
    int n_workers, started;
    int pooled; /* the started threads are the pool's */
} Crew;

/* Starts the pass's other threads (they take tasks at once); the pass must stay in place. */
static void start_threads(Pass *pass, Crew *crew) {
    crew->n_workers = threads_used(pass->n_threads, pass->members * pass->chunks);
    crew->started = 0;
    crew->pooled = 0;
    for (int t = 0; t < crew->n_workers; t++) {
        crew->workers[t].pass = pass;
        crew->workers[t].scratch = pass->workspace + t * thread_floats(pass->net, pass->chunk);
    }
    const int helpers = crew->n_workers - 1;
    const int pooled = helpers > 0 ? pool_take(helpers) : 0;
    if (pooled > 0) {
        pthread_mutex_lock(&pool.lock);
        for (int t = 0; t < pooled; t++) {
            pool.next[t] = &crew->workers[t + 1];
        }
        pool.pending = pooled;
        pthread_cond_broadcast(&pool.wake);
        pthread_mutex_unlock(&pool.lock);
        crew->started = pooled;
        crew->pooled = 1;
        return; /* fewer threads than helpers: the others take the tasks */
    }
    for (int t = 1; t < crew->n_workers; t++) {
        if (pthread_create(&crew->threads[crew->started], NULL, worker, &crew->workers[t]) != 0) {
            break; /* fewer threads: the remaining ones take the tasks */
        }
        crew->started++;
    }
}

/* The calling thread takes the tasks left, then waits for the others. */
static void join_threads(Crew *crew) {
    if (crew->n_workers == 0) {
        return; /* no samples */
    }
    worker(&crew->workers[0]);
    if (crew->pooled) {
        pthread_mutex_lock(&pool.lock);
        while (pool.pending > 0) {
            pthread_cond_wait(&pool.done, &pool.lock);
        }
        pool.taken = 0;
        pthread_mutex_unlock(&pool.lock);
        return;
    }
    for (int t = 0; t < crew->started; t++) {
        pthread_join(crew->threads[t], NULL);
    }
}

/* Each member's gradient of a backward pass: its first chunk's, plus the others' in order. */
static void sum_partials(const Pass *pass) {
    const Net *n = pass->net;
    if (pass->chunks == 0) {
        memset(pass->grad, 0, (size_t)(pass->members * n->n_params) * sizeof(float));
    }
    for (idx m = 0; m < pass->members; m++) {
        float *g = pass->grad + m * n->n_params;
        for (idx c = 1; c < pass->chunks; c++) {
            const float *part = pass->partial + (m * pass->chunks + c) * n->n_params;
            for (idx i = 0; i < n->n_params; i++) {
                g[i] += part[i];
            }
        }
    }
}

/*
 * A pass over members x samples on threads: its split into tasks, and where in its workspace
 * the threads' slices end (the partial gradients of a backward pass follow them). Every entry
 * point sizes and reads the workspace through this one layout.
 */
static Pass pass_new(const Net *n, const float **params, idx members, idx samples, int threads,
                     float *workspace) {
    const idx chunk = chunk_size(members, samples);
    Pass pass = {.net = n,
                 .params = params,
                 .members = members,
                 .samples = samples,
                 .chunk = chunk,
                 .chunks = (samples + chunk - 1) / chunk,
                 .n_threads = threads,
                 .workspace = workspace};
    return pass;
}

static idx thread_slices_floats(const Pass *pass) {
    return threads_used(pass->n_threads, pass->members * pass->chunks) *
           thread_floats(pass->net, pass->chunk);
}

/* -- Python interface ----------------------------------------------------------------------- */

static void free_net(Net *n) {
    free(n->tap_off);
    free(n->cell_off);
    free((int32_t *)n->spread.entries);
    free(n);
}

static void net_free(PyObject *capsule) {
    free_net(PyCapsule_GetPointer(capsule, "csweep_qnet"));
}

static const Net *get_net(PyObject *capsule) {
    return (const Net *)PyCapsule_GetPointer(capsule, "csweep_qnet");
}

static PyObject *net_new(PyObject *self, PyObject *args) {
    PyObject *dims, *offsets, *tables;
    if (!PyArg_ParseTuple(args, "O!O!O!", &PyTuple_Type, &dims, &PyTuple_Type, &offsets,
                          &PyTuple_Type, &tables)) {
        return NULL;
    }
    if (PyTuple_GET_SIZE(dims) != N_DIMS || PyTuple_GET_SIZE(offsets) != N_SLOTS ||
        PyTuple_GET_SIZE(tables) != 2 * N_TABLES) {
        PyErr_SetString(PyExc_ValueError, "net_new: wrong number of sizes, offsets or tables");
        return NULL;
    }
    Net *n = calloc(1, sizeof(Net));
    if (n == NULL) {
        return PyErr_NoMemory();
    }
    idx *fields[N_DIMS] = {&n->c0, &n->c1,   &n->c2, &n->c3, &n->fc,       &n->n0,
                           &n->n1, &n->n2,   &n->n3, &n->n4, &n->h1,       &n->w1,
                           &n->pool, &n->t1, &n->t2, &n->t3, &n->n_params, &n->h0,
                           &n->w0, &n->k1,   &n->s1, &n->p1};
    for (int i = 0; i < N_DIMS; i++) {
        *fields[i] = PyLong_AsSsize_t(PyTuple_GET_ITEM(dims, i));
    }
    for (int i = 0; i < N_SLOTS; i++) {
        n->offset[i] = PyLong_AsSsize_t(PyTuple_GET_ITEM(offsets, i));
    }
    Table t[N_TABLES];
    for (int i = 0; i < N_TABLES; i++) {
        t[i].entries = (const int32_t *)PyLong_AsSsize_t(PyTuple_GET_ITEM(tables, 2 * i));
        t[i].width = PyLong_AsSsize_t(PyTuple_GET_ITEM(tables, 2 * i + 1));
    }
    const Conv conv2 = {n->n2, n->c1, n->n3, n->c2, n->t2, t[T_G2], t[T_S2]};
    const Conv conv3 = {n->n3, n->c2, n->n4, n->c3, n->t3, t[T_G3], t[T_S3]};
    const Conv up1 = {n->n0, 1, n->n2, n->c1, n->t1, t[T_G1D], t[T_S1D]};
    n->conv2 = conv2;
    n->conv3 = conv3;
    n->up1 = up1;
    if (PyErr_Occurred()) {
        free_net(n);
        return NULL;
    }
    n->hp = n->h0 + 2 * n->p1;
    n->wp = n->w0 + 2 * n->p1;
    n->tap_off = malloc((size_t)(n->t1 * n->c0) * sizeof(idx));
    n->cell_off = malloc((size_t)n->n1 * sizeof(idx));
    if (n->tap_off == NULL || n->cell_off == NULL) {
        free_net(n);
        return PyErr_NoMemory();
    }
    for (idx ky = 0; ky < n->k1; ky++) {
        for (idx kx = 0; kx < n->k1; kx++) {
            for (idx c = 0; c < n->c0; c++) {
                n->tap_off[c * n->t1 + ky * n->k1 + kx] = (c * n->hp + ky) * n->wp + kx;
            }
        }
    }
    for (idx oy = 0; oy < n->h1; oy++) {
        for (idx ox = 0; ox < n->w1; ox++) {
            n->cell_off[oy * n->w1 + ox] = oy * n->s1 * n->wp + ox * n->s1;
        }
    }
    /* conv1's spread: a padded cell (py, px) is tap (py - s oy, px - s ox) of output (oy, ox). */
    const idx per_side = (n->k1 + n->s1 - 1) / n->s1;
    const idx width = per_side * per_side, padded = n->hp * n->wp;
    int32_t *spread = malloc((size_t)(2 * padded * width) * sizeof(int32_t));
    if (spread == NULL) {
        free_net(n);
        return PyErr_NoMemory();
    }
    n->spread.entries = spread;
    n->spread.width = width;
    for (idx py = 0; py < n->hp; py++) {
        for (idx px = 0; px < n->wp; px++) {
            int32_t *e = spread + 2 * (py * n->wp + px) * width;
            idx used = 0;
            for (idx oy = 0; oy < n->h1; oy++) {
                for (idx ox = 0; ox < n->w1; ox++) {
                    const idx ky = py - oy * n->s1, kx = px - ox * n->s1;
                    if (ky >= 0 && ky < n->k1 && kx >= 0 && kx < n->k1) {
                        e[2 * used] = (int32_t)((oy * n->w1 + ox) * n->c1);
                        e[2 * used + 1] = (int32_t)((ky * n->k1 + kx) * n->c0 * n->c1);
                        used++;
                    }
                }
            }
            for (; used < width; used++) {
                e[2 * used] = e[2 * used + 1] = -1;
            }
        }
    }
    PyObject *capsule = PyCapsule_New(n, "csweep_qnet", net_free);
    if (capsule == NULL) {
        free_net(n);
    }
    return capsule;
}

static PyObject *saved_floats(PyObject *self, PyObject *args) {
    PyObject *capsule;
    Py_ssize_t samples;
    if (!PyArg_ParseTuple(args, "On", &capsule, &samples)) {
        return NULL;
    }
    const Net *n = get_net(capsule);
    if (n == NULL) {
        return NULL;
    }
    return PyLong_FromSsize_t(samples * saved_per_sample(n));
}

static PyObject *workspace_floats(PyObject *self, PyObject *args) {
    PyObject *capsule;
    Py_ssize_t members, samples;
    int threads;
    if (!PyArg_ParseTuple(args, "Onni", &capsule, &members, &samples, &threads)) {
        return NULL;
    }
    const Net *n = get_net(capsule);
    if (n == NULL) {
        return NULL;
    }
    const Pass pass = pass_new(n, NULL, members, samples, threads, NULL);
    const idx partial = pass.chunks > 1 ? members * pass.chunks * n->n_params : 0;
    return PyLong_FromSsize_t(thread_slices_floats(&pass) + partial);
}

/*
 * A pass's network (from its capsule) and the parameter address of every member (from a tuple
 * of integers; PyMem_Free it), or NULL with an exception set.
 */
static const float **pass_inputs(PyObject *capsule, PyObject *addresses, const Net **net) {
    *net = get_net(capsule);
    if (*net == NULL) {
        return NULL;
    }
    const Py_ssize_t members = PyTuple_GET_SIZE(addresses);
    const float **params = PyMem_Malloc((size_t)(members > 0 ? members : 1) * sizeof(*params));
    if (params == NULL) {
        PyErr_NoMemory();
        return NULL;
    }
    for (Py_ssize_t m = 0; m < members; m++) {
        params[m] = (const float *)PyLong_AsSsize_t(PyTuple_GET_ITEM(addresses, m));
    }
    if (PyErr_Occurred()) {
        PyMem_Free(params);
        return NULL;
    }
    return params;
}

/*
 * A pass running: its threads other than the caller's start at once and take tasks, so that
 * Python can go on with other work; finish has the calling thread take the tasks left, waits
 * for the others and sums a backward pass's partial gradients.
 */
typedef struct {
    Pass pass;
    Crew crew;
    Adam adam;
    int finished;
} Job;

static void job_finish(Job *job) {
    if (job->finished) {
        return;
    }
    join_threads(&job->crew);
    if (job->pass.backward) {
        sum_partials(&job->pass);
    }
    if (job->pass.adam != NULL && job->pass.chunks != 1) {
        for (idx m = 0; m < job->pass.members; m++) {
            adam_member(&job->pass, m);
        }
    }
    job->finished = 1;
}

/* Waits for the job's threads if it was not finished (an exception in between), frees it. */
static void job_dispose(Job *job) {
    Py_BEGIN_ALLOW_THREADS
    job_finish(job);
    Py_END_ALLOW_THREADS
    PyMem_Free((void *)job->pass.params);
    PyMem_Free(job);
}

static void job_free(PyObject *capsule) {
    Job *job = PyCapsule_GetPointer(capsule, "csweep_qnet_job");
    if (job != NULL) {
        job_dispose(job);
    }
}

/*
 * A job for a pass over the members at addresses (a tuple of integers), its Pass filled in by
 * the caller before job_start; NULL with an exception set.
 */
static Job *job_new(PyObject *capsule, PyObject *addresses, idx samples, int threads,
                    Py_ssize_t workspace) {
    const Net *n;
    const float **params = pass_inputs(capsule, addresses, &n);
    if (params == NULL) {
        return NULL;
    }
    Job *job = PyMem_Malloc(sizeof(Job));
    if (job == NULL) {
        PyMem_Free(params);
        PyErr_NoMemory();
        return NULL;
    }
    job->pass = pass_new(n, params, PyTuple_GET_SIZE(addresses), samples, threads,
                         (float *)workspace);
    job->finished = 0;
    return job;
}

static PyObject *job_start(Job *job) {
    start_threads(&job->pass, &job->crew);
    PyObject *handle = PyCapsule_New(job, "csweep_qnet_job", job_free);
    if (handle == NULL) {
        job_dispose(job);
    }
    return handle;
}

/* A forward pass's observations (G groups), Q-values and saved activations (or 0). */
static void set_forward_buffers(Pass *pass, Py_ssize_t obs, Py_ssize_t q, Py_ssize_t saved,
                                Py_ssize_t groups) {
    pass->obs = (const float *)obs;
    pass->q = (float *)q;
    pass->saved = (float *)saved;
    pass->groups = groups;
}

/* A backward pass's saved activations, Q-value gradient and parameter gradient. */
static void set_backward_buffers(Pass *pass, Py_ssize_t saved, Py_ssize_t grad_q,
                                 Py_ssize_t grad) {
    pass->saved = (float *)saved;
    pass->grad_q = (float *)grad_q;
    pass->grad = (float *)grad;
    pass->partial = pass->workspace + thread_slices_floats(pass);
    pass->backward = 1;
}

static PyObject *forward(PyObject *self, PyObject *args) {
    PyObject *capsule, *addresses;
    Py_ssize_t obs, q, saved, workspace, groups, samples;
    int threads;
    if (!PyArg_ParseTuple(args, "OnO!nnnnni", &capsule, &workspace, &PyTuple_Type, &addresses,
                          &obs, &q, &saved, &groups, &samples, &threads)) {
        return NULL;
    }
    Job *job = job_new(capsule, addresses, samples, threads, workspace);
    if (job == NULL) {
        return NULL;
    }
    set_forward_buffers(&job->pass, obs, q, saved, groups);
    return job_start(job);
}

static PyObject *backward(PyObject *self, PyObject *args) {
    PyObject *capsule, *addresses;
    Py_ssize_t saved, grad_q, grad, workspace, samples;
    int threads;
    if (!PyArg_ParseTuple(args, "OnO!nnnni", &capsule, &workspace, &PyTuple_Type, &addresses,
                          &saved, &grad_q, &grad, &samples, &threads)) {
        return NULL;
    }
    Job *job = job_new(capsule, addresses, samples, threads, workspace);
    if (job == NULL) {
        return NULL;
    }
    set_backward_buffers(&job->pass, saved, grad_q, grad);
    return job_start(job);
}

static PyObject *td(PyObject *self, PyObject *args) {
    PyObject *capsule, *addresses, *adam, *targets;
    Py_ssize_t workspace, obs, actions, q, errors, grad_q, saved, grad, groups, samples;
    int threads;
    if (!PyArg_ParseTuple(args, "OnO!nnOnnnnnnniO", &capsule, &workspace, &PyTuple_Type,
                          &addresses, &obs, &actions, &targets, &q, &errors, &grad_q, &saved,
                          &grad, &groups, &samples, &threads, &adam)) {
        return NULL;
    }
    const Net *n = get_net(capsule);
    if (n == NULL) {
        return NULL;
    }
    const idx rows = PyTuple_GET_SIZE(addresses) * samples;
    /* targets: an address, or (offset, online, online_stride, target, target_stride, free) */
    Py_ssize_t given = 0;
    Bootstrap bootstrap = {0};
    if (PyTuple_Check(targets)) {
        Py_ssize_t offset, online, online_stride, target, target_stride, free;
        if (!PyArg_ParseTuple(targets, "nnnnnn", &offset, &online, &online_stride, &target,
                              &target_stride, &free)) {
            return NULL;
        }
        bootstrap = (Bootstrap){(const float *)offset, (const float *)online,
                                (const float *)target, online_stride, target_stride,
                                (const uint8_t *)free};
        for (idx r = 0; r < rows; r++) {
            const uint8_t *free_row = bootstrap.free + r * n->n0;
            idx c = 0;
            while (c < n->n0 && free_row[c] == 0) {
                c++;
            }
            if (c == n->n0) {
                PyErr_SetString(PyExc_ValueError, "a free-cell mask has no free cell");
                return NULL;
            }
        }
    } else {
        given = PyLong_AsSsize_t(targets);
        if (PyErr_Occurred()) {
            return NULL;
        }
    }
    /* adam: None, or (exp_avg, exp_avg_sq, lr, beta1, beta2, eps, t) */
    Adam step = {0};
    if (adam != Py_None) {
        Py_ssize_t exp_avg, exp_avg_sq, t;
        double lr, beta1, beta2, eps;
        if (!PyArg_ParseTuple(adam, "nnddddn", &exp_avg, &exp_avg_sq, &lr, &beta1, &beta2, &eps,
                              &t)) {
            return NULL;
        }
        const idx total = PyTuple_GET_SIZE(addresses) * n->n_params;
        step.exp_avg = (float *)exp_avg;
        step.exp_avg_sq = (float *)exp_avg_sq;
        step.lerp_weight = (float)(1.0 - beta1);
        step.beta2 = (float)beta2;
        step.one_minus_beta2 = (float)(1.0 - beta2);
        step.bias_correction2_sqrt = (float)sqrt(1.0 - pow(beta2, (double)t));
        step.eps = (float)eps;
        step.step_size = (float)(lr / (1.0 - pow(beta1, (double)t)));
        step.vector_end = total - total % 8;
    }
    const int64_t *taken = (const int64_t *)actions;
    for (idx i = 0; i < rows; i++) {
        if (taken[i] < 0 || taken[i] >= n->n0) {
            PyErr_Format(PyExc_ValueError, "td: action %lld is not a cell of the grid",
                         (long long)taken[i]);
            return NULL;
        }
    }
    Job *job = job_new(capsule, addresses, samples, threads, workspace);
    if (job == NULL) {
        return NULL;
    }
    Pass *pass = &job->pass;
    set_forward_buffers(pass, obs, q, saved, groups);
    set_backward_buffers(pass, saved, grad_q, grad);
    pass->actions = taken;
    pass->targets = (const float *)given;
    pass->bootstrap = bootstrap;
    pass->td = (float *)errors;
    pass->td_pass = 1;
    if (adam != Py_None) {
        job->adam = step;
        pass->adam = &job->adam;
    }
    return job_start(job);
}

static PyObject *finish(PyObject *self, PyObject *args) {
    PyObject *handle;
    if (!PyArg_ParseTuple(args, "O", &handle)) {
        return NULL;
    }
    Job *job = PyCapsule_GetPointer(handle, "csweep_qnet_job");
    if (job == NULL) {
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS
    job_finish(job);
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

/*
 * masked_argmax(q, mask, out, rows, cells): out[r] = the first cell with the highest value
 * among the row's free cells (NaN counts as -inf; with every free value -inf, the first free
 * cell). Returns False when a row has no free cell.
 */
static PyObject *masked_argmax(PyObject *self, PyObject *args) {
    Py_ssize_t q_addr, mask_addr, out_addr, rows, cells;
    if (!PyArg_ParseTuple(args, "nnnnn", &q_addr, &mask_addr, &out_addr, &rows, &cells)) {
        return NULL;
    }
    const float *q = (const float *)q_addr;
    const uint8_t *mask = (const uint8_t *)mask_addr;
    int64_t *out = (int64_t *)out_addr;
    for (idx r = 0; r < rows; r++) {
        const idx best = row_argmax(q + r * cells, mask + r * cells, cells);
        if (best < 0) {
            Py_RETURN_FALSE;
        }
        out[r] = best;
    }
    Py_RETURN_TRUE;
}

static PyMethodDef methods[] = {
    {"net_new", net_new, METH_VARARGS,
     "net_new(dims, offsets, tables): the compiled network (a capsule; the caller keeps the "
     "tables alive)."},
    {"saved_floats", saved_floats, METH_VARARGS,
     "saved_floats(net, samples): floats the forward pass saves per member."},
    {"workspace_floats", workspace_floats, METH_VARARGS,
     "workspace_floats(net, members, samples, threads): floats of a pass's workspace."},
    {"forward", forward, METH_VARARGS,
     "forward(net, workspace, member_params, obs, q, saved, groups, samples, threads) -> job."},
    {"backward", backward, METH_VARARGS,
     "backward(net, workspace, member_params, saved, grad_q, grad, samples, threads) -> job."},
    {"td", td, METH_VARARGS,
     "td(net, workspace, member_params, obs, actions, targets, q, td, grad_q, saved, grad, "
     "groups, samples, threads, adam) -> job: forward, TD errors, loss gradient, backward and "
     "(adam: None or (exp_avg, exp_avg_sq, lr, beta1, beta2, eps, t)) an Adam step; targets "
     "an address or (offset, online, online_stride, target, target_stride, free): double-DQN "
     "targets computed in the pass."},
    {"finish", finish, METH_VARARGS,
     "finish(job): this thread takes the job's tasks left; returns once all are done."},
    {"masked_argmax", masked_argmax, METH_VARARGS,
     "masked_argmax(q, mask, out, rows, cells) -> False if a row has no free cell."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_qnet_kernels",
    "The Q-network's im2col backend, compiled (forward, backward, masked argmax).", -1, methods,
};

PyMODINIT_FUNC PyInit__qnet_kernels(void) {
    pthread_atfork(NULL, NULL, pool_forget);
#if HAVE_X86
    __builtin_cpu_init();
    const char *portable = getenv("CSWEEP_QNET_PORTABLE");
    if ((portable == NULL || strcmp(portable, "1") != 0) && __builtin_cpu_supports("avx2") &&
        __builtin_cpu_supports("fma")) {
        gemm = gemm_avx2;
        conv1_spread = spread_avx2;
        adam_step = adam_avx2;
        row_argmax = row_argmax_avx2;
        maxpool = maxpool_avx2;
        transpose = transpose_avx2;
        sparse_backward = sparse_backward_avx2;
    }
#endif
    return PyModule_Create(&module);
}
