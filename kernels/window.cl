/* prcl: online ICM's window, one query at a time (SPEC.md section 8). OpenCL C 1.2, float32.
 * Launched by prcl/online/window.py; the float64 reference of the same protocol is
 * prcl/reference/online.py. The row layout and the vector macros are in window.h.
 *
 * Rows of D (the normalised S_db with zero diagonal, kernels/dense_side.cl) have 1.0 in their
 * padding: every database-side term of a padded k is then 0 (loop D_ik p_k = 1 * 0,
 * exclusion (1 - D_ik) ... = 0).
 *
 * Buffers of an Online object (rows of ms floats):
 *   ring_p    2W rows: the frozen window columns, each stored twice (rows u and u + W for
 *             the column t with t mod W = u), so any W consecutive columns are W contiguous
 *             rows (the window starts at row wbase = its first column mod W)
 *   ring_raw  2W rows, the same slots: every window column before normalisation (S minus a
 *             fixed offset chosen by the host in float64, or the contrast enhancement -DD);
 *             S_hat = (raw - lo) * scale (clamped to [PRCL_CLIP_LO, PRCL_CLIP_HI] when
 *             the range does not follow every value)
 *   pa / pn   ping-pong: the iterate of the na active columns (rows 0..na-1, oldest first)
 *             and its squares (rows na..2na-1), so [P; P^2] is one contiguous block
 *   dbv       the database-side sums of the active columns (see PRCL_DB_MODE), rows 0..na-1
 *             and na..2na-1 like pa
 *
 * Compile-time constants (-D), besides window.h's:
 *   PRCL_MIN      0: `mul` exclusion, 1: `min`
 *   PRCL_DB_MODE  0: no database factors; 1: dbv = loop sums sum_k D_ik p_k and exclusion
 *                 sums (kernels/dense_side.cl); 2: dbv = D~ P and D~ P^2 with D~ = D0 + diag(g)
 *                 in the descriptor form (kernels/descriptor_side.cl), `mul` exclusion
 *                 from colsum(P^2) (aux[aux0 + a]); 3: dbv rows 0..na-1 = D~ P, the `min`
 *                 den of the database side from the descriptor scan (kernels/lowrank.cl
 *                 prcl_min_scan) in scan (rows of M floats)
 *   PRCL_SEQ_*    the line geometry: exact integer offsets (prcl.online.window.line_defines);
 *                 PRCL_SEQ_SHIFT0 / PRCL_SEQ_SHIFTMAX: the lines of the column with absolute
 *                 index t0 + col are shifted forward by clamp(SHIFT0 - (t0 + col), 0,
 *                 SHIFTMAX) queries (the stream's first columns keep L samples:
 *                 prcl.reference.online.start_shift); PRCL_SEQ_DROWX: the row offsets of
 *                 slope s at line position t + shift (PRCL_SEQ_XLEN = LEN + SHIFTMAX per slope)
 *   PRCL_CLIP_LO, PRCL_CLIP_HI  the bounds of a clipped S_hat (float literals)
 */

#include "window.h"

__constant int prcl_on_drow[PRCL_SEQ_SLOPES * PRCL_SEQ_LEN] = PRCL_SEQ_DROW;
__constant int prcl_on_dcol[PRCL_SEQ_LEN] = PRCL_SEQ_DCOL;
__constant int prcl_on_drowx[PRCL_SEQ_SLOPES * PRCL_SEQ_XLEN] = PRCL_SEQ_DROWX;
__constant float prcl_on_lanes[16] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};

/* S_hat of a raw value: (raw - lo) * scale, clamped to [PRCL_CLIP_LO, PRCL_CLIP_HI] with
 * clip (a range that does not follow every value: an outlier outside it is bounded). */
inline float prcl_shat(const float raw, const float lo, const float scale, const int clip)
{
    const float x = (raw - lo) * scale;
    return clip ? clamp(x, PRCL_CLIP_LO, PRCL_CLIP_HI) : x;
}

inline PRCL_FV prcl_shat_v(const PRCL_FV raw, const float lo, const float scale, const int clip)
{
    const PRCL_FV x = (raw - lo) * scale;
    return clip ? clamp(x, (PRCL_FV)(PRCL_CLIP_LO), (PRCL_FV)(PRCL_CLIP_HI)) : x;
}

#include "groupmax.h"

