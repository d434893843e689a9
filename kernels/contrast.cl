/* prcl: SeqSLAM's contrast enhancement (SPEC 7; also ICM's enhance= option) and the device
 * steps the baselines share (min / max, affine maps, SeqConv's lines through an affine map),
 * launched by prcl/baselines/contrast.py. OpenCL C 1.2, float32.
 *
 * Sizes, window lengths and weights are kernel arguments (one build serves every size; the
 * options are the vector width PRCL_VEC of vector.h and, for prcl_seq_affine only, SeqConv's
 * compile-time table of seqlines.h: that kernel exists only when PRCL_SEQ_LEN is defined).
 * Matrices are row-major M x N (rows = database images, columns = queries).
 */
#include "vector.h"

/* SeqSLAM's local contrast enhancement (SPEC 7 step 2), before the global shift.
 *
 * X is norm(S) (or S: the result does not depend on an affine map of S with positive scale).
 * With D = 1 - X, DD_ij = (D_ij - mean) / std = -(X_ij - mean_X) / std_X, so this writes
 * Z = -DD: Z_ij = (X_ij - mean) / std over the rows max(0, i - hw) .. min(M - 1, i + hw) of
 * column j (sample std, n - 1), and Z_ij = 0 where the std is 0 or the window has one row.
 * The window is summed relative to its own centre X_ij, so a constant window gives exactly
 * zero deviations (std 0 -> Z 0, never rounding noise divided by rounding noise).
 * Global size (ceil(N / PRCL_VEC), M). */
inline float prcl_zscore_one(__global const float *restrict X, const int N, const int lo,
                             const int hi, const int i, const int j)
{
    const int n = hi - lo + 1;
    const float c = X[(size_t)i * N + j];
    float s = 0.0f;
    for (int r = lo; r <= hi; ++r)
        s += X[(size_t)r * N + j] - c;
    const float m = s / (float)n;                  /* mean - X_ij */
    float q = 0.0f;
    for (int r = lo; r <= hi; ++r) {
        const float d = (X[(size_t)r * N + j] - c) - m;
        q += d * d;
    }
    return q > 0.0f ? -m / sqrt(q / (float)max(n - 1, 1)) : 0.0f;   /* n = 1: q = 0 */
}

__kernel void prcl_zscore(const int M, const int N, const int hw,
                          __global const float *restrict X, __global float *restrict Z)
{
    const int j0 = (int)get_global_id(0) * PRCL_VEC;
    const int i = (int)get_global_id(1);
    if (i >= M || j0 >= N)
        return;
    const int lo = max(0, i - hw), hi = min(M - 1, i + hw);
#if PRCL_VEC > 1
    if (j0 + PRCL_VEC <= N) {
        const int n = hi - lo + 1;
        const PRCL_BL_FV c = PRCL_BL_LOAD(X + (size_t)i * N + j0);
        PRCL_BL_FV s = (PRCL_BL_FV)(0.0f);
        for (int r = lo; r <= hi; ++r)
            s += PRCL_BL_LOAD(X + (size_t)r * N + j0) - c;
        const PRCL_BL_FV m = s / (float)n;
        PRCL_BL_FV q = (PRCL_BL_FV)(0.0f);
        for (int r = lo; r <= hi; ++r) {
            const PRCL_BL_FV d = (PRCL_BL_LOAD(X + (size_t)r * N + j0) - c) - m;
            q += d * d;
        }
        const PRCL_BL_FV z = -m / sqrt(q / (float)max(n - 1, 1));
        PRCL_BL_STORE(select((PRCL_BL_FV)(0.0f), z, q > 0.0f), Z + (size_t)i * N + j0);
        return;
    }
#endif
    for (int j = j0; j < j0 + PRCL_VEC && j < N; ++j)
        Z[(size_t)i * N + j] = prcl_zscore_one(X, N, lo, hi, i, j);
}

