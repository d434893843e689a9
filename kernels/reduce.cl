/* prcl: per-node loop and exclusion sums of the ICM update (SPEC.md section 2).
 *
 * OpenCL C 1.2, float32 only. Register-blocked for CPU devices (PoCL): each work-item owns
 * PRCL_ROWS rows x PRCL_VEC columns of the output and keeps their sums in private vectors,
 * so every D / Q value is read once per PRCL_VEC outputs and every P vector once per
 * PRCL_ROWS outputs. No __local memory; the tiling is a per-device choice (see prcl/reduce.py).
 *
 * Compile-time constants (-D):
 *   PRCL_VEC    2, 4, 8 or 16: columns per work-item (vector width)
 *   PRCL_ROWS   rows per work-item
 *   PRCL_MIN    0: `mul` exclusion, 1: `min` exclusion
 *   PRCL_FIRST  1: this side writes num/den, 0: it adds to what the other side wrote
 *   PRCL_LOOP   1 (default): loop sums into num as well; 0: exclusion sums into den only
 *               (the host-BLAS path of prcl/reduce.py wrote num)
 *   PRCL_SIDE_Q 0: database side, 1: query side (see prcl_reduce below)
 *   PRCL_PANEL  1: the vector operand is read from packed panels (CPUs), 0: row-major (GPUs:
 *               neighbouring work-items read neighbouring memory)
 *
 * Grid guards: the last column block may load up to PRCL_VEC-1 floats past a row end
 * (every matrix buffer carries that much zeroed slack); those lanes are never stored.
 * Rows past M are clamped for loading and never stored.
 *
 * Outputs, per node (i, j):
 *   num_ij = s_hat_ij + c_loop * loop_ij                 (-b/2 without the seq term)
 *   den_ij = 1 + a_loop + c_excl * excl_ij                (a without the seq term)
 * and with PRCL_FIRST == 0 these are added to num/den (without the prior terms).
 */

#ifndef PRCL_LOOP
#define PRCL_LOOP 1
#endif

#define PRCL_CAT_(a, b) a##b
#define PRCL_CAT(a, b) PRCL_CAT_(a, b)
#define PRCL_FLOATV PRCL_CAT(float, PRCL_VEC)
#define PRCL_LOADV(p) PRCL_CAT(vload, PRCL_VEC)(0, (p))
#define PRCL_STOREV(v, p) PRCL_CAT(vstore, PRCL_VEC)((v), 0, (p))

/* Write one PRCL_VEC-wide block of num/den, guarded against the right border. */
inline void prcl_store_block(__global float *num, __global float *den,
                             __global const float *shat, const size_t off, const int lanes,
                             const PRCL_FLOATV n, const PRCL_FLOATV d)
{
    float nv[PRCL_VEC], dv[PRCL_VEC];
    PRCL_STOREV(n, nv);
    PRCL_STOREV(d, dv);
    for (int t = 0; t < lanes; ++t) {
#if PRCL_FIRST
#if PRCL_LOOP
        num[off + t] = shat[off + t] + nv[t];
#endif
        den[off + t] = 1.0f + dv[t];
#else
#if PRCL_LOOP
        num[off + t] += nv[t];
#endif
        den[off + t] += dv[t];
#endif
    }
}

/* ---------------------------------------------------------------------------------------
 * The reduction kernel, both sides, both layouts. With PRCL_PANEL (the CPU plan of the
 * pure-OpenCL path) the vector operand is read from a packed panel layout, so every
 * work-item streams contiguous memory instead of one cache
 * line (and one page) per k of a row-major matrix.
 *
 * Panel layout of a K x C row-major matrix X: panel jb holds columns jb*VEC .. jb*VEC+VEC-1
 * for every k, contiguously:  Xp[(jb * K + k) * VEC + t] = X[k, jb*VEC + t]  (0 past C).
 *
 * prcl_reduce computes, for output rows i (M of them) and column block jb,
 *   loop_ij = sum_k A[i, k] B[k, j]        (A: M x K row-major, B: K x N as panels or row-major)
 *   DB side (PRCL_SIDE_Q 0): A = D0, B = P,   K = M
 *     mul: excl = colsum(P^2)_j - p_ij^2 - sum_k A_ik B_kj^2
 *     min: excl = sum_k [p_ij < B_kj] (1 - A_ik)
 *   Q side (PRCL_SIDE_Q 1):  A = P,  B = QT,  K = N
 *     mul: excl = rowsum(P^2)_i - p_ij^2 - sum_l A_il^2 B_lj
 *     min: excl = sum_l [p_ij < A_il] (1 - B_lj)
 * D0 is the normalised S_db with zero diagonal, QT the transpose of the normalised S_q with
 * zero diagonal (QT[l, j] = Q0[j, l]); a_vec = c_loop * rowsum(D0) (DB) or c_loop * rowsum(Q0) (Q).
 * Global size with PRCL_PANEL (ceil(M / PRCL_ROWS), ceil(N / PRCL_VEC)): dimension 0 runs over
 * row blocks so that consecutive work-groups reuse the same panels from cache; row-major
 * (ceil(N / PRCL_VEC), ceil(M / PRCL_ROWS)): neighbouring work-items, neighbouring columns.
 * --------------------------------------------------------------------------------------- */
#ifndef PRCL_SIDE_Q
#define PRCL_SIDE_Q 0
#endif
#ifndef PRCL_PANEL
#define PRCL_PANEL 1
#endif

