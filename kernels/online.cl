/* prcl: online ICM, one query at a time (SPEC.md section 8). OpenCL C 1.2, float32.
 * The host side and the protocol are in prcl/online.py; the float64 reference of the same
 * protocol is prcl/reference.py (section "SPEC 8: online operation").
 *
 * Everything is stored query-major: one row of ms floats per query column, the database
 * image i at offset PRCL_PADL + i. The PRCL_PADL floats before and the floats after the M
 * values are zero in every iterate row (never written), so a SeqConv sample whose database
 * row leaves 0..M-1 reads a 0: for the line SUM that is exactly SPEC 3's truncation, and the
 * vector loads of the line kernels need no border checks. Rows of D (the normalised S_db with
 * zero diagonal) have 1.0 in their padding: every database-side term of a padded k is then 0
 * (loop D_ik p_k = 1 * 0, exclusion (1 - D_ik) ... = 0).
 *
 * Buffers of an Online object (rows of ms floats, ms a multiple of 32):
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
 * Compile-time constants (-D):
 *   PRCL_V        float vector width of the row-parallel kernels (16 on CPUs, 4 on GPUs)
 *   PRCL_PADL     the leading zeros of a row (the row stride ms, the window W and the
 *                 capacity capA of pa in active columns are kernel arguments)
 *   PRCL_MIN      0: `mul` exclusion, 1: `min`
 *   PRCL_DB_MODE  0: no database factors; 1: dbv = loop sums sum_k D_ik p_k and exclusion
 *                 sums (prcl_online_db); 2: dbv = D~ P and D~ P^2 with D~ = D0 + diag(g) in
 *                 the descriptor form (the prcl_online_lr_* kernels), `mul` exclusion
 *                 from colsum(P^2) (aux[aux0 + a]); 3: dbv rows 0..na-1 = D~ P, the `min`
 *                 den of the database side from the descriptor scan (kernels/lowrank.cl
 *                 prcl_min_scan) in scan (rows of M floats)
 *   PRCL_SEQ_*    the line geometry: exact integer offsets (prcl.online.line_defines)
 *   PRCL_CLIP_LO, PRCL_CLIP_HI  the bounds of a clipped S_hat (float literals)
 *   PRCL_DB_ROWS, PRCL_DB_COLS  register blocking of prcl_online_db (rows x active columns)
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

__constant int prcl_on_drow[PRCL_SEQ_SLOPES * PRCL_SEQ_LEN] = PRCL_SEQ_DROW;
__constant int prcl_on_dcol[PRCL_SEQ_LEN] = PRCL_SEQ_DCOL;
__constant float prcl_on_lanes[16] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};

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
 * zero padding and never stored.
 * --------------------------------------------------------------------------------------- */
__kernel void prcl_online_sweep(const int M, const int ms, const int W, const int capA,
                                const int nf, const int na, const int wbase,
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
            int inside = 1;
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
                    const int c = col + prcl_on_dcol[t];
                    if (c < 0 || c >= nw)
                        continue;                       /* outside the window: dropped */
                    const int o = prcl_on_drow[s * PRCL_SEQ_LEN + t];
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

/* ---------------------------------------------------------------------------------------
 * Descriptor mode (X_db): the database sums through the low-rank form of prcl/descriptors.py,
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