/* Partial (min, max) of the n floats of X into part[2g], part[2g + 1] for work-item g; the host
 * combines them. PRCL_VEC > 1 (CPUs): work-item g scans the contiguous chunk
 * g * chunk .. (g + 1) * chunk - 1 with vector loads; PRCL_VEC = 1 (GPUs): g, g + G, g + 2G, ...
 * (G = the global size; neighbouring work-items read neighbouring floats). */
__kernel void prcl_minmax(const long n, const long chunk, __global const float *restrict X,
                          __global float *restrict part)
{
    const long g = (long)get_global_id(0);
    float lo = INFINITY, hi = -INFINITY;
#if PRCL_VEC > 1
    const long a = g * chunk, b = min(n, a + chunk);
    long k = a;
    if (a < b) {
        PRCL_BL_FV vlo = (PRCL_BL_FV)(INFINITY), vhi = (PRCL_BL_FV)(-INFINITY);
        for (; k + PRCL_VEC <= b; k += PRCL_VEC) {
            const PRCL_BL_FV x = PRCL_BL_LOAD(X + k);
            vlo = fmin(vlo, x);
            vhi = fmax(vhi, x);
        }
        float tl[PRCL_VEC], th[PRCL_VEC];
        PRCL_BL_STORE(vlo, tl);
        PRCL_BL_STORE(vhi, th);
        for (int t = 0; t < PRCL_VEC; ++t) {
            lo = fmin(lo, tl[t]);
            hi = fmax(hi, th[t]);
        }
    }
    for (; k < b; ++k) {
        lo = fmin(lo, X[k]);
        hi = fmax(hi, X[k]);
    }
#else
    const long G = (long)get_global_size(0);
    for (long k = g; k < n; k += G) {
        const float x = X[k];
        lo = fmin(lo, x);
        hi = fmax(hi, x);
    }
#endif
    part[2 * g] = lo;
    part[2 * g + 1] = hi;
}

/* X = (X - lo) * scale in place (min-max normalisation with host-computed lo, scale), for the
 * n floats of X; work-item k takes floats k * PRCL_VEC .. k * PRCL_VEC + PRCL_VEC - 1. */
__kernel void prcl_affine(const long n, const float lo, const float scale, __global float *X)
{
    const long k0 = (long)get_global_id(0) * PRCL_VEC;
#if PRCL_VEC > 1
    if (k0 + PRCL_VEC <= n) {
        PRCL_BL_STORE((PRCL_BL_LOAD(X + k0) - lo) * scale, X + k0);
        return;
    }
#endif
    for (long k = k0; k < k0 + PRCL_VEC && k < n; ++k)
        X[k] = (X[k] - lo) * scale;
}

#ifdef PRCL_SEQ_LEN
#include "seqlines.h"
#ifdef PRCL_SEQ_VEC
#define PRCL_SEQA_W PRCL_SEQ_VEC
#else
#define PRCL_SEQA_W 1
#endif
/* SeqConv's line value (seqconv.cl, PRCL_SEQ_MEAN for the mean) through an affine map:
 * out_ij = (prcl_seq_value(P, i, j) - lo) * scale. SeqSLAM (SPEC 7 step 3) is
 * SeqConv(-DD) = SeqConv(Z) - max Z (lo = max Z, scale = 1); Diagonal is the single slope 1.0,
 * causal, on norm(S). A work-item takes PRCL_SEQA_W consecutive nodes of a row (vector loads
 * where their whole windows are inside). Global size (ceil(N / W), M). */
__kernel void prcl_seq_affine(const int M, const int N, __global const float *restrict P,
                              const float lo, const float scale, __global float *restrict out)
{
    const int i = (int)get_global_id(1);
    const int j0 = (int)get_global_id(0) * PRCL_SEQA_W;
    if (i >= M || j0 >= N)
        return;
    const size_t o = (size_t)i * N + j0;
#ifdef PRCL_SEQ_VEC
    if (prcl_seq_block_inside(M, N, i, j0, PRCL_SEQ_VEC)) {
        PRCL_SEQ_STOREV((prcl_seq_value_v(P + o, N) - lo) * scale, out + o);
        return;
    }
#endif
    for (int t = 0; t < PRCL_SEQA_W && j0 + t < N; ++t)
        out[o + t] = (prcl_seq_value(P, M, N, i, j0 + t) - lo) * scale;
}
#endif