/* Xp = panels of the R x C row-major X. Global size (ceil(C / PRCL_VEC), R). */
__kernel void prcl_pack_panels(const int R, const int C, __global const float *restrict X,
                               __global float *restrict Xp)
{
    const int jb = (int)get_global_id(0);
    const int k = (int)get_global_id(1);
    if (k >= R || jb * PRCL_VEC >= C)
        return;
    const int j0 = jb * PRCL_VEC;
    PRCL_FLOATV v = PRCL_LOADV(X + (size_t)k * C + j0);      /* slack covers the overrun */
    if (j0 + PRCL_VEC > C) {
        float lanes[PRCL_VEC];
        PRCL_STOREV(v, lanes);
        for (int t = C - j0; t < PRCL_VEC; ++t)
            lanes[t] = 0.0f;
        v = PRCL_LOADV(lanes);
    }
    PRCL_STOREV(v, Xp + ((size_t)jb * R + k) * PRCL_VEC);
}

__kernel void prcl_reduce(const int M, const int N, const int K,
                          __global const float *restrict A,
                          __global const float *restrict B,
                          __global const float *restrict P,
                          __global const float *restrict shat,
                          __global const float *restrict a_vec,
                          const float c_loop, const float c_excl,
                          __global float *restrict num, __global float *restrict den)
{
#if PRCL_PANEL
    const int i0 = (int)get_global_id(0) * PRCL_ROWS;
    const int jb = (int)get_global_id(1);
    /* panel jb: element (k, t) at bp[k * PRCL_VEC + t] */
    __global const float *bp = B + (size_t)jb * K * PRCL_VEC;
#define PRCL_B_STRIDE PRCL_VEC
#else
    const int jb = (int)get_global_id(0);
    const int i0 = (int)get_global_id(1) * PRCL_ROWS;
    /* row-major K x N: element (k, t) at bp[k * N + t] */
    __global const float *bp = B + (size_t)jb * PRCL_VEC;
#define PRCL_B_STRIDE N
#endif
    const int j0 = jb * PRCL_VEC;
    if (j0 >= N || i0 >= M)
        return;
    __global const float *arow[PRCL_ROWS];
    PRCL_FLOATV acc_loop[PRCL_ROWS], acc_excl[PRCL_ROWS];
#if PRCL_MIN
    PRCL_FLOATV self[PRCL_ROWS];
#endif
#if !PRCL_MIN && PRCL_SIDE_Q
    float acc_sq[PRCL_ROWS];
#endif
    for (int r = 0; r < PRCL_ROWS; ++r) {
        const int i = min(i0 + r, M - 1);
        arow[r] = A + (size_t)i * K;
        acc_loop[r] = (PRCL_FLOATV)(0.0f);
        acc_excl[r] = (PRCL_FLOATV)(0.0f);
#if PRCL_MIN
        self[r] = PRCL_LOADV(P + (size_t)i * N + j0);
#endif
#if !PRCL_MIN && PRCL_SIDE_Q
        acc_sq[r] = 0.0f;
#endif
    }
#if !PRCL_MIN && !PRCL_SIDE_Q
    PRCL_FLOATV acc_sq = (PRCL_FLOATV)(0.0f);
#endif
#ifndef PRCL_UNROLL
#define PRCL_UNROLL 1
#endif
#pragma unroll PRCL_UNROLL
    for (int k = 0; k < K; ++k) {
        const PRCL_FLOATV b = PRCL_LOADV(bp + (size_t)k * PRCL_B_STRIDE);
#if !PRCL_MIN && !PRCL_SIDE_Q
        const PRCL_FLOATV b2 = b * b;
        acc_sq += b2;
#endif
#if PRCL_MIN && PRCL_SIDE_Q
        const PRCL_FLOATV omb = 1.0f - b;
#endif
        for (int r = 0; r < PRCL_ROWS; ++r) {
            const float a = arow[r][k];
#if PRCL_LOOP
            acc_loop[r] = fma((PRCL_FLOATV)(a), b, acc_loop[r]);
#endif
#if PRCL_MIN && !PRCL_SIDE_Q
            acc_excl[r] += select((PRCL_FLOATV)(0.0f), (PRCL_FLOATV)(1.0f - a), isless(self[r], b));
#elif PRCL_MIN
            acc_excl[r] += select((PRCL_FLOATV)(0.0f), omb, isless(self[r], (PRCL_FLOATV)(a)));
#elif !PRCL_SIDE_Q
            acc_excl[r] = fma((PRCL_FLOATV)(a), b2, acc_excl[r]);
#else
            const float a2 = a * a;
            acc_sq[r] += a2;
            acc_excl[r] = fma((PRCL_FLOATV)(a2), b, acc_excl[r]);
#endif
        }
    }
    const int lanes = min(PRCL_VEC, N - j0);
#if PRCL_SIDE_Q
    float acol_lanes[PRCL_VEC];
    for (int t = 0; t < PRCL_VEC; ++t)
        acol_lanes[t] = a_vec[min(j0 + t, N - 1)];
    const PRCL_FLOATV acol = PRCL_LOADV(acol_lanes);
#endif
    for (int r = 0; r < PRCL_ROWS; ++r) {
        const int i = i0 + r;
        if (i >= M)
            break;
#if PRCL_MIN
        const PRCL_FLOATV excl = acc_excl[r];
#else
        const PRCL_FLOATV pij = PRCL_LOADV(P + (size_t)i * N + j0);
#if PRCL_SIDE_Q
        const PRCL_FLOATV excl = (PRCL_FLOATV)(acc_sq[r]) - pij * pij - acc_excl[r];
#else
        const PRCL_FLOATV excl = acc_sq - pij * pij - acc_excl[r];
#endif
#endif
#if PRCL_SIDE_Q
        const PRCL_FLOATV abase = acol;
#else
        const PRCL_FLOATV abase = (PRCL_FLOATV)(a_vec[i]);
#endif
        prcl_store_block(num, den, shat, (size_t)i * N + j0, lanes, c_loop * acc_loop[r],
                         abase + c_excl * excl);
    }
}
