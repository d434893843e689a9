/* prcl: shared device code of the online kernels (#include "window.h"): the query-major row
 * layout of prcl/online's buffers and the float vectors of the row-parallel kernels.
 *
 * Every buffer is stored query-major: one row of ms floats per query column (ms, a multiple
 * of 32, is a kernel argument of every kernel that uses PRCL_ROW), the database image i at
 * offset PRCL_PADL + i. The PRCL_PADL floats before and the floats after the M values are
 * zero in every iterate row (never written), so a SeqConv sample whose database row leaves
 * 0..M-1 reads a 0 and the vector loads need no border checks.
 *
 * Compile-time constants (-D):
 *   PRCL_V        float vector width of the row-parallel kernels (16 on CPUs, 4 on GPUs;
 *                 prcl.Online(vector_width=) overrides it)
 *   PRCL_PADL     the leading zeros of a row
 */

#define PRCL_CAT_(a, b) a##b
#define PRCL_CAT(a, b) PRCL_CAT_(a, b)
#if PRCL_V == 1
#define PRCL_FV float
#define PRCL_IV int
#else
#define PRCL_FV PRCL_CAT(float, PRCL_V)
#define PRCL_IV PRCL_CAT(int, PRCL_V)
#endif
#if PRCL_V == 1
#define PRCL_LOAD(p) (*(p))
#define PRCL_STORE(v, p) (*(p) = (v))
#else
#define PRCL_LOAD(p) PRCL_CAT(vload, PRCL_V)(0, (p))
#define PRCL_STORE(v, p) PRCL_CAT(vstore, PRCL_V)((v), 0, (p))
#endif

/* row r of a buffer, at its first database image (every kernel has the row stride ms) */
#define PRCL_ROW(buf, r) ((buf) + (size_t)(r) * ms + PRCL_PADL)

/* Horizontal max / sum of a vector. */
inline float prcl_hmax(const PRCL_FV v)
{
#if PRCL_V == 1
    return v;
#else
    float t[PRCL_V];
    PRCL_STORE(v, t);
    float m = t[0];
    for (int k = 1; k < PRCL_V; ++k)
        m = fmax(m, t[k]);
    return m;
#endif
}

/* Horizontal sum of a vector, by halves (a few vector adds, no trip through memory). */
inline float prcl_hsum(const PRCL_FV v)
{
#if PRCL_V == 1
    return v;
#elif PRCL_V == 2
    return v.x + v.y;
#elif PRCL_V == 4
    const float2 b = v.lo + v.hi;
    return b.x + b.y;
#elif PRCL_V == 8
    const float4 a = v.lo + v.hi;
    const float2 b = a.lo + a.hi;
    return b.x + b.y;
#else
    const float8 h = v.lo + v.hi;
    const float4 a = h.lo + h.hi;
    const float2 b = a.lo + a.hi;
    return b.x + b.y;
#endif
}
