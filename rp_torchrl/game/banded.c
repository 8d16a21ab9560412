/* Policy evaluation's linear solve, X = (I - gamma P_pi)^{-1} B, for soft_bellman.solve_policy_system_
 * (rp_torchrl/game/soft_bellman.py) in C, built with the other loops by rp_torchrl/game/native.py. It
 * computes what that function's torch ops compute (policy_system, then solve_banded_), operation for
 * operation, so both give the same bits:
 *
 *   the system   s = P[c, c', 0] pi[c, 0], then s = fma(P[c, c', a], pi[c, a], s) for a = 1, 2, ...
 *                (torch's addcmul), then s * (-gamma), plus 1 on the diagonal;
 *   elimination  Gaussian, without pivoting (I - gamma P_pi is strictly diagonally dominant):
 *                factor = A[i, k] / A[k, k] and every update a = a - f * b as a rounded product and a
 *                rounded difference (-ffp-contract=off: no fused multiply-add), in the same order; the back
 *                substitution subtracts the band's terms one by one, ascending, then divides.
 *
 * Only the band |c - c'| <= bw is built and touched, for a chunk of LANES systems at a time that stays
 * in cache (as torch ops: the dense (C, C, N) system, then about 300 small operations over the batch).
 *
 * Layout: policy (N, C, A); P_by_cell (C, C, A), P[a, c, c'] at [c, c', a]; B (C, M, N), the batch
 * innermost, overwritten by X.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define LANES 32

/* Systems [first, last) of the batch of N. Returns 0, or -1 if the band's scratch could not be allocated. */
int policy_solve(int64_t first, int64_t last, int64_t N, int C, int A, int M, int bw, double gamma,
                 const double *policy, const double *P_by_cell, double *B) {
    const int width = 2 * bw + 1;
    double *band = malloc(sizeof(double) * C * width * LANES), *pi = malloc(sizeof(double) * C * A * LANES);
    double factor[LANES];
    if (band == NULL || pi == NULL) {
        free(band);
        free(pi);
        return -1;
    }
#define U(i, j) (band + ((int64_t)(i) * width + (j) - (i) + bw) * LANES) /* A[i, j] of the chunk, |i - j| <= bw */
#define XT(i, m) (B + ((int64_t)(i) * M + (m)) * N + lo)
    for (int64_t lo = first; lo < last; lo += LANES) {
        const int len = (int)(last - lo < LANES ? last - lo : LANES);
        for (int l = 0; l < len; l++)  /* the chunk's policies, lane innermost: pi[c, a, l] */
            for (int ca = 0; ca < C * A; ca++) pi[ca * LANES + l] = policy[(lo + l) * C * A + ca];
        for (int c = 0; c < C; c++) {  /* the band of I - gamma P_pi */
            const int from = c - bw > 0 ? c - bw : 0, to = c + bw < C - 1 ? c + bw : C - 1;
            for (int d = from; d <= to; d++) {
                const double *p = P_by_cell + ((int64_t)c * C + d) * A, *pc = pi + (int64_t)c * A * LANES;
                double *restrict u = U(c, d);
                for (int l = 0; l < len; l++) u[l] = p[0] * pc[l];
                for (int a = 1; a < A; a++)
                    for (int l = 0; l < len; l++) u[l] = fma(p[a], pc[a * LANES + l], u[l]);
                for (int l = 0; l < len; l++) u[l] = u[l] * -gamma;
                if (d == c)
                    for (int l = 0; l < len; l++) u[l] = u[l] + 1.0;
            }
        }
        for (int k = 0; k < C - 1; k++) {  /* forward elimination: column k below the diagonal */
            const int end = (k + bw < C - 1 ? k + bw : C - 1) + 1;
            const double *akk = U(k, k);
            for (int i = k + 1; i < end; i++) {
                const double *aik = U(i, k);
                for (int l = 0; l < len; l++) factor[l] = aik[l] / akk[l];
                for (int j = k + 1; j < end; j++) {
                    double *restrict aij = U(i, j);
                    const double *akj = U(k, j);
                    for (int l = 0; l < len; l++) aij[l] = aij[l] - factor[l] * akj[l];
                }
                for (int m = 0; m < M; m++) {
                    double *restrict xim = XT(i, m);
                    const double *xkm = XT(k, m);
                    for (int l = 0; l < len; l++) xim[l] = xim[l] - factor[l] * xkm[l];
                }
            }
        }
        for (int k = C - 1; k >= 0; k--) {  /* back substitution, term by term in ascending order */
            const int end = (k + bw < C - 1 ? k + bw : C - 1) + 1;
            const double *akk = U(k, k);
            for (int m = 0; m < M; m++) {
                double *restrict xkm = XT(k, m);
                for (int j = k + 1; j < end; j++) {
                    const double *akj = U(k, j), *xjm = XT(j, m);
                    for (int l = 0; l < len; l++) xkm[l] = xkm[l] - akj[l] * xjm[l];
                }
                for (int l = 0; l < len; l++) xkm[l] = xkm[l] / akk[l];
            }
        }
    }
#undef U
#undef XT
    free(band);
    free(pi);
    return 0;
}