#ifdef PRCL_OSEQ_DS
/* OpenSeqSLAM's trajectory search (SPEC 7, trajectory="openseqslam", doFindMatches.m) on
 * Z = -DD before its global shift (prcl_zscore), zmax = max Z, so DD = zmax - Z.
 * Cell (i, j) holds the score of start row s = i - ds/2 at the query window q0 = j - ds/2 ..
 * j + ds/2: -(min over the slopes whose line fits, s + drow[v][ds] <= M - 1, of the SUM of DD at
 * rows s + drow[v][k], queries q0 + k, k = 0..ds) -- the original's sum, in its order, of its
 * single-precision DD. +INFINITY where the original reports no score (s < 0, a window past the
 * queries, or no line that fits); the host gives those cells the minimum of the others.
 * PRCL_OSEQ_DROW: floor(k v) for each slope, slope-major (prcl.seqlines.openseqslam_offsets).
 * A work-item takes PRCL_VEC consecutive cells of row i (vector loads where all of their
 * windows are inside the queries; which lines fit depends on i alone).
 * Global size (ceil(N / PRCL_VEC), M). */
__constant int prcl_oseq_drow[PRCL_OSEQ_SLOPES * (PRCL_OSEQ_DS + 1)] = PRCL_OSEQ_DROW;

inline float prcl_openseq_one(__global const float *restrict Z, const int M, const int N,
                              const float zmax, const int i, const int j)
{
    const int hw = PRCL_OSEQ_DS / 2, s = i - hw, q0 = j - hw;
    float best = INFINITY;
    if (s >= 0 && q0 >= 0 && j + hw <= N - 1) {
        for (int v = 0; v < PRCL_OSEQ_SLOPES; ++v) {
            __constant const int *off = prcl_oseq_drow + v * (PRCL_OSEQ_DS + 1);
            if (s + off[PRCL_OSEQ_DS] > M - 1)
                continue;
            float t = 0.0f;
            for (int k = 0; k <= PRCL_OSEQ_DS; ++k)
                t += zmax - Z[(size_t)(s + off[k]) * N + q0 + k];
            best = fmin(best, t);
        }
    }
    return best == INFINITY ? INFINITY : -best;
}

__kernel void prcl_openseq(const int M, const int N, __global const float *restrict Z,
                           const float zmax, __global float *restrict out)
{
    const int j0 = (int)get_global_id(0) * PRCL_VEC, i = (int)get_global_id(1);
    if (i >= M || j0 >= N)
        return;
#if PRCL_VEC > 1
    const int hw = PRCL_OSEQ_DS / 2, s = i - hw;
    if (s >= 0 && j0 - hw >= 0 && j0 + PRCL_VEC - 1 + hw <= N - 1) {
        PRCL_BL_FV best = (PRCL_BL_FV)(INFINITY);
        for (int v = 0; v < PRCL_OSEQ_SLOPES; ++v) {
            __constant const int *off = prcl_oseq_drow + v * (PRCL_OSEQ_DS + 1);
            if (s + off[PRCL_OSEQ_DS] > M - 1)
                continue;
            PRCL_BL_FV t = (PRCL_BL_FV)(0.0f);
            for (int k = 0; k <= PRCL_OSEQ_DS; ++k)
                t += zmax - PRCL_BL_LOAD(Z + (size_t)(s + off[k]) * N + j0 - hw + k);
            best = fmin(best, t);
        }
        PRCL_BL_STORE(select(-best, (PRCL_BL_FV)(INFINITY), isinf(best)),
                      out + (size_t)i * N + j0);
        return;
    }
#endif
    for (int j = j0; j < j0 + PRCL_VEC && j < N; ++j)
        out[(size_t)i * N + j] = prcl_openseq_one(Z, M, N, zmax, i, j);
}
#endif
