/* prcl: per-node loop and exclusion sums of the ICM update (SPEC.md section 2).
 *
 * OpenCL C 1.2, float32 only. Register-blocked for CPU devices (PoCL): each work-item owns
 * PRCL_ROWS rows x PRCL_VEC columns of the output and keeps their sums in private vectors,
 * so every D / Q value is read once per PRCL_VEC outputs and every P vector once per
 * PRCL_ROWS outputs. No __local memory; the tiling is a per-device choice (see prcl/reduce.py).
 *
 * Written so that every PoCL build compiles the k loop to straight vector code:
 *  - the rows are unrolled by the preprocessor (PRCL_FOR_ROWS), so the per-row sums are
 *    registers, not a private array in memory (PoCL 3.1 kept such arrays on the stack);
 *  - the k loop calls no built-in function (no vloadN / select / isless / fma): operators
 *    only (`*` `+` contract to FMA, `<` gives an integer mask, `?:` on vectors is select), and
 *    panels are read by an aligned vector dereference. The PyPI wheel's PoCL 3.0-rc2 (LLVM 14)
 *    does not inline its built-in library on CPUs whose LLVM name differs from the library's
 *    (e.g. "rocketlake" vs "skylake-avx512"): every built-in in the loop was a function call.
 *
 * Compile-time constants (-D):
 *   PRCL_VEC    2, 4, 8 or 16: columns per work-item (vector width)
 *   PRCL_ROWS   1..16: rows per work-item
 *   PRCL_MIN    0: `mul` exclusion, 1: `min` exclusion
 *   PRCL_FIRST  1: this side writes num/den, 0: it adds to what the other side wrote
 *   PRCL_LOOP   1 (default): loop sums into num as well; 0: exclusion sums into den only
 *               (the host BLAS wrote num)
 *   PRCL_SIDE_Q 0: database side, 1: query side (see prcl_reduce below)
 *   PRCL_PANEL  1: the vector operand is read from packed panels (CPUs), 0: row-major (GPUs:
 *               neighbouring work-items read neighbouring memory)
 *   PRCL_ALIGNED 1 (default): panel vectors are read as aligned PRCL_FLOATV (the buffers'
 *               base alignment allows it); 0: vloadN
 *   PRCL_HALF   1: S_db / S_q are stored as IEEE half (storage="half"): the database side's A
 *               (D0 or W) row-major as half bits, the query side's B (QT) as panels of uint
 *               pairs (lane t in the low 16 bits, lane t + VEC/2 in the high ones) or, without
 *               panels, row-major half (vload_halfN). Panels and A are converted by integer
 *               operations (prcl_h2f), not by a built-in.
 *   PRCL_DB_W   1: (database side of `min`) A holds W = 1 - D0 (diagonal 1) instead of D0:
 *               the comparison sum adds W_ik directly and the loop sum is
 *               colsum(P)_j - sum_k W_ik p_kj (three vector operations per k and row, not five)
 *
 * Grid guards: the last column block may load up to PRCL_VEC-1 floats past a row end
 * (every matrix buffer carries that much zeroed slack); those lanes are never stored.
 * Rows past M are clamped for loading and never stored.
 *
 * Outputs, per node (i, j):
 *   num_ij = s_hat_ij + c_loop * loop_ij                 (-b/2 without the seq term,
 *            s_hat_ij = (shat_ij - shat_lo) * shat_scale: see prcl_store_block)
 *   den_ij = 1 + a_loop + c_excl * excl_ij                (a without the seq term)
 * and with PRCL_FIRST == 0 these are added to num/den (without the prior terms).
 */

#ifndef PRCL_LOOP
#define PRCL_LOOP 1
#endif
#ifndef PRCL_SIDE_Q
#define PRCL_SIDE_Q 0
#endif
#ifndef PRCL_PANEL
#define PRCL_PANEL 1
#endif
#ifndef PRCL_ALIGNED
#define PRCL_ALIGNED 1
#endif
#ifndef PRCL_DB_W
#define PRCL_DB_W 0
#endif
#ifndef PRCL_HALF
#define PRCL_HALF 0
#endif
#if PRCL_DB_W && (!PRCL_MIN || PRCL_SIDE_Q)
#error "PRCL_DB_W is for the database side of min"
#endif

#define PRCL_CAT_(a, b) a##b
#define PRCL_CAT(a, b) PRCL_CAT_(a, b)
#define PRCL_FLOATV PRCL_CAT(float, PRCL_VEC)
#define PRCL_LOADV(p) PRCL_CAT(vload, PRCL_VEC)(0, (p))
#define PRCL_STOREV(v, p) PRCL_CAT(vstore, PRCL_VEC)((v), 0, (p))