/* ---------------------------------------------------------------------------------------
 * One synchronous sweep over the na active columns: s = -b / 2a of SPEC 2 for every node
 * from the current iterate (frozen window columns in ring_p, active ones in pa), written to
 * pn (iterate rows 0..na-1, squares rows na..2na-1); flags[slot] = max |s - p| (as float
 * bits; +inf for a non-finite s; slot 0 or 1: the sweeps alternate, each zeroes the other
 * slot for the next, so the host only reads).
 *
 * Window column l (0 = the oldest, nf + na - 1 = the newest query) is ring_p row wbase + l
 * for l < nf, else pa row l - nf; its raw values are ring_raw row wbase + l (S_hat =
 * prcl_shat(raw)). Query-side weights (made by the host per arrival, scaled by the
 * factors' coefficients): qw[a W + l] = c_loop_q Q_al and qw[A W + a W + l] = c_excl_q
 * (1 - Q_al), both 0 for the column itself, qw[2 A W + a] = c_loop_q sum_l Q_al. The
 * queries that left the window (use_far: some have): num += far0 acc1_i,
 * den += far1 + far2 acc2_i (each term may be 0 on its own: w_loop_q = 0, or qbar = 0).
 * Global size (ceil(M / PRCL_V) rounded to the group, na); lanes past M are computed on the
 * zero padding and never stored. t0: the absolute query index of window column 0 (the
 * start-of-stream shift of the lines, PRCL_SEQ_SHIFT0).
 * --------------------------------------------------------------------------------------- */
