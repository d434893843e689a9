/* prcl: the synchronous ICM update s_ij = -b / (2a) (SPEC.md section 2), fused with the
 * reduction of delta = max |S - P| to one scalar. OpenCL C 1.2, float32.
 * Built after seqconv.cl (prcl_seq_value) in the same program.
 *
 * Compile-time constants (-D):
 *   PRCL_HAS_SUMS  1: num/den were written by prcl_reduce_db/_q, 0: no intra-set factor
 *   PRCL_SEQ_*     see seqconv.cl
 *
 * num = -b/2 and den = a of the prior and intra-set factors; the seq factor adds
 * w_seq * seq_value to num and w_seq to den. A non-finite result makes delta +inf, so the
 * host sees divergence. delta is returned as the bits of a non-negative float in *delta_bits,
 * combined with atomic_max: the maximum does not depend on the order, so runs are bit-identical.
 */
__kernel void prcl_update(const int M, const int N,
                          __global const float *restrict P,
                          __global const float *restrict shat,
                          __global const float *restrict num,
                          __global const float *restrict den,
                          const float w_seq,
                          __constant const int *restrict drow, __constant const int *restrict dcol,
                          __global float *restrict S,
                          __global int *restrict delta_bits,
                          __local float *scratch)
{
    const int j = (int)get_global_id(0);
    const int i = (int)get_global_id(1);
    const int lid = (int)(get_local_id(1) * get_local_size(0) + get_local_id(0));
    const int lsize = (int)(get_local_size(0) * get_local_size(1));

    float diff = 0.0f;
    if (i < M && j < N) {
        const size_t o = (size_t)i * N + j;
#if PRCL_HAS_SUMS
        float n = num[o], d = den[o];
#else
        float n = shat[o], d = 1.0f;
#endif
        if (w_seq > 0.0f) {
            n += w_seq * prcl_seq_value(P, M, N, i, j, drow, dcol);
            d += w_seq;
        }
        const float s = n / d;
        S[o] = s;
        diff = isfinite(s) ? fabs(s - P[o]) : INFINITY;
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
