/* Episode totals G of the gathering game: the backward recursion of FactoredMDP.discounted_sums
 * (rp_torchrl/game/mdp.py) in C, built on first use by rp_torchrl/game/native.py.
 *
 *     V_1 = r,   u[x, y] = sum_j wx[j, x] V_t[x + o_j, y]              (x's move, 5-point stencil)
 *                V_{t+1}[x, y] = r[x, y] + sum_j wy[j, x, y] u[x, y + o_j]   (y's move given x's cell)
 *
 * with the offsets o_j = (0, -n, -1, 1, n) of a cell's neighbourhood on the n x n grid. The arithmetic
 * is the torch loop's, operation for operation: u starts as one product, then every term is one fused
 * multiply-add in stencil order (torch's vectorised addcmul fuses them too), so both give the same bits.
 * Terms whose neighbour is off the grid are skipped: their weight is 0, and the torch loop's fma(0, .,
 * acc) leaves acc unchanged.
 *
 * Layout: LANES (type, table) pairs side by side, the lane innermost, so each term is a run of LANES
 * contiguous fused multiply-adds. A state's terms are summed in registers and stored once, and a
 * block's arrays (about 0.64 MB for 16 lanes) stay close to the core for all steps: 16 lanes ran
 * about 15% faster than 32 (1.3 MB) on a Zen3 core with 512 KB of L2. No threads here: the caller
 * runs blocks on several threads (ctypes releases the GIL).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define LANES 16

int stencil_lanes(void) { return LANES; }

/* LANES outputs of up to five stencil terms, accumulated in registers in stencil order: the first term
 * a product (or, with `add`, a fused multiply-add onto it), then one fused multiply-add a term. M is a
 * compile-time count, so the lane loop vectorises with the sum held in a register. */
#define TERMS(M)                                                                                         \
    static inline void terms##M(const double *const *w, const double *const *v, const double *add,      \
                                double *restrict out) {                                                  \
        for (int l = 0; l < LANES; l++) {                                                                \
            double acc = add ? fma(w[0][l], v[0][l], add[l]) : w[0][l] * v[0][l];                        \
            for (int k = 1; k < M; k++) acc = fma(w[k][l], v[k][l], acc);                                \
            out[l] = acc;                                                                                \
        }                                                                                                \
    }
TERMS(1)
TERMS(2)
TERMS(3)
TERMS(4)
TERMS(5)

static inline void terms(int m, const double *const *w, const double *const *v, const double *add,
                         double *restrict out) {
    switch (m) {
        case 5: terms5(w, v, add, out); break;
        case 4: terms4(w, v, add, out); break;
        case 3: terms3(w, v, add, out); break;
        case 2: terms2(w, v, add, out); break;
        default: terms1(w, v, add, out);
    }
}

/* One block: wx (5, C, LANES), wy (5, C, C, LANES), r and v (C, C, LANES); u is scratch (C, C, LANES). */
static void block_sums(int n, int steps, const double *wx, const double *wy, const double *r,
                       double *restrict v, double *restrict u, const int64_t *off, const uint8_t *valid) {
    const int C = n * n, row = C * LANES;
    memcpy(v, r, sizeof(double) * C * row);
    for (int t = 0; t < steps - 1; t++) {
        for (int x = 0; x < C; x++) {  /* x's move */
            const double *w[5], *vj[5];
            int m = 0;
            for (int j = 0; j < 5; j++)
                if (j == 0 || valid[j * C + x]) {
                    w[m] = wx + (j * C + x) * LANES;
                    vj[m++] = v + (x + off[j]) * row;
                }
            double *ux = u + x * row;
            for (int y = 0; y < C; y++) {
                const double *at[5];
                for (int k = 0; k < m; k++) at[k] = vj[k] + y * LANES;
                terms(m, w, at, NULL, ux + y * LANES);
            }
        }
        for (int x = 0; x < C; x++) {  /* y's move given x's cell, then + r */
            for (int y = 0; y < C; y++) {
                const int i = x * row + y * LANES;
                const double *w[5], *at[5];
                int m = 0;
                for (int j = 0; j < 5; j++)
                    if (j == 0 || valid[j * C + y]) {
                        w[m] = wy + (size_t)j * C * row + i;
                        at[m++] = u + i + off[j] * LANES;
                    }
                terms(m, w, at, r + i, v + i);
            }
        }
    }
}

