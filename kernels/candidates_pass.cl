/* prcl: the streaming pass of candidate ICM (SPEC.md section 9), launched by
 * prcl/icm/candidates/stream.py. OpenCL C 1.2, float32.
 *
 * Over S (or T, its enhancement) in column blocks, rows = database: prcl_cand_topk picks the K
 * largest entries of each column of a block (ties to the lower row) and its min / max,
 * prcl_cand_seqconv makes SeqConv of the block's own columns (scanned by prcl_cand_topk too),
 * prcl_cand_lines takes T and the raw line sums at the chosen candidates, and prcl_cand_square
 * the centred T and its square for the descriptor path's host GEMMs. Work-items take PRCL_VEC
 * consecutive columns (vector loads on CPU devices; 1 on GPUs).
 */
#include "candlines.h"

#ifndef PRCL_VEC
#define PRCL_VEC 1
#endif

/* ------------------------------------------------------------------ the streaming pass */
#ifdef PRCL_TOPK
#if PRCL_VEC > 1
#define PRCL_TOPK_CAT_(a, b) a##b
#define PRCL_TOPK_CAT(a, b) PRCL_TOPK_CAT_(a, b)
#define PRCL_TOPK_FV PRCL_TOPK_CAT(float, PRCL_VEC)
#define PRCL_TOPK_LOAD(p) PRCL_TOPK_CAT(vload, PRCL_VEC)(0, (p))
#define PRCL_TOPK_STORE(v, p) PRCL_TOPK_CAT(vstore, PRCL_VEC)((v), 0, (p))
#endif
/* Insert (v, i) into the sorted list (descending; equal values keep their order, so an earlier,
 * lower row stays ahead) of *cnt <= K entries; returns the list's new threshold: the value an
 * entry must exceed to enter (-INFINITY until the list is full). */
inline float prcl_topk_insert(__global float *restrict vals, __global int *restrict idx,
                              int *cnt, const int K, const float v, const int i)
{
    int p;
    if (*cnt < K) {
        p = *cnt;
        *cnt += 1;
    } else {
        p = K - 1;
    }
    while (p > 0 && vals[p - 1] < v) {
        vals[p] = vals[p - 1];
        idx[p] = idx[p - 1];
        --p;
    }
    vals[p] = v;
    idx[p] = i;
    return *cnt < K ? -INFINITY : vals[K - 1];
}

/* Columns c0 .. c0 + nc - 1 of the M x ld row-major block X: the rows of the K largest values
 * of each column (ties to the lower row) into idx[q * K ...] (q = column - c0), best first
 * (vals: scratch of the same size), and each column's min / max into mins[q], maxs[q]. Work-item
 * g takes PRCL_VEC consecutive columns, scanning the rows once with vector loads; an entry enters
 * only above the column's threshold (rarely, after the first rows). Global size
 * ceil(nc / PRCL_VEC). */
__kernel void prcl_cand_topk(const int M, const int ld, const int c0, const int nc, const int K,
                             __global const float *restrict X, __global float *restrict vals,
                             __global int *restrict idx, __global float *restrict mins,
                             __global float *restrict maxs)
{
    const int q0 = (int)get_global_id(0) * PRCL_VEC;
    if (q0 >= nc)
        return;
    const int lanes = min(PRCL_VEC, nc - q0);
    int cnt[PRCL_VEC];
    float thr[PRCL_VEC], lo[PRCL_VEC], hi[PRCL_VEC];
    for (int t = 0; t < PRCL_VEC; ++t) {
        cnt[t] = 0;
        thr[t] = -INFINITY;
        lo[t] = INFINITY;
        hi[t] = -INFINITY;
    }
    __global const float *restrict x = X + c0 + q0;
#if PRCL_VEC > 1
    if (lanes == PRCL_VEC) {
        PRCL_TOPK_FV vlo = (PRCL_TOPK_FV)(INFINITY), vhi = (PRCL_TOPK_FV)(-INFINITY);
        PRCL_TOPK_FV th = (PRCL_TOPK_FV)(-INFINITY);
        for (int i = 0; i < M; ++i) {
#ifdef PRCL_PREFETCH
            /* rows ld floats apart: a page apart for wide blocks, where the hardware prefetcher
             * stops; ask for the row PRCL_PREFETCH ahead (PoCL CPU devices: clang's builtin) */
            if (i + PRCL_PREFETCH < M)
                __builtin_prefetch((__global const char *)(x + (size_t)(i + PRCL_PREFETCH) * ld));
#endif
            const PRCL_TOPK_FV v = PRCL_TOPK_LOAD(x + (size_t)i * ld);
            vlo = fmin(vlo, v);
            vhi = fmax(vhi, v);
            if (any(v > th)) {
                float lane[PRCL_VEC];
                PRCL_TOPK_STORE(v, lane);
                for (int t = 0; t < PRCL_VEC; ++t)
                    if (lane[t] > thr[t])
                        thr[t] = prcl_topk_insert(vals + (size_t)(q0 + t) * K, idx + (size_t)(q0 + t) * K,
                                                  &cnt[t], K, lane[t], i);
                th = PRCL_TOPK_LOAD(thr);
            }
        }
        PRCL_TOPK_STORE(vlo, mins + q0);
        PRCL_TOPK_STORE(vhi, maxs + q0);
        return;
    }
#endif
    for (int i = 0; i < M; ++i)
        for (int t = 0; t < lanes; ++t) {
            const float v = x[(size_t)i * ld + t];
            lo[t] = fmin(lo[t], v);
            hi[t] = fmax(hi[t], v);
            if (v > thr[t])
                thr[t] = prcl_topk_insert(vals + (size_t)(q0 + t) * K, idx + (size_t)(q0 + t) * K,
                                          &cnt[t], K, v, i);
        }
    for (int t = 0; t < lanes; ++t) {
        mins[q0 + t] = lo[t];
        maxs[q0 + t] = hi[t];
    }
}

