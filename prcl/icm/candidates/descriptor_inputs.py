"""The problem from descriptors X_db, X_q (phase 2; S, S_db, S_q never formed): one streaming
pass of GEMM blocks, the Gram ranges, the frozen sums in low-rank form (the per-node dot
products on the device) or accumulated during the pass, and each side as pair weights or as
its descriptors, split in two where its segments are very unequal.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg.blas import sgemm

from ...baselines.contrast import minmax
from ...errors import InputError
from ...memory import SLACK_FLOATS, _alloc
from ...params import Params
from ..moments import contract, third_moment, third_moment_flops
from .defines import KERNEL_FILE
from .problem import Problem, SideData, _side_used, _tick
from .stream import BLOCK_FLOATS, _Pass, _affine, _range_of

#: Rows per chunk of the pass's float32 GEMMs that accumulate over the database axis (each
#: chunk's result is added in float64).
ROW_CHUNK = 1 << 14
#: Blocks whose float32 query-axis accumulations are summed before adding them in float64.
FLUSH_BLOCKS = 8
#: Pair weights of one side at most (bytes); beyond, or where the descriptors are cheaper, a
#: side with descriptors uses prcl_cand_lowrank.
PAIR_BYTES = 1 << 30



def gram_range(handle, X: np.ndarray):
    """(min, max) of X X^T, diagonal included (SPEC 1 on S_db = X X^T): float32 GEMM blocks of
    the upper block triangle written into a mapped device buffer, each reduced there
    (contrast.minmax: every core, one read) instead of two numpy passes."""
    lo, hi = math.inf, -math.inf
    n = X.shape[0]
    block = max(1, min(1024, BLOCK_FLOATS // n))
    cl = handle.cl
    buf = _alloc(handle, block * n + SLACK_FLOATS)
    try:
        for r0 in range(0, n, block):
            r1 = min(n, r0 + block)
            m = (r1 - r0) * (n - r0)
            view, _ = cl.enqueue_map_buffer(handle.queue, buf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                            0, (m,), np.float32)
            np.matmul(X[r0:r1], X[r0:].T, out=view.reshape(r1 - r0, n - r0))
            view.base.release(handle.queue)
            a, b = minmax(handle, buf, m)
            lo, hi = min(lo, a), max(hi, b)
    finally:
        buf.release()
    return lo, hi


#: build_descriptors(sides=): how a side's candidate sums are formed ("auto": pairs where
#: cheaper and within PAIR_BYTES, else the descriptors)
SIDE_KINDS = ("auto", "pairs", "lowrank")


#: build_descriptors(moment=): how `mul`'s exclusion sums over the frozen nodes are formed
#: ("accumulate": GEMMs on each block's (T - c0)^2, 4 M N d flops; "tensor": the third-moment
#: tensor of the descriptors, prcl.icm.moments, 2 e^3 (M + N) per side; "auto": the cheaper)
MOMENT_KINDS = ("auto", "accumulate", "tensor")


def tensor_cheaper(M: int, N: int, d: int) -> bool:
    """The third-moment route costs fewer flops than the pass's accumulations (both sides)."""
    return 2 * third_moment_flops(M, N, d) < 4 * M * N * (d + 1)


