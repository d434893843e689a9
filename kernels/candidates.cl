/* prcl: candidate (sparse) ICM, SPEC.md section 9, launched by prcl/icm/candidates/
 * (stepper.py; descriptor_inputs.py and prcl/icm/indexed.py: the one-time dots).
 * OpenCL C 1.2, float32.
 *
 * The variables are the nnz candidate nodes, numbered column by column (rows ascending within a
 * column). Every frozen node (not a candidate) keeps p = s_hat for ever, so everything it adds
 * to a node's sums was computed once on the host: per node, nbase (s_hat + the loop factors'
 * sums over every node at s_hat) and dbase (1 + the loop row sums + the `mul` exclusion sums
 * over every node at s_hat), and per node and slope the line sum of s_hat. Each iteration adds
 * the candidates' part with y = p - s_hat (and y2 = p^2 - s_hat^2):
 *   num = nbase + c_loop_db sum_{k in C_j, k != i} D_ik y_kj + c_loop_q (the same along row i)
 *         + w_seq seq
 *   den = dbase + `mul`: c_excl sum (1 - D_ik) y2_kj (+ row i)
 *               `min`:  c_excl sum_{k in C_j: p_ij < p_kj} (1 - D_ik) (+ row i; frozen nodes
 *                       add nothing, SPEC 9) + w_seq
 * A side (the database factors along a column's candidates, the query factors along a row's) is a
 * list of segments (a column, a row); its weights are stored per pair of a segment
 * (prcl_cand_pairs) or come from the descriptors of the side (prcl_cand_lowrank: one work-item
 * per segment, sums of descriptors, and for `min` the segment sorted by p and scanned).
 *
 * The streaming pass over S that chooses the candidates is kernels/candidates_pass.cl; the
 * tables of SeqConv's line positions that both use are kernels/candlines.h.
 */
#include "groupmax.h"
#include "candlines.h"

/* --------------------------------------------------------------- one-time: line references */
#ifdef PRCL_CAND_U

/* refs[n * U + u] = the candidate node at position u of node n's lines, or -1 (a frozen node, or
 * outside the matrix): a binary search among the rows of that column's candidates. */
__kernel void prcl_cand_refs(const int nnz, const int M, const int N,
                             __global const int *restrict rows, __global const int *restrict cols,
                             __global const int *restrict indptr, __global int *restrict refs)
{
    const int n = (int)get_global_id(0);
    if (n >= nnz)
        return;
    const int i = rows[n], j = cols[n];
    for (int u = 0; u < PRCL_CAND_U; ++u) {
        const int r = i + prcl_cand_pr[u], c = j + prcl_cand_pc[u];
        int found = -1;
        if (r >= 0 && r < M && c >= 0 && c < N) {
            int lo = indptr[c], hi = indptr[c + 1] - 1;
            while (lo <= hi) {
                const int mid = (lo + hi) >> 1;
                const int v = rows[mid];
                if (v == r) {
                    found = mid;
                    break;
                }
                if (v < r)
                    lo = mid + 1;
                else
                    hi = mid - 1;
            }
        }
        refs[(size_t)n * PRCL_CAND_U + u] = found;
    }
}
#endif

/* ------------------------------------------------------- one-time: dot products, pair weights */
#ifdef PRCL_SETUP_DV
#include "dot8.h"
/* x . y of two rows of 8 PRCL_SETUP_DV floats */
#define prcl_cand_dot2(x, y) prcl_dot8((x), (y), PRCL_SETUP_DV)

/* out[t] = X[xi[t]] . Y[yi[t]] (the per-node dot products of the frozen sums). */
__kernel void prcl_cand_dots(const int count, __global const int *restrict xi,
                             __global const int *restrict yi, __global const float *restrict X,
                             __global const float *restrict Y, __global float *restrict out)
{
    const int t = (int)get_global_id(0);
    if (t < count)
        out[t] = prcl_cand_dot2(X + (size_t)xi[t] * (8 * PRCL_SETUP_DV),
                                Y + (size_t)yi[t] * (8 * PRCL_SETUP_DV));
}

/* Pair weights of a side from its descriptors: row a (position t) of segment g's block,
 * W[wptr[g] + a n + b] = (x_a . x_b - lo) / s for b != a, 0 for b = a (x = X[uidx]). */