/* Half storage: element types of A and B, and the conversion. */
#if PRCL_HALF && !PRCL_SIDE_Q
#define PRCL_A_T ushort
#define PRCL_AVAL(r) prcl_h2f(arow##r[k])
#else
#define PRCL_A_T float
#define PRCL_AVAL(r) (arow##r[k])
#endif
#define PRCL_HALF_PANELS (PRCL_HALF && PRCL_SIDE_Q && PRCL_PANEL)
#if PRCL_HALF_PANELS
#define PRCL_B_T uint
#define PRCL_B_PER_K (PRCL_VEC / 2)
#elif PRCL_HALF && PRCL_SIDE_Q
#define PRCL_B_T half
#define PRCL_B_PER_K PRCL_VEC
#else
#define PRCL_B_T float
#define PRCL_B_PER_K PRCL_VEC
#endif
#if PRCL_VEC == 2
#define PRCL_UINTH uint
#define PRCL_FLOATH float
#define PRCL_AS_FLOATH as_float
#define PRCL_AS_UINTH as_uint
#define PRCL_LOADH(p) (*(p))
#elif PRCL_VEC == 4
#define PRCL_UINTH uint2
#define PRCL_FLOATH float2
#define PRCL_AS_FLOATH as_float2
#define PRCL_AS_UINTH as_uint2
#define PRCL_LOADH(p) vload2(0, (p))
#elif PRCL_VEC == 8
#define PRCL_UINTH uint4
#define PRCL_FLOATH float4
#define PRCL_AS_FLOATH as_float4
#define PRCL_AS_UINTH as_uint4
#define PRCL_LOADH(p) vload4(0, (p))
#else
#define PRCL_UINTH uint8
#define PRCL_FLOATH float8
#define PRCL_AS_FLOATH as_float8
#define PRCL_AS_UINTH as_uint8
#define PRCL_LOADH(p) vload8(0, (p))
#endif

/* IEEE half bits (finite: the host checks |x| <= 65504) to float, exactly, subnormals too. */
inline float prcl_h2f(const uint h)
{
    const uint em = h & 0x7fffu;
    const float mag = em >= 0x400u ? as_float((em << 13) + (112u << 23))
                                   : as_float((em << 13) | (113u << 23)) - 0x1p-14f;
    return as_float(as_uint(mag) | ((h & 0x8000u) << 16));
}

#if PRCL_HALF_PANELS
inline PRCL_FLOATH prcl_h2f_v(const PRCL_UINTH h)
{
    const PRCL_UINTH em = h & 0x7fffu;
    const PRCL_FLOATH norm = PRCL_AS_FLOATH((em << 13) + (112u << 23));
    const PRCL_FLOATH sub = PRCL_AS_FLOATH((em << 13) | (113u << 23)) - 0x1p-14f;
    const PRCL_FLOATH mag = (em >= 0x400u) ? norm : sub;
    return PRCL_AS_FLOATH(PRCL_AS_UINTH(mag) | ((h & 0x8000u) << 16));
}

/* One panel row of packed half pairs: lanes 0 .. VEC/2-1 low, VEC/2 .. VEC-1 high. */
inline PRCL_FLOATV prcl_h2f_pairs(const PRCL_UINTH x)
{
    return (PRCL_FLOATV)(prcl_h2f_v(x & 0xffffu), prcl_h2f_v(x >> 16));
}
#endif