def build_descriptors(handle, A, B, kind, value, params: Params, block=None,
                      sides: str = "auto", vec=None, moment: str = "auto") -> Problem:
    """The problem from row-normalised float32 descriptors A (M x d) and B (N x d): one pass of
    GEMM blocks X_db X_q[J]^T; the frozen sums low-rank (enhance=None) or accumulated. block:
    columns per block of the pass; sides: SIDE_KINDS.

    The frozen sums at node (i, j), with S_hat = (T - lo) sc, D = (A A^T - lo_d) / s_d:
      sum_{k != i} D_ik s_kj = (a_i . V_j - lo_d c_j) / s_d - g_i s_ij,
      V_j = sum_k a_k s_kj = sc (G_d b_j - lo sum_k a_k) (G_d = A^T A; accumulated for enhance=),
      sum_{k != i} (1 - D_ik) s_kj^2 = (c2_j - s_ij^2) - ((a_i . V2_j - lo_d c2_j) / s_d - g_i s_ij^2),
      V2_j = sum_k a_k s_kj^2 (accumulated); the query side alike along the rows with B.
    V, V2 are formed (centred, float64) per column and the per-node dot products a_i . V_j run
    on the device (prcl_cand_dots)."""
    if sides not in SIDE_KINDS:
        raise InputError(f"sides must be one of {', '.join(SIDE_KINDS)}, got {sides!r}")
    if moment not in MOMENT_KINDS:
        raise InputError(f"moment must be one of {', '.join(MOMENT_KINDS)}, got {moment!r}")
    M, d = A.shape
    N = B.shape[0]
    timings = {}
    mul = params.method == "mul"
    c_loop_db, c_excl_db = params.w_loop_db / (M - 1), params.w_excl_db / (M - 1)
    c_loop_q, c_excl_q = params.w_loop_q / (N - 1), params.w_excl_q / (N - 1)
    db_loop, db_sq = c_loop_db > 0, mul and c_excl_db > 0
    q_loop, q_sq = c_loop_q > 0, mul and c_excl_q > 0
    need_sq = db_sq or q_sq
    need_lin = params.enhance is not None and (db_loop or q_loop or need_sq)
    # `mul`'s exclusion sums from the third moments where cheaper (T = S itself: enhance=None)
    tensor = need_sq and params.enhance is None and (
        moment == "tensor" or (moment == "auto" and tensor_cheaper(M, N, d)))
    acc = _Accumulator(A, B, need_lin, need_sq and not tensor)

    def fill(c0, c1, out):
        np.matmul(A, B[c0:c1].T, out=out)

    ps = _Pass(handle, M, N, params, kind, value, fill, block, vec)
    indptr, rows, traw, lraw = ps.run(acc if (need_lin or (need_sq and not tensor)) else None)
    acc.finish()
    timings.update(ps.timings)
    t = time.perf_counter()
    prob = Problem(M, N, indptr, rows, ps.K)
    what = ("S = X_db X_q^T" if params.enhance is None else
            {"contrast": "S after contrast enhancement (-DD)", "seqslam": "seqslam(S)"}[params.enhance])
    lo, sc = _range_of(ps.tmin, ps.tmax, params.normalize or params.enhance is not None, what)
    _affine(prob, traw, lraw, lo, sc)
    # the Gram ranges (SPEC 1 on S_db = X_db X_db^T, S_q = X_q X_q^T): blocked passes
    if params.normalize:
        lo_d, hi_d = gram_range(handle, A)
        lo_q, hi_q = gram_range(handle, B)
        for l_, h_, nm in ((lo_d, hi_d, "X_db"), (lo_q, hi_q, "X_q")):
            if h_ == l_:
                raise InputError(f"{nm} {nm}^T is constant (every value is {l_:g}): it cannot be "
                                 "min-max normalised (are all descriptors identical?)")
        s_d, s_q = hi_d - lo_d, hi_q - lo_q
    else:
        lo_d, s_d, lo_q, s_q = 0.0, 1.0, 0.0, 1.0
    t = _tick(timings, "pass: Gram ranges", t)
    A64, B64 = A.astype(np.float64), B.astype(np.float64)
    asum, bsum = A64.sum(axis=0), B64.sum(axis=0)
    g_d = (np.einsum("ij,ij->i", A64, A64) - lo_d) / s_d
    g_q = (np.einsum("ij,ij->i", B64, B64) - lo_q) / s_q
    rs_d = (A64 @ asum - M * lo_d) / s_d - g_d
    rs_q = (B64 @ bsum - N * lo_q) / s_q - g_q
    r, c, x = prob.rows, prob.cols, prob.shat
    prob.nbase = x.copy()
    prob.dbase = 1.0 + c_loop_db * rs_d[r] + c_loop_q * rs_q[c]
    dots = _Dots(handle, r, c)
    # S_hat-space sums per column (database side) and per row (query side), centred: the
    # accumulator's centre c0 (T - c0 accumulated), delta = lo - c0
    for side_loop, side_sq, X64, Y64, X32, Y32, xsum, n_side, lo_s, s_s, gs, cl_, ce_, by_col, accs in (
            (db_loop, db_sq, A64, B64, A, B, asum, M, lo_d, s_d, g_d, c_loop_db, c_excl_db, True,
             (acc.V, acc.V2)),
            (q_loop, q_sq, B64, A64, B, A, bsum, N, lo_q, s_q, g_q, c_loop_q, c_excl_q, False,
             (acc.U, acc.U2))):
        if not (side_loop or side_sq):
            continue
        seg_idx, mem_idx = (c, r) if by_col else (r, c)     # the sum's index, the node's own image
        # V1[k] = sum over the side of x_m (T_m,k - lo) and its count column (T space, centred)
        if params.enhance is None:
            Gm = X64.T @ X64
            V1 = np.empty((Y64.shape[0], X64.shape[1] + 1))
            V1[:, :-1] = Y64 @ Gm - lo * xsum[None, :]
            V1[:, -1] = Y64 @ xsum - n_side * lo
        else:
            V1 = accs[0] - (lo - acc.c0) * acc.count_row(xsum, n_side)[None, :]
        own = mem_idx
        if side_loop:
            dv = dots(X64, own, V1[:, :-1], seg_idx)          # x_i . sum_k x_k (T_kj - lo)
            F = (sc * dv - lo_s * sc * V1[seg_idx, -1]) / s_s - gs[own] * x
            prob.nbase += cl_ * F
        if side_sq and tensor:
            # V2[k] = sum over the side of [x_m, 1] (T_m,k - lo)^2 from the side's third moments
            t = _tick(timings, "precompute: frozen sums", t)
            V2 = np.empty((Y32.shape[0], X32.shape[1] + 1))
            contract(third_moment(X32, 1.0), Y32, -lo, out=V2)
            t = _tick(timings, "pass: third moments", t)
        elif side_sq:
            delta = lo - acc.c0
            if params.enhance is None:
                V1c = V1 + (lo - acc.c0) * acc.count_row(xsum, n_side)[None, :]   # centred at c0
            else:
                V1c = accs[0]
            V2 = accs[1] - 2.0 * delta * V1c + delta * delta * acc.count_row(xsum, n_side)[None, :]
        if side_sq:
            dv2 = dots(X64, own, V2[:, :-1], seg_idx)         # x_i . sum_k x_k (T_kj - lo)^2
            c2 = sc * sc * V2[seg_idx, -1]
            E = (c2 - x * x) - ((sc * sc * dv2 - lo_s * c2) / s_s - gs[own] * x * x)
            prob.dbase += ce_ * E
    dots.release()
    t = _tick(timings, "precompute: frozen sums", t)
    acc.release()
    side = SideData("db", prob.indptr, None, prob.rows, c_loop_db, c_excl_db)
    if _side_used(side):
        _descriptor_side(side, A, lo_d, s_d, sides)
        prob.db = side
    segptr, order, ucols = prob.row_side_order()
    side = SideData("query", segptr, order, ucols, c_loop_q, c_excl_q)
    if _side_used(side):
        prob.q = side
        parts = _split_side(side, B.shape[1]) if sides == "auto" else None
        if parts is None:
            _descriptor_side(side, B, lo_q, s_q, sides)
        else:
            prob.q_parts = parts
            _descriptor_side(parts[0], B, lo_q, s_q, "pairs")
            _descriptor_side(parts[1], B, lo_q, s_q, "lowrank")
    _tick(timings, "precompute: sides", t)
    prob.timings = timings
    return prob


