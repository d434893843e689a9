/* prcl: the synchronous ICM update s_ij = -b / (2a) (SPEC.md section 2), fused with the
 * reduction of delta = max |S - P| to one scalar. OpenCL C 1.2, float32.
 * Built after seqconv.cl (prcl_seq_value, prcl_seq_value_v) in the same program.
 *
 * Compile-time constants (-D):
 *   PRCL_HAS_SUMS    1: num/den were written by the reducer; the result overwrites num in place
 *                    (num_ij is read and s_ij written by the same work-item only)
 *                    0: no intra-set factor; num = s_hat, den = 1, the result goes to out
 *   PRCL_UPDATE_VEC  1: one node per work-item (GPUs: neighbouring work-items, neighbouring
 *                    memory); 8 or 16: a work-item updates that many consecutive nodes of a row
 *                    with vector loads where the whole SeqConv window is inside (CPUs)
 *   PRCL_SEQ_*       see seqconv.cl
 *
 * num = -b/2 and den = a of the prior and intra-set factors; the seq factor adds
 * w_seq * seq_value to num and w_seq to den. A non-finite result makes delta +inf, so the
 * host sees divergence. delta is returned as the bits of a non-negative float in *delta_bits,
 * combined with atomic_max: the maximum does not depend on the order, so runs are bit-identical.
 */

/* One node, with border checks; returns its |s - p| (inf for a non-finite s). */
inline float prcl_update_node(const int M, const int N, const int i, const int j,
                              __global const float *restrict P, __global const float *restrict shat,
                              __global float *num, __global const float *den, const float w_seq,
                              __global float *out)
{
    const size_t o = (size_t)i * N + j;
#if PRCL_HAS_SUMS
    float n = num[o], d = den[o];
#else
    float n = shat[o], d = 1.0f;
#endif
    if (w_seq > 0.0f) {
        n += w_seq * prcl_seq_value(P, M, N, i, j);
        d += w_seq;
    }
    const float s = n / d;
    out[o] = s;
    return isfinite(s) ? fabs(s - P[o]) : INFINITY;
}

__kernel void prcl_update(const int M, const int N,
                          __global const float *restrict P,
                          __global const float *restrict shat,
                          __global float *num,                 /* read, then overwritten with s */
                          __global const float *den,
                          const float w_seq,
                          __global float *out,                 /* == num when PRCL_HAS_SUMS */
                          __global int *restrict delta_bits,
                          __local float *scratch)
{
    const int i = (int)get_global_id(1);
    const int j0 = (int)get_global_id(0) * PRCL_UPDATE_VEC;
    const int lid = (int)(get_local_id(1) * get_local_size(0) + get_local_id(0));
    const int lsize = (int)(get_local_size(0) * get_local_size(1));

    float diff = 0.0f;
    if (i < M && j0 < N) {
#if PRCL_UPDATE_VEC > 1
        if (prcl_seq_block_inside(M, N, i, j0, PRCL_UPDATE_VEC)) {
            /* the whole block and its windows are inside: vector loads, no checks */
            const size_t o = (size_t)i * N + j0;
#if PRCL_HAS_SUMS
            PRCL_SEQ_FLOATV n = PRCL_SEQ_LOADV(num + o), d = PRCL_SEQ_LOADV(den + o);
#else
            PRCL_SEQ_FLOATV n = PRCL_SEQ_LOADV(shat + o), d = (PRCL_SEQ_FLOATV)(1.0f);
#endif
            if (w_seq > 0.0f) {
                n += w_seq * prcl_seq_value_v(P + o, N);
                d += w_seq;
            }
            const PRCL_SEQ_FLOATV s = n / d;
            PRCL_SEQ_STOREV(s, out + o);
            const PRCL_SEQ_FLOATV dv = select((PRCL_SEQ_FLOATV)(INFINITY),
                                              fabs(s - PRCL_SEQ_LOADV(P + o)), isfinite(s));
            float lanes[PRCL_UPDATE_VEC];
            PRCL_SEQ_STOREV(dv, lanes);
            for (int t = 0; t < PRCL_UPDATE_VEC; ++t)
                diff = fmax(diff, lanes[t]);
        } else
#endif
        {
            for (int t = 0; t < PRCL_UPDATE_VEC && j0 + t < N; ++t)
                diff = fmax(diff, prcl_update_node(M, N, i, j0 + t, P, shat, num, den, w_seq, out));
        }
    }
    scratch[lid] = diff;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = lsize / 2; step > 0; step /= 2) {   /* lsize is a power of two */
        if (lid < step)
            scratch[lid] = fmax(scratch[lid], scratch[lid + step]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        atomic_max(delta_bits, as_int(scratch[0]));
}
