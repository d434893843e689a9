/* prcl: the pass-free candidate ICM (SPEC.md section 9 from the caller's candidate lists and
 * normalisation ranges), launched by prcl/icm/indexed.py. OpenCL C 1.2, float32.
 *
 * No M x N block exists: T = x_i . y_j is a dot product of two descriptors wherever it is
 * needed. prcl_idx_lines gives each candidate node (i, j) T at the node and, per slope of
 * SeqConv's lines (SPEC 3), the raw sum of T over the line's in-range positions and their count
 * (positions outside rows 0..M-1 or columns 0..N-1 are skipped: the border rule of
 * prcl_cand_lines in kernels/candidates.cl, there applied to a block of T).
 *
 * Defines: PRCL_IDX_DV (descriptor floats / 8, rows zero-padded to whole float8 vectors),
 * PRCL_IDX_SEQ (1: the line sums too), PRCL_IDX_U0 (the position at offset (0, 0)) and, with
 * PRCL_IDX_SEQ, the line tables of prcl.icm.candidates.line_defines (PRCL_CAND_U, _S, _L, _PR,
 * _PC, _POS).
 */

#include "dot8.h"
/* x . y of two rows of 8 PRCL_IDX_DV floats */
#define prcl_idx_dot(x, y) prcl_dot8((x), (y), PRCL_IDX_DV)

#if PRCL_IDX_SEQ
__constant int prcl_idx_pr[PRCL_CAND_U] = PRCL_CAND_PR;
__constant int prcl_idx_pc[PRCL_CAND_U] = PRCL_CAND_PC;
__constant int prcl_idx_pos[PRCL_CAND_S * PRCL_CAND_L] = PRCL_CAND_POS;
#endif

/* Nodes n0 .. n0 + count - 1 (rows[], cols[]: every node's database row and query column; A:
 * M rows, B: N rows of 8 PRCL_IDX_DV floats): tval[n - n0] = T at the node; with PRCL_IDX_SEQ
 * lsum[(n - n0) S + s] = the sum of T over slope s's in-range line positions and lcnt[...] their
 * count. */
__kernel void prcl_idx_lines(const int count, const int n0, const int M, const int N,
                             __global const int *restrict rows, __global const int *restrict cols,
                             __global const float *restrict A, __global const float *restrict B,
                             __global float *restrict tval, __global float *restrict lsum,
                             __global float *restrict lcnt)
{
    const int t = (int)get_global_id(0);
    if (t >= count)
        return;
    const int i = rows[n0 + t], j = cols[n0 + t];
#if PRCL_IDX_SEQ
    float v[PRCL_CAND_U];
    int ok[PRCL_CAND_U];
    for (int u = 0; u < PRCL_CAND_U; ++u) {
        const int r = i + prcl_idx_pr[u], c = j + prcl_idx_pc[u];
        ok[u] = r >= 0 && r < M && c >= 0 && c < N;
        v[u] = ok[u] ? prcl_idx_dot(A + (size_t)r * (8 * PRCL_IDX_DV), B + (size_t)c * (8 * PRCL_IDX_DV))
                     : 0.0f;
    }
    tval[t] = v[PRCL_IDX_U0];
    for (int s = 0; s < PRCL_CAND_S; ++s) {
        float sum = 0.0f;
        int k = 0;
        for (int q = 0; q < PRCL_CAND_L; ++q) {
            const int u = prcl_idx_pos[s * PRCL_CAND_L + q];
            if (ok[u]) {
                sum += v[u];
                ++k;
            }
        }
        lsum[(size_t)t * PRCL_CAND_S + s] = sum;
        lcnt[(size_t)t * PRCL_CAND_S + s] = (float)k;
    }
#else
    tval[t] = prcl_idx_dot(A + (size_t)i * (8 * PRCL_IDX_DV), B + (size_t)j * (8 * PRCL_IDX_DV));
#endif
}