#ifdef PRCL_CAND_U
#ifdef PRCL_CAND_NSL
/* SeqConv (SPEC 3, the mean of the lines, max over slopes) of the columns c0 .. c0 + nc - 1 of
 * the M x ld block X into out (M x nc). The slopes' lines share positions: every line holds the
 * PRCL_CAND_NCORE core positions (PRCL_CAND_CORE), and the PRCL_CAND_NSL distinct lines (equal
 * slopes merged: 0.9 and 1.0 for L = 11) add their own PRCL_CAND_NREST positions (PRCL_CAND_REST,
 * -1 padded): 28 additions for L = 11 instead of 55. Vectors of PRCL_VEC columns where the
 * whole window is inside, else prcl_cand_seqconv1 (every slope, border counts).
 * Global size (ceil(nc / PRCL_VEC), M). */
__constant int prcl_cand_core[PRCL_CAND_NCORE] = PRCL_CAND_CORE;
__constant int prcl_cand_rest[PRCL_CAND_NSL * PRCL_CAND_NREST] = PRCL_CAND_REST;

/* The same for one node with border checks (samples outside dropped, the mean over the in-range
 * ones), summed in the vector path's order: equal windows give equal values on either path. */
inline float prcl_cand_seqconv1(__global const float *restrict X, const int M, const int ld,
                                const int i, const int c)
{
    float core = 0.0f;
    int ncore = 0;
    for (int k = 0; k < PRCL_CAND_NCORE; ++k) {
        const int u = prcl_cand_core[k];
        const int r = i + prcl_cand_pr[u], cc = c + prcl_cand_pc[u];
        if (r >= 0 && r < M && cc >= 0 && cc < ld) {
            core += X[(size_t)r * ld + cc];
            ++ncore;
        }
    }
    float best = -INFINITY;
    for (int s = 0; s < PRCL_CAND_NSL; ++s) {
        float sum = core;
        int count = ncore;
        for (int k = 0; k < PRCL_CAND_NREST; ++k) {
            const int u = prcl_cand_rest[s * PRCL_CAND_NREST + k];
            if (u < 0)
                continue;
            const int r = i + prcl_cand_pr[u], cc = c + prcl_cand_pc[u];
            if (r >= 0 && r < M && cc >= 0 && cc < ld) {
                sum += X[(size_t)r * ld + cc];
                ++count;
            }
        }
        best = fmax(best, sum / (float)count);
    }
    return best;
}