/* blocks [first, last) of arrays laid out block after block: wx (B, 5, C, LANES), wy (B, 5, C, C, LANES),
 * r and v (B, C, C, LANES); off (5,) the stencil offsets; valid (5, C): whether c + o_j is c's neighbour.
 * Returns 0, or -1 if the scratch buffer could not be allocated. */
int backward_sums(int64_t first, int64_t last, int n, int steps, const double *wx, const double *wy,
                  const double *r, double *v, const int64_t *off, const uint8_t *valid) {
    const int64_t C = n * n, cells = C * C * LANES;
    double *u = malloc(sizeof(double) * cells);
    if (u == NULL) return -1;
    for (int64_t b = first; b < last; b++)
        block_sums(n, steps, wx + b * 5 * C * LANES, wy + b * 5 * cells, r + b * cells, v + b * cells, u, off,
                   valid);
    free(u);
    return 0;
}

/* G's recursion for deterministic tables of y (FactoredMDP.table_totals), each block's weights built here
 * from per-type arrays and the tables: the values FactoredMDP.discounted_sums forms as torch tensors from
 * one-hot tables for backward_sums, copied, so the same bits, without the (5, C, C, pairs) weights of every
 * pair in memory at once.
 *
 * Pairs [first * LANES, last * LANES) of N: pair i is type type_idx[i] with table tables[table_idx[i]]
 * (P, S) int64, actions in [0, A) (checked by the caller). wx_types (K, 5, C): x's stencil weights per
 * type; r_types (K, C * C); agent (5, A, C): y's stencil weights per action, agent[j, a, y] =
 * P[a, y, y + o_j]. out (C * C, N): V at every joint state, pairs innermost. Returns 0, or -1 if scratch
 * could not be allocated. */
int table_sums(int64_t first, int64_t last, int64_t N, int n, int steps, int A, const double *wx_types,
               const double *r_types, const double *agent, const int64_t *type_idx, const int64_t *table_idx,
               const int64_t *tables, const int64_t *off, const uint8_t *valid, double *out) {
    const int64_t C = n * n, S = C * C, cells = S * LANES;
    double *wx = malloc(sizeof(double) * 5 * C * LANES), *wy = malloc(sizeof(double) * 5 * cells),
           *r = malloc(sizeof(double) * cells), *v = malloc(sizeof(double) * cells),
           *u = malloc(sizeof(double) * cells);
    if (wx == NULL || wy == NULL || r == NULL || v == NULL || u == NULL) {
        free(wx);
        free(wy);
        free(r);
        free(v);
        free(u);
        return -1;
    }
    for (int64_t b = first; b < last; b++) {
        const int64_t i0 = b * LANES;
        for (int l = 0; l < LANES; l++) {  /* lane l: pair i0 + l, or a padding lane of zeros */
            const int64_t i = i0 + l;
            const int live = i < N;
            const double *wx_k = live ? wx_types + type_idx[i] * 5 * C : NULL;
            const double *r_k = live ? r_types + type_idx[i] * S : NULL;
            const int64_t *table = live ? tables + table_idx[i] * S : NULL;
            for (int64_t c = 0; c < 5 * C; c++) wx[c * LANES + l] = live ? wx_k[c] : 0.0;
            for (int64_t s = 0; s < S; s++) {
                r[s * LANES + l] = live ? r_k[s] : 0.0;
                const int64_t y = s % C, a = live ? table[s] : 0;
                for (int j = 0; j < 5; j++) wy[(j * S + s) * LANES + l] = live ? agent[(j * A + a) * C + y] : 0.0;
            }
        }
        block_sums(n, steps, wx, wy, r, v, u, off, valid);
        for (int64_t s = 0; s < S; s++)
            for (int l = 0; l < LANES && i0 + l < N; l++) out[s * N + i0 + l] = v[s * LANES + l];
    }
    free(wx);
    free(wy);
    free(r);
    free(v);
    free(u);
    return 0;
}

/* Row vectors under a single agent's kernel, d0^T K^H: soft_bellman.start_row_power in
 * rp_torchrl/game/soft_bellman.py, whose torch ops (row_step_weights, then _stencil_steps) this computes
 * operation for operation (the same bits). With K = gamma * P_pi and its pull weights on the 5-point
 * stencil (the neighbourhood is symmetric),
 *
 *     w[j, c] = K[c + o_j, c] = sum_a pi[c + o_j, a] * k_in[a, j, c],   k_in[a, j, c] = gamma P[a, c + o_j, c]
 *     v_0 = e_start,   v_{t+1}[c] = sum_j w[j, c] v_t[c + o_j]
 *
 * each sum one product, then one fused multiply-add a term in order. k_in is 0 off the grid, and an
 * off-grid term reads the cell itself with its zero weight: fma(0, v, acc) = acc.
 *
 * Layout: ROW_LANES rows side by side, the lane innermost; a block's weights and rows (about 22 KB)
 * stay in a core's L1 cache for all the steps. */
