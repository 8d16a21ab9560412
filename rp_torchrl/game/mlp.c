/* AdaptDQN's network in C, built on first use by rp_torchrl/game/native.py: the greedy action tables over
 * every joint state (greedy_tables; the caller: AdaptDQNPolicy.action_table, rp_torchrl/policies/dqn.py) and
 * the gradient of the paper's regression loss on a minibatch (regression_gradients; the caller:
 * RegressionStep, rp_torchrl/training/adaptdqn.py). The network: a first Linear layer on one-hot(x),
 * one-hot(y) and theta, then LeakyReLU and Linear layers in turn.
 *
 * Greedy tables. For type n and joint state s the first layer's pre-activation is cells[s] + type_part[n] (the one-hot
 * columns of x's and y's cells plus the bias, and W_theta theta_n, both computed by the caller); then
 * LeakyReLU and Linear layers in turn; the last layer's outputs are the action values, and the table holds
 * the first action of the largest value.
 *
 * Arithmetic: float32; each output of a layer is one accumulator over its inputs in order (a fused
 * multiply-add where the CPU has one), then + bias. That is a plain dot product, not torch's GEMM blocking,
 * so the values differ from torch's by round-off (below 1e-6 for AdaptDQN's network). Where the top two
 * values are within tol * (1 + |top|) of each other the state is marked undecided and the caller decides it
 * again in float64: the table is the float64 network's greedy action, whatever the BLAS or the CPU.
 *
 * Regression gradients. loss = mean((Q - target)^2) over the minibatch and the actions, and its gradient in
 * every weight and bias: the forward pass, then the backward pass written out (the first layer's weight
 * gradient as sums into the one-hot columns of x's and y's cells, plus theta's two columns). Float32; every
 * sum over the minibatch runs in sample order. The values equal autograd's to float32 round-off (tests).
 *
 * Layout: every layer's width is padded to a multiple of 8 floats with zero weights and biases (so the
 * padded activations are exactly 0 and add nothing); 8 states or samples at a time, their activations in
 * the core's L1 cache; the accumulators of a few rows' outputs in vector registers, so each weight vector
 * loaded is used by all of them. No threads here: the caller runs ranges of types on several threads
 * (ctypes releases the GIL).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define GROUP 8    /* states per group */
#define WIDTH 8    /* floats per vector */
#define MAX_HIDDEN 1024

typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));  /* for loads and stores at any address */
typedef int32_t i8v __attribute__((vector_size(32)));

#if defined(__FMA__)
#include <immintrin.h>
static inline v8 vfma(v8 a, v8 b, v8 c) { return (v8)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c); }
#else
static inline v8 vfma(v8 a, v8 b, v8 c) { return a * b + c; }
#endif

static inline v8 splat(float v) { return (v8){v, v, v, v, v, v, v, v}; }

static inline v8 leaky(v8 r, float slope) {
    i8v positive = r > (v8){0};
    return (v8)((positive & (i8v)r) | (~positive & (i8v)(r * slope)));
}

/* z[g][j] = b[j] + sum_k a[g][k] wt[k][j] for the GROUP states g and NV vectors of outputs j, SB states at a
 * time (NV * SB accumulators in registers); wt has row stride ws floats; LeakyReLU after where act. */
#define LAYER(NV, SB)                                                                                        \
    static void layer_##NV(int in, const float *restrict a, int as, const float *restrict wt, int ws,         \
                           const float *restrict b, float *restrict z, int zs, int act, float slope) {        \
        for (int g0 = 0; g0 < GROUP; g0 += SB) {                                                             \
            v8 acc[SB][NV];                                                                                  \
            for (int q = 0; q < SB; q++)                                                                     \
                for (int v = 0; v < NV; v++) acc[q][v] = (v8){0};                                            \
            for (int k = 0; k < in; k++) {                                                                   \
                v8 w[NV];                                                                                    \
                for (int v = 0; v < NV; v++) w[v] = *(const v8u *)(wt + (int64_t)k * ws + v * WIDTH);        \
                for (int q = 0; q < SB; q++) {                                                               \
                    v8 x = splat(a[(g0 + q) * as + k]);                                                   \
                    for (int v = 0; v < NV; v++) acc[q][v] = vfma(x, w[v], acc[q][v]);                       \
                }                                                                                            \
            }                                                                                                \
            for (int q = 0; q < SB; q++)                                                                     \
                for (int v = 0; v < NV; v++) {                                                               \
                    v8 r = *(const v8u *)(b + v * WIDTH) + acc[q][v];                                        \
                    *(v8u *)(z + (g0 + q) * zs + v * WIDTH) = act ? leaky(r, slope) : r;                     \
                }                                                                                            \
        }                                                                                                    \
    }

