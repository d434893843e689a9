/* prcl: standalone SeqConv / SeqSum (SPEC.md section 3), launched by prcl/icm/seqconv.py.
 * OpenCL C 1.2, float32. The line geometry and sample code are in seqlines.h. */
#include "seqlines.h"

/* Standalone SeqConv (or SeqSum): out_ij = prcl_seq_value(P, i, j). Global size (N, M). */
__kernel void prcl_seqconv(const int M, const int N, __global const float *restrict P,
                           __global float *restrict out)
{
    const int j = (int)get_global_id(0);
    const int i = (int)get_global_id(1);
    if (i >= M || j >= N)
        return;
    out[(size_t)i * N + j] = prcl_seq_value(P, M, N, i, j);
}
