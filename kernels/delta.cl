/* prcl: the column pass of Delta descriptors (SPEC 7), launched by prcl/baselines/delta.py.
 * OpenCL C 1.2, float32. */
#include "vector.h"

/* Delta descriptors (SPEC 7): v_k = +w for k < L/2, -w for k >= L/2 (w = 2/L), c = (L-1)/2,
 * (K x)_t = sum_k v_k x_{t + c - k} over the in-range indices (np.convolve(x, v, "same")).
 * The + taps are the samples t + c - L/2 + 1 .. t + c, the - taps t + c - L + 1 .. t + c - L/2.
 *
 * The host does the row pass in float64 (prcl.baselines.delta.delta_rows) and the norms
 * (prcl.baselines.delta.delta_sq_norms): dot products of descriptors far from 0 are large, nearly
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
