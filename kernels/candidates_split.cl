/* prcl: the long segments of a low-rank side in chunks (hub rows: one database row in many
 * queries' lists), launched by prcl/icm/candidates/split.py. OpenCL C 1.2, float32, no atomics.
 *
 * prcl_cand_lowrank (kernels/candidates.cl) gives a segment one work-item, so a row in 46,687
 * lists is one work-item's 46,687 descriptor reads, twice. Here a long segment's positions are
 * cut into chunks of at most PRCL_CH; chunk c of long segment i covers positions
 * c0 = segptr[g] + (c - cbase[i]) PRCL_CH .. min(c0 + PRCL_CH, segptr[g + 1]), g = lseg[i].
 *   prcl_split_chunk (one work-item per chunk): the chunk's partial sums into part[c]:
 *       Z = sum y u (loop), sum y (scalar lane 0); `mul`: Z2 = sum y2 u, sum y2 (lane 1);
 *       `min`: T = sum u over the chunk in order[] (sorted by p, descending), and H = the sum
 *       over the chunk's positions before the tie group of its last member (clamped to c0).
 *   prcl_split_scan (one work-item per long segment and float8 component): Z, Z2 and the
 *       scalars summed over the segment's chunks into its first chunk; `min`: T replaced by its
 *       exclusive prefix E over the chunks (the sum of every position before the chunk).
 *   prcl_split_apply (one work-item per chunk): each member's num / den as prcl_cand_lowrank's
 *       pass 2 with the segment's totals; `min` scans the chunk in order[] from C = E[c]. A tie
 *       group that began in an earlier chunk c' (at f = tstart[c] < c0) is scored with
 *       C = E[c'] + H[c'] (every position before f) and count f - segptr[g].
 *   prcl_sort_chunks, prcl_sort_merge, prcl_sort_tlast, prcl_sort_tstart (`min`, before the
 *       above): order[] sorted by p, descending, stable (equal p keep the last iteration's
 *       order; the host's first order is sorted by s_hat): each chunk insertion-sorts its own
 *       positions, then merge passes (one work-item per chunk of output positions: a binary
 *       search for its start, then a sequential merge) double the sorted runs, ping-pong between order[] and scratch[] (segment g's
 *       position a0 + r at scratch[cb PRCL_CH + r]), an even number of passes (the last one may
 *       only copy), so that they end in order[]; then tl[c] = the last tie-group start in each
 *       chunk (or -1) and tstart[c] = the start of the tie group holding each chunk's first
 *       position, one work-item per long segment over its chunks.
 *   prcl_split_sort (`min`, one work-item per long segment; only prcl.icm.candidates.split's
 *       SERIAL_SORT, for benchmarks/bench_hubs.py): the same order[] and tstart[] by an
 *       insertion sort of the whole segment.
 * A chunk's work is at most PRCL_CH members (the insertion sort: PRCL_CH^2 / 2 comparisons),
 * a merge item's a binary search and PRCL_CH outputs, a scan item's at most the segment's chunks (the host bounds
 * them). The apply and `min`'s scan are kernels/lowrank_apply.h's, shared with
 * prcl_cand_lowrank. part[c] holds PRCL_NC = 3 PRCL_DV + 1 float8: Z, Z2 or T/E, H, scalars.
 */
#include "lowrank_apply.h"
#define PRCL_NC (3 * PRCL_DV + 1)
#define PRCL_PART(c) (part + (size_t)(c) * PRCL_NC)

/* the chunk's range: returns the chunk's segment g, c0, c1 and the first chunk cb */
#define PRCL_CHUNK_RANGE(c)                                                                     \
    const int li = cseg[c], g = lseg[li], cb = cbase[li];                                      \
    const int s0 = segptr[g], s1 = segptr[g + 1];                                              \
    const int c0 = s0 + (c - cb) * PRCL_CH, c1 = min(c0 + PRCL_CH, s1)

