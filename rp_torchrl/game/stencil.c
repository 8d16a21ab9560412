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
 * contiguous fused multiply-adds and a block's arrays (about 1.3 MB) stay in a core's L2 cache for all
 * steps. No threads here: the caller runs blocks on several threads (ctypes releases the GIL).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define LANES 32

int stencil_lanes(void) { return LANES; }

/* One block: wx (5, C, LANES), wy (5, C, C, LANES), r and v (C, C, LANES); u is scratch (C, C, LANES). */
static void block_sums(int n, int steps, const double *wx, const double *wy, const double *r,
                       double *restrict v, double *restrict u, const int64_t *off, const uint8_t *valid) {
    const int C = n * n, row = C * LANES;
    memcpy(v, r, sizeof(double) * C * row);
    for (int t = 0; t < steps - 1; t++) {
        for (int x = 0; x < C; x++) {  /* x's move */
            double *restrict ux = u + x * row;
            const double *w0 = wx + x * LANES, *vx = v + x * row;
            for (int y = 0; y < C; y++)
                for (int l = 0; l < LANES; l++) ux[y * LANES + l] = w0[l] * vx[y * LANES + l];
            for (int j = 1; j < 5; j++) {
                if (!valid[j * C + x]) continue;
                const double *wj = wx + (j * C + x) * LANES, *vj = v + (x + off[j]) * row;
                for (int y = 0; y < C; y++)
                    for (int l = 0; l < LANES; l++)
                        ux[y * LANES + l] = fma(wj[l], vj[y * LANES + l], ux[y * LANES + l]);
            }
        }
        for (int x = 0; x < C; x++) {  /* y's move given x's cell, then + r */
            for (int y = 0; y < C; y++) {
                const int i = x * row + y * LANES;
                double *restrict vi = v + i;
                const double *ui = u + i, *ri = r + i, *w0 = wy + i;
                for (int l = 0; l < LANES; l++) vi[l] = fma(w0[l], ui[l], ri[l]);
                for (int j = 1; j < 5; j++) {
                    if (!valid[j * C + y]) continue;
                    const double *wj = wy + (size_t)j * C * row + i, *uj = ui + off[j] * LANES;
                    for (int l = 0; l < LANES; l++) vi[l] = fma(wj[l], uj[l], vi[l]);
                }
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
