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
 *   prcl_split_sort (`min`, one work-item per long segment): the insertion sort of order[]
 *       (reads p only; the host's first order is sorted by s_hat) and tstart[c] = the start of
 *       the tie group holding each chunk's first position.
 * A chunk's work is at most PRCL_CH members, a scan item's at most the segment's chunks (the
 * host bounds both). part[c] holds PRCL_NC = 3 PRCL_DV + 1 float8: Z, Z2 or T/E, H, scalars.
 */
#if PRCL_CAND_FIRST
#define PRCL_CAND_PUT(a, v) ((a) = (v))
#else
#define PRCL_CAND_PUT(a, v) ((a) += (v))
#endif
#if PRCL_CAND_IDENTITY
#define PRCL_NODE(m) (m)
#else
#define PRCL_NODE(m) members[m]
#endif
#define PRCL_ROW(m) (X + (size_t)uidx[m] * (8 * PRCL_DV))
#define PRCL_MULX (PRCL_CAND_EXCL && PRCL_CAND_MUL)
#define PRCL_MINX (PRCL_CAND_EXCL && !PRCL_CAND_MUL)
#define PRCL_NC (3 * PRCL_DV + 1)
#define PRCL_PART(c) (part + (size_t)(c) * PRCL_NC)

/* the chunk's range: returns the chunk's segment g, c0, c1 and the first chunk cb */
#define PRCL_CHUNK_RANGE(c)                                                                     \
    const int li = cseg[c], g = lseg[li], cb = cbase[li];                                      \
    const int s0 = segptr[g], s1 = segptr[g + 1];                                              \
    const int c0 = s0 + (c - cb) * PRCL_CH, c1 = min(c0 + PRCL_CH, s1)

static inline float prcl_hsum8(const float8 v)
{
    const float4 h = v.lo + v.hi;
    return (h.x + h.y) + (h.z + h.w);
}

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
    for (int t = 0; t < PRCL_DV; ++t) {
        /* one float8 component at a time over the chunk's members (bounded by PRCL_CH) */
        float8 z = (float8)(0.0f), w = (float8)(0.0f), hh = (float8)(0.0f);
        for (int q = c0; q < c1; ++q) {
#if PRCL_MINX
            const int m = order[q];
#else
            const int m = q;
#endif
            const int node = PRCL_NODE(m);
            const float8 xv = vload8(t, PRCL_ROW(m));
#if PRCL_CAND_LOOP
            z = fma((float8)(y[node]), xv, z);
#endif
#if PRCL_MULX
            w = fma((float8)(y2[node]), xv, w);
#elif PRCL_MINX
            w += xv;
            if (q < lts)
                hh += xv;
#endif
        }
        out[t] = z;
        out[PRCL_DV + t] = w;
        out[2 * PRCL_DV + t] = hh;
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
    const float sy = sc.s0, sy2 = sc.s1;
#if PRCL_MINX
    float8 C[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        C[t] = PRCL_PART(c)[PRCL_DV + t];
    const float base = 1.0f + lo * inv_s;
    const int f = tstart[c];                             /* < c0: a tie group from before */
    __global const float8 *restrict pf = PRCL_PART(cb + (f - s0) / PRCL_CH);
    int r = c0;
    while (r < c1) {
        const float pv = p[PRCL_NODE(order[r])];
        int r1 = r + 1;
        while (r1 < c1 && p[PRCL_NODE(order[r1])] == pv)
            ++r1;
        const int from_before = r == c0 && f < c0;
        const float cnt = (float)((from_before ? f : r) - s0);
        const int single = r1 == r + 1 && !from_before;
        for (int q = r; q < r1; ++q) {
            const int m = order[q];
            const int node = PRCL_NODE(m);
            __global const float *restrict x = PRCL_ROW(m);
            float8 dz = (float8)(0.0f), dc = (float8)(0.0f);
            for (int t = 0; t < PRCL_DV; ++t) {
                const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
                dz = fma(xv, tot[t], dz);
#endif
                if (from_before)
                    dc = fma(xv, pf[PRCL_DV + t] + pf[2 * PRCL_DV + t], dc);
                else
                    dc = fma(xv, C[t], dc);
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
            for (int q = r; q < r1; ++q) {
                __global const float *restrict x = PRCL_ROW(order[q]);
                for (int t = 0; t < PRCL_DV; ++t)
                    C[t] += vload8(t, x);
            }
        r = r1;
    }
#else
    for (int m = c0; m < c1; ++m) {
        const int node = PRCL_NODE(m);
        const int u = uidx[m];
        __global const float *restrict x = PRCL_ROW(m);
        float8 dz = (float8)(0.0f), d2 = (float8)(0.0f);
        for (int t = 0; t < PRCL_DV; ++t) {
            const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
            dz = fma(xv, tot[t], dz);
#endif
#if PRCL_MULX
            d2 = fma(xv, tot[PRCL_DV + t], d2);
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
#endif