__kernel void prcl_cand_pairw(const int count, __global const int *restrict seg,
                              __global const int *restrict segptr, __global const long *restrict wptr,
                              __global const int *restrict uidx, __global const float *restrict X,
                              const float lo, const float inv_s, __global float *restrict W)
{
    const int t = (int)get_global_id(0);
    if (t >= count)
        return;
    const int g = seg[t];
    const int a0 = segptr[g], n = segptr[g + 1] - a0, a = t - a0;
    __global float *restrict w = W + wptr[g] + (long)a * n;
    __global const float *restrict xa = X + (size_t)uidx[t] * (8 * PRCL_SETUP_DV);
    for (int b = 0; b < n; ++b)
        w[b] = b == a ? 0.0f
                      : (prcl_cand_dot2(xa, X + (size_t)uidx[a0 + b] * (8 * PRCL_SETUP_DV)) - lo) * inv_s;
}
#endif

/* ------------------------------------------------------------------------ every iteration */
#ifdef PRCL_CAND_ITER
/* A side's sums: the first side over a node writes them (PRCL_CAND_FIRST), later ones add. */
#if PRCL_CAND_FIRST
#define PRCL_CAND_PUT(a, v) ((a) = (v))
#else
#define PRCL_CAND_PUT(a, v) ((a) += (v))
#endif
/* y = p - s_hat, y2 = p^2 - s_hat^2 (PRCL_CAND_MUL) of every candidate. */
__kernel void prcl_cand_prep(const int nnz, __global const float *restrict p,
                             __global const float *restrict shat, __global float *restrict y,
                             __global float *restrict y2)
{
    const int n = (int)get_global_id(0);
    if (n >= nnz)
        return;
    const float v = p[n], s = shat[n];
    y[n] = v - s;
#if PRCL_CAND_MUL
    y2[n] = v * v - s * s;
#endif
}

/* The member order of a side that is not the node order (the query side: by row): pq, yq, y2q
 * = p, y, y2 of members[t], so that a segment's values are contiguous for prcl_cand_pairs. */
__kernel void prcl_cand_gather(const int count, __global const int *restrict members,
                               __global const float *restrict p, __global const float *restrict y,
                               __global const float *restrict y2, __global float *restrict pq,
                               __global float *restrict yq, __global float *restrict y2q)
{
    const int t = (int)get_global_id(0);
    if (t >= count)
        return;
    const int n = members[t];
    pq[t] = p[n];
    yq[t] = y[n];
#if PRCL_CAND_MUL
    y2q[t] = y2[n];
#endif
}

/* Write (PRCL_CAND_FIRST) or add the candidates' part of one side's sums into num / den.
 * Work-item t is position t of the side's member order (the column side: the node order itself,
 * PRCL_CAND_IDENTITY; the row side: node members[t], its values gathered into member order by
 * prcl_cand_gather); its segment is seg[t], the segment's positions segptr[g] .. segptr[g+1]-1,
 * and its pair weights the row a of W[wptr[g] ...] (n x n, zero diagonal: D_ik, or Q_jl):
 *   loop  sum_b W_ab y_b;  `mul` sum_{b != a} (1 - W_ab) y2_b = sum_b (1 - W_ab) y2_b - y2_a;
 *   `min` sum_{b: p_a < p_b} (1 - W_ab)
 * (float8 vectors over b: a segment's weights and values are contiguous). */
