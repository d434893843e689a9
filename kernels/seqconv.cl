/* prcl: SeqConv line sums (SPEC.md section 3). OpenCL C 1.2, float32.
 *
 * The sample positions come from the host in exact integers (prcl/seqlines.py):
 *   dcol[t]               query offset d of sample t, t < PRCL_SEQ_LEN
 *   drow[s * LEN + t]     database offset o(v_s, d_t) = round_half_away(v_s * d_t)
 * Samples outside the matrix are dropped (the line is truncated at the borders).
 *
 * Compile-time constants (-D):
 *   PRCL_SEQ_LEN     L, samples per line
 *   PRCL_SEQ_SLOPES  number of slopes
 *   PRCL_SEQ_MEAN    0: max over slopes of the line SUM (the ICM target), 1: of the line MEAN
 */

/* The sequence value of node (i, j) of the M x N matrix P. */
inline float prcl_seq_value(__global const float *restrict P, const int M, const int N,
                            const int i, const int j,
                            __constant const int *restrict drow, __constant const int *restrict dcol)
{
    float best = -INFINITY;
    for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
        float sum = 0.0f;
#if PRCL_SEQ_MEAN
        int count = 0;
#endif
        for (int t = 0; t < PRCL_SEQ_LEN; ++t) {
            const int r = i + drow[s * PRCL_SEQ_LEN + t];
            const int c = j + dcol[t];
            if (r >= 0 && r < M && c >= 0 && c < N) {
                sum += P[(size_t)r * N + c];
#if PRCL_SEQ_MEAN
                ++count;
#endif
            }
        }
#if PRCL_SEQ_MEAN
        sum /= (float)count;   /* d = 0 (o = 0) is always in range: count >= 1 */
#endif
        best = fmax(best, sum);
    }
    return best;
}

/* Standalone SeqConv (or SeqSum): out_ij = prcl_seq_value(P, i, j). Global size (N, M). */
__kernel void prcl_seqconv(const int M, const int N, __global const float *restrict P,
                           __constant const int *restrict drow, __constant const int *restrict dcol,
                           __global float *restrict out)
{
    const int j = (int)get_global_id(0);
    const int i = (int)get_global_id(1);
    if (i >= M || j >= N)
        return;
    out[(size_t)i * N + j] = prcl_seq_value(P, M, N, i, j, drow, dcol);
}
