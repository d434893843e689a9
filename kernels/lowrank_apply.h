/* prcl: a low-rank side's apply (pass 2: each member's num / den from its segment's totals)
 * and `min`'s insertion sort of a segment's order[], shared by prcl_cand_lowrank
 * (kernels/candidates.cl: a whole segment, its totals in private memory) and the chunked kernels
 * of kernels/candidates_split.cl (prcl_split_apply: one chunk, the segment's totals copied from
 * part[]; prcl_sort_chunks: one chunk's sort). Compiled with PRCL_DV, PRCL_CAND_FIRST /
 * _IDENTITY / _LOOP / _EXCL / _MUL; the functions take the kernels' own buffers, so the macros
 * below name them as the kernels do. OpenCL C 1.2, float32. */
#ifndef PRCL_LOWRANK_APPLY_H
#define PRCL_LOWRANK_APPLY_H

/* A side's sums: the first side over a node writes them (PRCL_CAND_FIRST), later ones add. */
#ifndef PRCL_CAND_PUT
#if PRCL_CAND_FIRST
#define PRCL_CAND_PUT(a, v) ((a) = (v))
#else
#define PRCL_CAND_PUT(a, v) ((a) += (v))
#endif
#endif
#if PRCL_CAND_IDENTITY
#define PRCL_NODE(m) (m)
#else
#define PRCL_NODE(m) members[m]
#endif
#define PRCL_ROW(m) (X + (size_t)uidx[m] * (8 * PRCL_DV))
#define PRCL_MULX (PRCL_CAND_EXCL && PRCL_CAND_MUL)
#define PRCL_MINX (PRCL_CAND_EXCL && !PRCL_CAND_MUL)

static inline float prcl_hsum8(const float8 v)
{
    const float4 h = v.lo + v.hi;
    return (h.x + h.y) + (h.z + h.w);
}

#if PRCL_MINX
/* `min`: positions a0 .. a1 - 1 of order[] sorted by p, descending, by insertion (stable: equal
 * p keep their order; from the last iteration's order, nearly sorted already). */
inline void prcl_insertion_sort(const int a0, const int a1, __global const int *restrict members,
                                __global const float *restrict p, __global int *restrict order)
{
    for (int m = a0 + 1; m < a1; ++m) {
        const int key = order[m];
        const float pk = p[PRCL_NODE(key)];
        int q = m - 1;
        while (q >= a0 && p[PRCL_NODE(order[q])] < pk) {
            order[q + 1] = order[q];
            --q;
        }
        order[q + 1] = key;
    }
}

/* `min`: positions r0 .. r1 - 1 of order[] (sorted by p, descending; s0 = the segment's first
 * position) scanned with the running sum C of the strictly greater members' descriptors (in
 * and out); Z = the loop total (sum y u). A member without ties is scored and added to C in
 * one read, a group of equal p is scored, then added. The first group, where it began before
 * r0 (at f < r0, a chunk's tie group from an earlier chunk), is scored with Cf (the sum over
 * every position before f) and count f - s0 instead. */
inline void prcl_lowrank_apply_min(const int r0, const int r1, const int s0, const int f,
                                   __global const int *restrict order,
                                   __global const int *restrict members,
                                   __global const int *restrict uidx, __global const float *restrict X,
                                   __global const float *restrict gself,
                                   __global const float *restrict p, __global const float *restrict y,
                                   const float lo, const float inv_s, const float sy,
                                   const float c_loop, const float c_excl, const float8 *Z,
                                   float8 *C, const float8 *Cf, __global float *restrict num,
                                   __global float *restrict den)
{
    const float base = 1.0f + lo * inv_s;
    int r = r0;
    while (r < r1) {
        const float pv = p[PRCL_NODE(order[r])];
        int r2 = r + 1;
        while (r2 < r1 && p[PRCL_NODE(order[r2])] == pv)
            ++r2;
        const int from_before = r == r0 && f < r0;
        const float cnt = (float)((from_before ? f : r) - s0);
        const int single = r2 == r + 1 && !from_before;
        for (int q = r; q < r2; ++q) {
            const int m = order[q];
            const int node = PRCL_NODE(m);
            __global const float *restrict x = PRCL_ROW(m);
            float8 dz = (float8)(0.0f), dc = (float8)(0.0f);
            for (int t = 0; t < PRCL_DV; ++t) {
                const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
                dz = fma(xv, Z[t], dz);
#endif
                dc = fma(xv, from_before ? Cf[t] : C[t], dc);
                if (single)
                    C[t] += xv;
            }
#if PRCL_CAND_LOOP
            const float lv = (prcl_hsum8(dz) - lo * sy) * inv_s - gself[uidx[m]] * y[node];
            PRCL_CAND_PUT(num[node], c_loop * lv);
#elif PRCL_CAND_FIRST
            num[node] = 0.0f;
#endif
            const float ev = cnt * base - prcl_hsum8(dc) * inv_s;
            PRCL_CAND_PUT(den[node], c_excl * ev);
        }
        if (!single)
            for (int q = r; q < r2; ++q) {
                __global const float *restrict x = PRCL_ROW(order[q]);
                for (int t = 0; t < PRCL_DV; ++t)
                    C[t] += vload8(t, x);
            }
        r = r2;
    }
}
#else
/* loop and `mul`: positions m0 .. m1 - 1 (member order), x . Z and x . Z2 in one read, with
 * the segment's totals Z = sum y u, sy = sum y, Z2 = sum y2 u, sy2 = sum y2. */
inline void prcl_lowrank_apply(const int m0, const int m1, __global const int *restrict members,
                               __global const int *restrict uidx, __global const float *restrict X,
                               __global const float *restrict gself, __global const float *restrict y,
                               __global const float *restrict y2, const float lo,
                               const float inv_s, const float sy, const float sy2,
                               const float c_loop, const float c_excl, const float8 *Z,
                               const float8 *Z2, __global float *restrict num,
                               __global float *restrict den)
{
    for (int m = m0; m < m1; ++m) {
        const int node = PRCL_NODE(m);
        const int u = uidx[m];
        __global const float *restrict x = PRCL_ROW(m);
        float8 dz = (float8)(0.0f), d2 = (float8)(0.0f);
        for (int t = 0; t < PRCL_DV; ++t) {
            const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
            dz = fma(xv, Z[t], dz);
#endif
#if PRCL_MULX
            d2 = fma(xv, Z2[t], d2);
#endif
        }
#if PRCL_CAND_LOOP
        const float lv = (prcl_hsum8(dz) - lo * sy) * inv_s - gself[u] * y[node];
        PRCL_CAND_PUT(num[node], c_loop * lv);
#elif PRCL_CAND_FIRST
        num[node] = 0.0f;
#endif
#if PRCL_MULX
        const float v2 = y2[node];
        const float w = (prcl_hsum8(d2) - lo * sy2) * inv_s - gself[u] * v2;
        PRCL_CAND_PUT(den[node], c_excl * ((sy2 - v2) - w));
#elif PRCL_CAND_FIRST
        den[node] = 0.0f;
#endif
    }
}
#endif
#endif