__kernel void prcl_online_sweep(const int M, const int ms, const int W, const int capA,
                                const int nf, const int na, const int wbase, const int t0,
                                __global const float *restrict ring_p,
                                __global const float *restrict ring_raw,
                                __global const float *restrict pa,
                                __global float *restrict pn,
                                const float lo, const float scale, const int clip,
                                __global const float *restrict dbv,
                                __global const float *restrict aux,    /* aux[aux0 + a]: colsum(P^2) */
                                const int aux0,
                                __global const float *restrict adb,    /* 1 + c_loop_db rowsum(D0) */
                                __global const float *restrict gdb,    /* g (modes 2, 3) */
                                __global const float *restrict scan,   /* mode 3: den rows, stride M */
                                const float c_loop_db, const float c_excl_db,
                                __global const float *restrict qw, const int use_q,
                                __global const float *restrict acc, const int use_far,
                                const float far0, const float far1, const float far2,
                                const float w_seq,
                                __global int *restrict flags, const int slot,
                                __local float *scratch)
{
    const int a = (int)get_global_id(1);
    const int i0 = (int)get_global_id(0) * PRCL_V;
    if (a == 0 && i0 == 0) {             /* the next sweep's slot starts from 0 */
        flags[1 - slot] = 0;
    }
    float dmax = 0.0f;
    if (a < na && i0 < M) {
        const int nw = nf + na, col = nf + a;
        const PRCL_FV p = PRCL_LOAD(PRCL_ROW(pa, a) + i0);
        const PRCL_FV shat = prcl_shat_v(PRCL_LOAD(PRCL_ROW(ring_raw, wbase + col) + i0), lo, scale, clip);
        PRCL_FV num = shat, den = (PRCL_FV)(1.0f);
#if PRCL_DB_MODE > 0
        den = PRCL_LOAD(adb + i0);
#endif
#if PRCL_DB_MODE == 1
        num += c_loop_db * PRCL_LOAD(PRCL_ROW(dbv, a) + i0);
        den += c_excl_db * PRCL_LOAD(PRCL_ROW(dbv, na + a) + i0);
#elif PRCL_DB_MODE == 2 || PRCL_DB_MODE == 3
        const PRCL_FV g = PRCL_LOAD(gdb + i0);
        num += c_loop_db * (PRCL_LOAD(PRCL_ROW(dbv, a) + i0) - g * p);
#if PRCL_DB_MODE == 2
        const PRCL_FV p2 = PRCL_LOAD(PRCL_ROW(pa, na + a) + i0);
        /* sum_{k != i} (1 - D_ik) p_k^2 = colsum(P^2) - p_i^2 - (D0 P^2)_i */
        den += c_excl_db * ((aux[aux0 + a] - p2) - (PRCL_LOAD(PRCL_ROW(dbv, na + a) + i0) - g * p2));
#else
        den = PRCL_LOAD(scan + (size_t)a * M + i0);
#endif
#endif
        if (use_q) {
            __global const float *ql = qw + a * W;
            __global const float *qe = qw + capA * W + a * W;
            den += qw[2 * capA * W + a];
            for (int l = 0; l < nw; ++l) {
                __global const float *r = l < nf ? PRCL_ROW(ring_p, wbase + l) : PRCL_ROW(pa, l - nf);
                const PRCL_FV v = PRCL_LOAD(r + i0);
                num += ql[l] * v;
#if PRCL_MIN
                den += (p < v) ? (PRCL_FV)(qe[l]) : (PRCL_FV)(0.0f);
#else
                den += qe[l] * (v * v);
#endif
            }
            if (use_far) {
                num += far0 * PRCL_LOAD(PRCL_ROW(acc, 0) + i0);
                den += far1 + far2 * PRCL_LOAD(PRCL_ROW(acc, 1) + i0);
            }
        }
        if (w_seq > 0.0f) {
            PRCL_FV best = (PRCL_FV)(-INFINITY);
            /* the rows of the line's columns; every column inside the window (the usual case:
             * the window holds the active columns' past) takes the unrolled path, where the
             * compiler sees every offset and loads each distinct sample once */
            __global const float *rp[PRCL_SEQ_LEN];
            const int sh = clamp(PRCL_SEQ_SHIFT0 - (t0 + col), 0, PRCL_SEQ_SHIFTMAX);
            int inside = sh == 0;
#pragma unroll
            for (int t = 0; t < PRCL_SEQ_LEN; ++t) {
                const int c = col + prcl_on_dcol[t], cc = clamp(c, 0, nw - 1);
                inside &= (c >= 0) & (c < nw);
                rp[t] = (cc < nf ? PRCL_ROW(ring_p, wbase + cc) : PRCL_ROW(pa, cc - nf)) + i0;
            }
#if !PRCL_SEQ_MEAN
            if (inside) {
#pragma unroll
                for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
                    PRCL_FV sum = (PRCL_FV)(0.0f);
#pragma unroll
                    for (int t = 0; t < PRCL_SEQ_LEN; ++t)
                        sum += PRCL_LOAD(rp[t] + prcl_on_drow[s * PRCL_SEQ_LEN + t]);
                    best = fmax(best, sum);
                }
            } else
#endif
            {
#if PRCL_SEQ_MEAN
            const PRCL_FV lane = PRCL_LOAD(prcl_on_lanes) + (float)i0;
#endif
            for (int s = 0; s < PRCL_SEQ_SLOPES; ++s) {
                PRCL_FV sum = (PRCL_FV)(0.0f);
#if PRCL_SEQ_MEAN
                PRCL_FV cnt = (PRCL_FV)(0.0f);
#endif
                for (int t = 0; t < PRCL_SEQ_LEN; ++t) {
                    const int c = col + prcl_on_dcol[t] + sh;
                    if (c < 0 || c >= nw)
                        continue;                       /* outside the window: dropped */
                    const int o = prcl_on_drowx[s * PRCL_SEQ_XLEN + t + sh];
                    __global const float *r = c < nf ? PRCL_ROW(ring_p, wbase + c) : PRCL_ROW(pa, c - nf);
                    sum += PRCL_LOAD(r + i0 + o);       /* rows outside 0..M-1 read the zero pad */
#if PRCL_SEQ_MEAN
                    const PRCL_FV row = lane + (float)o;
                    cnt += (row >= 0.0f && row < (float)M) ? (PRCL_FV)(1.0f) : (PRCL_FV)(0.0f);
#endif
                }
#if PRCL_SEQ_MEAN
                sum /= fmax(cnt, (PRCL_FV)(1.0f));
#endif
                best = fmax(best, sum);
            }
            }
            num += w_seq * best;
            den += w_seq;
        }
        const PRCL_FV s = num / den;
        const PRCL_FV dv = fabs(s - p);
        __global float *out = PRCL_ROW(pn, a) + i0, *out2 = PRCL_ROW(pn, na + a) + i0;
#if PRCL_V == 1
        *out = s;
        *out2 = s * s;
        dmax = isfinite(s) ? dv : INFINITY;
#else
        float sv[PRCL_V], dd[PRCL_V];
        PRCL_STORE(s, sv);
        PRCL_STORE(dv, dd);
        const int full = i0 + PRCL_V <= M;
        if (full) {
            PRCL_STORE(s, out);
            PRCL_STORE(s * s, out2);
        }
        for (int k = 0; k < PRCL_V && i0 + k < M; ++k) {
            if (!full) {
                out[k] = sv[k];
                out2[k] = sv[k] * sv[k];
            }
            const int fin = isfinite(sv[k]);
            dmax = fmax(dmax, fin ? dd[k] : INFINITY);
        }
#endif
    }
    prcl_group_max(dmax, scratch, flags + slot);
}

/* ---------------------------------------------------------------------------------------
 * The bookkeeping of one arrival, one work-item per database row i (< M). Before it, pa
 * holds the na_old active columns (iterates rows 0..na_old-1, squares rows na_old..):
 *   - the first n_leave of them stop being active: each goes to its two ring slots
 *     (slot0 + r) mod W and + W, except the first one when retire_first (it leaves the
 *     window: with use_acc its value is added to the far-field sums acc);
 *   - retire_ring >= 0: the frozen column in that ring slot leaves the window (into acc);
 *   - the others move up into pn rows 0..na_new-2 (squares at na_new + r), and the new
 *     column's raw value x = snew[i] goes to ring_raw slots new_slot, new_slot + W, with
 *     S_hat = prcl_shat(x) as its iterate in pn row na_new - 1.
 * --------------------------------------------------------------------------------------- */
