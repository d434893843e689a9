/* prcl: online ICM's database side from descriptors X_db (launched by
 * prcl/online/descriptor_side.py): the low-rank sums, the new query's dot products and the
 * sort keys of `min`'s scan (kernels/lowrank.cl prcl_min_scan). OpenCL C 1.2, float32; the
 * row layout is window.h's.
 *
 * Compile-time constants (-D), besides window.h's:
 *   PRCL_LR_ROWS  rows of one group of the low-rank passes (<= 12)
 */

#include "window.h"

/* float -> uint with the same order (as kernels/lowrank.cl's prcl_order_bits). */
inline uint prcl_on_order_bits(float p)
{
    const uint u = as_uint(p + 0.0f);
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

/* `min` with descriptors: keys[a M + i] = order(P[a][i]) << 32 | i for the sort of each active
 * column (then kernels/lowrank.cl prcl_min_scan). Global size (>= M, na). */
__kernel void prcl_online_pack(const int M, const int ms, const int na,
                               __global const float *restrict pa, __global ulong *restrict keys)
{
    const int i = (int)get_global_id(0);
    const int a = (int)get_global_id(1);
    if (i >= M || a >= na)
        return;
    keys[(size_t)a * M + i] = ((ulong)prcl_on_order_bits(PRCL_ROW(pa, a)[i]) << 32) | (ulong)(uint)i;
}

/* ---------------------------------------------------------------------------------------
 * Descriptor mode (X_db): the database sums through the low-rank form of prcl/icm/descriptors.py,
 * D~ Y = Lb (Xa^T Y) for the R rows Y of pa ([P; P^2], or P for `min`), in three passes:
 *   compress  part[c][r][k] = sum over the images i of chunk c of Y_r[i] Xa[i][k]
 *   reduce    Z[r][k] = sum_c part[c][r][k] (stored transposed)
 *   expand    dbv_r[i] = sum_k Z[r][k] LbT[k][i]
 * Xa in panels of PRCL_V columns, Lb in panels of PRCL_V images (see the kernels); part and
 * Z rows are kp = K rounded up to PRCL_V long. Rows are processed in groups of PRCL_LR_ROWS
 * (<= 12, unrolled: the partial sums stay in registers; one group reads Xa / LbT once, so
 * the whole [P; P^2] of `mul`, 12 rows at lag 5, is one group); the last grid dimension runs
 * over groups.
 * --------------------------------------------------------------------------------------- */
#ifdef PRCL_LR_ROWS
#define PRCL_LR0(X) X(0)
#if PRCL_LR_ROWS > 1
#define PRCL_LR1(X) X(1)
#else
#define PRCL_LR1(X)
#endif
#if PRCL_LR_ROWS > 2
#define PRCL_LR2(X) X(2)
#else
#define PRCL_LR2(X)
#endif
#if PRCL_LR_ROWS > 3
#define PRCL_LR3(X) X(3)
#else
#define PRCL_LR3(X)
#endif
#if PRCL_LR_ROWS > 4
#define PRCL_LR4(X) X(4)
#else
#define PRCL_LR4(X)
#endif
#if PRCL_LR_ROWS > 5
#define PRCL_LR5(X) X(5)
#else
#define PRCL_LR5(X)
#endif
#if PRCL_LR_ROWS > 6
#define PRCL_LR6(X) X(6)
#else
#define PRCL_LR6(X)
#endif
#if PRCL_LR_ROWS > 7
#define PRCL_LR7(X) X(7)
#else
#define PRCL_LR7(X)
#endif
#if PRCL_LR_ROWS > 8
#define PRCL_LR8(X) X(8)
#else
#define PRCL_LR8(X)
#endif
#if PRCL_LR_ROWS > 9
#define PRCL_LR9(X) X(9)
#else
#define PRCL_LR9(X)
#endif
#if PRCL_LR_ROWS > 10
#define PRCL_LR10(X) X(10)
#else
#define PRCL_LR10(X)
#endif
#if PRCL_LR_ROWS > 11
#define PRCL_LR11(X) X(11)
#else
#define PRCL_LR11(X)
#endif
#define PRCL_FOR_LR(X) PRCL_LR0(X) PRCL_LR1(X) PRCL_LR2(X) PRCL_LR3(X) PRCL_LR4(X) PRCL_LR5(X) PRCL_LR6(X) PRCL_LR7(X) PRCL_LR8(X) PRCL_LR9(X) PRCL_LR10(X) PRCL_LR11(X)

/* part[c][r][kb V + t] = sum over the images i of chunk c of Y_r[i] Xa[i][kb V + t]. Xa is
 * stored in panels of PRCL_V columns, XaP[(kb mp + i) PRCL_V + t] = Xa[i][kb PRCL_V + t]
 * (mp = M rounded up to the chunk, zero past M): each work-item streams a contiguous panel
 * slice, the Y values are broadcast from cache, the partial sums stay vectors. Global size
 * (kp / PRCL_V, chunks, ceil(R / PRCL_LR_ROWS)). */
__kernel void prcl_online_lr_compress(const int M, const int ms, const int R, const int mp,
                                      const int kp, const int chunk,
                                      __global const float *restrict Y,
                                      __global const float *restrict XaP,
                                      __global float *restrict part)
{
    const int kb = (int)get_global_id(0);
    const int c = (int)get_global_id(1);
    const int r0 = (int)get_global_id(2) * PRCL_LR_ROWS;
    if (kb * PRCL_V >= kp || r0 >= R)
        return;
    const int i0 = c * chunk, i1 = min(M, i0 + chunk);
    __global const float *x = XaP + ((size_t)kb * mp) * PRCL_V;
#define PRCL_LR_DECL(r) PRCL_FV acc##r = (PRCL_FV)(0.0f); \
    __global const float *y##r = PRCL_ROW(Y, min(r0 + r, R - 1));
    PRCL_FOR_LR(PRCL_LR_DECL)
    for (int i = i0; i < i1; ++i) {
        const PRCL_FV xv = PRCL_LOAD(x + (size_t)i * PRCL_V);
#define PRCL_LR_ACC(r) acc##r += y##r[i] * xv;
        PRCL_FOR_LR(PRCL_LR_ACC)
    }
#define PRCL_LR_OUT(r) if (r0 + r < R) PRCL_STORE(acc##r, part + ((size_t)c * R + r0 + r) * kp + kb * PRCL_V);
    PRCL_FOR_LR(PRCL_LR_OUT)
}

/* ZT[k][r] = sum_c part[c][r][k] (transposed: the R values of one k are contiguous for the
 * expand pass), global size (R * kp). */
__kernel void prcl_online_lr_reduce(const int R, const int kp, const int chunks,
                                    __global const float *restrict part,
                                    __global float *restrict ZT)
{
    const int e = (int)get_global_id(0);
    const int n = R * kp;
    if (e >= n)
        return;
    float s = 0.0f;
    for (int c = 0; c < chunks; ++c)
        s += part[(size_t)c * n + e];
    ZT[(e % kp) * R + e / kp] = s;
}

/* dbv_r[i] = sum_k Z[r][k] Lb[i][k] for the PRCL_V images of block ib per work-item. Lb is
 * stored in panels, LbP[(ib K + k) PRCL_V + t] = Lb[ib PRCL_V + t][k] (zero past M): each
 * work-item streams its contiguous panel once, ZT (kp x R) comes from cache, no horizontal
 * sums. Global size (ceil(M / PRCL_V) rounded to the group, ceil(R / PRCL_LR_ROWS)). */
__kernel void prcl_online_lr_expand(const int M, const int ms, const int R, const int K,
                                    __global const float *restrict ZT,
                                    __global const float *restrict LbP,
                                    __global float *restrict dbv)
{
    const int ib = (int)get_global_id(0);
    const int r0 = (int)get_global_id(1) * PRCL_LR_ROWS;
    if (ib * PRCL_V >= M || r0 >= R)
        return;
    __global const float *panel = LbP + (size_t)ib * K * PRCL_V;
#define PRCL_LE_DECL(r) PRCL_FV a##r = (PRCL_FV)(0.0f);
    PRCL_FOR_LR(PRCL_LE_DECL)
    const int last = R - 1 - r0;                       /* rows past R repeat the last one */
    for (int k = 0; k < K; ++k) {
        const PRCL_FV u = PRCL_LOAD(panel + (size_t)k * PRCL_V);
        __global const float *zk = ZT + (size_t)k * R + r0;
#define PRCL_LE_ACC(r) a##r += zk[min(r, last)] * u;
        PRCL_FOR_LR(PRCL_LE_ACC)
    }
    /* past M the panel is zero: the padding of dbv gets zeros */
#define PRCL_LE_OUT(r) if (r0 + r < R) PRCL_STORE(a##r, PRCL_ROW(dbv, r0 + r) + ib * PRCL_V);
    PRCL_FOR_LR(PRCL_LE_OUT)
}
#endif

/* out[off + i] = X[i] . x for the n rows of X (row stride dp, zero-padded to PRCL_V): the
 * new query's similarities to the database (and to the window's query descriptors). */
__kernel void prcl_online_dots(const int n, const int dp, __global const float *restrict X,
                               __global const float *restrict x, __global float *restrict out,
                               const int off)
{
    const int i = (int)get_global_id(0);
    if (i >= n)
        return;
    out += off;
    __global const float *row = X + (size_t)i * dp;
    PRCL_FV acc = (PRCL_FV)(0.0f);
    for (int k = 0; k < dp; k += PRCL_V)
        acc += PRCL_LOAD(row + k) * PRCL_LOAD(x + k);
    out[i] = prcl_hsum(acc);
}
