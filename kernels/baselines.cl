/* prcl: the sequence baselines of SPEC.md section 7 (SeqSLAM, Delta descriptors, Diagonal) and
 * the contrast enhancement of ICM's enhance= option. OpenCL C 1.2, float32.
 *
 * Sizes, window lengths and weights are kernel arguments (one build serves every size; the
 * only option is the vector width PRCL_VEC below); prcl_seq_affine also needs SeqConv's
 * compile-time table: it is built after seqconv.cl (prcl_seq_value, prcl_seq_value_v and their
 * PRCL_SEQ_* constants) and exists only when PRCL_SEQ_LEN is defined.
 * Matrices are row-major M x N (rows = database images, columns = queries).
 */

/* PRCL_VEC (-D, default 1): consecutive columns per work-item. CPUs: 8 (explicit vectors: PoCL's
 * work-item-loop vectorizer leaves kernels with runtime-length inner loops scalar); GPUs: 1
 * (neighbouring work-items read neighbouring memory). Blocks that reach past the last column take
 * the scalar path, one column at a time. */
#ifndef PRCL_VEC
#define PRCL_VEC 1
#endif
#define PRCL_BL_CAT_(a, b) a##b
#define PRCL_BL_CAT(a, b) PRCL_BL_CAT_(a, b)
#if PRCL_VEC > 1
#define PRCL_BL_FV PRCL_BL_CAT(float, PRCL_VEC)
#define PRCL_BL_LOAD(p) PRCL_BL_CAT(vload, PRCL_VEC)(0, (p))
#define PRCL_BL_STORE(v, p) PRCL_BL_CAT(vstore, PRCL_VEC)((v), 0, (p))
#endif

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

/* Delta descriptors (SPEC 7): v_k = +w for k < L/2, -w for k >= L/2 (w = 2/L), c = (L-1)/2,
 * (K x)_t = sum_k v_k x_{t + c - k} over the in-range indices (np.convolve(x, v, "same")).
 * The + taps are the samples t + c - L/2 + 1 .. t + c, the - taps t + c - L + 1 .. t + c - L/2.
 *
 * The host does the row pass in float64 (prcl.baselines.delta_rows) and the norms
 * (prcl.baselines.delta_sq_norms): dot products of descriptors far from 0 are large, nearly
 * equal sums, which K cancels; in float32 that cancellation kept mostly rounding noise. What
 * is left for the device is the column pass (the query axis), fused with the cosine:
 * T = K_db S / w - r 1^T (row i minus its mean r_i, so T holds no common part of a row),
 * out_iu = w ((T K_q^T)_iu / w + r_i n_u) inv_db_i inv_q_u, where n_u = (K_q 1)_u / w is the
 * in-range + taps minus the in-range - taps of column u (0 inside for even L, so the large
 * r_i only enters at the borders and for odd L, where |Delta_q,u| is large too), inv_db
 * = w / |Delta_db| and inv_q = 1 / |Delta_q| (0 for a zero norm). T is M x N.
 * Global (ceil(N / VEC), M). */
__kernel void prcl_delta_cols(const int M, const int N, const int L, const float w,
                              __global const float *restrict T, __global const float *restrict r,
                              __global const float *restrict inv_db,
                              __global const float *restrict inv_q, __global float *restrict out)
{
    const int u0 = (int)get_global_id(0) * PRCL_VEC;
    const int i = (int)get_global_id(1);
    if (i >= M || u0 >= N)
        return;
    const int c = (L - 1) / 2, h = L / 2;
    __global const float *restrict row = T + (size_t)i * N;
    const float a = w * inv_db[i], ri = r[i];
#if PRCL_VEC > 1
    if (u0 + c - L + 1 >= 0 && u0 + PRCL_VEC - 1 + c < N) {    /* every window inside */
        PRCL_BL_FV sp = (PRCL_BL_FV)(0.0f), sn = (PRCL_BL_FV)(0.0f);
        for (int k = 0; k < h; ++k)
            sp += PRCL_BL_LOAD(row + u0 + c - k);
        for (int k = h; k < L; ++k)
            sn += PRCL_BL_LOAD(row + u0 + c - k);
        const float rn = ri * (float)(2 * h - L);
        PRCL_BL_STORE(a * ((sp - sn) + rn) * PRCL_BL_LOAD(inv_q + u0), out + (size_t)i * N + u0);
        return;
    }
#endif
    for (int u = u0; u < u0 + PRCL_VEC && u < N; ++u) {
        const int p0 = max(0, u + c - h + 1), p1 = min(N - 1, u + c);
        const int n0 = max(0, u + c - L + 1), n1 = min(N - 1, u + c - h);
        float sp = 0.0f, sn = 0.0f;
        for (int q = p0; q <= p1; ++q)
            sp += row[q];
        for (int q = n0; q <= n1; ++q)
            sn += row[q];
        const int taps = max(p1 - p0 + 1, 0) - max(n1 - n0 + 1, 0);
        out[(size_t)i * N + u] = a * ((sp - sn) + ri * (float)taps) * inv_q[u];
    }
}

#ifdef PRCL_SEQ_LEN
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