LAYER(1, 8)
LAYER(2, 4)
LAYER(3, 2)
LAYER(4, 2)
LAYER(5, 1)
LAYER(6, 1)
LAYER(7, 1)
LAYER(8, 1)

typedef void (*layer_fn)(int, const float *, int, const float *, int, const float *, float *, int, int, float);
static const layer_fn LAYERS[9] = {0, layer_1, layer_2, layer_3, layer_4, layer_5, layer_6, layer_7, layer_8};

/* One layer of width out (a multiple of WIDTH) in column blocks of at most 8 vectors. */
static void layer(int in, int out, const float *a, int as, const float *wt, const float *b, float *z, int zs,
                  int act, float slope) {
    for (int c = 0; c < out; c += 8 * WIDTH) {
        int nv = (out - c) / WIDTH < 8 ? (out - c) / WIDTH : 8;
        LAYERS[nv](in, a, as, wt + c, out, b + c, z + c, zs, act, slope);
    }
}

int mlp_max_width(void) { return MAX_HIDDEN; }

/* Types [n0, n1) over all S states. dims[0..L]: the padded widths (dims[0] the first layer's, dims[L] the
 * last's, holding the actions values first); weights[l] (dims[l], dims[l + 1]) transposed, biases[l]
 * (dims[l + 1]) for the L layers after the first; cells (S, dims[0]), type_part (N, dims[0]);
 * table (N, S) int64 and undecided (N, S) uint8 out. Returns 1 if a width exceeds MAX_HIDDEN, else 0. */