def _padded(X) -> np.ndarray:
    """X as float32 rows of a whole number of float8 vectors (zero-padded)."""
    d = X.shape[1]
    dv = max(1, -(-d // 8))
    out = np.zeros((X.shape[0], 8 * dv), dtype=np.float32)
    out[:, :d] = X
    return out


class _Dots:
    """out[n] = X[xi[n]] . Y[yi[n]] for every node on the device (prcl_cand_dots, float32)."""

    def __init__(self, handle, rows, cols):
        cl = handle.cl
        self.h = handle
        self.n = rows.size
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        self.idx = {}
        for name, a in (("rows", rows), ("cols", cols)):
            host = np.ascontiguousarray(a, dtype=np.int32) if a.size else np.zeros(1, np.int32)
            self.idx[id(a)] = cl.Buffer(handle.context, ro, hostbuf=host)
        self.out = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4 * max(1, self.n))

    def __call__(self, X, xi, Y, yi) -> np.ndarray:
        if self.n == 0:
            return np.zeros(0)
        cl, h = self.h.cl, self.h
        Xp, Yp = _padded(X), _padded(Y)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        bx = cl.Buffer(h.context, ro, hostbuf=Xp)
        by = cl.Buffer(h.context, ro, hostbuf=Yp)
        try:
            k = h.launcher(KERNEL_FILE, "prcl_cand_dots", {"PRCL_SETUP_DV": Xp.shape[1] // 8},
                           "ibbbbb")
            k((self.n,), self.n, self.idx[id(xi)], self.idx[id(yi)], bx, by, self.out)
            out = np.empty(self.n, dtype=np.float32)
            cl.enqueue_copy(h.queue, out, self.out)
        finally:
            bx.release()
            by.release()
        return out.astype(np.float64)

    def release(self):
        for b in self.idx.values():
            b.release()
        self.out.release()


def _split_side(side: SideData, d: int):
    """(pairs part, low-rank part) of a side whose segments are very unequal (the query side's
    hub rows: a database image among the candidates of thousands of queries): pair weights for
    the segments of at most n_max members, the descriptors for the longer ones, n_max the
    largest size <= 2 d (a pair sum costs n per member, the descriptors' 4 d) whose weights fit
    PAIR_BYTES. None where one kind suits every segment."""
    n = side.sizes
    if n.size == 0 or n.max() <= 2 * d and 4 * side.pairs <= PAIR_BYTES:
        return None
    sizes = np.sort(n[n > 0])
    fits = np.cumsum(sizes.astype(np.float64) ** 2) * 4 <= PAIR_BYTES
    ok = sizes[fits & (sizes <= 2 * d)]
    if ok.size == 0:
        return None
    n_max = int(ok.max())
    small = n <= n_max
    if small.all() or not small.any():
        return None
    pos_seg = np.repeat(np.arange(n.size), n)
    parts = []
    for keep, name in ((small, "query (rows of <= %d)" % n_max), (~small, "query (rows of > %d)" % n_max)):
        segs = np.flatnonzero(keep & (n > 0))
        at = keep[pos_seg]
        segptr = np.zeros(segs.size + 1, dtype=np.int64)
        np.cumsum(n[segs], out=segptr[1:])
        parts.append(SideData(name, segptr, side.members[at], side.uidx[at], side.c_loop,
                              side.c_excl))
    return parts


def _descriptor_side(side: SideData, X, lo, s, sides="auto"):
    """Pair weights (made on the device from X) where they are cheaper than the descriptors
    and fit PAIR_BYTES, else the low-rank form (sides: SIDE_KINDS)."""
    nnz = int(side.segptr[-1])
    cheaper = 4 * side.pairs <= PAIR_BYTES and side.pairs <= nnz * X.shape[1]
    side.set_lowrank(X, lo, s)
    if sides == "pairs" or (sides == "auto" and cheaper):
        side.kind = "pairs"                    # W from X on the device (prcl_cand_pairw)
        n = side.sizes
        side.wptr = np.zeros(n.size + 1, dtype=np.int64)
        np.cumsum(n * n, out=side.wptr[1:])


class _Accumulator:
    """The pass's sums that are not low-rank, in T space centred at c0 (the first block's
    minimum, so that (T - c0)^2 keeps its precision), from descriptors A (M x d), B (N x d):
    V2 = [A, 1]^T (T - c0)^2 (N x (d + 1), by column), U2 = (T - c0)^2 [B, 1] (M x (d + 1)); with
    enhance= also V = [A, 1]^T (T - c0) and U = (T - c0) [B, 1]. float32 GEMMs, added in float64
    (database axis in ROW_CHUNK rows, query axis every FLUSH_BLOCKS blocks)."""

    def __init__(self, A, B, lin, sq):
        M, d = A.shape
        N = B.shape[0]
        self.lin, self.sq = lin, sq
        self.c0 = 0.0
        self._centred = False
        self.A1 = np.hstack([A, np.ones((M, 1), dtype=np.float32)]) if (lin or sq) else None
        self.B1 = np.hstack([B, np.ones((N, 1), dtype=np.float32)]) if (lin or sq) else None
        self.V = np.zeros((N, d + 1)) if lin else None
        self.U = np.zeros((M, d + 1)) if lin else None
        self.V2 = np.zeros((N, d + 1)) if sq else None
        self.U2 = np.zeros((M, d + 1)) if sq else None
        self._u32 = np.zeros((M, d + 1), dtype=np.float32) if lin else None
        self._u232 = np.zeros((M, d + 1), dtype=np.float32) if sq else None
        self._blocks = 0

    @staticmethod
    def count_row(xsum, n):
        """[sum of the side's descriptors, n]: what a constant 1 in T accumulates to."""
        return np.append(xsum, n)

    @property
    def centred(self) -> bool:
        return self._centred

    def set_centre(self, c0: float):
        self.c0, self._centred = float(c0), True

    def add(self, X1, X2, j0, j1):
        """A block's T - c0 (X1, lin) and (T - c0)^2 (X2, sq), M x (j1 - j0) each."""
        for on, X, V, U32 in ((self.lin, X1, self.V, self._u32), (self.sq, X2, self.V2, self._u232)):
            if not on:
                continue
            for r0 in range(0, X.shape[0], ROW_CHUNK):
                V[j0:j1] += (X[r0:r0 + ROW_CHUNK].T @ self.A1[r0:r0 + ROW_CHUNK])
            # U32 += X B1[J] in place (BLAS beta = 1 on the transposed, Fortran-ordered view:
            # no M x (d + 1) temporary per block)
            out = sgemm(1.0, self.B1[j0:j1].T, X.T, beta=1.0, c=U32.T, overwrite_c=1)
            if not np.shares_memory(out, U32):         # pragma: no cover - a copying BLAS
                U32[...] = out.T
        self._blocks += 1
        if self._blocks % FLUSH_BLOCKS == 0:
            self._flush()

    def _flush(self):
        for U, U32 in ((self.U, self._u32), (self.U2, self._u232)):
            if U is not None:
                U += U32
                U32[...] = 0.0

    def finish(self):
        self._flush()

    def release(self):
        self.V = self.U = self.V2 = self.U2 = self._u32 = self._u232 = None
        self.A1 = self.B1 = None