__kernel void prcl_cand_pairs(const int count, __global const int *restrict seg,
                              __global const int *restrict segptr, __global const long *restrict wptr,
                              __global const float *restrict W, __global const int *restrict members,
                              __global const float *restrict p, __global const float *restrict y,
                              __global const float *restrict y2, const float c_loop,
                              const float c_excl, __global float *restrict num,
                              __global float *restrict den)
{
    const int t = (int)get_global_id(0);
    if (t >= count)
        return;
    const int g = seg[t];
    const int a0 = segptr[g], n = segptr[g + 1] - a0, a = t - a0;
#if PRCL_CAND_IDENTITY
    const int node = t;
#else
    const int node = members[t];
#endif
    __global const float *restrict w = W + wptr[g] + (long)a * n;
    __global const float *restrict ps = p + a0;
    __global const float *restrict ys = y + a0;
    __global const float *restrict y2s = y2 + a0;
    const float pa = ps[a];
    float8 lv = (float8)(0.0f), ev = (float8)(0.0f);
    int b = 0;
    for (; b + 8 <= n; b += 8) {
        const float8 wv = vload8(0, w + b);
#if PRCL_CAND_LOOP
        lv = fma(wv, vload8(0, ys + b), lv);
#endif
#if PRCL_CAND_EXCL
#if PRCL_CAND_MUL
        ev = fma((float8)(1.0f) - wv, vload8(0, y2s + b), ev);
#else
        ev += select((float8)(0.0f), (float8)(1.0f) - wv, (int8)((float8)(pa) < vload8(0, ps + b)));
#endif
#endif
    }
    const float4 l4 = lv.lo + lv.hi, e4 = ev.lo + ev.hi;
    float loop = (l4.x + l4.y) + (l4.z + l4.w), excl = (e4.x + e4.y) + (e4.z + e4.w);
    for (; b < n; ++b) {
        const float wb = w[b];
#if PRCL_CAND_LOOP
        loop = fma(wb, ys[b], loop);
#endif
#if PRCL_CAND_EXCL
#if PRCL_CAND_MUL
        excl = fma(1.0f - wb, y2s[b], excl);
#else
        if (pa < ps[b])
            excl += 1.0f - wb;
#endif
#endif
    }
#if PRCL_CAND_EXCL && PRCL_CAND_MUL
    excl -= y2s[a];                                    /* b = a: (1 - W_aa) y2_a, W_aa = 0 */
#endif
    PRCL_CAND_PUT(num[node], c_loop * loop);
    PRCL_CAND_PUT(den[node], c_excl * excl);
}

#ifdef PRCL_DV
#include "lowrank_apply.h"
/* The same sums from the side's descriptors (the weights W_ab = (u_a . u_b - lo) / s for a != b,
 * u = X[uidx]), one work-item per segment g = segs[id] (the short ones: a side's long segments,
 * hub rows, run in chunks, kernels/candidates_split.cl):
 *   loop:  sum_{b != a} W_ab y_b = (u_a . Z - lo sum y) / s - g_a y_a,  Z = sum_b y_b u_b
 *   `mul`: sum_{b != a} (1 - W_ab) y2_b = (sum y2 - y2_a) - ((u_a . Z2 - lo sum y2) / s - g_a y2_a)
 *   `min`: sum_{b: p_a < p_b} (1 - W_ab) = c (1 + lo / s) - (u_a . C) / s, c the number of
 *          strictly greater members and C the sum of their descriptors: the segment's positions
 *          in order[] are kept sorted by p, descending (insertion sort from the last iteration's
 *          order: nearly sorted already), then scanned with the running sum C; a group of
 *          equal p is scored first, then added (ties add nothing).
 * gself[u] = (u . u - lo) / s. X rows hold 8 PRCL_DV floats (zero-padded). */
__kernel void prcl_cand_lowrank(const int nseg, __global const int *restrict segs,
                                __global const int *restrict segptr,
                                __global const int *restrict members,
                                __global const int *restrict uidx, __global const float *restrict X,
                                __global const float *restrict gself,
                                __global const float *restrict p, __global const float *restrict y,
                                __global const float *restrict y2, const float lo, const float inv_s,
                                const float c_loop, const float c_excl, __global int *restrict order,
                                __global float *restrict num, __global float *restrict den)
{
    const int gid = (int)get_global_id(0);
    if (gid >= nseg)
        return;
    const int g = segs[gid];
    const int a0 = segptr[g], a1 = segptr[g + 1];
    if (a0 == a1)
        return;
    /* pass 1 (one read of each member's descriptor): Z = sum y u (loop), Z2 = sum y2 u (mul) */
    float8 Z[PRCL_DV], Z2[PRCL_DV];
    for (int t = 0; t < PRCL_DV; ++t)
        Z[t] = Z2[t] = (float8)(0.0f);
    float sy = 0.0f, sy2 = 0.0f;
#if PRCL_CAND_LOOP || PRCL_MULX
    for (int m = a0; m < a1; ++m) {
        const int node = PRCL_NODE(m);
        __global const float *restrict x = PRCL_ROW(m);
#if PRCL_CAND_LOOP
        const float v = y[node];
        sy += v;
#endif
#if PRCL_MULX
        const float v2 = y2[node];
        sy2 += v2;
#endif
        for (int t = 0; t < PRCL_DV; ++t) {
            const float8 xv = vload8(t, x);
#if PRCL_CAND_LOOP
            Z[t] = fma((float8)(v), xv, Z[t]);
#endif
#if PRCL_MULX
            Z2[t] = fma((float8)(v2), xv, Z2[t]);
#endif
        }
    }
#endif
#if PRCL_MINX
    /* `min`: sort the positions a0..a1-1 of order[] by p, descending (kernels/lowrank_apply.h) */
    prcl_insertion_sort(a0, a1, members, p, order);
    /* pass 2 in that order (kernels/lowrank_apply.h): x . Z (loop) and x . C (C = the sum
     * over the strictly greater members, in Z2) in one read */
    prcl_lowrank_apply_min(a0, a1, a0, a0, order, members, uidx, X, gself, p, y, lo, inv_s, sy,
                           c_loop, c_excl, Z, Z2, Z2, num, den);
#else
    /* pass 2: x . Z and x . Z2 in one read (kernels/lowrank_apply.h) */
    prcl_lowrank_apply(a0, a1, members, uidx, X, gself, y, y2, lo, inv_s, sy, sy2, c_loop, c_excl,
                       Z, Z2, num, den);
#endif
}
#endif

