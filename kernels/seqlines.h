/* prcl: SeqConv's lines (SPEC.md section 3), shared device code: #include "seqlines.h"
 * (prcl.device resolves the include once per program). OpenCL C 1.2, float32.
 *
 * The sample positions come from the host's exact integer table (prcl/seqlines.py), baked in
 * as compile-time constants so the compiler sees every offset (and loads each of the distinct
 * positions once: 23 for L = 11 and the five slopes):
 *   PRCL_SEQ_DCOL   {d_0, ..., d_{L-1}}               query offset of sample t
 *   PRCL_SEQ_DROW   {o(v_0, d_0), ..., o(v_S-1, d_L-1)} database offset, slope-major
 *   PRCL_SEQ_RMIN / PRCL_SEQ_RMAX, PRCL_SEQ_CMIN / PRCL_SEQ_CMAX   extremes of the offsets
 *   PRCL_SEQ_LEN (L), PRCL_SEQ_SLOPES, PRCL_SEQ_MEAN (0: max of line SUMS, the ICM target;
 *   1: max of line MEANS, standalone SeqConv)
 * Samples outside the matrix are dropped (the line is truncated at the borders); nodes whose
 * whole window is inside take a branch without the checks.
 */

__constant int prcl_seq_drow[PRCL_SEQ_SLOPES * PRCL_SEQ_LEN] = PRCL_SEQ_DROW;
__constant int prcl_seq_dcol[PRCL_SEQ_LEN] = PRCL_SEQ_DCOL;

/* The sequence value of node (i, j) of the M x N matrix P. */
inline float prcl_seq_value(__global const float *restrict P, const int M, const int N,
                            const int i, const int j)
{
    float best = -INFINITY;
    __global const float *restrict c = P + (size_t)i * N + j;
    if (i + PRCL_SEQ_RMIN >= 0 && i + PRCL_SEQ_RMAX < M &&
        j + PRCL_SEQ_CMIN >= 0 && j + PRCL_SEQ_CMAX < N) {
#pragma unroll
        for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
            float sum = 0.0f;
#pragma unroll
            for (int t = 0; t < PRCL_SEQ_LEN; ++t)
                sum += c[prcl_seq_drow[s * PRCL_SEQ_LEN + t] * N + prcl_seq_dcol[t]];
#if PRCL_SEQ_MEAN
            sum /= (float)PRCL_SEQ_LEN;
#endif
            best = fmax(best, sum);
        }
        return best;
    }
    for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
        float sum = 0.0f;
        int count = 0;
        for (int t = 0; t < PRCL_SEQ_LEN; ++t) {
            const int r = i + prcl_seq_drow[s * PRCL_SEQ_LEN + t];
            const int col = j + prcl_seq_dcol[t];
            if (r >= 0 && r < M && col >= 0 && col < N) {
                sum += P[(size_t)r * N + col];
                ++count;
            }
        }
#if PRCL_SEQ_MEAN
        sum /= (float)count;   /* d = 0 (o = 0) is always in range: count >= 1 */
#endif
        best = fmax(best, sum);
    }
    return best;
}

/* Is the window of every node (i, j0 .. j0+width-1) inside the matrix? */
inline int prcl_seq_block_inside(const int M, const int N, const int i, const int j0, const int width)
{
    return i + PRCL_SEQ_RMIN >= 0 && i + PRCL_SEQ_RMAX < M &&
           j0 + PRCL_SEQ_CMIN >= 0 && j0 + width - 1 + PRCL_SEQ_CMAX < N;
}

#ifdef PRCL_SEQ_VEC
#define PRCL_SEQ_CAT_(a, b) a##b
#define PRCL_SEQ_CAT(a, b) PRCL_SEQ_CAT_(a, b)
#define PRCL_SEQ_FLOATV PRCL_SEQ_CAT(float, PRCL_SEQ_VEC)
#define PRCL_SEQ_LOADV(p) PRCL_SEQ_CAT(vload, PRCL_SEQ_VEC)(0, (p))
#define PRCL_SEQ_STOREV(v, p) PRCL_SEQ_CAT(vstore, PRCL_SEQ_VEC)((v), 0, (p))

/* The sequence values of PRCL_SEQ_VEC consecutive nodes of a row, c pointing at the first;
 * only for blocks where prcl_seq_block_inside holds (no checks, every line whole). */
inline PRCL_SEQ_FLOATV prcl_seq_value_v(__global const float *restrict c, const int N)
{
    PRCL_SEQ_FLOATV best = (PRCL_SEQ_FLOATV)(-INFINITY);
#pragma unroll
    for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
        PRCL_SEQ_FLOATV sum = (PRCL_SEQ_FLOATV)(0.0f);
#pragma unroll
        for (int t = 0; t < PRCL_SEQ_LEN; ++t)
            sum += PRCL_SEQ_LOADV(c + prcl_seq_drow[s * PRCL_SEQ_LEN + t] * N + prcl_seq_dcol[t]);
#if PRCL_SEQ_MEAN
        sum /= (float)PRCL_SEQ_LEN;
#endif
        best = fmax(best, sum);
    }
    return best;
}
#endif