__kernel void prcl_split_chunk(const int nchunk, __global const int *restrict cseg,
                               __global const int *restrict lseg, __global const int *restrict cbase,
                               __global const int *restrict segptr, __global const int *restrict members,
                               __global const int *restrict uidx, __global const float *restrict X,
                               __global const float *restrict p, __global const float *restrict y,
                               __global const float *restrict y2, __global const int *restrict order,
                               __global float8 *restrict part)
{
    const int c = (int)get_global_id(0);
    if (c >= nchunk)
        return;
    PRCL_CHUNK_RANGE(c);
    __global float8 *restrict out = PRCL_PART(c);
    float sy = 0.0f, sy2 = 0.0f;
#if PRCL_MINX
    /* lts: the first position of the tie group of the chunk's last member, clamped to c0 */
    int lts = c1 - 1;
    {
        const float pl = p[PRCL_NODE(order[c1 - 1])];
        while (lts > c0 && p[PRCL_NODE(order[lts - 1])] == pl)
            --lts;
    }
#endif
    /* one read of each member's descriptor row (contiguous), the sums in private memory */
    float8 z[PRCL_DV], w[PRCL_DV], hh[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        z[t] = w[t] = hh[t] = (float8)(0.0f);
    for (int q = c0; q < c1; ++q) {
#if PRCL_MINX
        const int m = order[q];
#else
        const int m = q;
#endif
        const int node = PRCL_NODE(m);
        __global const float *restrict x = PRCL_ROW(m);
#if PRCL_CAND_LOOP
        const float v = y[node];
#endif
#if PRCL_MULX
        const float v2 = y2[node];
#endif
        for (int t = 0; t < PRCL_DV; ++t) {
            const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
            z[t] = fma((float8)(v), xv, z[t]);
#endif
#if PRCL_MULX
            w[t] = fma((float8)(v2), xv, w[t]);
#elif PRCL_MINX
            w[t] += xv;
#endif
        }
#if PRCL_MINX
        if (q + 1 == lts)
            for (int t = 0; t < PRCL_DV; ++t)
                hh[t] = w[t];
#endif
    }
    for (int t = 0; t < PRCL_DV; ++t) {
        out[t] = z[t];
        out[PRCL_DV + t] = w[t];
        out[2 * PRCL_DV + t] = hh[t];
    }
    for (int m = c0; m < c1; ++m) {
        const int node = PRCL_NODE(m);
#if PRCL_CAND_LOOP
        sy += y[node];
#endif
#if PRCL_MULX
        sy2 += y2[node];
#endif
    }
    out[3 * PRCL_DV] = (float8)(sy, sy2, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
}

__kernel void prcl_split_scan(const int nlong, __global const int *restrict cbase,
                              __global float8 *restrict part)
{
    const int gid = (int)get_global_id(0);
    if (gid >= nlong * PRCL_NC)
        return;
    const int li = gid / PRCL_NC, t = gid - li * PRCL_NC;
    if (t >= 2 * PRCL_DV && t < 3 * PRCL_DV)
        return;                                          /* H stays per chunk */
    const int cb = cbase[li], ce = cbase[li + 1];
#if PRCL_MINX
    if (t >= PRCL_DV && t < 2 * PRCL_DV) {                /* T -> its exclusive prefix E */
        float8 run = (float8)(0.0f);
        for (int c = cb; c < ce; ++c) {
            const float8 v = PRCL_PART(c)[t];
            PRCL_PART(c)[t] = run;
            run += v;
        }
        return;
    }
#endif
    float8 run = (float8)(0.0f);
    for (int c = cb; c < ce; ++c)
        run += PRCL_PART(c)[t];
    PRCL_PART(cb)[t] = run;
}

__kernel void prcl_split_apply(const int nchunk, __global const int *restrict cseg,
                               __global const int *restrict lseg, __global const int *restrict cbase,
                               __global const int *restrict segptr, __global const int *restrict members,
                               __global const int *restrict uidx, __global const float *restrict X,
                               __global const float *restrict gself, __global const float *restrict p,
                               __global const float *restrict y, __global const float *restrict y2,
                               const float lo, const float inv_s, const float c_loop,
                               const float c_excl, __global const int *restrict order,
                               __global const int *restrict tstart,
                               __global const float8 *restrict part, __global float *restrict num,
                               __global float *restrict den)
{
    const int c = (int)get_global_id(0);
    if (c >= nchunk)
        return;
    PRCL_CHUNK_RANGE(c);
    __global const float8 *restrict tot = PRCL_PART(cb);
    const float8 sc = tot[3 * PRCL_DV];
    float8 Z[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        Z[t] = tot[t];
#if PRCL_MINX
    float8 C[PRCL_DV], Cf[PRCL_DV];
    const int f = tstart[c];                             /* < c0: a tie group from before */
    __global const float8 *restrict pf = PRCL_PART(cb + (f - s0) / PRCL_CH);
    for (int t = 0; t < PRCL_DV; ++t) {
        C[t] = PRCL_PART(c)[PRCL_DV + t];
        Cf[t] = pf[PRCL_DV + t] + pf[2 * PRCL_DV + t];
    }
    prcl_lowrank_apply_min(c0, c1, s0, f, order, members, uidx, X, gself, p, y, lo, inv_s, sc.s0,
                           c_loop, c_excl, Z, C, Cf, num, den);
#else
    float8 Z2[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        Z2[t] = tot[PRCL_DV + t];
    prcl_lowrank_apply(c0, c1, members, uidx, X, gself, y, y2, lo, inv_s, sc.s0, sc.s1, c_loop,
                       c_excl, Z, Z2, num, den);
#endif
}

#if PRCL_MINX
__kernel void prcl_split_sort(const int nlong, __global const int *restrict lseg,
                              __global const int *restrict cbase, __global const int *restrict segptr,
                              __global const int *restrict members, __global const float *restrict p,
                              __global int *restrict order, __global int *restrict tstart)
{
    const int li = (int)get_global_id(0);
    if (li >= nlong)
        return;
    const int g = lseg[li], a0 = segptr[g], a1 = segptr[g + 1];
    prcl_insertion_sort(a0, a1, members, p, order);
    /* tstart[c]: the first position of the tie group holding chunk c's first position */
    int gs = a0, c = cbase[li];
    float prev = p[PRCL_NODE(order[a0])];
    for (int q = a0; q < a1; ++q) {
        const float pv = p[PRCL_NODE(order[q])];
        if (pv != prev)
            gs = q;
        prev = pv;
        if ((q - a0) % PRCL_CH == 0)
            tstart[c++] = gs;
    }
}

/* The tie-group start at or before position q of a sorted segment starting at a0 is q itself
 * where q == a0 or p differs from position q - 1. */
#define PRCL_PORD(q) p[PRCL_NODE(order[q])]
#define PRCL_GSTART(q, a0) ((q) == (a0) || PRCL_PORD((q) - 1) != PRCL_PORD(q))

/* Each chunk's own positions sorted (in place: a work-item writes only its chunk). */
__kernel void prcl_sort_chunks(const int nchunk, __global const int *restrict cseg,
                               __global const int *restrict lseg, __global const int *restrict cbase,
                               __global const int *restrict segptr, __global const int *restrict members,
                               __global const float *restrict p, __global int *restrict order)
{
    const int c = (int)get_global_id(0);
    if (c >= nchunk)
        return;
    PRCL_CHUNK_RANGE(c);
    prcl_insertion_sort(c0, c1, members, p, order);
}

/* One merge pass over the long segments, one work-item per chunk c (its output positions
 * c0 .. c1 - 1): the sorted runs of `width` positions of src (order[] where from_order, else
 * scratch[]) merged in pairs into dst, stable (left first on ties). The chunk's first output k
 * of its pair (left run A, right run B) takes i = the number of A among the first k, the first
 * i where A[i] >= B[k - i - 1] fails (a binary search: merge path), then merges c1 - c0 outputs
 * from A[i], B[k - i]. Where A's last p >= B's first, the runs are in order: a copy. */
__kernel void prcl_sort_merge(const int nchunk, __global const int *restrict cseg,
                              __global const int *restrict lseg, __global const int *restrict cbase,
                              __global const int *restrict segptr, __global const int *restrict members,
                              __global const float *restrict p, const int width, const int from_order,
                              __global const int *restrict src, __global int *restrict dst)
{
    const int c = (int)get_global_id(0);
    if (c >= nchunk)
        return;
    PRCL_CHUNK_RANGE(c);
    const int n = s1 - s0, r0 = c0 - s0, r1 = c1 - s0;
    __global const int *restrict in = src + (from_order ? s0 : cb * PRCL_CH);
    __global int *restrict out = dst + (from_order ? cb * PRCL_CH : s0);
    const int L0 = r0 - r0 % (2 * width);
    const int mid = L0 + min(width, n - L0), R1 = mid + min(width, n - mid);
    if (mid == R1 || p[PRCL_NODE(in[mid - 1])] >= p[PRCL_NODE(in[mid])]) {
        for (int r = r0; r < r1; ++r)                 /* no right run, or the runs in order */
            out[r] = in[r];
        return;
    }
    const int a = mid - L0, b = R1 - mid, k = r0 - L0;
    int lo = max(0, k - b), hi = min(k, a);
    while (lo < hi) {
        const int m = (lo + hi) >> 1;
        if (p[PRCL_NODE(in[L0 + m])] >= p[PRCL_NODE(in[mid + k - m - 1])])
            lo = m + 1;
        else
            hi = m;
    }
    int i = lo, j = k - lo;
    int ka = i < a ? in[L0 + i] : 0, kb = j < b ? in[mid + j] : 0;
    float pa = i < a ? p[PRCL_NODE(ka)] : 0.0f, pb = j < b ? p[PRCL_NODE(kb)] : 0.0f;
    for (int r = r0; r < r1; ++r) {
        if (j >= b || (i < a && pa >= pb)) {
            out[r] = ka;
            if (++i < a) {
                ka = in[L0 + i];
                pa = p[PRCL_NODE(ka)];
            }
        } else {
            out[r] = kb;
            if (++j < b) {
                kb = in[mid + j];
                pb = p[PRCL_NODE(kb)];
            }
        }
    }
}

/* tl[c] = the last tie-group start among chunk c's positions of the sorted order[], or -1. */
__kernel void prcl_sort_tlast(const int nchunk, __global const int *restrict cseg,
                              __global const int *restrict lseg, __global const int *restrict cbase,
                              __global const int *restrict segptr, __global const int *restrict members,
                              __global const float *restrict p, __global const int *restrict order,
                              __global int *restrict tl)
{
    const int c = (int)get_global_id(0);
    if (c >= nchunk)
        return;
    PRCL_CHUNK_RANGE(c);
    int q = c1 - 1;
    while (q >= c0 && !PRCL_GSTART(q, s0))
        --q;
    tl[c] = q >= c0 ? q : -1;
}

/* tstart[c] for each chunk of long segment li (one work-item per segment, over its chunks):
 * c0 where c0 starts a tie group, else the last start in an earlier chunk. */
__kernel void prcl_sort_tstart(const int nlong, __global const int *restrict lseg,
                               __global const int *restrict cbase, __global const int *restrict segptr,
                               __global const int *restrict members, __global const float *restrict p,
                               __global const int *restrict order, __global const int *restrict tl,
                               __global int *restrict tstart)
{
    const int li = (int)get_global_id(0);
    if (li >= nlong)
        return;
    const int a0 = segptr[lseg[li]], cb = cbase[li], ce = cbase[li + 1];
    int last = a0;
    for (int c = cb; c < ce; ++c) {
        const int c0 = a0 + (c - cb) * PRCL_CH;
        tstart[c] = PRCL_GSTART(c0, a0) ? c0 : last;
        if (tl[c] >= 0)
            last = tl[c];
    }
}
#endif