/* The update of every candidate: s = num / den with
 *   num = nbase + acc_num + w_seq seq,  den = dbase + acc_den + w_seq
 * (acc_*: the sides' sums, PRCL_CAND_SUMS; seq: max over slopes of the line sum (or mean,
 * PRCL_CAND_MEAN) of p, from lsum (s_hat's line sums, nnz x S) plus the candidates' y on the
 * line). delta = max |s - p| into *delta_bits (groupmax.h); a non-finite s makes it +inf. */
__kernel void prcl_cand_update(const int nnz, const int M, const int N,
                               __global const int *restrict rows, __global const int *restrict cols,
                               __global const float *restrict p, __global const float *restrict y,
                               __global const float *restrict nbase,
                               __global const float *restrict dbase,
                               __global const float *restrict acc_num,
                               __global const float *restrict acc_den,
                               __global const float *restrict lsum, __global const int *restrict refs,
                               const float w_seq, __global float *restrict out,
                               __global int *restrict delta_bits, __local float *scratch)
{
    const int n = (int)get_global_id(0);
    float diff = 0.0f;
    if (n < nnz) {
        float num = nbase[n], den = dbase[n];
#if PRCL_CAND_SUMS
        num += acc_num[n];
        den += acc_den[n];
#endif
#ifdef PRCL_CAND_U
        if (w_seq > 0.0f) {
            /* y at the distinct positions of the node's lines (0 where frozen or outside),
             * loaded once, then each slope's line from the private copy */
            __global const int *restrict ref = refs + (size_t)n * PRCL_CAND_U;
            float yu[PRCL_CAND_U];
#pragma unroll
            for (int u = 0; u < PRCL_CAND_U; ++u) {
                const int r = ref[u];
                yu[u] = r >= 0 ? y[r] : 0.0f;
            }
#if PRCL_CAND_MEAN
            const int i = rows[n], j = cols[n];
#endif
            float best = -INFINITY;
#pragma unroll
            for (int s = 0; s < PRCL_CAND_S; ++s) {
                float sum = lsum[(size_t)n * PRCL_CAND_S + s];
#if PRCL_CAND_MEAN
                int count = 0;
#endif
#pragma unroll
                for (int t = 0; t < PRCL_CAND_L; ++t) {
                    const int u = prcl_cand_pos[s * PRCL_CAND_L + t];
                    sum += yu[u];
#if PRCL_CAND_MEAN
                    const int ri = i + prcl_cand_pr[u], cj = j + prcl_cand_pc[u];
                    count += (ri >= 0 && ri < M && cj >= 0 && cj < N);
#endif
                }
#if PRCL_CAND_MEAN
                sum /= (float)count;
#endif
                best = fmax(best, sum);
            }
            num += w_seq * best;
            den += w_seq;
        }
#endif
        const float s = num / den;
        out[n] = s;
        diff = isfinite(s) ? fabs(s - p[n]) : INFINITY;
    }
    prcl_group_max(diff, scratch, delta_bits);
}

/* accelerate=True: h = omega * s + (1 - omega) * h over the nnz candidates, in place. */
__kernel void prcl_cand_extrapolate(const int nnz, const float omega,
                                    __global const float *restrict s, __global float *restrict h)
{
    const int n = (int)get_global_id(0);
    if (n < nnz)
        h[n] = omega * s[n] + (1.0f - omega) * h[n];
}
#endif
