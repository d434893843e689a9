"""Online candidate ICM (SPEC 8 + SPEC 9): ``prcl.Online(X_db=..., candidates=K)`` (or with S_db).

The rule is prcl/reference/online_candidates.py's docstring (float64 reference:
:class:`prcl.reference.online_candidates.OnlineCandidateReference`); this module computes the
same with per-column sums that never touch M x M or M x W:

- **Per arrival, O(M d)**: s = X_db x (one float32 GEMV), S_hat_t (the online mode's
  s_adapt rules, shared with the dense reference's protocol), C_t = top-K rows of S_hat_t and
  of the column's online SeqConv(S_hat) (O(M) partitions; the lines on the window's S_hat
  columns, O(55 M)), and the frozen database sums of the column at S_hat through
  G-free low-rank identities: u = X_db^T S_hat_t and v = X_db^T S_hat_t^2 (one float32 GEMM,
  M x d x 2), then for the candidates i: sum_{k != i} D_ik s_k = (x_i . u - lo sum s) / s_D -
  g_i s_i and sum_{k != i} (1 - D_ik) s_k^2 likewise (D = (X X^T - lo) / s_D, g = diag D).
  With S_db: D[C] @ [S_hat, S_hat^2] (O(|C| M)).
- **Per sweep, O(sum over active columns of |C|^2 + |C| (W + 55))**: the database side is the
  frozen sum plus the candidates' deviations y = p - S_hat through the |C| x |C| block of D
  (`min`: the comparison sums over the candidates alone), the query side gathers the window
  columns at the candidate rows, the lines gather their 55 samples per node.

Everything runs on the host (numpy, float64 for the per-node sums; float32 np.einsum for the
O(M d) products: see _XSide.similarities for why not BLAS). Why not kernels: an arrival has at most active x 2K nodes (6 x 100 at K = 50), a
sweep ~10^5 flops; OpenCL launches (tens of microseconds each on PoCL) and the transfers of
the candidate arrays would cost more than the work. The O(M) passes (normalisation, top-K,
one SeqConv column) and the O(M d) products are memory-bound single passes that numpy / BLAS
do at memory speed (benchmarks/README-online.md: measured stage times).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import DivergenceError, InputError
from ..icm.factors import Side
from ..params import DIVERGENCE_THRESHOLD, backoff
from ..reference.candidates import DEFAULT_K
from ..reference.online import shifted_line_offsets
from ..reference.online_candidates import OnlineCandidateReference



def resolve_k(candidates) -> int:
    """K of ``candidates=`` online: a count >= 1, or True (DEFAULT_K). Own lists are batch-only."""
    if candidates is True:
        return DEFAULT_K
    if isinstance(candidates, (bool, np.bool_)) or not isinstance(candidates, (int, np.integer)):
        raise InputError(f"candidates must be a count K >= 1 or True (K = {DEFAULT_K}) online, "
                         f"got {candidates!r} (candidate lists are for batch prcl.optimize only: "
                         "online, each column's candidates are chosen at its arrival)")
    K = int(candidates)
    if K < 1:
        raise InputError(f"candidates must be a count K >= 1 (or True), got {K}")
    return K


def top_k_fast(v: np.ndarray, K: int) -> np.ndarray:
    """The K rows of largest v, ties to the lower row, ascending (O(M))."""
    M = v.shape[0]
    if K >= M:
        return np.arange(M)
    kth = np.partition(v, M - K)[M - K]
    gt = np.flatnonzero(v > kth)
    eq = np.flatnonzero(v == kth)[:K - gt.size]
    return np.sort(np.concatenate([gt, eq]))


def seqconv_fast(cols, j: int, dcol, drow) -> np.ndarray:
    """prcl.reference.online_candidates.online_seqconv by slices (the same additions in the same
    order: bit-identical). Rows farther than the largest row offset B from both ends have every
    sample of an in-window column, so their count is one scalar and the max over slopes is
    taken before the division (exact: rounding is monotonic); the 2 B border rows are counted."""
    n = len(cols)
    M = cols[0].shape[0]
    B = int(np.abs(drow).max())
    if M <= 2 * B + 1:
        B = M                               # small M: count every row
    best = None
    nc = 0
    borders = []
    for srow in drow:
        total = np.zeros(M)
        cnt = np.zeros(2 * B)
        rlo = np.arange(B)
        rhi = np.arange(M - B, M)
        nc = 0
        for d, o in zip(dcol, srow):
            col = j + int(d)
            if col < 0 or col >= n:
                continue
            nc += 1
            o = int(o)
            i0, i1 = max(0, -o), M - max(0, o)
            if i1 <= i0:
                continue
            total[i0:i1] += cols[col][i0 + o:i1 + o]
            cnt[:B] += (rlo >= i0) & (rlo < i1)
            cnt[B:] += (rhi >= i0) & (rhi < i1)
        borders.append(np.concatenate([total[:B], total[M - B:]]) / np.maximum(cnt, 1.0))
        best = total if best is None else np.maximum(best, total)
    out = best / float(max(nc, 1))
    bb = np.max(np.stack(borders), axis=0)
    out[:B] = bb[:B]
    out[M - B:] = bb[B:]
    return out


def gram_matrix(X32):
    """(G = X^T X, X^T 1) in float64 of the float32 descriptors (once per map)."""
    X64 = X32.astype(np.float64)
    return X64.T @ X64, X64.sum(axis=0)


class _XSide:
    """Database sums from descriptors: D = (X X^T - lo) / s_D (prcl.icm.factors.Side's lo,
    s_D, g = diag D and the row sums), in the space of the L2-normalised X itself.

    A column's part is u = X^T S_hat and (`mul`) v = X^T S_hat^2. S_hat = clip(a s + b) with
    s = X x, so X^T S_hat = a G x + b X^T 1 + the clipped rows' corrections (G = X^T X, d x d,
    once per map: O(d^2) per column, no pass over X); X^T S_hat^2 = a^2 X^T s^2 + 2 a b G x +
    b^2 X^T 1 + corrections, where X^T s^2 is one more GEMV at the arrival (`mul` only)."""

    def __init__(self, X, params, gram=None, G=None, moments=None):
        # gram, G, moments: X X^T's (min, max), (G, X^T 1) and the row sums where known
        # (prcl.Online.prepare)
        self.side = Side(X, "X_db", params.w_loop_db, params.w_excl_db, params.normalize, gram,
                         moments)
        # the low-rank panels of the dense modes (M x (d + 1), float32 and 2 x float64: ~500 MB
        # at 100k x 256) are not used here: Side makes them only where they are read
        self.X32 = np.ascontiguousarray(X, dtype=np.float32)
        if G is not None:
            self.G, self.xsum = G
        else:
            self.G, self.xsum = gram_matrix(self.X32)
        self.mul = params.method == "mul"
        self.c_loop, self.c_excl = self.side.c_loop, self.side.c_excl
        self.rowsum = self.side.rowsum

    def similarities(self, x):
        """s = X x (float64) and, for `mul`, X^T s^2 (float64, d): two GEMVs over X, by
        np.einsum (single-threaded SIMD loops). Not BLAS: numpy's OpenBLAS splits a GEMV of this
        size over its threads, and on the loaded 2-core machine each such call then waited for a
        descheduled thread (12 ms for a 3000 x 256 GEMV that takes 0.2 ms, measured); einsum is
        as fast at 100k (memory-bound) and never waits. A blocked single pass (s then X^T s^2
        of the same rows) measured slower."""
        s32 = np.einsum("ij,j->i", self.X32, x)
        if not self.mul:
            return s32.astype(np.float64), None
        return s32.astype(np.float64), np.einsum("i,ij->j", s32 * s32, self.X32).astype(np.float64)

    def column(self, shat, raw, norm, x, w2):
        """(u, v, sum S_hat, sum S_hat^2) of a column: S_hat = norm(raw), raw = s = X x (the
        float64 x), w2 = X^T s^2 (`mul`)."""
        a = norm.scale
        b = -norm.lo * norm.scale
        Gx = self.G @ x
        aff = (raw - norm.lo) * norm.scale          # S_hat before clipping
        cl = np.flatnonzero(aff != shat)
        u = a * Gx + b * self.xsum
        v = None
        if cl.size:
            Xc = self.X32[cl].astype(np.float64)
            u += (shat[cl] - aff[cl]) @ Xc
        if self.mul:
            v = a * a * w2 + 2.0 * a * b * Gx + b * b * self.xsum
            if cl.size:
                v += (shat[cl] ** 2 - aff[cl] ** 2) @ Xc
        return u, v, float(shat.sum()), float((shat * shat).sum())

    def column_dense(self, shat):
        """The same by products with X (where S_hat is not an affine map of X x: contrast)."""
        Y = np.empty((shat.shape[0], 2), dtype=np.float32)
        Y[:, 0] = shat
        Y[:, 1] = shat * shat
        UV = np.einsum("ik,ij->kj", Y, self.X32).astype(np.float64)
        return UV[0], UV[1], float(shat.sum()), float((shat * shat).sum())

    def rows(self, col, C, shat):
        """(sum_{k != i} D_ik s_k, sum_{k != i} (1 - D_ik) s_k^2 (`mul`), D_CC with a zero
        diagonal) for the candidate rows C."""
        sd = self.side
        u, v, su, sv = col
        XC = self.X32[C].astype(np.float64)
        sC = shat[C]
        gC = sd.g[C]
        loop = (XC @ u - sd.lo * su) / sd.s - gC * sC
        excl = None
        if self.mul:
            dsq = (XC @ v - sd.lo * sv) / sd.s - gC * sC * sC
            excl = (sv - sC * sC) - dsq
        DC = (XC @ XC.T - sd.lo) / sd.s
        np.fill_diagonal(DC, 0.0)
        return loop, excl, DC


class _DenseSide:
    """Database sums from the normalised S_db (rows of D at the candidates: O(|C| M))."""

    def __init__(self, D, params):
        M = D.shape[0]
        self.D = D
        self.diag = np.diagonal(D).astype(np.float64)
        self.c_loop = params.w_loop_db / (M - 1)
        self.c_excl = params.w_excl_db / (M - 1)
        self.rowsum = D.sum(axis=1, dtype=np.float64) - self.diag

    def column(self, shat):
        return None, float((shat * shat).sum())

    def rows(self, col, C, shat):
        _, sv = col
        DC = self.D[C].astype(np.float64)
        sC = shat[C]
        z = DC @ np.stack([shat, shat * shat], axis=1)
        loop = z[:, 0] - self.diag[C] * sC
        excl = (sv - sC * sC) - (z[:, 1] - self.diag[C] * sC * sC)
        DCC = DC[:, C]
        np.fill_diagonal(DCC, 0.0)
        return loop, excl, np.ascontiguousarray(DCC)


class CandidateWindow(OnlineCandidateReference):
    """The host implementation: the protocol of the reference with cached S_hat columns,
    per-column database sums and vectorised sweeps over the candidates. ``D``: the normalised
    S_db (float32 or float64, M x M) or None; ``X``: the L2-normalised X_db (float32) or None;
    ``gram``, ``G``, ``moments``: its prepared X X^T range, (X^T X, X^T 1) and row sums
    (prcl.icm.factors.row_moments), or None (computed here)."""

    def __init__(self, params, plan, K, M, D=None, X=None, gram=None, G=None, moments=None):
        super().__init__(None, params, plan, K, M=M)
        self.side = _XSide(X, params, gram, G, moments) if X is not None else (
            _DenseSide(D, params) if D is not None else None)
        self.shat = []              # S_hat of the window columns (oldest first)
        self.cols = []              # per column: the side's O(M d) part (None: not yet)
        self.rowsets = []           # per column: its candidate rows (ascending)
        self.cache = []             # per column: the frozen sums at its candidates (None: not yet)
        self.ver = None
        self._xq = []               # the window's query descriptors (X_db mode)
        self._w2 = []               # per window column (X_db, `mul`): X^T s^2

    # -- descriptors ---------------------------------------------------------------------------
    def add_x(self, x):
        """Query t from its L2-normalised descriptor (float32): s = X_db x, s_q to the window."""
        s, w2 = self.side.similarities(x)
        self._w2.append(w2)
        t = self.t + 1
        prev = min(t, self.W - 1)
        s_q = None
        if t:
            Q = np.stack(self._xq[len(self._xq) - prev:])
            s_q = (Q.astype(np.float64) @ x.astype(np.float64))
        self._xq.append(x)
        if len(self._xq) > self.W:
            self._xq.pop(0)
            self._w2.pop(0)
        return self.add(s, s_q)

    # -- one arrival ---------------------------------------------------------------------------
    def _optimise(self):
        n = len(self.P)
        M = self.P[0].shape[0]
        for lst, v in ((self.masks, np.zeros(M, dtype=bool)), (self.shat, None),
                       (self.cols, None), (self.rowsets, None), (self.cache, None)):
            lst.append(v)
            if len(lst) > n:
                lst.pop(0)
        ver = (self.s_norm.lo, self.s_norm.hi)
        if ver != self.ver:                 # the range changed: every S_hat (and its sums) again
            self.ver = ver
            for c in range(n):
                self.shat[c] = self.s_norm(self.raw[c])
                self.cols[c] = None
                self.cache[c] = None
                m = self.masks[c]
                self.P[c] = np.where(m, self.P[c], self.shat[c])
        else:
            self.shat[n - 1] = self.P[n - 1].copy()     # the base add() set P = S_hat
        for c in self._chosen(n):
            sc = seqconv_fast(self.shat, c, *self._lines(c, n))
            rows = np.union1d(top_k_fast(self.shat[c], self.Kc), top_k_fast(sc, self.Kc))
            old = self.rowsets[c]
            if old is not None and old.shape == rows.shape and np.array_equal(old, rows):
                continue
            m = np.zeros(M, dtype=bool)
            m[rows] = True
            keep = m & self.masks[c]
            P = self.shat[c].copy()
            P[keep] = self.P[c][keep]
            self.P[c] = P
            self.masks[c] = m
            self.rowsets[c] = rows
            self.cache[c] = None
        self._loop()

    def _column_terms(self, c):
        """(rows, (loop, excl, DC, WC)) of window column c: the frozen database sums at S_hat and
        the candidates' block of D (and 1 - D), zero on the diagonal."""
        rows, terms = self.rowsets[c], self.cache[c]
        if terms is None:
            shat = self.shat[c]
            side = self.side
            if side is None:
                terms = (None, None, None, None)
            else:
                if self.cols[c] is None:
                    if isinstance(side, _XSide) and self.enhance is None:
                        self.cols[c] = side.column(shat, self.raw[c], self.s_norm,
                                                   self._xq[c].astype(np.float64), self._w2[c])
                    elif isinstance(side, _XSide):
                        self.cols[c] = side.column_dense(shat)
                    else:
                        self.cols[c] = side.column(shat)
                loop, excl, DC = side.rows(self.cols[c], rows, shat)
                WC = 1.0 - DC
                np.fill_diagonal(WC, 0.0)
                terms = (loop, excl, DC, WC)
            self.cache[c] = terms
        return rows, terms

    def _loop(self):
        p = self.params
        n = len(self.P)
        warm = self.t < self.warmup
        A = n if warm else min(self.A, n)
        act = list(range(n - A, n))
        st = self._prepare(self._Q(), act)
        budget = p.max_iter if warm else self.K
        done = total = 0
        delta = np.inf
        while done < budget:
            v = self._fast_sweep(st)
            old = st["PU"][st["col"], st["loc"]]
            delta = float(np.max(np.abs(v - old))) if v.size else 0.0
            if not np.isfinite(delta):
                delta = math.inf
            done += 1
            total += 1
            if not delta <= DIVERGENCE_THRESHOLD and self.w > 0:
                self.w = backoff(self.w)
                self.backoffs += 1
                self.P = [x.copy() for x in self.shat]
                st["PU"] = self._gather(st["U"])
                done = 0
                continue
            if not math.isfinite(delta):
                raise DivergenceError(f"the online iterate became non-finite at query {self.t} "
                                      f"with w_seq = {self.w} and nothing left to back off")
            st["PU"][st["col"], st["loc"]] = v
            for c, rows, sl in st["cols"]:
                self.P[c][rows] = v[sl]
            if delta < p.tol:
                break
        self.sweeps_done.append(done)
        self.sweeps_total.append(total)
        self.stopped.append(bool(delta < p.tol))

    def _gather(self, U):
        """PU[l, u] = P[l][U[u]]: the window columns at every row an arrival's sweeps read."""
        return np.stack([x[U] for x in self.P])

    def _prepare(self, Q, act):
        """The arrival's fixed structures: the active candidates (rows, columns), the rows U
        their sums read, gather indices of the query side and of the lines into PU (n x |U|),
        the query weights, and per column the database blocks."""
        p = self.params
        n = len(self.P)
        M = self.P[0].shape[0]
        cols, rows_all, col_all, parts = [], [], [], []
        o = 0
        for j in act:
            rows, terms = self._column_terms(j)
            cols.append((j, rows, slice(o, o + rows.size)))
            parts.append(terms)
            rows_all.append(rows)
            col_all.append(np.full(rows.size, j))
            o += rows.size
        rows = np.concatenate(rows_all)
        col = np.concatenate(col_all)
        # the lines of each node's column: the run's, shifted at the stream's start
        sh = np.array([self._shift(self.t - n + 1 + j) for j in range(n)], dtype=np.int64)[col]
        dn = self.dcol[None, :].astype(np.int64) + sh[:, None]             # nodes x L
        lo = int(self.dcol[0])
        _, drowx = shifted_line_offsets(np.arange(lo, int(dn.max()) + 1), 0)   # slopes x d
        drow_n = np.transpose(drowx[:, dn - lo], (1, 2, 0))                # nodes x L x S
        offs = np.unique(drow_n)
        R = rows[:, None] + offs[None, :]
        U = np.unique(np.concatenate([rows, R[(R >= 0) & (R < M)]]))
        loc = np.searchsorted(U, rows)
        st = {"cols": cols, "parts": parts, "rows": rows, "col": col, "loc": loc, "U": U,
              "PU": self._gather(U), "shat": np.concatenate([self.shat[j][r] for j, r, _ in cols])}
        w = self.w
        if w > 0:                           # lines: flat indices into PU, in-range weights
            nU = U.size
            cc = col[:, None] + dn                                      # nodes x L
            okc = (cc >= 0) & (cc < n)
            RR = rows[:, None, None] + drow_n                           # nodes x L x S
            ok = okc[:, :, None] & (RR >= 0) & (RR < M)
            li = np.searchsorted(U, np.clip(RR, 0, M - 1))
            li = np.minimum(li, nU - 1)
            st["lidx"] = np.where(ok, np.clip(cc, 0, n - 1)[:, :, None] * nU + li, 0)
            st["lok"] = ok.astype(np.float64)
            st["lcnt"] = ok.sum(axis=1).astype(np.float64)             # nodes x S
        st["use_q"] = use_q = Q is not None and n > 1
        if use_q:
            nq = max(self.t + 1, self.q_count, 2) if self.q_far else max(self.q_count, 2)
            c_lq, c_eq = p.w_loop_q / (nq - 1), p.w_excl_q / (nq - 1)
            qbar = float(self.q_norm(self.q_sum / self.q_n)) if self.q_n else 0.0
            other = np.arange(n)[:, None] != col[None, :]               # n x nodes
            QL = Q[col].T * other
            QE = (1.0 - Q[col].T) * other
            base_a = c_lq * QL.sum(axis=0)
            base_b = np.zeros(rows.size)
            if self.q_far and self.n_out:
                base_a = base_a + c_lq * qbar * self.n_out
                base_b = -2.0 * c_lq * qbar * self.acc1[rows]
                if p.method == "mul":
                    base_a = base_a + c_eq * (1.0 - qbar) * self.acc2[rows]
            st.update(QL=c_lq * QL, QE=c_eq * QE, qa=base_a, qb=base_b)
            if p.method == "min":
                st["Mq"] = np.stack([m[rows] for m in self.masks])      # n x nodes
        return st

    def _fast_sweep(self, st):
        """One synchronous update of every active candidate from the current iterate (PU)."""
        p = self.params
        mul = p.method == "mul"
        PU = st["PU"]
        pC = PU[st["col"], st["loc"]]
        sC = st["shat"]
        a = np.ones(pC.size)
        b = -2.0 * sC
        if self.side is not None:
            cl, ce = self.side.c_loop, self.side.c_excl
            for (j, rows, sl), terms in zip(st["cols"], st["parts"]):
                loop, excl, DC, WC = terms[:4]
                pj, sj = pC[sl], sC[sl]
                a[sl] += cl * self.side.rowsum[rows]
                b[sl] += -2.0 * cl * (loop + DC @ (pj - sj))
                if mul:
                    a[sl] += ce * (excl + WC @ (pj * pj - sj * sj))
                else:
                    a[sl] += ce * (WC * (pj[:, None] < pj[None, :])).sum(axis=1)
        if st["use_q"]:
            Pq = PU[:, st["loc"]]                                         # n x nodes
            a += st["qa"]
            b += st["qb"] - 2.0 * (st["QL"] * Pq).sum(axis=0)
            if mul:
                a += (st["QE"] * (Pq * Pq)).sum(axis=0)
            else:
                a += (st["QE"] * ((pC[None, :] < Pq) & st["Mq"])).sum(axis=0)
        if self.w > 0:
            vals = PU.ravel()[st["lidx"]] * st["lok"]                     # nodes x L x S
            tot = vals.sum(axis=1)
            if p.seq_target == "mean":
                tot = tot / np.maximum(st["lcnt"], 1.0)
            a += self.w
            b += -2.0 * self.w * tot.max(axis=1)
        return -b / (2.0 * a)
