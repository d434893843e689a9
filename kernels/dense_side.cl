/* prcl: online ICM's database side from a dense S_db (launched by prcl/online/dense_side.py).
 * OpenCL C 1.2, float32; the row layout is window.h's. Rows of D (the normalised S_db with
 * zero diagonal) have 1.0 in their padding: every database-side term of a padded k is 0.
 *
 * Compile-time constants (-D), besides window.h's:
 *   PRCL_MIN      0: `mul` exclusion, 1: `min`
 *   PRCL_DB_ROWS, PRCL_DB_COLS  register blocking of prcl_online_db (rows x active columns)
 */

#include "window.h"

/* ---------------------------------------------------------------------------------------
 * Database-side sums of the active columns from the dense D (kernel path; the `min`
 * comparison sums always come from here with a dense S_db):
 *   dbv[a][i]      = sum_k D_ik p_ak                                   (loop)
 *   dbv[A + a][i]  = sum_{k != i} (1 - D_ik) p_ak^2                   (`mul` exclusion)
 *                  = sum_{k: p_ai < p_ak} (1 - D_ik)                  (`min`, strict: ties add nothing)
 * Each work-item owns PRCL_DB_ROWS rows i and PRCL_DB_COLS active columns and streams its D
 * rows once (aligned PRCL_V vectors over the whole padded row: the padding adds 0). Global
 * size (ceil(M / PRCL_DB_ROWS), ceil(na / PRCL_DB_COLS)).
 * --------------------------------------------------------------------------------------- */
#ifdef PRCL_DB_ROWS
#define PRCL_DBR0(X) X(0)
#if PRCL_DB_ROWS > 1
#define PRCL_DBR1(X) X(1)
#else
#define PRCL_DBR1(X)
#endif
#if PRCL_DB_ROWS > 2
#define PRCL_DBR2(X) X(2)
#else
#define PRCL_DBR2(X)
#endif
#if PRCL_DB_ROWS > 3
#define PRCL_DBR3(X) X(3)
#else
#define PRCL_DBR3(X)
#endif
#define PRCL_FOR_DBR(X) PRCL_DBR0(X) PRCL_DBR1(X) PRCL_DBR2(X) PRCL_DBR3(X)

#define PRCL_DBC0(X, r) X(r, 0)
#if PRCL_DB_COLS > 1
#define PRCL_DBC1(X, r) X(r, 1)
#else
#define PRCL_DBC1(X, r)
#endif
#if PRCL_DB_COLS > 2
#define PRCL_DBC2(X, r) X(r, 2)
#else
#define PRCL_DBC2(X, r)
#endif
#if PRCL_DB_COLS > 3
#define PRCL_DBC3(X, r) X(r, 3)
#else
#define PRCL_DBC3(X, r)
#endif
#if PRCL_DB_COLS > 4
#define PRCL_DBC4(X, r) X(r, 4)
#else
#define PRCL_DBC4(X, r)
#endif
#if PRCL_DB_COLS > 5
#define PRCL_DBC5(X, r) X(r, 5)
#else
#define PRCL_DBC5(X, r)
#endif
#if PRCL_DB_COLS > 6
#define PRCL_DBC6(X, r) X(r, 6)
#else
#define PRCL_DBC6(X, r)
#endif
#if PRCL_DB_COLS > 7
#define PRCL_DBC7(X, r) X(r, 7)
#else
#define PRCL_DBC7(X, r)
#endif
#define PRCL_FOR_DBC(X, r) PRCL_DBC0(X, r) PRCL_DBC1(X, r) PRCL_DBC2(X, r) PRCL_DBC3(X, r) \
    PRCL_DBC4(X, r) PRCL_DBC5(X, r) PRCL_DBC6(X, r) PRCL_DBC7(X, r)
#define PRCL_DBC_ONLY(X) PRCL_FOR_DBC(X, 0)

/* the vector operands are read with aligned dereferences (rows are ms floats, a multiple of 32) */
#define PRCL_VLD(p) (*(__global const PRCL_FV *)(p))

