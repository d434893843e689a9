/* prcl: x . y of two rows of 8 dv floats (dv float8 vectors; rows zero-padded to whole
 * vectors), two accumulators. Shared by kernels/candidates.cl (the streaming pass's one-time
 * dots) and kernels/indexed.cl (the pass-free path's per-node dots); dv is a compile-time
 * constant at every call, so the loop is specialised after inlining. OpenCL C 1.2. */
#ifndef PRCL_DOT8_H
#define PRCL_DOT8_H

inline float prcl_dot8(__global const float *restrict x, __global const float *restrict y,
                       const int dv)
{
    float8 a0 = (float8)(0.0f), a1 = (float8)(0.0f);
    int t = 0;
    for (; t + 1 < dv; t += 2) {
        a0 = fma(vload8(t, x), vload8(t, y), a0);
        a1 = fma(vload8(t + 1, x), vload8(t + 1, y), a1);
    }
    for (; t < dv; ++t)
        a0 = fma(vload8(t, x), vload8(t, y), a0);
    const float8 acc = a0 + a1;
    const float4 h = acc.lo + acc.hi;
    return (h.x + h.y) + (h.z + h.w);
}

#endif