/* PRCL_FOR_ROWS(X) expands to X(0) X(1) ... X(PRCL_ROWS - 1) */
#define PRCL_R0(X) X(0)
#if PRCL_ROWS > 1
#define PRCL_R1(X) X(1)
#else
#define PRCL_R1(X)
#endif
#if PRCL_ROWS > 2
#define PRCL_R2(X) X(2)
#else
#define PRCL_R2(X)
#endif
#if PRCL_ROWS > 3
#define PRCL_R3(X) X(3)
#else
#define PRCL_R3(X)
#endif
#if PRCL_ROWS > 4
#define PRCL_R4(X) X(4)
#else
#define PRCL_R4(X)
#endif
#if PRCL_ROWS > 5
#define PRCL_R5(X) X(5)
#else
#define PRCL_R5(X)
#endif
#if PRCL_ROWS > 6
#define PRCL_R6(X) X(6)
#else
#define PRCL_R6(X)
#endif
#if PRCL_ROWS > 7
#define PRCL_R7(X) X(7)
#else
#define PRCL_R7(X)
#endif
#if PRCL_ROWS > 8
#define PRCL_R8(X) X(8)
#else
#define PRCL_R8(X)
#endif
#if PRCL_ROWS > 9
#define PRCL_R9(X) X(9)
#else
#define PRCL_R9(X)
#endif
#if PRCL_ROWS > 10
#define PRCL_R10(X) X(10)
#else
#define PRCL_R10(X)
#endif
#if PRCL_ROWS > 11
#define PRCL_R11(X) X(11)
#else
#define PRCL_R11(X)
#endif
#if PRCL_ROWS > 12
#define PRCL_R12(X) X(12)
#else
#define PRCL_R12(X)
#endif
#if PRCL_ROWS > 13
#define PRCL_R13(X) X(13)
#else
#define PRCL_R13(X)
#endif
#if PRCL_ROWS > 14
#define PRCL_R14(X) X(14)
#else
#define PRCL_R14(X)
#endif
#if PRCL_ROWS > 15
#define PRCL_R15(X) X(15)
#else
#define PRCL_R15(X)
#endif
#define PRCL_FOR_ROWS(X) PRCL_R0(X) PRCL_R1(X) PRCL_R2(X) PRCL_R3(X) PRCL_R4(X) PRCL_R5(X) PRCL_R6(X) PRCL_R7(X) PRCL_R8(X) PRCL_R9(X) PRCL_R10(X) PRCL_R11(X) PRCL_R12(X) PRCL_R13(X) PRCL_R14(X) PRCL_R15(X)

/* Write one PRCL_VEC-wide block of num/den, guarded against the right border. s_hat is
 * (shat - shat_lo) * shat_scale: shat holds the caller's S on CPU devices (no normalised copy),
 * else the normalised S_hat with shat_lo = 0, shat_scale = 1 (exact). */