__kernel void prcl_cand_seqconv(const int M, const int ld, const int c0, const int nc,
                                __global const float *restrict X, __global float *restrict out)
{
    const int q0 = (int)get_global_id(0) * PRCL_VEC;
    const int i = (int)get_global_id(1);
    if (q0 >= nc || i >= M)
        return;
    const int cb = c0 + q0;
#if PRCL_VEC > 1
    if (q0 + PRCL_VEC <= nc && i + PRCL_CAND_RMIN >= 0 && i + PRCL_CAND_RMAX < M &&
        cb + PRCL_CAND_CMIN >= 0 && cb + PRCL_VEC - 1 + PRCL_CAND_CMAX < ld) {
        __global const float *restrict base = X + (size_t)i * ld + cb;
        PRCL_TOPK_FV core = (PRCL_TOPK_FV)(0.0f);
#pragma unroll
        for (int k = 0; k < PRCL_CAND_NCORE; ++k) {
            const int u = prcl_cand_core[k];
            core += PRCL_TOPK_LOAD(base + prcl_cand_pr[u] * ld + prcl_cand_pc[u]);
        }
        PRCL_TOPK_FV best = (PRCL_TOPK_FV)(-INFINITY);
#pragma unroll
        for (int s = 0; s < PRCL_CAND_NSL; ++s) {
            PRCL_TOPK_FV sum = core;
#pragma unroll
            for (int k = 0; k < PRCL_CAND_NREST; ++k) {
                const int u = prcl_cand_rest[s * PRCL_CAND_NREST + k];
                if (u >= 0)
                    sum += PRCL_TOPK_LOAD(base + prcl_cand_pr[u] * ld + prcl_cand_pc[u]);
            }
            best = fmax(best, sum);
        }
        PRCL_TOPK_STORE(best / (float)PRCL_CAND_L, out + (size_t)i * nc + q0);
        return;
    }
#endif
    for (int t = 0; t < PRCL_VEC && q0 + t < nc; ++t)
        out[(size_t)i * nc + q0 + t] = prcl_cand_seqconv1(X, M, ld, i, cb + t);
}
#endif

/* At the candidates of a block: T (tval) and, per slope, the raw line sum of T (lsum) and the
 * number of in-range samples (lcnt), for node n at row rows[n], block column lcols[n]. */
__kernel void prcl_cand_lines(const int count, const int M, const int ld,
                              __global const int *restrict rows, __global const int *restrict lcols,
                              __global const float *restrict X, __global float *restrict tval,
                              __global float *restrict lsum, __global float *restrict lcnt)
{
    const int n = (int)get_global_id(0);
    if (n >= count)
        return;
    const int i = rows[n], c = lcols[n];
    tval[n] = X[(size_t)i * ld + c];
    for (int s = 0; s < PRCL_CAND_S; ++s) {
        float sum = 0.0f;
        int k = 0;
        for (int t = 0; t < PRCL_CAND_L; ++t) {
            const int u = prcl_cand_pos[s * PRCL_CAND_L + t];
            const int r = i + prcl_cand_pr[u], cc = c + prcl_cand_pc[u];
            if (r >= 0 && r < M && cc >= 0 && cc < ld) {
                sum += X[(size_t)r * ld + cc];
                ++k;
            }
        }
        lsum[(size_t)n * PRCL_CAND_S + s] = sum;
        lcnt[(size_t)n * PRCL_CAND_S + s] = (float)k;
    }
}
#endif

/* out[i * nc + q] = (X[i * ld + c0 + q] - c)^2 (and out1 = X - c with PRCL_CAND_LIN): the
 * centred T and its square of a block's own columns, contiguous, for the host's GEMMs.
 * Global size (ceil(nc / PRCL_VEC), M). */
__kernel void prcl_cand_square(const int M, const int ld, const int c0, const int nc, const float c,
                               __global const float *restrict X, __global float *restrict out1,
                               __global float *restrict out2)
{
    const int q0 = (int)get_global_id(0) * PRCL_VEC;
    const int i = (int)get_global_id(1);
    if (q0 >= nc || i >= M)
        return;
    __global const float *restrict x = X + (size_t)i * ld + c0 + q0;
    const size_t o = (size_t)i * nc + q0;
#if PRCL_VEC > 1
    if (q0 + PRCL_VEC <= nc) {
        const PRCL_TOPK_FV v = PRCL_TOPK_LOAD(x) - c;
#if PRCL_CAND_LIN
        PRCL_TOPK_STORE(v, out1 + o);
#endif
        PRCL_TOPK_STORE(v * v, out2 + o);
        return;
    }
#endif
    for (int t = 0; t < PRCL_VEC && q0 + t < nc; ++t) {
        const float v = x[t] - c;
#if PRCL_CAND_LIN
        out1[o + t] = v;
#endif
        out2[o + t] = v * v;
    }
}
#endif
