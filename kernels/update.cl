/* prcl: the synchronous ICM update s_ij = -b / (2a) (SPEC.md section 2), fused with the
 * reduction of delta = max |S - P| to one scalar. OpenCL C 1.2, float32.
 * Launched by prcl/icm/update.py; SeqConv's lines from seqlines.h, the delta reduction from
 * groupmax.h.
 *
 * Compile-time constants (-D):
 *   PRCL_HAS_SUMS    1: num/den were written by the reducer; the result overwrites num in place
 *                    (num_ij is read and s_ij written by the same work-item only)
 *                    0: no intra-set factor; num = s_hat, den = 1, the result goes to out
 *   PRCL_UPDATE_VEC  1: one node per work-item (GPUs: neighbouring work-items, neighbouring
 *                    memory); 8 or 16: a work-item updates that many consecutive nodes of a row
 *                    with vector loads where the whole SeqConv window is inside (CPUs)
 *   PRCL_SEQ_*       see seqlines.h
 *
 * num = -b/2 and den = a of the prior and intra-set factors; the seq factor adds
 * w_seq * seq_value to num and w_seq to den. A non-finite result makes delta +inf, so the
 * host sees divergence. delta is returned as the bits of a non-negative float in *delta_bits,
 * combined with atomic_max: the maximum does not depend on the order, so runs are bit-identical.
 */

#include "seqlines.h"
#include "groupmax.h"

/* One node, with border checks; returns its |s - p| (inf for a non-finite s). */
inline float prcl_update_node(const int M, const int N, const int i, const int j,
                              __global const float *restrict P, __global const float *restrict shat,
                              __global float *num, __global const float *den, const float w_seq,
                              __global float *out)
{
    const size_t o = (size_t)i * N + j;
#if PRCL_HAS_SUMS
    float n = num[o], d = den[o];
#else
    float n = shat[o], d = 1.0f;
#endif
    if (w_seq > 0.0f) {
        n += w_seq * prcl_seq_value(P, M, N, i, j);
        d += w_seq;
    }
    const float s = n / d;
    out[o] = s;
    return isfinite(s) ? fabs(s - P[o]) : INFINITY;
}

__kernel void prcl_update(const int M, const int N,
                          __global const float *restrict P,
                          __global const float *restrict shat,
                          __global float *num,                 /* read, then overwritten with s */
                          __global const float *den,
                          const float w_seq,
                          __global float *out,                 /* == num when PRCL_HAS_SUMS */
                          __global int *restrict delta_bits,
                          __local float *scratch)
{
    const int i = (int)get_global_id(1);
    const int j0 = (int)get_global_id(0) * PRCL_UPDATE_VEC;

    float diff = 0.0f;
    if (i < M && j0 < N) {
#if PRCL_UPDATE_VEC > 1
        if (prcl_seq_block_inside(M, N, i, j0, PRCL_UPDATE_VEC)) {
            /* the whole block and its windows are inside: vector loads, no checks */
            const size_t o = (size_t)i * N + j0;
#if PRCL_HAS_SUMS
            PRCL_SEQ_FLOATV n = PRCL_SEQ_LOADV(num + o), d = PRCL_SEQ_LOADV(den + o);
#else
            PRCL_SEQ_FLOATV n = PRCL_SEQ_LOADV(shat + o), d = (PRCL_SEQ_FLOATV)(1.0f);
#endif
            if (w_seq > 0.0f) {
                n += w_seq * prcl_seq_value_v(P + o, N);
                d += w_seq;
            }
            const PRCL_SEQ_FLOATV s = n / d;
            PRCL_SEQ_STOREV(s, out + o);
            const PRCL_SEQ_FLOATV dv = select((PRCL_SEQ_FLOATV)(INFINITY),
                                              fabs(s - PRCL_SEQ_LOADV(P + o)), isfinite(s));
            float lanes[PRCL_UPDATE_VEC];
            PRCL_SEQ_STOREV(dv, lanes);
            for (int t = 0; t < PRCL_UPDATE_VEC; ++t)
                diff = fmax(diff, lanes[t]);
        } else
#endif
        {
            for (int t = 0; t < PRCL_UPDATE_VEC && j0 + t < N; ++t)
                diff = fmax(diff, prcl_update_node(M, N, i, j0 + t, P, shat, num, den, w_seq, out));
        }
    }
    prcl_group_max(diff, scratch, delta_bits);
}