inline void prcl_store_block(__global float *num, __global float *den,
                             __global const float *shat, const float shat_lo,
                             const float shat_scale, const size_t off, const int lanes,
                             const PRCL_FLOATV n, const PRCL_FLOATV d)
{
    float nv[PRCL_VEC], dv[PRCL_VEC];
    PRCL_STOREV(n, nv);
    PRCL_STOREV(d, dv);
    for (int t = 0; t < lanes; ++t) {
#if PRCL_FIRST
#if PRCL_LOOP
        const float prior = (shat[off + t] - shat_lo) * shat_scale;   /* own statement: no FMA */
        num[off + t] = prior + nv[t];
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
 * The reduction kernel, both sides, both layouts. With PRCL_PANEL (the CPU plan) the vector
 * operand is read from a packed panel layout, so every work-item streams contiguous memory
 * instead of one cache line (and one page) per k of a row-major matrix.
 *
 * Panel layout of a K x C row-major matrix X: panel jb holds columns jb*VEC .. jb*VEC+VEC-1
 * for every k, contiguously:  Xp[(jb * K + k) * VEC + t] = X[k, jb*VEC + t]  (0 past C).
 *
 * prcl_reduce computes, for output rows i (M of them) and column block jb,
 *   loop_ij = sum_k A[i, k] B[k, j]        (A: M x K row-major, B: K x N as panels or row-major)
 *   DB side (PRCL_SIDE_Q 0): A = D0, B = P,   K = M
 *     mul: excl = colsum(P^2)_j - p_ij^2 - sum_k A_ik B_kj^2
 *     min: excl = sum_k [p_ij < B_kj] (1 - A_ik)
 *     min with PRCL_DB_W (A = W = 1 - D0): excl = sum_k [p_ij < B_kj] W_ik,
 *                                          loop = colsum(P)_j - sum_k W_ik B_kj
 *   Q side (PRCL_SIDE_Q 1):  A = P,  B = QT,  K = N
 *     mul: excl = rowsum(P^2)_i - p_ij^2 - sum_l A_il^2 B_lj
 *     min: excl = sum_l [p_ij < A_il] (1 - B_lj)
 * D0 is the normalised S_db with zero diagonal, QT the transpose of the normalised S_q with
 * zero diagonal (QT[l, j] = Q0[j, l]); a_vec = c_loop * rowsum(D0) (DB) or c_loop * rowsum(Q0) (Q).
 * The diagonal needs no test: its D0 / QT entry is 0, and for `min` p_ij < p_ij is false.
 * Global size with PRCL_PANEL (ceil(M / PRCL_ROWS), ceil(N / PRCL_VEC)): dimension 0 runs over
 * row blocks so that consecutive work-groups reuse the same panels from cache; row-major
 * (ceil(N / PRCL_VEC), ceil(M / PRCL_ROWS)): neighbouring work-items, neighbouring columns.
 * --------------------------------------------------------------------------------------- */

/* Xp = panels of the R x C row-major X. Global size (ceil(C / PRCL_VEC), R). */
__kernel void prcl_pack_panels(const int R, const int C, __global const float *restrict X,
                               __global float *restrict Xp)
{
    const int jb = (int)get_global_id(0);
    const int k = (int)get_global_id(1);
    if (k >= R || jb * PRCL_VEC >= C)
        return;
    const int j0 = jb * PRCL_VEC;
    __global const float *src = X + (size_t)k * C + j0;
    __global float *dst = Xp + ((size_t)jb * R + k) * PRCL_VEC;
    const int lanes = min(PRCL_VEC, C - j0);
    for (int t = 0; t < PRCL_VEC; ++t)
        dst[t] = t < lanes ? src[t] : 0.0f;
}

#if PRCL_HALF_PANELS && PRCL_ALIGNED
#define PRCL_LOAD_B(k) prcl_h2f_pairs(bv[(k)])
#elif PRCL_HALF_PANELS
#define PRCL_LOAD_B(k) prcl_h2f_pairs(PRCL_LOADH(bp + (size_t)(k) * PRCL_B_PER_K))
#elif PRCL_HALF && PRCL_SIDE_Q
#define PRCL_LOAD_B(k) PRCL_CAT(vload_half, PRCL_VEC)(0, bp + (size_t)(k) * PRCL_B_STRIDE)
#elif PRCL_PANEL && PRCL_ALIGNED
#define PRCL_LOAD_B(k) (bv[(k)])
#else
#define PRCL_LOAD_B(k) PRCL_LOADV(bp + (size_t)(k) * PRCL_B_STRIDE)
#endif

/* Per-row state: the row of A, the sums, and what the method needs. */
#if PRCL_MIN
#define PRCL_ROW_EXTRA(r) const PRCL_FLOATV self##r = PRCL_LOADV(P + (size_t)min(i0 + (r), M - 1) * N + j0);
#elif PRCL_SIDE_Q
#define PRCL_ROW_EXTRA(r) float sq##r = 0.0f;
#else
#define PRCL_ROW_EXTRA(r)
#endif
#define PRCL_DECL(r) \
    __global const PRCL_A_T *arow##r = A + (size_t)min(i0 + (r), M - 1) * K; \
    PRCL_FLOATV loop##r = (PRCL_FLOATV)(0.0f), excl##r = (PRCL_FLOATV)(0.0f); \
    PRCL_ROW_EXTRA(r)

#if PRCL_LOOP
#define PRCL_LOOP_ACC(r, a) loop##r = (a) * b + loop##r;
#else
#define PRCL_LOOP_ACC(r, a)
#endif

/* One k for row r (b: the vector operand at k). */
#if PRCL_MIN && PRCL_SIDE_Q
#define PRCL_STEP(r) { const PRCL_FLOATV a = (PRCL_FLOATV)(PRCL_AVAL(r)); PRCL_LOOP_ACC(r, a) \
    excl##r = (self##r < a) ? excl##r + omb : excl##r; }
#elif PRCL_MIN && PRCL_DB_W
#define PRCL_STEP(r) { const PRCL_FLOATV w = (PRCL_FLOATV)(PRCL_AVAL(r)); PRCL_LOOP_ACC(r, w) \
    excl##r = (self##r < b) ? excl##r + w : excl##r; }
#elif PRCL_MIN
#define PRCL_STEP(r) { const float a = PRCL_AVAL(r); PRCL_LOOP_ACC(r, (PRCL_FLOATV)(a)) \
    excl##r = (self##r < b) ? excl##r + (PRCL_FLOATV)(1.0f - a) : excl##r; }
#elif PRCL_SIDE_Q
#define PRCL_STEP(r) { const float a = PRCL_AVAL(r); const float a2 = a * a; sq##r += a2; \
    PRCL_LOOP_ACC(r, (PRCL_FLOATV)(a)) excl##r = (PRCL_FLOATV)(a2) * b + excl##r; }
#else
#define PRCL_STEP(r) { const PRCL_FLOATV a = (PRCL_FLOATV)(PRCL_AVAL(r)); PRCL_LOOP_ACC(r, a) \
    excl##r = a * b2 + excl##r; }
#endif

/* The exclusion sum of row r as the formula above wants it. */
#if PRCL_MIN
#define PRCL_EXCL(r) excl##r
#elif PRCL_SIDE_Q
#define PRCL_EXCL(r) ((PRCL_FLOATV)(sq##r) - pij * pij - excl##r)
#else
#define PRCL_EXCL(r) (acc_sq - pij * pij - excl##r)
#endif
#if PRCL_DB_W && PRCL_LOOP
#define PRCL_LOOPSUM(r) (csum - loop##r)
#else
#define PRCL_LOOPSUM(r) loop##r
#endif
#if PRCL_SIDE_Q
#define PRCL_ABASE(r) acol
#else
#define PRCL_ABASE(r) ((PRCL_FLOATV)(a_vec[i0 + (r)]))
#endif
#if PRCL_MIN
#define PRCL_PIJ(r)
#else
#define PRCL_PIJ(r) const PRCL_FLOATV pij = PRCL_LOADV(P + (size_t)(i0 + (r)) * N + j0);
#endif
#define PRCL_OUT(r) if (i0 + (r) < M) { PRCL_PIJ(r) \
    prcl_store_block(num, den, shat, shat_lo, shat_scale, (size_t)(i0 + (r)) * N + j0, lanes, \
                     c_loop * PRCL_LOOPSUM(r), PRCL_ABASE(r) + c_excl * PRCL_EXCL(r)); }

__kernel void prcl_reduce(const int M, const int N, const int K,
                          __global const PRCL_A_T *restrict A,
                          __global const PRCL_B_T *restrict B,
                          __global const float *restrict P,
                          __global const float *restrict shat,
                          __global const float *restrict a_vec,
                          const float c_loop, const float c_excl,
                          __global float *restrict num, __global float *restrict den,
                          const float shat_lo, const float shat_scale)
{
#if PRCL_PANEL
    const int i0 = (int)get_global_id(0) * PRCL_ROWS;
    const int jb = (int)get_global_id(1);
    /* panel jb: element (k, t) at bp[k * PRCL_VEC + t] (half pairs: PRCL_VEC / 2 uints per k) */
    __global const PRCL_B_T *bp = B + (size_t)jb * K * PRCL_B_PER_K;
#define PRCL_B_STRIDE PRCL_B_PER_K
#else
    const int jb = (int)get_global_id(0);
    const int i0 = (int)get_global_id(1) * PRCL_ROWS;
    /* row-major K x N: element (k, t) at bp[k * N + t] */
    __global const PRCL_B_T *bp = B + (size_t)jb * PRCL_VEC;
#define PRCL_B_STRIDE N
#endif
#if PRCL_HALF_PANELS && PRCL_ALIGNED
    __global const PRCL_UINTH *bv = (__global const PRCL_UINTH *)bp;
#elif PRCL_PANEL && PRCL_ALIGNED
    __global const PRCL_FLOATV *bv = (__global const PRCL_FLOATV *)bp;
#endif
    const int j0 = jb * PRCL_VEC;
    if (j0 >= N || i0 >= M)
        return;
    PRCL_FOR_ROWS(PRCL_DECL)
#if !PRCL_MIN && !PRCL_SIDE_Q
    PRCL_FLOATV acc_sq = (PRCL_FLOATV)(0.0f);
#endif
#if PRCL_DB_W && PRCL_LOOP
    PRCL_FLOATV csum = (PRCL_FLOATV)(0.0f);
#endif
    for (int k = 0; k < K; ++k) {
        const PRCL_FLOATV b = PRCL_LOAD_B(k);
#if !PRCL_MIN && !PRCL_SIDE_Q
        const PRCL_FLOATV b2 = b * b;
        acc_sq += b2;
#endif
#if PRCL_MIN && PRCL_SIDE_Q
        const PRCL_FLOATV omb = 1.0f - b;
#endif
#if PRCL_DB_W && PRCL_LOOP
        csum += b;
#endif
        PRCL_FOR_ROWS(PRCL_STEP)
    }
    const int lanes = min(PRCL_VEC, N - j0);
#if PRCL_SIDE_Q
    float acol_lanes[PRCL_VEC];
    for (int t = 0; t < PRCL_VEC; ++t)
        acol_lanes[t] = a_vec[min(j0 + t, N - 1)];
    const PRCL_FLOATV acol = PRCL_LOADV(acol_lanes);
#endif
    PRCL_FOR_ROWS(PRCL_OUT)
}