int greedy_tables(int64_t n0, int64_t n1, int64_t S, int L, const int64_t *dims, int actions,
                  const float *cells, const float *type_part, const float *const *weights,
                  const float *const *biases, float slope, float tol, int64_t *table, uint8_t *undecided) {
    for (int l = 0; l <= L; l++)
        if (dims[l] > MAX_HIDDEN || dims[l] % WIDTH) return 1;
    static __thread float buf[2][GROUP * MAX_HIDDEN] __attribute__((aligned(32)));
    for (int64_t n = n0; n < n1; n++) {
        const float *tp = type_part + n * dims[0];
        for (int64_t s0 = 0; s0 < S; s0 += GROUP) {
            float *a = buf[0], *z = buf[1];
            const int h0 = (int)dims[0];
            for (int g = 0; g < GROUP; g++) {  /* the last group repeats state S - 1 where S is not a multiple */
                const int64_t s = s0 + g < S ? s0 + g : S - 1;
                const float *cs = cells + s * h0;
                for (int k = 0; k < h0; k += WIDTH)
                    *(v8u *)(a + g * h0 + k) = leaky(*(const v8u *)(cs + k) + *(const v8u *)(tp + k), slope);
            }
            for (int l = 0; l < L; l++) {
                layer((int)dims[l], (int)dims[l + 1], a, (int)dims[l], weights[l], biases[l], z, (int)dims[l + 1],
                      l < L - 1, slope);
                float *t = a; a = z; z = t;
            }
            const int width = (int)dims[L];
            for (int g = 0; g < GROUP && s0 + g < S; g++) {
                const float *q = a + g * width;
                int best = 0, finite = isfinite(q[0]);
                for (int i = 1; i < actions; i++) {
                    finite &= isfinite(q[i]);
                    if (q[i] > q[best]) best = i;
                }
                float second = -INFINITY;
                for (int i = 0; i < actions; i++)
                    if (i != best && q[i] > second) second = q[i];
                const int64_t at = n * S + s0 + g;
                table[at] = best;
                undecided[at] = !finite || !(q[best] - second > tol * (1.0f + fabsf(q[best])));
            }
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ regression gradients */

/* g[j][k] += sum_b G[b][j] H[b][k] (b < rows, in order) for RJ rows j at a time and NV vectors of k, the
 * accumulators in registers. G has row stride gs, H row stride hs, g row stride os (all in floats). */
#define OUTER(NV, RJ)                                                                                        \
    static void outer_##NV(int rows, int out, const float *restrict G, int gs, const float *restrict H,       \
                           int hs, float *restrict g, int os) {                                               \
        for (int j0 = 0; j0 < out; j0 += RJ) {                                                               \
            v8 acc[RJ][NV];                                                                                  \
            for (int r = 0; r < RJ; r++)                                                                     \
                for (int v = 0; v < NV; v++) acc[r][v] = *(const v8u *)(g + (j0 + r) * os + v * WIDTH);      \
            for (int b = 0; b < rows; b++) {                                                                 \
                v8 h[NV];                                                                                    \
                for (int v = 0; v < NV; v++) h[v] = *(const v8u *)(H + (int64_t)b * hs + v * WIDTH);         \
                for (int r = 0; r < RJ; r++) {                                                               \
                    v8 x = splat(G[(int64_t)b * gs + j0 + r]);                                               \
                    for (int v = 0; v < NV; v++) acc[r][v] = vfma(x, h[v], acc[r][v]);                       \
                }                                                                                            \
            }                                                                                                \
            for (int r = 0; r < RJ; r++)                                                                     \
                for (int v = 0; v < NV; v++) *(v8u *)(g + (j0 + r) * os + v * WIDTH) = acc[r][v];           \
        }                                                                                                    \
    }

OUTER(1, 8)
OUTER(2, 4)
OUTER(3, 2)
OUTER(4, 2)

typedef void (*outer_fn)(int, int, const float *, int, const float *, int, float *, int);
static const outer_fn OUTERS[5] = {0, outer_1, outer_2, outer_3, outer_4};

#define CHUNK 64  /* samples whose activations and gradients stay in L1 while every tile of g reads them */

/* g (out, in) = G^T H over rows samples: G (rows, out) stride gs, H (rows, in) stride hs; out a multiple of 8. */
static void outer(int rows, int out, int in, const float *G, int gs, const float *H, int hs, float *g) {
    memset(g, 0, sizeof(float) * out * in);
    for (int b0 = 0; b0 < rows; b0 += CHUNK) {
        const int n = rows - b0 < CHUNK ? rows - b0 : CHUNK;
        for (int c = 0; c < in; c += 4 * WIDTH) {
            int nv = (in - c) / WIDTH < 4 ? (in - c) / WIDTH : 4;
            OUTERS[nv](n, out, G + (int64_t)b0 * gs, gs, H + (int64_t)b0 * hs + c, hs, g + c, in);
        }
    }
}

/* out[k] = sum_b G[b][k] over rows samples in order, k < width (a multiple of 8); G row stride gs. */
static void column_sums(int64_t rows, int width, const float *G, int64_t gs, float *out) {
    for (int c = 0; c < width; c += 8 * WIDTH) {
        const int nv = (width - c) / WIDTH < 8 ? (width - c) / WIDTH : 8;
        v8 acc[8];
        for (int v = 0; v < nv; v++) acc[v] = (v8){0};
        for (int64_t b = 0; b < rows; b++)
            for (int v = 0; v < nv; v++) acc[v] = acc[v] + *(const v8u *)(G + b * gs + c + v * WIDTH);
        for (int v = 0; v < nv; v++) *(v8u *)(out + c + v * WIDTH) = acc[v];
    }
}

/* src (r, c) row-major into dst (R, C) at the top left, zero elsewhere; transposed: dst[j][i] = src[i][j]. */
static void pack(const float *src, int r, int c, float *dst, int R, int C, int transposed) {
    memset(dst, 0, sizeof(float) * R * C);
    for (int i = 0; i < r; i++)
        for (int j = 0; j < c; j++) {
            if (transposed) dst[j * C + i] = src[i * c + j];
            else dst[i * C + j] = src[i * c + j];
        }
}

/* One minibatch of B samples. sizes[0..L]: the widths (sizes[0] the first layer's outputs, sizes[L] the
 * actions); inputs = 2C + 2. cols (B, 2): x and C + y, the one-hot columns; theta (B, 2); target (B, sizes[L]).
 * w1 (sizes[0], inputs) and b1; w[l] (sizes[l + 1], sizes[l]) and b[l] for the L layers after the first, as
 * torch holds them. Out: g_w1, g_b1, g_w[l], g_b[l] in the same shapes, and *loss. Returns 1 where a width
 * exceeds MAX_HIDDEN or memory runs out, 2 where a column index is outside 0..inputs - 3, else 0. */
int regression_gradients(int64_t B, int L, const int64_t *sizes, int64_t inputs, const int64_t *cols,
                         const float *theta, const float *target, const float *w1, const float *b1,
                         const float *const *w, const float *const *b, float slope, float *g_w1, float *g_b1,
                         float *const *g_w, float *const *g_b, double *loss) {
    if (L < 1 || L > 16) return 1;
    for (int64_t i = 0; i < 2 * B; i++)
        if (cols[i] < 0 || cols[i] >= inputs - 2) return 2;  /* a cell outside the one-hot columns */
    int dims[17], offset[18];  /* padded widths; offsets of each layer's activations in H */
    offset[0] = 0;
    for (int l = 0; l <= L; l++) {
        if (sizes[l] > MAX_HIDDEN) return 1;
        dims[l] = (int)((sizes[l] + WIDTH - 1) / WIDTH * WIDTH);
        offset[l + 1] = offset[l] + dims[l];
    }
    const int64_t Bp = (B + GROUP - 1) / GROUP * GROUP, width = offset[L + 1];
    const int A = (int)sizes[L], C2 = (int)inputs - 2;
    int64_t packed = 2 * (int64_t)inputs * dims[0] + dims[0];
    for (int l = 0; l < L; l++) packed += 2 * (int64_t)dims[l] * dims[l + 1] + dims[l + 1] + (int64_t)dims[l + 1] * dims[l];
    /* H: every layer's output per sample (post-activation; the last: the values), G: the gradients likewise */
    /* the scratch is kept from call to call (one per thread, grown as needed): a fresh megabyte per step
     * would come back from the OS as new pages, zeroed, every time */
    static __thread float *mem = 0;
    static __thread int64_t capacity = 0;
    const int64_t need = 2 * Bp * width + packed;
    if (need > capacity) {
        free(mem);
        mem = malloc(sizeof(float) * need);
        capacity = mem ? need : 0;
        if (!mem) return 1;
    }
    float *H = mem, *G = H + Bp * width, *p = G + Bp * width;
    float *w1t = p; p += inputs * dims[0];  /* (inputs, dims[0]): row c = the first layer's column c */
    float *b1p = p; p += dims[0];
    float *gcol = p; p += inputs * dims[0];  /* the first layer's weight gradient, (inputs, dims[0]) */
    float *wt[16], *wn[16], *bp[16], *gw[16];
    for (int l = 0; l < L; l++) {
        wt[l] = p; p += (int64_t)dims[l] * dims[l + 1];  /* forward: (in, out) */
        wn[l] = p; p += (int64_t)dims[l + 1] * dims[l];  /* backward: (out, in) */
        bp[l] = p; p += dims[l + 1];
        gw[l] = p; p += (int64_t)dims[l + 1] * dims[l];  /* the weight gradient, padded */
    }
    pack(w1, (int)sizes[0], (int)inputs, w1t, (int)inputs, dims[0], 1);
    pack(b1, 1, (int)sizes[0], b1p, 1, dims[0], 0);
    for (int l = 0; l < L; l++) {
        pack(w[l], (int)sizes[l + 1], (int)sizes[l], wt[l], dims[l], dims[l + 1], 1);
        pack(w[l], (int)sizes[l + 1], (int)sizes[l], wn[l], dims[l + 1], dims[l], 0);
        pack(b[l], 1, (int)sizes[l + 1], bp[l], 1, dims[l + 1], 0);
    }
    const int h0 = dims[0];
    static __thread float zeros[MAX_HIDDEN] __attribute__((aligned(32)));
    /* forward: the first layer (theta's two columns, then the bias, then the two cells' columns), LeakyReLU */
    for (int64_t s = 0; s < Bp; s++) {
        float *h = H + s * width;
        if (s >= B) { memset(h, 0, sizeof(float) * h0); continue; }
        const float *rx = w1t + cols[2 * s] * h0, *ry = w1t + cols[2 * s + 1] * h0;
        const float *t0 = w1t + (int64_t)C2 * h0, *t1 = t0 + h0;
        v8 th0 = splat(theta[2 * s]), th1 = splat(theta[2 * s + 1]);
        for (int k = 0; k < h0; k += WIDTH) {
            v8 z = vfma(th1, *(const v8u *)(t1 + k), th0 * *(const v8u *)(t0 + k));
            z = *(const v8u *)(b1p + k) + z;
            z = z + *(const v8u *)(rx + k);
            z = z + *(const v8u *)(ry + k);
            *(v8u *)(h + k) = leaky(z, slope);
        }
    }
    for (int64_t s0 = 0; s0 < Bp; s0 += GROUP)
        for (int l = 0; l < L; l++)
            layer(dims[l], dims[l + 1], H + s0 * width + offset[l], (int)width, wt[l], bp[l],
                  H + s0 * width + offset[l + 1], (int)width, l < L - 1, slope);
    /* loss and d loss / d values: 2 (Q - target) / (B A) */
    const float scale = (float)(2.0 / ((double)B * A));
    double total = 0.0;
    for (int64_t s = 0; s < Bp; s++) {
        const float *q = H + s * width + offset[L];
        float *g = G + s * width + offset[L];
        memset(g, 0, sizeof(float) * dims[L]);
        if (s >= B) continue;
        for (int a = 0; a < A; a++) {
            const float d = q[a] - target[s * A + a];
            total += (double)d * d;
            g[a] = d * scale;
        }
    }
    *loss = total / ((double)B * A);
    /* backward: layer l's weight gradient G[l + 1]^T H[l], its bias gradient the sum of G[l + 1], and
     * G[l] = (G[l + 1] W_l) times LeakyReLU's slope where H[l] <= 0 */
    for (int l = L - 1; l >= 0; l--) {
        outer((int)B, dims[l + 1], dims[l], G + offset[l + 1], (int)width, H + offset[l], (int)width, gw[l]);
        column_sums(B, dims[l + 1], G + offset[l + 1], width, bp[l]);  /* the packed bias is no longer read */
        memcpy(g_b[l], bp[l], sizeof(float) * sizes[l + 1]);
        for (int i = 0; i < sizes[l + 1]; i++)
            for (int k = 0; k < sizes[l]; k++) g_w[l][i * sizes[l] + k] = gw[l][i * dims[l] + k];
        for (int64_t s0 = 0; s0 < Bp; s0 += GROUP)
            layer(dims[l + 1], dims[l], G + s0 * width + offset[l + 1], (int)width, wn[l], zeros,
                  G + s0 * width + offset[l], (int)width, 0, slope);
        for (int64_t s = 0; s < Bp; s++) {
            const float *h = H + s * width + offset[l];
            float *g = G + s * width + offset[l];
            for (int k = 0; k < dims[l]; k += WIDTH) {
                v8 hv = *(const v8u *)(h + k), gv = *(const v8u *)(g + k);
                i8v positive = hv > (v8){0};
                *(v8u *)(g + k) = (v8)((positive & (i8v)gv) | (~positive & (i8v)(gv * slope)));
            }
        }
    }
    /* the first layer: bias, theta's columns, and the one-hot columns (sums in sample order) */
    memset(gcol, 0, sizeof(float) * inputs * h0);
    for (int64_t s = 0; s < B; s++) {
        const float *g = G + s * width;
        float *cx = gcol + cols[2 * s] * h0, *cy = gcol + cols[2 * s + 1] * h0;
        float *c0 = gcol + (int64_t)C2 * h0, *c1 = c0 + h0;
        v8 th0 = splat(theta[2 * s]), th1 = splat(theta[2 * s + 1]);
        for (int k = 0; k < h0; k += WIDTH) {
            v8 gv = *(const v8u *)(g + k);
            *(v8u *)(cx + k) = *(v8u *)(cx + k) + gv;
            *(v8u *)(cy + k) = *(v8u *)(cy + k) + gv;
            *(v8u *)(c0 + k) = vfma(th0, gv, *(v8u *)(c0 + k));
            *(v8u *)(c1 + k) = vfma(th1, gv, *(v8u *)(c1 + k));
        }
    }
    column_sums(B, h0, G, width, b1p);
    memcpy(g_b1, b1p, sizeof(float) * sizes[0]);
    for (int j = 0; j < sizes[0]; j++)
        for (int c = 0; c < inputs; c++) g_w1[j * inputs + c] = gcol[c * h0 + j];
    return 0;
}