__kernel void prcl_online_db(const int M, const int ms, const int na, __global const float *restrict D,
                             __global const float *restrict pa, __global float *restrict dbv)
{
    const int ib = (int)get_global_id(0) * PRCL_DB_ROWS;
    const int cb = (int)get_global_id(1) * PRCL_DB_COLS;
    if (ib >= M || cb >= na)
        return;
    /* rows past M and columns past na are clamped for loading and never stored */
#define PRCL_DB_IDX(r) const int i##r = min(ib + r, M - 1); \
    __global const float *d##r = D + (size_t)i##r * ms;
    PRCL_FOR_DBR(PRCL_DB_IDX)
#define PRCL_DB_CIDX(r, c) const int a##c = min(cb + c, na - 1); \
    __global const float *p##c = pa + (size_t)a##c * ms; \
    __global const float *q##c = pa + (size_t)(na + a##c) * ms;
    PRCL_DBC_ONLY(PRCL_DB_CIDX)
#define PRCL_DB_ACC(r, c) PRCL_FV L##r##_##c = (PRCL_FV)(0.0f), E##r##_##c = (PRCL_FV)(0.0f);
#define PRCL_DB_ACC_R(r) PRCL_FOR_DBC(PRCL_DB_ACC, r)
    PRCL_FOR_DBR(PRCL_DB_ACC_R)
#if PRCL_MIN
#define PRCL_DB_PI(r, c) const PRCL_FV pi##r##_##c = (PRCL_FV)(p##c[PRCL_PADL + i##r]);
#define PRCL_DB_PI_R(r) PRCL_FOR_DBC(PRCL_DB_PI, r)
    PRCL_FOR_DBR(PRCL_DB_PI_R)
#endif
    for (int k = 0; k < ms; k += PRCL_V) {
#define PRCL_DB_LD(r) const PRCL_FV dv##r = PRCL_VLD(d##r + k), wv##r = 1.0f - dv##r;
        PRCL_FOR_DBR(PRCL_DB_LD)
#define PRCL_DB_PLD(r, c) const PRCL_FV pv##c = PRCL_VLD(p##c + k);
        PRCL_DBC_ONLY(PRCL_DB_PLD)
#if PRCL_MIN
#define PRCL_DB_STEP(r, c) L##r##_##c += dv##r * pv##c; \
        E##r##_##c += (pi##r##_##c < pv##c) ? wv##r : (PRCL_FV)(0.0f);
#else
#define PRCL_DB_QLD(r, c) const PRCL_FV qv##c = PRCL_VLD(q##c + k);
        PRCL_DBC_ONLY(PRCL_DB_QLD)
#define PRCL_DB_STEP(r, c) L##r##_##c += dv##r * pv##c; E##r##_##c += wv##r * qv##c;
#endif
#define PRCL_DB_STEP_R(r) PRCL_FOR_DBC(PRCL_DB_STEP, r)
        PRCL_FOR_DBR(PRCL_DB_STEP_R)
    }
#if PRCL_MIN
#define PRCL_DB_EX(r, c) hsumE = prcl_hsum(E##r##_##c);
#else
    /* the k = i term of sum_k (1 - D_ik) p_k^2 is (1 - 0) p_i^2: take it out */
#define PRCL_DB_EX(r, c) hsumE = prcl_hsum(E##r##_##c) - q##c[PRCL_PADL + i##r];
#endif
#define PRCL_DB_OUT(r, c) if (ib + r < M && cb + c < na) { float hsumE; PRCL_DB_EX(r, c) \
        dbv[(size_t)a##c * ms + PRCL_PADL + i##r] = prcl_hsum(L##r##_##c); \
        dbv[(size_t)(na + a##c) * ms + PRCL_PADL + i##r] = hsumE; }
#define PRCL_DB_OUT_R(r) PRCL_FOR_DBC(PRCL_DB_OUT, r)
    PRCL_FOR_DBR(PRCL_DB_OUT_R)
}
#endif