#ifdef PRCL_LOWRANK
/* Descriptor (low-rank) mode, prcl/descriptors.py. The host GEMMs leave only their low-rank
 * parts in num and den; the elementwise terms of the algebra are added here, in the same pass
 * as the update (no extra pass over the M x N buffers):
 *   num_ij += shat_ij (PRCL_LOWRANK_SHAT 1; with 0, S_hat is already a term of the num GEMM)
 *             - p_ij (alpha_i + beta_j)                     (loop sums: the diagonal k = i, l = j)
 *   den_ij -= p_ij^2 (alpha2_i + beta2_j)                   (PRCL_LOWRANK 2, `mul` exclusion;
 *                                                            1: den is complete, `min`)
 * then s = (num + w_seq seq) / (den + w_seq) as prcl_update, written over num in place, and
 * delta = max |s - p| the same way. alpha / alpha2 have M entries, beta / beta2 N (+ slack).
 * Extra compile-time constants: PRCL_LOWRANK (1 or 2), PRCL_LOWRANK_SHAT (0 or 1). */
inline float prcl_lowrank_node(const int M, const int N, const int i, const int j,
                               __global const float *restrict P, __global const float *restrict shat,
                               __global float *num, __global const float *den,
                               __global const float *restrict alpha, __global const float *restrict beta,
                               __global const float *restrict alpha2, __global const float *restrict beta2,
                               const float w_seq)
{
    const size_t o = (size_t)i * N + j;
    const float p = P[o];
    float n = num[o] - p * (alpha[i] + beta[j]), d = den[o];
#if PRCL_LOWRANK_SHAT
    n += shat[o];
#endif
#if PRCL_LOWRANK == 2
    d -= (p * p) * (alpha2[i] + beta2[j]);
#endif
    if (w_seq > 0.0f) {
        n += w_seq * prcl_seq_value(P, M, N, i, j);
        d += w_seq;
    }
    const float s = n / d;
    num[o] = s;
    return isfinite(s) ? fabs(s - p) : INFINITY;
}

__kernel void prcl_update_lowrank(const int M, const int N,
                                  __global const float *restrict P,
                                  __global const float *restrict shat,  /* unused unless PRCL_LOWRANK_SHAT */
                                  __global float *num,                  /* read, then overwritten with s */
                                  __global const float *den,
                                  __global const float *restrict alpha,
                                  __global const float *restrict beta,
                                  __global const float *restrict alpha2, /* unused unless PRCL_LOWRANK 2 */
                                  __global const float *restrict beta2,
                                  const float w_seq,
                                  __global int *restrict delta_bits,
                                  __local float *scratch)
{
    const int i = (int)get_global_id(1);
    const int j0 = (int)get_global_id(0) * PRCL_UPDATE_VEC;

    float diff = 0.0f;
    if (i < M && j0 < N) {
#if PRCL_UPDATE_VEC > 1
        if (prcl_seq_block_inside(M, N, i, j0, PRCL_UPDATE_VEC)) {
            const size_t o = (size_t)i * N + j0;
            const PRCL_SEQ_FLOATV p = PRCL_SEQ_LOADV(P + o);
            PRCL_SEQ_FLOATV n = PRCL_SEQ_LOADV(num + o) - p * (alpha[i] + PRCL_SEQ_LOADV(beta + j0));
            PRCL_SEQ_FLOATV d = PRCL_SEQ_LOADV(den + o);
#if PRCL_LOWRANK_SHAT
            n += PRCL_SEQ_LOADV(shat + o);
#endif
#if PRCL_LOWRANK == 2
            d -= (p * p) * (alpha2[i] + PRCL_SEQ_LOADV(beta2 + j0));
#endif
            if (w_seq > 0.0f) {
                n += w_seq * prcl_seq_value_v(P + o, N);
                d += w_seq;
            }
            const PRCL_SEQ_FLOATV s = n / d;
            PRCL_SEQ_STOREV(s, num + o);
            const PRCL_SEQ_FLOATV dv = select((PRCL_SEQ_FLOATV)(INFINITY), fabs(s - p), isfinite(s));
            float lanes[PRCL_UPDATE_VEC];
            PRCL_SEQ_STOREV(dv, lanes);
            for (int t = 0; t < PRCL_UPDATE_VEC; ++t)
                diff = fmax(diff, lanes[t]);
        } else
#endif
        {
            for (int t = 0; t < PRCL_UPDATE_VEC && j0 + t < N; ++t)
                diff = fmax(diff, prcl_lowrank_node(M, N, i, j0 + t, P, shat, num, den, alpha, beta,
                                                    alpha2, beta2, w_seq));
        }
    }
    prcl_group_max(diff, scratch, delta_bits);
}
#endif

#ifdef PRCL_ACCELERATE
/* The accelerated iterate of prcl.optimize's accelerate=True (prcl/accelerate.py):
 * h = omega * s + (1 - omega) * h over n floats, in place (h: the iterate before p). */
__kernel void prcl_extrapolate(const long n, const float omega, __global const float *restrict s,
                               __global float *restrict h)
{
    const size_t k = get_global_id(0);
    if (k < (size_t)n)
        h[k] = omega * s[k] + (1.0f - omega) * h[k];
}
#endif