__kernel void prcl_online_arrive(const int M, const int ms, const int W,
                                 const int n_leave, const int slot0,
                                 const int retire_first, const int retire_ring, const int use_acc,
                                 const int na_old, const int na_new, const int new_slot,
                                 __global float *restrict ring_p, __global float *restrict ring_raw,
                                 __global const float *restrict pa, __global float *restrict pn,
                                 __global float *restrict acc, __global const float *restrict snew,
                                 const float lo, const float scale, const int clip)
{
    const int i = (int)get_global_id(0);
    if (i >= M)
        return;
    float a1 = 0.0f, a2 = 0.0f;
    for (int r = 0; r < n_leave; ++r) {
        const float v = PRCL_ROW(pa, r)[i];
        if (r == 0 && retire_first) {
            a1 += v;
            a2 += v * v;
            continue;
        }
        const int u = (slot0 + r) % W;
        PRCL_ROW(ring_p, u)[i] = v;
        PRCL_ROW(ring_p, u + W)[i] = v;
    }
    if (retire_ring >= 0) {
        const float v = PRCL_ROW(ring_p, retire_ring)[i];
        a1 += v;
        a2 += v * v;
    }
    if (use_acc && (retire_first || retire_ring >= 0)) {
        PRCL_ROW(acc, 0)[i] += a1;
        PRCL_ROW(acc, 1)[i] += a2;
    }
    for (int r = 0; r < na_new - 1; ++r) {
        PRCL_ROW(pn, r)[i] = PRCL_ROW(pa, r + n_leave)[i];
        PRCL_ROW(pn, na_new + r)[i] = PRCL_ROW(pa, na_old + r + n_leave)[i];
    }
    const float x = snew[i];
    const float sh = prcl_shat(x, lo, scale, clip);
    PRCL_ROW(ring_raw, new_slot)[i] = x;
    PRCL_ROW(ring_raw, new_slot + W)[i] = x;
    PRCL_ROW(pn, na_new - 1)[i] = sh;
    PRCL_ROW(pn, 2 * na_new - 1)[i] = sh * sh;
}

/* Divergence (SPEC 4): every window column back to its S_hat: the nf frozen ones in their
 * ring slots (rows wbase + l and their twins), the na active ones in pa (and squares). */
__kernel void prcl_online_reset(const int M, const int ms, const int W, const int wbase,
                                const int nf, const int na,
                                __global float *restrict ring_p,
                                __global const float *restrict ring_raw,
                                __global float *restrict pa, const float lo, const float scale,
                                const int clip)
{
    const int i = (int)get_global_id(0);
    if (i >= M)
        return;
    for (int l = 0; l < nf + na; ++l) {
        const float sh = prcl_shat(PRCL_ROW(ring_raw, wbase + l)[i], lo, scale, clip);
        if (l < nf) {
            const int u = (wbase + l) % W;
            PRCL_ROW(ring_p, u)[i] = sh;
            PRCL_ROW(ring_p, u + W)[i] = sh;
        } else {
            PRCL_ROW(pa, l - nf)[i] = sh;
            PRCL_ROW(pa, na + l - nf)[i] = sh * sh;
        }
    }
}

/* x = ca x + cb on rows row0 .. row0 + nrows - 1 of buf (the M values only; the zero padding
 * stays zero); with sq > 0 also buf row r + sq = x^2 (the squares of an iterate). A widened
 * running range maps the stored iterates to the new units this way. */
__kernel void prcl_online_affine(const int M, const int ms, __global float *restrict buf,
                                 const int row0, const int nrows, const float ca, const float cb, const int sq)
{
    const int i = (int)get_global_id(0);
    if (i >= M)
        return;
    for (int r = row0; r < row0 + nrows; ++r) {
        const float x = ca * PRCL_ROW(buf, r)[i] + cb;
        PRCL_ROW(buf, r)[i] = x;
        if (sq > 0)
            PRCL_ROW(buf, r + sq)[i] = x * x;
    }
}

/* The far-field sums under x -> ca x + cb: acc2 = ca^2 acc2 + 2 ca cb acc1 + cb^2 n,
 * acc1 = ca acc1 + cb n (n = the number of queries in them). */
__kernel void prcl_online_acc_affine(const int M, const int ms, __global float *restrict acc,
                                     const float ca, const float cb, const float n)
{
    const int i = (int)get_global_id(0);
    if (i >= M)
        return;
    const float s1 = PRCL_ROW(acc, 0)[i], s2 = PRCL_ROW(acc, 1)[i];
    PRCL_ROW(acc, 1)[i] = ca * ca * s2 + 2.0f * ca * cb * s1 + cb * cb * n;
    PRCL_ROW(acc, 0)[i] = ca * s1 + cb * n;
}
