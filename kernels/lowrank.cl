/* prcl: the `min` exclusion sums of the descriptor-space (low-rank) mode, exactly.
 * OpenCL C 1.2, float32 (ulong only as sort keys, no fp64).
 *
 * With D = (X X^T - lo) / s (the normalised Gram matrix of the L2-normalised descriptors X),
 * the database-side `min` exclusion of node (i, j) is
 *     sum_{k: p_kj > p_ij} (1 - D_ik) = c_ij (1 + lo / s) - (x_i . C_j(c_ij)) / s
 * where c_ij = #{k : p_kj > p_ij} (strictly greater: ties add nothing, k = i drops out by
 * itself) and C_j(c) is the sum of the descriptors of the c largest entries of column j.
 * The query side is the same along the rows of P with the query descriptors.
 *
 * One "segment" is a column of P (database side) or a row of P (query side). The host packs
 * every segment into 64-bit keys  (order-preserving bits of p) << 32 | element index,
 * sorts each segment ascending (prcl_pack_* below, then a host sort), and prcl_min_scan walks
 * each sorted segment from its largest value down, keeping the running descriptor sum C.
 *
 * Compile-time constants (-D):
 *   PRCL_DV     descriptor length in float8 vectors (X rows are padded with zeros to 8 PRCL_DV)
 *   PRCL_FIRST  1: den = 1 + a_elem[e] + a_seg[g] + c_cnt * cnt - c_dot * v  (overwrite)
 *               0: den += c_cnt * cnt - c_dot * v
 */

/* float -> uint with the same order (-0.0 and +0.0 both map to the key of +0.0). */
inline uint prcl_order_bits(float p)
{
    const uint u = as_uint(p + 0.0f);          /* -0.0 + 0.0 = +0.0: equal values, equal keys */
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

/* Database side: the segments are the columns j0 .. j0 + ncols - 1 of the M x N matrix P.
 * keys[(j - j0) * M + i] = order(P[i, j]) << 32 | i. Global size (>= ncols, >= M). */
__kernel void prcl_pack_cols(const int M, const int N, const int j0, const int ncols,
                             __global const float *restrict P, __global ulong *restrict keys)
{
    const int c = (int)get_global_id(0);
    const int i = (int)get_global_id(1);
    if (c >= ncols || i >= M)
        return;
    const float p = P[(size_t)i * N + (j0 + c)];
    keys[(size_t)c * M + i] = ((ulong)prcl_order_bits(p) << 32) | (ulong)(uint)i;
}

/* Query side: the segments are the rows i0 .. i0 + nrows - 1 of P.
 * keys[(i - i0) * N + l] = order(P[i, l]) << 32 | l. Global size (>= N, >= nrows). */
__kernel void prcl_pack_rows(const int M, const int N, const int i0, const int nrows,
                             __global const float *restrict P, __global ulong *restrict keys)
{
    const int l = (int)get_global_id(0);
    const int r = (int)get_global_id(1);
    if (l >= N || r >= nrows)
        return;
    const float p = P[(size_t)(i0 + r) * N + l];
    keys[(size_t)r * N + l] = ((ulong)prcl_order_bits(p) << 32) | (ulong)(uint)l;
}

/* One work-item per sorted segment g (seg0 + gid) of length n. For each element e of the
 * segment, in descending order of p, with cnt = number of strictly greater elements and
 * v = x_e . (sum of x over those elements):
 *     den[g * seg_stride + e * elem_stride]  (=|+=)  c_cnt * cnt - c_dot * v  (+ base)
 * X is n x (8 PRCL_DV) floats (zero-padded descriptors of the segment's side).
 * A group of equal keys is first scored against C, then added to C (ties add nothing). */
__kernel void prcl_min_scan(const int n, const int nseg, const int seg0,
                            __global const ulong *restrict keys,
                            __global const float *restrict X,
                            __global const float *restrict a_elem,
                            __global const float *restrict a_seg,
                            const float c_cnt, const float c_dot,
                            const long seg_stride, const long elem_stride,
                            __global float *restrict den)
{
    const int gl = (int)get_global_id(0);
    if (gl >= nseg)
        return;
    const int g = seg0 + gl;
    __global const ulong *k = keys + (size_t)gl * n;
    __global float *out = den + (size_t)g * (size_t)seg_stride;
#if PRCL_FIRST
    const float base_seg = 1.0f + a_seg[g];
#endif
    float8 C[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        C[t] = (float8)(0.0f);
    int cnt = 0;
    int r = n - 1;
    while (r >= 0) {
        const uint key = (uint)(k[r] >> 32);
        int r1 = r;
        while (r1 > 0 && (uint)(k[r1 - 1] >> 32) == key)
            --r1;
        const float excl_cnt = c_cnt * (float)cnt;
        for (int q = r; q >= r1; --q) {
            const uint e = (uint)k[q];
            __global const float *x = X + (size_t)e * (8 * PRCL_DV);
            float8 acc = (float8)(0.0f);
            for (int t = 0; t < PRCL_DV; ++t)
                acc = fma(vload8(t, x), C[t], acc);
            const float4 h = acc.lo + acc.hi;
            const float v = (h.x + h.y) + (h.z + h.w);
            const float val = excl_cnt - c_dot * v;
            const size_t o = (size_t)e * (size_t)elem_stride;
#if PRCL_FIRST
            out[o] = (base_seg + a_elem[e]) + val;
#else
            out[o] += val;
#endif
        }
        for (int q = r; q >= r1; --q) {
            __global const float *x = X + (size_t)(uint)k[q] * (8 * PRCL_DV);
            for (int t = 0; t < PRCL_DV; ++t)
                C[t] += vload8(t, x);
        }
        cnt += r - r1 + 1;
        r = r1 - 1;
    }
}