#define ROW_LANES 16

int row_lanes(void) { return ROW_LANES; }

static void block_steps(int C, int steps, const double *w, double *v, double *u, const int *neighbour) {
    double *from = v, *to = u;
    for (int t = 0; t < steps; t++) {
        for (int c = 0; c < C; c++) {
            const int *at = neighbour + 5 * c;
            const double *v0 = from + at[0], *v1 = from + at[1], *v2 = from + at[2], *v3 = from + at[3],
                         *v4 = from + at[4];
            const double *w0 = w + c * ROW_LANES, *w1 = w0 + C * ROW_LANES, *w2 = w1 + C * ROW_LANES,
                         *w3 = w2 + C * ROW_LANES, *w4 = w3 + C * ROW_LANES;
            double *restrict out = to + c * ROW_LANES;
            for (int l = 0; l < ROW_LANES; l++) {  /* the five terms in a register, one store */
                double acc = w0[l] * v0[l];
                acc = fma(w1[l], v1[l], acc);
                acc = fma(w2[l], v2[l], acc);
                acc = fma(w3[l], v3[l], acc);
                acc = fma(w4[l], v4[l], acc);
                out[l] = acc;
            }
        }
        double *swap = from;
        from = to;
        to = swap;
    }
    if (from != v) memcpy(v, from, sizeof(double) * C * ROW_LANES);
}

/* Blocks [first, last) of ROW_LANES rows of policy (N, C, A); k_in (A, 5, C); off (5,), valid (5, C) as
 * for backward_sums; out (N, C): row i's d0^T K^steps. Returns 0, or -1 if scratch could not be allocated. */
int row_powers(int64_t first, int64_t last, int64_t N, int n, int A, int steps, int start, const double *policy,
               const double *k_in, const int64_t *off, const uint8_t *valid, double *out) {
    const int C = n * n;
    double *w = malloc(sizeof(double) * 5 * C * ROW_LANES), *v = malloc(sizeof(double) * C * ROW_LANES),
           *u = malloc(sizeof(double) * C * ROW_LANES);
    int *neighbour = malloc(sizeof(int) * 5 * C);  /* where term j of cell c reads v, in doubles */
    if (w == NULL || v == NULL || u == NULL || neighbour == NULL) {
        free(w);
        free(v);
        free(u);
        free(neighbour);
        return -1;
    }
    for (int c = 0; c < C; c++)
        for (int j = 0; j < 5; j++) neighbour[5 * c + j] = (valid[j * C + c] ? c + (int)off[j] : c) * ROW_LANES;
    for (int64_t b = first; b < last; b++) {
        const int64_t i0 = b * ROW_LANES;
        for (int j = 0; j < 5; j++)
            for (int c = 0; c < C; c++) {
                const int source = valid[j * C + c] ? c + (int)off[j] : c;
                double *wjc = w + (j * C + c) * ROW_LANES;
                for (int l = 0; l < ROW_LANES; l++) {
                    if (i0 + l >= N) {  /* a padding lane: no kernel, a zero row */
                        wjc[l] = 0.0;
                        continue;
                    }
                    const double *pi = policy + ((i0 + l) * C + source) * A;
                    double acc = pi[0] * k_in[j * C + c];
                    for (int a = 1; a < A; a++) acc = fma(pi[a], k_in[(a * 5 + j) * C + c], acc);
                    wjc[l] = acc;
                }
            }
        memset(v, 0, sizeof(double) * C * ROW_LANES);
        for (int l = 0; l < ROW_LANES; l++) v[start * ROW_LANES + l] = 1.0;
        block_steps(C, steps, w, v, u, neighbour);
        for (int l = 0; l < ROW_LANES && i0 + l < N; l++)
            for (int c = 0; c < C; c++) out[(i0 + l) * C + c] = v[c * ROW_LANES + l];
    }
    free(w);
    free(v);
    free(u);
    free(neighbour);
    return 0;
}
