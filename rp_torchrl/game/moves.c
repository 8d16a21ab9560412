/* One step of GatheringEnv (rp_torchrl/envs/gathering.py) in C, built with stencil.c by
 * rp_torchrl/game/native.py: the env's chain of about twenty batched gathers and index operations in
 * one call, with the same draws (MoveTable.draw in rp_torchrl/game/sampling.py) and so the same bits.
 *
 * A draw from an alias table: with scaled = u * W (one float64 product), the slot is offset + (int)
 * scaled, kept iff scaled < threshold[slot], and the pick is 2 * slot + keep; the outcome tables are
 * read at the pick. y moves first (its row: its action and cell), then the reward R(s_t) of the state
 * before the move is read, then x moves (its row: its cell and its type's slot in the bank). The
 * one-hot observation of the new state, the step count and the done flags are written last.
 *
 * x's tables and the rewards are large (one row per cell and type in play) and read at random, so the
 * instances run in chunks and each kind of read is its own pass over a chunk: the reads of a pass are
 * independent, and the core keeps many of their cache misses in flight at once.
 */
#include <stdint.h>
#include <string.h>

#define CHUNK 256

/* Returns 0, or 1 + the first instance whose action is outside 0..actions-1 (then nothing is written). */
int gathering_step(int64_t B, int64_t C, int64_t actions, const double *u, const int64_t *action,
                   int64_t y_width, const double *y_threshold, const uint8_t *y_cell, const int32_t *y_next,
                   int64_t x_width, const double *x_threshold, const uint8_t *x_label, const uint8_t *x_cell,
                   const float *reward_flat, const int64_t *slot,
                   const int64_t *x_offset, const int64_t *y_offset, const int64_t *s, const int64_t *x_base,
                   int64_t *x_out, int64_t *y_out, int64_t *s_out, int64_t *x_offset_out, int64_t *y_offset_out,
                   int64_t *x_action_out, float *reward_out, float *observation,
                   int64_t horizon, int64_t *t, uint8_t *truncated, uint8_t *done, uint8_t *terminated,
                   uint8_t *new_partner) {
    for (int64_t i = 0; i < B; i++)
        if (action[i] < 0 || action[i] >= actions) return (int)(1 + i);
    const double yw = (double)y_width, xw = (double)x_width;
    const int64_t y_action_stride = C * y_width, x_stride = B * x_width;
    int64_t pick[CHUNK];
    for (int64_t lo = 0; lo < B; lo += CHUNK) {
        const int64_t hi = lo + CHUNK < B ? lo + CHUNK : B;
        for (int64_t i = lo; i < hi; i++) {  /* y: row (action, cell); its tables are small */
            const double scaled = u[B + i] * yw;
            const int64_t at = y_offset[i] + action[i] * y_action_stride + (int64_t)scaled;
            const int64_t p = 2 * at + (scaled < y_threshold[at]);
            y_out[i] = y_cell[p];
            y_offset_out[i] = y_next[p];
        }
        for (int64_t i = lo; i < hi; i++) reward_out[i] = reward_flat[s[i] * B + slot[i]];  /* R(s_t) */
        for (int64_t i = lo; i < hi; i++) {  /* x: row (cell, slot) */
            const double scaled = u[i] * xw;
            const int64_t at = x_offset[i] + (int64_t)scaled;
            pick[i - lo] = 2 * at + (scaled < x_threshold[at]);
        }
        for (int64_t i = lo; i < hi; i++) {
            x_action_out[i] = x_label[pick[i - lo]];
            x_out[i] = x_cell[pick[i - lo]];
        }
    }
    for (int64_t i = 0; i < B; i++) {
        const int64_t x = x_out[i], y = y_out[i];
        float *row = observation + i * 2 * C;
        s_out[i] = x * C + y;
        x_offset_out[i] = x_base[i] + x * x_stride;
        memset(row, 0, sizeof(float) * 2 * C);
        row[x] = 1.0f;
        row[C + y] = 1.0f;
        t[i] += 1;  /* in place: the env's own counter, never an output */
        truncated[i] = done[i] = t[i] >= horizon;
        terminated[i] = new_partner[i] = 0;
    }
    return 0;
}

/* Steps t0..t1-1 of x's episodes: PartnerSampler.sample (rp_torchrl/game/sampling.py), the same draws from
 * the same uniforms. At step t row i draws the pick p from its uniform at its row offset, writes
 * x_actions[i, t] = label[p] and, but for the last step, x_cells[i, t + 1] = cell[p] (x_cells and x_actions
 * are (N, T), row-major), then goes on from next[p]; offset[i] is left at the row after step t1 - 1. The
 * uniforms of the steps come in groups of R rows, (N / R, t1 - t0, R): row i = g * R + r reads
 * u[g, t - t0, r] (one group, R = N: time-major (t1 - t0, N); a group per test type and episode: each
 * type's random stream writes its uniforms in place). Rows [first, last), a chunk of rows at a time over
 * all the steps, so the reads of a step are independent and their cache misses overlap, and a chunk's
 * output lines stay in cache across steps. Returns 0, or 1 + the index in u of a uniform outside [0, 1)
 * (the rows' outputs are then incomplete). */
int64_t partner_walks(int64_t first, int64_t last, int64_t N, int64_t t0, int64_t t1, int64_t T, int64_t R,
                      int64_t width, const double *threshold, const uint8_t *label, const uint8_t *cell,
                      const int32_t *next, int32_t *offset, const double *u, uint8_t *x_cells, uint8_t *x_actions) {
    const double w = (double)width;
    const int64_t steps = t1 - t0;
    int32_t at[CHUNK];
    int64_t base[CHUNK];  /* where row i's uniform of step t0 is; each later step's is R further on */
    for (int64_t lo = first; lo < last; lo += CHUNK) {
        const int64_t hi = lo + CHUNK < last ? lo + CHUNK : last;
        for (int64_t i = lo; i < hi; i++) {
            at[i - lo] = offset[i];
            base[i - lo] = (i / R) * steps * R + i % R;
        }
        for (int64_t t = t0; t < t1; t++) {
            const double *ut = u + (t - t0) * R;
            for (int64_t i = lo; i < hi; i++)
                if (!(ut[base[i - lo]] >= 0.0 && ut[base[i - lo]] < 1.0)) return 1 + (t - t0) * R + base[i - lo];
            for (int64_t i = lo; i < hi; i++) {
                const double scaled = ut[base[i - lo]] * w;
                const int32_t slot = at[i - lo] + (int32_t)scaled;
                const int32_t p = 2 * slot + (scaled < threshold[slot]);
                x_actions[i * T + t] = label[p];
                if (t + 1 < T) x_cells[i * T + t + 1] = cell[p];
                at[i - lo] = next[p];
            }
        }
        for (int64_t i = lo; i < hi; i++) offset[i] = at[i - lo];
    }
    return 0;
}
