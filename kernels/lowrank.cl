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
 *   PRCL_FIRST  1: the scan writes 1 + a_elem[e] + a_seg[g] + c_cnt * cnt - c_dot * v
 *               0: it adds c_cnt * cnt - c_dot * v
 *   PRCL_OUT_T  1: into a segment-major scratch (database side, moved into den by
 *                  prcl_store_transposed), 0: straight into den (query side: rows of den)
 *   PRCL_TILE   side of the square local-memory tiles of the two transposing kernels
 *   PRCL_PREFETCH  (optional) prefetch the descriptor row that many elements ahead in the scan
 *               (clang's __builtin_prefetch: set by the host for PoCL CPU devices only)
 */

/* float -> uint with the same order (-0.0 and +0.0 both map to the key of +0.0). */
inline uint prcl_order_bits(float p)
{
    const uint u = as_uint(p + 0.0f);          /* -0.0 + 0.0 = +0.0: equal values, equal keys */
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

/* Database side: the segments are the columns j0 .. j0 + ncols - 1 of the M x N matrix P.
 * keys[(j - j0) * M + i] = order(P[i, j]) << 32 | i. A transpose: square tiles of PRCL_TILE
 * through local memory keep reads and writes contiguous. Global size
 * (ceil(ncols/TILE)*TILE, ceil(M/TILE)*TILE), local size (PRCL_TILE, PRCL_TILE). */
__kernel void prcl_pack_cols(const int M, const int N, const int j0, const int ncols,
                             __global const float *restrict P, __global ulong *restrict keys,
                             __local float *tile)
{
    const int lx = (int)get_local_id(0), ly = (int)get_local_id(1);
    const int bx = (int)get_group_id(0) * PRCL_TILE, by = (int)get_group_id(1) * PRCL_TILE;
    {
        const int i = by + ly, c = bx + lx;          /* read row i of P, contiguous along c */
        tile[ly * (PRCL_TILE + 1) + lx] = (c < ncols && i < M) ? P[(size_t)i * N + (j0 + c)] : 0.0f;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    {
        const int c = bx + ly, i = by + lx;          /* write segment c, contiguous along i */
        if (c < ncols && i < M)
            keys[(size_t)c * M + i] = ((ulong)prcl_order_bits(tile[lx * (PRCL_TILE + 1) + ly]) << 32)
                                      | (ulong)(uint)i;
    }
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

/* One work-item per sorted segment g (seg0 + gl) of length n. For each element e of the
 * segment, in descending order of p, with cnt = number of strictly greater elements and
 * v = x_e . (sum of x over those elements), the value  c_cnt * cnt - c_dot * v  is
 *   PRCL_OUT_T 1: written to out[gl * n + e] (+ 1 + a_elem[e] + a_seg[g] with PRCL_FIRST)
 *                 (segment-major scratch; prcl_add_transposed moves it into den)
 *   PRCL_OUT_T 0: added to / written to den[g * seg_stride + e * elem_stride]
 * X is n x (8 PRCL_DV) floats (zero-padded descriptors of the segment's side).
 * An element without ties is scored and added to C in one pass over its descriptor; a group
 * of equal keys is first scored against C, then added to C (ties add nothing). */
__kernel void prcl_min_scan(const int n, const int nseg, const int seg0,
                            __global const ulong *restrict keys,
                            __global const float *restrict X,
                            __global const float *restrict a_elem,
                            __global const float *restrict a_seg,
                            const float c_cnt, const float c_dot,
                            const long seg_stride, const long elem_stride,
                            __global float *restrict out)
{
    const int gl = (int)get_global_id(0);
    if (gl >= nseg)
        return;
    const int g = seg0 + gl;
    __global const ulong *k = keys + (size_t)gl * n;
#if PRCL_OUT_T
    __global float *o_seg = out + (size_t)gl * n;
    const size_t e_stride = 1;
#else
    __global float *o_seg = out + (size_t)g * (size_t)seg_stride;
    const size_t e_stride = (size_t)elem_stride;
#endif
#if PRCL_FIRST
    const float base_seg = 1.0f + a_seg[g];
#define PRCL_EMIT(e, val) o_seg[(size_t)(e) * e_stride] = (base_seg + a_elem[e]) + (val)
#else
#define PRCL_EMIT(e, val) o_seg[(size_t)(e) * e_stride] += (val)
#endif
    float8 C[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        C[t] = (float8)(0.0f);
    int r = n - 1;
    uint key = (uint)(k[r] >> 32);
    while (r >= 0) {
        const int cnt = n - 1 - r;
#if PRCL_PREFETCH
        /* the rows are gathered in sorted order, known ahead: ask for the row PRCL_PREFETCH
         * elements on (the loop is latency-bound on the random 1 KB gathers otherwise) */
        if (r >= PRCL_PREFETCH) {
            __global const char *pf = (__global const char *)(X + (size_t)(uint)k[r - PRCL_PREFETCH] * (8 * PRCL_DV));
            for (int c = 0; c < 32 * PRCL_DV; c += 64)
                __builtin_prefetch(pf + c);
        }
#endif
        const uint key_next = r > 0 ? (uint)(k[r - 1] >> 32) : ~key;
        if (key_next != key) {                     /* no tie: score and add in one pass */
            const uint e = (uint)k[r];
            __global const float *x = X + (size_t)e * (8 * PRCL_DV);
            /* four independent accumulators: the dot product is not one serial FMA chain */
            float8 a0 = (float8)(0.0f), a1 = (float8)(0.0f), a2 = (float8)(0.0f), a3 = (float8)(0.0f);
            int t = 0;
            for (; t + 3 < PRCL_DV; t += 4) {
                const float8 x0 = vload8(t, x), x1 = vload8(t + 1, x);
                const float8 x2 = vload8(t + 2, x), x3 = vload8(t + 3, x);
                a0 = fma(x0, C[t], a0);
                a1 = fma(x1, C[t + 1], a1);
                a2 = fma(x2, C[t + 2], a2);
                a3 = fma(x3, C[t + 3], a3);
                C[t] += x0;
                C[t + 1] += x1;
                C[t + 2] += x2;
                C[t + 3] += x3;
            }
            for (; t < PRCL_DV; ++t) {
                const float8 xv = vload8(t, x);
                a0 = fma(xv, C[t], a0);
                C[t] += xv;
            }
            const float8 acc = (a0 + a1) + (a2 + a3);
            const float4 hh = acc.lo + acc.hi;
            const float v = (hh.x + hh.y) + (hh.z + hh.w);
            PRCL_EMIT(e, c_cnt * (float)cnt - c_dot * v);
            --r;
            key = key_next;
            continue;
        }
        int r1 = r - 1;                            /* the tie group is r1 .. r */
        while (r1 > 0 && (uint)(k[r1 - 1] >> 32) == key)
            --r1;
        const float excl_cnt = c_cnt * (float)cnt;
        for (int q = r; q >= r1; --q) {
            const uint e = (uint)k[q];
            __global const float *x = X + (size_t)e * (8 * PRCL_DV);
            float8 a0 = (float8)(0.0f), a1 = (float8)(0.0f), a2 = (float8)(0.0f), a3 = (float8)(0.0f);
            int t = 0;
            for (; t + 3 < PRCL_DV; t += 4) {
                a0 = fma(vload8(t, x), C[t], a0);
                a1 = fma(vload8(t + 1, x), C[t + 1], a1);
                a2 = fma(vload8(t + 2, x), C[t + 2], a2);
                a3 = fma(vload8(t + 3, x), C[t + 3], a3);
            }
            for (; t < PRCL_DV; ++t)
                a0 = fma(vload8(t, x), C[t], a0);
            const float8 acc = (a0 + a1) + (a2 + a3);
            const float4 hh = acc.lo + acc.hi;
            const float v = (hh.x + hh.y) + (hh.z + hh.w);
            PRCL_EMIT(e, excl_cnt - c_dot * v);
        }
        for (int q = r; q >= r1; --q) {
            __global const float *x = X + (size_t)(uint)k[q] * (8 * PRCL_DV);
            for (int t = 0; t < PRCL_DV; ++t)
                C[t] += vload8(t, x);
        }
        r = r1 - 1;
        if (r >= 0)
            key = (uint)(k[r] >> 32);
    }
#undef PRCL_EMIT
}

/* den[i, j0 + c] = T[c * M + i] for the ncols columns of a chunk (T: ncols x M, segment-major
 * scratch of the database side). Square tiles of PRCL_TILE through local memory so that both
 * the reads and the writes are contiguous. Global size (ceil(ncols/TILE)*TILE, ceil(M/TILE)*TILE),
 * local size (PRCL_TILE, PRCL_TILE). */
__kernel void prcl_store_transposed(const int M, const int N, const int j0, const int ncols,
                                    __global const float *restrict T, __global float *restrict den,
                                    __local float *tile)
{
    const int lx = (int)get_local_id(0), ly = (int)get_local_id(1);
    const int bx = (int)get_group_id(0) * PRCL_TILE, by = (int)get_group_id(1) * PRCL_TILE;
    /* read: rows c = bx + ly of T, elements i = by + lx (contiguous along lx) */
    {
        const int c = bx + ly, i = by + lx;
        tile[ly * (PRCL_TILE + 1) + lx] = (c < ncols && i < M) ? T[(size_t)c * M + i] : 0.0f;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    /* write: rows i = by + ly of den, columns j0 + bx + lx (contiguous along lx) */
    {
        const int i = by + ly, c = bx + lx;
        if (c < ncols && i < M)
            den[(size_t)i * N + (j0 + c)] = tile[lx * (PRCL_TILE + 1) + ly];
    }
}

/* out[k] = p[k]^2 over n floats: the `mul` compress GEMMs' P^2, written into the num buffer,
 * which is scratch until the num GEMM (prcl/descriptors.py, panel layout). */
__kernel void prcl_square(const long n, __global const float *restrict P, __global float *restrict out)
{
    const size_t k = get_global_id(0);
    if (k < (size_t)n) {
        const float p = P[k];
        out[k] = p * p;
    }
}

/* accelerate=True, `mul`, panel layout: the next iterate h = omega * s + (1 - omega) * h in place
 * (h: the iterate before p), and its square written over s (the update S = F(P) is not needed
 * any more, and the num buffer is the compress GEMMs' P^2 scratch until the num GEMM). One pass
 * instead of prcl_extrapolate and then prcl_square. */
__kernel void prcl_extrapolate_square(const long n, const float omega, __global float *restrict s,
                                      __global float *restrict h)
{
    const size_t k = get_global_id(0);
    if (k < (size_t)n) {
        const float x = omega * s[k] + (1.0f - omega) * h[k];
        h[k] = x;
        s[k] = x * x;
    }
}
