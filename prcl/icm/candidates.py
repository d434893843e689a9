"""Candidate (sparse) ICM, SPEC.md section 9: ``prcl.optimize(..., candidates=K)`` and
``prcl.optimize_descriptors(..., candidates=K)``. Only the candidate nodes are variables; every
other node keeps S_hat for ever, and still enters every sum and every line with it.

Never an M x N buffer. Three phases:

1. **The streaming pass** over S in column blocks (from descriptors: GEMM blocks X_db X_q[J]^T
   into a mapped device buffer; a block carries the halo columns of SeqConv's lines, its
   columns laid out on whole float8 vectors): SeqConv(T) of the block's own columns runs on the
   device (prcl_cand_seqconv: the lines' shared positions summed once) and a device scan
   (prcl_cand_topk) picks every column's K best rows of T and of SeqConv(T) (ties to the lower
   row) and T's min / max; the host keeps their union; prcl_cand_lines takes T at the
   candidates and the raw line sums through them. From descriptors the sums that are not
   low-rank ([X_db, 1]^T (T - c0)^2 and (T - c0)^2 [X_q, 1] for `mul`; with enhance= also the
   linear ones) are float32 GEMMs on the centred block (prcl_cand_square), added in float64.
   T is S, or with ``enhance=`` the column-local z-score (contrast) / its SeqConv (seqslam),
   whose global normalisation norm(T) = S_hat is an affine map with a positive scale: it
   commutes with the ranking, the line means and every sum, so one pass suffices (the affine
   map is applied afterwards). The Gram ranges (SPEC 1 on S_db, S_q) are one more blocked GEMM
   pass per side. From dense S_db / S_q (where no descriptors exist) a second pass computes the
   frozen sums with GEMM blocks (S_db S_hat[:, J], S_hat[I, :] S_q^T).
2. **Precomputed per candidate node** (float64 on the host; the per-node dot products on the
   device, prcl_cand_dots): nbase = s_hat + the loop factors' sums over all nodes at s_hat,
   dbase = 1 + the loop row sums + the `mul` exclusion sums over all nodes at s_hat, the line
   sums of s_hat for each slope, and the references of its lines to other candidates
   (prcl_cand_refs). From descriptors the full sums are low-rank:
   sum_{k != i} D_ik s_kj = (x_i . sum_k x_k s_kj - lo c_j) / s - g_i s_ij, with
   sum_k x_k s_kj = sc (G_db x_q,j - lo sum_k x_k) (G_db = X_db^T X_db) for S_hat = norm(X_db X_q^T).
3. **Each iteration** touches only the candidates (kernels/candidates.cl): y = p - s_hat,
   y2 = p^2 - s_hat^2; the database side sums over each column's candidates, the query side over
   each row's, either from stored pair weights (prcl_cand_pairs, float8 vectors: a segment of n
   nodes costs n per node; weights made on the device from descriptors, prcl_cand_pairw) or
   from the side's descriptors (prcl_cand_lowrank: ~4 d per node, two reads of its descriptor;
   `min` keeps each segment sorted by p, insertion sort from the last order). The query side
   is split where rows are very unequal (hub rows: a database image among thousands of
   queries' candidates): pairs for rows of <= n_max candidates, descriptors for the rest. Then
   the update with the lines (23 distinct positions for L = 11, loaded once) and delta = max
   over the candidates. Work per iteration O(sum_j n_j^2 + sum_i min(r_i^2, 4 d r_i) + 55 nnz).

The float64 reference is prcl/reference/candidates.py (masked dense); backend="numpy" runs it.
"""
from __future__ import annotations

import math
import time
import warnings

import numpy as np
from scipy.linalg.blas import sgemm

from ..baselines.contrast import minmax, new_matrix, seq_affine, zscore
from ..device import get_handle
from ..errors import DeviceMemoryError, InputError
from ..eval.sparse import SparseResult
from ..memory import SLACK_FLOATS, _alloc, available_host_memory
from ..params import SEQSLAM_R, Params
from ..reference import icm as reference
from ..reference.baselines import enhanced
from ..reference.candidates import (CandidateReferenceStepper, candidate_mask, lists_mask,
                                    resolve_candidates)
from ..seqlines import line_offsets
from ..validate import (AsymmetryWarning, as_matrix, check_backend, check_inputs,
                        descriptor_pair, min_max_finite, normalization, warn_if_asymmetric)
from .loop import run_icm
from .moments import contract, third_moment, third_moment_flops

KERNEL_FILE = "candidates.cl"

#: Floats per block buffer of the streaming pass (M x block columns; 128 MB: 320 columns at
#: M = 100,000; 640 measured no faster there, the top-K scan slower on wider rows).
BLOCK_FLOATS = 1 << 25
#: Block columns are laid out on multiples of this many floats (one float8 vector).
ALIGN = 8
#: At most this many columns per block.
MAX_BLOCK = 1024
#: Nodes per chunk of the host's per-node gathers (bounds their temporaries).
NODE_CHUNK = 1 << 15
#: Rows per chunk of the pass's float32 GEMMs that accumulate over the database axis (each
#: chunk's result is added in float64).
ROW_CHUNK = 1 << 14
#: Blocks whose float32 query-axis accumulations are summed before adding them in float64.
FLUSH_BLOCKS = 8
#: Columns per work-item of the pass's kernels on CPU devices (one float vector; 1 on GPUs,
#: where neighbouring work-items read neighbouring columns).
CPU_VEC = 8
#: prcl_cand_topk on PoCL CPU devices: prefetch the row this many rows ahead (27,600 x 1,034
#: block: 0.29 -> 0.18 s; 16, 32 no better; float16 columns per work-item no better).
TOPK_PREFETCH = 8
#: Work-items (segments) per work-group of prcl_cand_lowrank on CPU devices.
LOWRANK_GROUP = 1
#: Pair weights of one side at most (bytes); beyond, or where the descriptors are cheaper, a
#: side with descriptors uses prcl_cand_lowrank.
PAIR_BYTES = 1 << 30
#: Floats per chunk when pair weights are built (stacked segment blocks of one size).
PAIR_CHUNK = 1 << 22


# ------------------------------------------------------------------------------ entry points


def optimize_candidates(S, S_db, S_q, candidates, params: Params, *, backend="opencl",
                        device=None, progress=None) -> SparseResult:
    """SPEC 9 on dense inputs (prcl.optimize(..., candidates=...) dispatches here)."""
    check_backend(backend, progress)
    _check_params(params)
    S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
    kind, value = resolve_candidates(candidates, M, N)
    t0 = time.perf_counter()
    for A, name in ((S_db, "S_db"), (S_q, "S_q")):
        if A is not None:
            warn_if_asymmetric(A, name, stacklevel=4)
    if backend == "numpy":
        return _reference_run(S, S_db, S_q, kind, value, params, progress, t0)
    handle = get_handle(device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AsymmetryWarning)
        prob = build_dense(handle, S, S_db, S_q, kind, value, params)
    return _device_run(handle, prob, params, progress, t0)


def optimize_descriptors_candidates(X_db, X_q, candidates, params: Params, *, backend="opencl",
                                    device=None, progress=None, mode="lowrank") -> SparseResult:
    """SPEC 9 from descriptors X_db (M x d), X_q (N x d), rows L2-normalised: S = X_db X_q^T,
    S_db = X_db X_db^T, S_q = X_q X_q^T, never formed (prcl.optimize_descriptors dispatches
    here). mode="dense" (and backend="numpy") forms them and runs the dense-input path."""
    check_backend(backend, progress)
    _check_params(params)
    if mode not in ("lowrank", "dense"):
        raise InputError(f"mode must be one of lowrank, dense, got {mode!r}")
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    M, N = A.shape[0], B.shape[0]
    if mode == "dense" or backend == "numpy":
        return optimize_candidates(A @ B.T, A @ A.T, B @ B.T, candidates, params, backend=backend,
                                   device=device, progress=progress)
    kind, value = resolve_candidates(candidates, M, N)
    t0 = time.perf_counter()
    handle = get_handle(device)
    prob = build_descriptors(handle, A, B, kind, value, params)
    return _device_run(handle, prob, params, progress, t0)


def _check_params(params: Params):
    if params.storage == "half":
        raise InputError("storage='half' is how the dense path holds S_db / S_q on the device; "
                         "candidate ICM stores per-candidate weights in float32: use "
                         "storage='float'")


def _sparse_result(shape, arrays, run, backend, device, params, t0, K, timings=None):
    iterations, converged, w, backoffs, delta = run
    indptr, rows, values = arrays
    return SparseResult(shape=shape, indptr=indptr, rows=rows, values=values,
                        iterations=iterations, converged=converged, w_seq=w, backoffs=backoffs,
                        delta=delta, backend=backend, device=device,
                        seconds=time.perf_counter() - t0, params=params.as_dict(),
                        timings=dict(timings or {}), K=K)


def _reference_run(S, S_db, S_q, kind, value, params, progress, t0) -> SparseResult:
    """backend="numpy": the float64 reference (masked dense, prcl.reference.candidates)."""

    def prep(X, name):
        if X is None:
            return None
        min_max_finite(X, name)
        return reference.normalize(X, name) if params.normalize else np.asarray(X, dtype=np.float64)

    if params.enhance is not None:
        min_max_finite(S, "S")
        S_hat = enhanced(S, params.enhance, params.L, params.causal)
    else:
        S_hat = prep(S, "S")
    M = S_hat.shape[0]
    mask = (candidate_mask(S_hat, value, params.L, params.causal) if kind == "k"
            else lists_mask(value, M))
    stepper = CandidateReferenceStepper(S_hat, prep(S_db, "S_db"), prep(S_q, "S_q"), mask, params)
    try:
        run = run_icm(stepper, params, progress)
        arrays = stepper.result()
    finally:
        stepper.close()
    return _sparse_result(S_hat.shape, arrays, run, "numpy", stepper.name, params, t0,
                          value if kind == "k" else None)


def run_problem(handle, prob, params, progress=None, t0=None) -> SparseResult:
    """Run a built Problem (build_dense / build_descriptors) on the device."""
    return _device_run(handle, prob, params, progress, time.perf_counter() if t0 is None else t0)


def _device_run(handle, prob, params, progress, t0) -> SparseResult:
    stepper = CandidateStepper(handle, prob, params)
    try:
        run = run_icm(stepper, params, progress)
        arrays = stepper.result()
    finally:
        stepper.close()
    timings = dict(prob.timings)
    timings["iterations"] = stepper.seconds
    return _sparse_result((prob.M, prob.N), arrays, run, "opencl",
                          f"{handle.description}; candidates ({prob.describe()})", params, t0,
                          prob.K, timings)


# ---------------------------------------------------------------------------- line geometry


def line_positions(L: int, causal: bool):
    """SeqConv's lines as distinct positions: (pr, pc, pos, member) with position u at row
    offset pr[u] and column offset pc[u], sample t of slope s at position pos[s, t], and
    member[u, s] = 1 where position u lies on slope s's line."""
    dcol, drow = line_offsets(L, causal)
    index, pr, pc = {}, [], []
    pos = np.empty(drow.shape, dtype=np.int64)
    for s in range(drow.shape[0]):
        for t in range(dcol.shape[0]):
            key = (int(drow[s, t]), int(dcol[t]))
            if key not in index:
                index[key] = len(pr)
                pr.append(key[0])
                pc.append(key[1])
            pos[s, t] = index[key]
    member = np.zeros((len(pr), drow.shape[0]))
    for s in range(drow.shape[0]):
        member[pos[s], s] = 1.0
    return np.array(pr, dtype=np.int64), np.array(pc, dtype=np.int64), pos, member


def _table(a) -> str:
    return "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"


def shared_lines(pos):
    """(core, rest): the positions on every slope's line, and for each distinct line (equal
    slopes merged) its other positions, padded with -1 to one length."""
    sets = []
    for row in pos:
        p = tuple(sorted(int(u) for u in row))
        if p not in sets:
            sets.append(p)
    core = sorted(set.intersection(*(set(p) for p in sets)))
    rest = [[u for u in p if u not in core] for p in sets]
    width = max(1, max(len(r) for r in rest))
    return core, [r + [-1] * (width - len(r)) for r in rest]


def line_defines(L: int, causal: bool) -> dict:
    pr, pc, pos, _ = line_positions(L, causal)
    core, rest = shared_lines(pos)
    assert core, "every line holds its node (d = 0, o = 0)"
    shared = {"PRCL_CAND_NCORE": len(core), "PRCL_CAND_CORE": _table(core),
              "PRCL_CAND_NSL": len(rest), "PRCL_CAND_NREST": len(rest[0]),
              "PRCL_CAND_REST": _table(rest)}
    return {"PRCL_CAND_U": len(pr), "PRCL_CAND_S": pos.shape[0], "PRCL_CAND_L": pos.shape[1],
            "PRCL_CAND_PR": _table(pr), "PRCL_CAND_PC": _table(pc), "PRCL_CAND_POS": _table(pos),
            "PRCL_CAND_RMIN": int(pr.min()), "PRCL_CAND_RMAX": int(pr.max()),
            "PRCL_CAND_CMIN": int(pc.min()), "PRCL_CAND_CMAX": int(pc.max()), **shared}


# ----------------------------------------------------------------------------- the problem


class SideData:
    """One side's segments on the host: the database side's segments are the columns (members
    in node order), the query side's the rows. kind "pairs": W (float32, n x n per segment,
    zero diagonal) at wptr; kind "lowrank": the side's descriptors X, gself, lo, s."""

    def __init__(self, name, segptr, members, uidx, c_loop, c_excl):
        self.name = name
        self.segptr = segptr.astype(np.int64)
        self.members = members               # None: the identity (node order)
        self.uidx = uidx.astype(np.int64)    # which image of the side each member is
        self.c_loop, self.c_excl = float(c_loop), float(c_excl)
        self.kind = None
        self.W = self.wptr = self.X = self.gself = None
        self.lo, self.s = 0.0, 1.0

    @property
    def sizes(self):
        return np.diff(self.segptr)

    @property
    def pairs(self) -> int:
        n = self.sizes
        return int(np.sum(n * n))

    def set_pairs(self, weight, width: int = 0):
        """Pair weights from weight(idx) -> (c, n, n) (c segments of n members, idx c x n;
        width: floats per member that weight() reads, which bounds the chunks too)."""
        n = self.sizes
        self.wptr = np.zeros(n.size + 1, dtype=np.int64)
        np.cumsum(n * n, out=self.wptr[1:])
        W = np.empty(int(self.wptr[-1]), dtype=np.float32)
        for size in np.unique(n[n > 0]):
            segs = np.flatnonzero(n == size)
            step = max(1, PAIR_CHUNK // (size * max(size, width)))
            ar = np.arange(size)
            for c0 in range(0, segs.size, step):
                g = segs[c0:c0 + step]
                idx = self.uidx[self.segptr[g][:, None] + ar[None, :]]
                w = np.asarray(weight(idx), dtype=np.float32)
                w[:, ar, ar] = 0.0
                at = self.wptr[g][:, None] + np.arange(size * size)[None, :]
                W[at] = w.reshape(g.size, -1)
        self.kind, self.W = "pairs", W

    def set_lowrank(self, X, lo, s):
        d = X.shape[1]
        dv = max(1, -(-d // 8))
        Xp = np.zeros((X.shape[0], 8 * dv), dtype=np.float32)
        Xp[:, :d] = X
        X64 = X.astype(np.float64)
        self.kind, self.X, self.dv = "lowrank", Xp, dv
        self.lo, self.s = float(lo), float(s)
        self.gself = ((np.einsum("ij,ij->i", X64, X64) - lo) / s).astype(np.float32)


class Problem:
    """What the pass and the precomputation leave for the iterations (host arrays)."""

    def __init__(self, M, N, indptr, rows, K):
        self.M, self.N, self.K = M, N, K
        self.indptr = indptr.astype(np.int64)
        self.rows = rows.astype(np.int64)
        self.cols = np.repeat(np.arange(N, dtype=np.int64), np.diff(self.indptr))
        self.nnz = int(self.indptr[-1])
        self.shat = self.lsum = self.nbase = self.dbase = None
        self.db = self.q = None
        #: the query side in parts (the descriptor path's hybrid: pair weights for rows with
        #: few candidates, the descriptors for the rest); None: the query side is self.q
        self.q_parts = None
        self.timings = {}

    def describe(self) -> str:
        sides = ", ".join(f"{s.name} {s.kind}" for s in self.sides)
        return f"nnz {self.nnz}" + (f"; {sides}" if sides else "")

    @property
    def sides(self) -> list:
        """Every side (or part of one) whose sums run each iteration, the database side first."""
        q = self.q_parts if self.q_parts is not None else ([self.q] if self.q is not None else [])
        return ([self.db] if self.db is not None else []) + q

    def row_side_order(self):
        """(segptr, members, cols) of the nodes ordered by row (then column)."""
        order = np.lexsort((self.cols, self.rows))
        segptr = np.zeros(self.M + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.rows, minlength=self.M), out=segptr[1:])
        return segptr, order, self.cols[order]


def _tick(timings, name, t):
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t
    return time.perf_counter()


# ------------------------------------------------------------------------ the streaming pass


class _Pass:
    """Column blocks of T over the device: the candidates, T at them, their raw line sums, the
    min / max of T; from descriptors the accumulated sums (callbacks on each block)."""

    def __init__(self, handle, M, N, params: Params, kind, value, fill, block=None, vec=None):
        self.h, self.M, self.N, self.p = handle, M, N, params
        #: columns per work-item of the pass kernels (CPU_VEC on CPUs, 1 on GPUs; tests set it)
        self.vec = (CPU_VEC if handle.is_cpu else 1) if vec is None else vec
        self.kind, self.value, self.fill = kind, value, fill
        self.L, self.causal = params.L, params.causal
        self.pr, self.pc, self.pos, self.member = line_positions(params.L, params.causal)
        dcol, drow = line_offsets(params.L, params.causal)
        self.left, self.right = int(-dcol.min()), int(dcol.max())       # SeqConv's column halo
        self.rmax = int(np.abs(drow).max())
        self.enhance = params.enhance
        # seqslam: T = SeqConv(Z) needs the halo twice
        self.extra = (self.left, self.right) if self.enhance == "seqslam" else (0, 0)
        # block columns start on a whole vector (ALIGN floats) where the block does not start
        # at column 0: aligned vector loads in the scans (measured 2x faster at 100k rows)
        self.lpad = -(-(self.left + self.extra[0]) // ALIGN) * ALIGN
        self.rpad = -(-(self.right + self.extra[1]) // ALIGN) * ALIGN + ALIGN
        halo = self.lpad + self.rpad
        if block is None:
            block = int(max(ALIGN, min(MAX_BLOCK, BLOCK_FLOATS // max(M, 1) - halo)))
            block -= block % ALIGN
        self.block = max(1, min(int(block), N))
        self.width = min(N, self.block + halo)
        self.tmin, self.tmax = math.inf, -math.inf
        self.timings = {}
        self.all_rows = kind == "k" and value >= M
        self.K = value if kind == "k" else None

    def run(self, acc=None):
        """Every column block once. acc (the descriptor path's _Accumulator, or None): its
        centre c0 is set from the first block, and each block's centred T - c0 and (T - c0)^2
        of its own columns (made on the device, prcl_cand_square) go to acc.add(X1, X2, j0, j1).
        Returns (indptr, rows, T at the nodes, raw line sums (nodes, 2, slopes) or None)."""
        h, M, N = self.h, self.M, self.N
        cl = h.cl
        bufs = []
        W = self.width
        vec = self.vec
        lines = dict(line_defines(self.L, self.causal), PRCL_TOPK=1, PRCL_VEC=vec)
        if h.is_cpu and h.is_pocl:     # the top-K scan's rows are a page apart (wide blocks)
            lines["PRCL_PREFETCH"] = TOPK_PREFETCH
        S_ = self.pos.shape[0]
        try:
            sbuf = _alloc(h, M * W + SLACK_FLOATS)
            bufs.append(sbuf)
            cl.enqueue_fill_buffer(h.queue, sbuf, np.float32(0), 0, 4 * (M * W + SLACK_FLOATS))
            select = self.kind == "k" and not self.all_rows
            if select:
                K = self.K
                scbuf = new_matrix(h, M, self.block)
                scratch = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * self.block * K)
                           for _ in range(2)]
                mm = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * (self.block + SLACK_FLOATS))
                      for _ in range(2)]
                bufs += [scbuf] + scratch + mm
                k_topk = h.launcher(KERNEL_FILE, "prcl_cand_topk", lines, "iiiiibbbbb",
                                    want=1 if h.is_cpu else 64)
                k_seq = h.launcher(KERNEL_FILE, "prcl_cand_seqconv", lines, "iiiibb")
                host_idx = np.empty(self.block * K, dtype=np.int32)
                host_mm = np.empty(self.block, dtype=np.float32)
            k_lines = h.launcher(KERNEL_FILE, "prcl_cand_lines", lines, "iiibbbbbb")
            if acc is not None:
                sq_def = dict(lines, PRCL_CAND_LIN=int(acc.lin))
                k_square = h.launcher(KERNEL_FILE, "prcl_cand_square", sq_def, "iiiifbbb")
                x2 = _alloc(h, M * self.block + SLACK_FLOATS)
                x1 = _alloc(h, M * self.block + SLACK_FLOATS) if acc.lin else x2
                xbufs = [x1, x2]
                bufs += [x2] + ([x1] if acc.lin else [])
            rows_parts, counts = [], np.zeros(N, dtype=np.int64)
            t_parts, l_parts = [], []
            for j0 in range(0, N, self.block):
                t = time.perf_counter()
                j1 = min(N, j0 + self.block)
                a2 = max(0, j0 - self.lpad)
                b2 = min(N, a2 + -(-(j1 - a2 + self.right + self.extra[1]) // ALIGN) * ALIGN)
                w = b2 - a2
                view, _ = cl.enqueue_map_buffer(h.queue, sbuf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                                0, (M * w,), np.float32)
                self.fill(a2, b2, view.reshape(M, w))
                view.base.release(h.queue)
                t = _tick(self.timings, "pass: S blocks", t)
                tbuf, owned = self._transform(sbuf, w)
                try:
                    if self.enhance:
                        h.queue.finish()
                        t = _tick(self.timings, "pass: enhance", t)
                    nb, c_off = j1 - j0, j0 - a2
                    if select:
                        # SeqConv of the block's own columns (prcl_cand_seqconv: the lines'
                        # shared positions summed once), then one scan of each for the K best
                        # rows (the T scan last: its min / max)
                        k_seq((-(-nb // vec), M), M, w, c_off, nb, tbuf, scbuf)
                        picks = []
                        for src, ld_, off in ((scbuf, nb, 0), (tbuf, w, c_off)):
                            k_topk((-(-nb // vec),), M, ld_, off, nb, K, src, *scratch, *mm)
                            cl.enqueue_copy(h.queue, host_idx[:nb * K], scratch[1])
                            picks.append(host_idx[:nb * K].reshape(nb, K).astype(np.int64))
                        cl.enqueue_copy(h.queue, host_mm[:nb], mm[0])
                        self.tmin = min(self.tmin, float(host_mm[:nb].min()))
                        cl.enqueue_copy(h.queue, host_mm[:nb], mm[1])
                        self.tmax = max(self.tmax, float(host_mm[:nb].max()))
                        t = _tick(self.timings, "pass: SeqConv + top-K (device)", t)
                        rows_blk, cnt = _union(picks[0], picks[1])
                    else:
                        mapped, _ = cl.enqueue_map_buffer(h.queue, tbuf, cl.map_flags.READ, 0,
                                                          (M * w,), np.float32)
                        TJ = mapped.reshape(M, w)[:, c_off:c_off + nb]
                        self.tmin = min(self.tmin, float(TJ.min()))
                        self.tmax = max(self.tmax, float(TJ.max()))
                        del TJ
                        mapped.base.release(h.queue)
                        if self.all_rows:
                            rows_blk = np.tile(np.arange(M, dtype=np.int64), nb)
                            cnt = np.full(nb, M, dtype=np.int64)
                        else:
                            rows_blk, cnt = _lists_rows(self.value[j0:j1])
                        t = _tick(self.timings, "pass: min / max", t)
                    counts[j0:j1] = cnt
                    rows_parts.append(rows_blk)
                    t_parts.append(self._gather(k_lines, tbuf, w, rows_blk, cnt, c_off, l_parts))
                    t = _tick(self.timings, "pass: gathers", t)
                    if acc is not None:
                        if not acc.centred:
                            acc.set_centre(self.tmin)
                        k_square((-(-nb // vec), M), M, w, c_off, nb, np.float32(acc.c0), tbuf,
                                 *xbufs)
                        maps = [cl.enqueue_map_buffer(h.queue, xb, cl.map_flags.READ, 0, (M * nb,),
                                                      np.float32)[0]
                                for xb in ([x1, x2] if acc.lin else [x2])]
                        if not acc.lin:
                            maps = [maps[0], maps[0]]
                        try:
                            acc.add(maps[0].reshape(M, nb) if acc.lin else None,
                                    maps[1].reshape(M, nb) if acc.sq else None, j0, j1)
                        finally:
                            for m_ in (maps if acc.lin else maps[:1]):
                                m_.base.release(h.queue)
                        t = _tick(self.timings, "pass: accumulations", t)
                finally:
                    if owned:
                        tbuf.release()
            indptr = np.zeros(N + 1, dtype=np.int64)
            np.cumsum(counts, out=indptr[1:])
            rows = np.concatenate(rows_parts) if rows_parts else np.zeros(0, dtype=np.int64)
            traw = np.concatenate(t_parts) if t_parts else np.zeros(0)
            lraw = (np.concatenate(l_parts) if l_parts else np.zeros((0, 2, S_))) \
                if self.p.seq else None
            return indptr, rows, traw, lraw
        finally:
            for buf in bufs:
                buf.release()

    def _gather(self, k_lines, tbuf, w, rows_blk, cnt, c_off, l_parts):
        """T at a block's candidates and (seq) their raw line sums, on the device."""
        h = self.h
        cl = h.cl
        n = int(rows_blk.size)
        if n == 0:
            if self.p.seq:
                l_parts.append(np.zeros((0, 2, self.pos.shape[0])))
            return np.zeros(0)
        S_ = self.pos.shape[0]
        lcols = np.repeat(np.arange(cnt.size, dtype=np.int32) + np.int32(c_off), cnt)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        b_rows = cl.Buffer(h.context, ro, hostbuf=rows_blk.astype(np.int32))
        b_cols = cl.Buffer(h.context, ro, hostbuf=lcols)
        outs = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * n * k) for k in (1, S_, S_)]
        try:
            k_lines((n,), n, self.M, w, b_rows, b_cols, tbuf, *outs)
            tval = np.empty(n, dtype=np.float32)
            cl.enqueue_copy(h.queue, tval, outs[0])
            if self.p.seq:
                ls = np.empty((n, 2, S_), dtype=np.float32)
                host = np.empty((n, S_), dtype=np.float32)
                cl.enqueue_copy(h.queue, host, outs[1])
                ls[:, 0] = host
                cl.enqueue_copy(h.queue, host, outs[2])
                ls[:, 1] = host
                l_parts.append(ls.astype(np.float64))
        finally:
            for buf in (b_rows, b_cols, *outs):
                buf.release()
        return tval.astype(np.float64)

    def _transform(self, sbuf, w):
        """T of the block in a device buffer: S itself, or enhance='contrast' / 'seqslam'."""
        if self.enhance is None:
            return sbuf, False
        Z = zscore(self.h, sbuf, self.M, w, SEQSLAM_R)
        if self.enhance == "contrast":
            return Z, True
        try:
            T = new_matrix(self.h, self.M, w)
            seq_affine(self.h, Z, T, self.M, w, self.L, self.causal)
        finally:
            Z.release()
        return T, True


def _union(a: np.ndarray, b: np.ndarray):
    """Per column (row of a, b: c x K rows), the sorted union: (rows flattened, counts)."""
    both = np.sort(np.concatenate([a, b], axis=1), axis=1)
    keep = np.ones(both.shape, dtype=bool)
    keep[:, 1:] = both[:, 1:] != both[:, :-1]
    return both[keep], keep.sum(axis=1)


def _lists_rows(lists: np.ndarray):
    """The caller's lists of some columns: sorted rows (no -1), flattened, and their counts."""
    srt = np.sort(lists, axis=1)
    keep = srt >= 0
    return srt[keep], keep.sum(axis=1)


def _affine(prob: Problem, traw, lraw, lo, sc):
    """S_hat at the nodes and the line sums of S_hat: norm = (T - lo) * sc."""
    prob.shat = (traw - lo) * sc
    if lraw is not None:
        prob.lsum = (lraw[:, 0] - lo * lraw[:, 1]) * sc


def _range_of(tmin, tmax, normalize, what):
    if not normalize:
        return 0.0, 1.0
    if not tmax > tmin:
        raise InputError(f"{what} is constant (every value is {tmin:g}): it cannot be min-max "
                         "normalised")
    return tmin, 1.0 / (tmax - tmin)


# ---------------------------------------------------------------------------- dense inputs


def build_dense(handle, S, S_db, S_q, kind, value, params: Params, block=None,
                vec=None) -> Problem:
    """The problem from dense S (M x N), S_db (M x M or None), S_q (N x N or None) (checked
    inputs; kind, value: resolve_candidates'; block: columns per block of the pass)."""
    M, N = S.shape
    timings = {}
    t = time.perf_counter()
    lo_s, sc_s = normalization(S, "S", params.normalize)

    def fill(c0, c1, out):
        out[...] = S[:, c0:c1]

    ps = _Pass(handle, M, N, params, kind, value, fill, block, vec)
    indptr, rows, traw, lraw = ps.run()
    timings.update(ps.timings)
    prob = Problem(M, N, indptr, rows, ps.K)
    if params.enhance is None:
        lo, sc = lo_s, (1.0 if sc_s is None else sc_s)
    else:
        what = {"contrast": "S after contrast enhancement (-DD)", "seqslam": "seqslam(S)"}[params.enhance]
        lo, sc = _range_of(ps.tmin, ps.tmax, True, what)
    _affine(prob, traw, lraw, lo, sc)
    t = _tick(timings, "pass", t)
    mul = params.method == "mul"
    prob.nbase = prob.shat.copy()
    prob.dbase = np.ones(prob.nnz)

    def shat_block(r0, r1, c0, c1):
        """S_hat[r0:r1, c0:c1] in float64 (T recomputed from S for enhance=)."""
        return (_t_block(handle, S, params, r0, r1, c0, c1) - lo) * sc

    if S_db is not None:
        lo_d, s_d = _side_range(S_db, "S_db", params.normalize)
        diag = (np.diagonal(S_db).astype(np.float64) - lo_d) / s_d
        rowsum = (_row_sums(S_db) - M * lo_d) / s_d - diag
        c_loop, c_excl = params.w_loop_db / (M - 1), params.w_excl_db / (M - 1)
        prob.dbase += c_loop * rowsum[prob.rows]
        F, E = _dense_db_sums(S_db, lo_d, s_d, diag, prob, shat_block, mul and c_excl > 0)
        prob.nbase += c_loop * F
        if E is not None:
            prob.dbase += c_excl * E
        side = SideData("db", prob.indptr, None, prob.rows, c_loop, c_excl)
        if _side_used(side):
            _check_pairs(side, "S_db")
            side.set_pairs(lambda idx: (S_db[idx[:, :, None], idx[:, None, :]] - lo_d) / s_d)
            prob.db = side
        t = _tick(timings, "precompute: database side", t)
    if S_q is not None:
        lo_q, s_q = _side_range(S_q, "S_q", params.normalize)
        diag = (np.diagonal(S_q).astype(np.float64) - lo_q) / s_q
        rowsum = (_row_sums(S_q) - N * lo_q) / s_q - diag
        c_loop, c_excl = params.w_loop_q / (N - 1), params.w_excl_q / (N - 1)
        prob.dbase += c_loop * rowsum[prob.cols]
        F, E = _dense_q_sums(S_q, lo_q, s_q, diag, prob, shat_block, mul and c_excl > 0)
        prob.nbase += c_loop * F
        if E is not None:
            prob.dbase += c_excl * E
        segptr, order, ucols = prob.row_side_order()
        side = SideData("query", segptr, order, ucols, c_loop, c_excl)
        if _side_used(side):
            _check_pairs(side, "S_q")
            side.set_pairs(lambda idx: (S_q[idx[:, :, None], idx[:, None, :]] - lo_q) / s_q)
            prob.q = side
        t = _tick(timings, "precompute: query side", t)
    prob.timings = timings
    return prob


def _side_used(side) -> bool:
    return side.c_loop > 0 or side.c_excl > 0


def _check_pairs(side, name):
    need = 4 * side.pairs
    avail = available_host_memory()
    if avail is not None and need > avail // 2:
        raise DeviceMemoryError(
            f"candidate ICM on dense {name} stores {side.pairs} pair weights ({need / 2**30:.2f} "
            f"GiB) for the {side.name} side, more than half the available host memory "
            f"({avail / 2**30:.2f} GiB): use fewer candidates, or descriptors "
            "(prcl.optimize_descriptors), whose sides need no pair weights")


def _side_range(A, name, normalize):
    lo, scale = normalization(A, name, normalize)
    return (lo, 1.0 / scale) if scale is not None else (0.0, 1.0)


def _row_sums(A) -> np.ndarray:
    out = np.empty(A.shape[0])
    for r0 in range(0, A.shape[0], 1024):
        out[r0:r0 + 1024] = np.asarray(A[r0:r0 + 1024], dtype=np.float64).sum(axis=1)
    return out


def _t_block(handle, S, params, r0, r1, c0, c1) -> np.ndarray:
    """T[r0:r1, c0:c1] (float64): S, or the enhanced transform computed from a slab of S with
    the halo its windows need (z-score rows, seqslam's lines), on the device."""
    if params.enhance is None:
        return np.asarray(S[r0:r1, c0:c1], dtype=np.float64)
    M, N = S.shape
    dcol, drow = line_offsets(params.L, params.causal)
    hz = SEQSLAM_R // 2
    seqslam = params.enhance == "seqslam"
    up = hz + (int(-drow.min()) if seqslam else 0)
    down = hz + (int(drow.max()) if seqslam else 0)
    left = int(-dcol.min()) if seqslam else 0
    right = int(dcol.max()) if seqslam else 0
    a0, a1 = max(0, r0 - up), min(M, r1 + down)
    b0, b1 = max(0, c0 - left), min(N, c1 + right)
    m, n = a1 - a0, b1 - b0
    X = _alloc(handle, m * n + SLACK_FLOATS)
    bufs = [X]
    try:
        cl = handle.cl
        view, _ = cl.enqueue_map_buffer(handle.queue, X, cl.map_flags.WRITE, 0,
                                        (m * n + SLACK_FLOATS,), np.float32)
        view[:m * n].reshape(m, n)[...] = S[a0:a1, b0:b1]
        view[m * n:] = 0.0
        view.base.release(handle.queue)
        T = zscore(handle, X, m, n, SEQSLAM_R)
        bufs.append(T)
        if seqslam:
            T2 = new_matrix(handle, m, n)
            bufs.append(T2)
            seq_affine(handle, T, T2, m, n, params.L, params.causal)
            T = T2
        host = np.empty((m, n), dtype=np.float32)
        cl.enqueue_copy(handle.queue, host, T)
        return host[r0 - a0:r1 - a0, c0 - b0:c1 - b0].astype(np.float64)
    finally:
        for b in bufs:
            b.release()


def _dense_db_sums(S_db, lo, s, diag, prob, shat_block, excl):
    """At every node, F = sum_{k != i} D_ik s_kj and (excl) E = sum_{k != i} (1 - D_ik) s_kj^2
    over all nodes at S_hat: GEMMs S_db S_hat[:, J] over column blocks."""
    M, N = prob.M, prob.N
    F = np.empty(prob.nnz)
    E = np.empty(prob.nnz) if excl else None
    block = max(1, min(N, (1 << 24) // max(M, 1)))
    dtype = np.float32 if S_db.dtype == np.float32 else np.float64
    for j0 in range(0, N, block):
        j1 = min(N, j0 + block)
        a, b = prob.indptr[j0], prob.indptr[j1]
        if a == b:
            continue
        X = shat_block(0, M, j0, j1)
        r, c = prob.rows[a:b], prob.cols[a:b] - j0
        x = X[r, c]
        G = (S_db @ X.astype(dtype))[r, c]
        F[a:b] = (G - lo * X.sum(axis=0)[c]) / s - diag[r] * x
        if excl:
            X2 = X * X
            c2 = X2.sum(axis=0)[c]
            G2 = (S_db @ X2.astype(dtype))[r, c]
            E[a:b] = (c2 - x * x) - ((G2 - lo * c2) / s - diag[r] * x * x)
    return F, E


def _dense_q_sums(S_q, lo, s, diag, prob, shat_block, excl):
    """At every node, F = sum_{l != j} Q_jl s_il and (excl) E = sum_{l != j} (1 - Q_jl) s_il^2:
    GEMMs S_hat[I, :] S_q^T over row blocks."""
    M, N = prob.M, prob.N
    F = np.empty(prob.nnz)
    E = np.empty(prob.nnz) if excl else None
    segptr, order, _ = prob.row_side_order()
    block = max(1, min(M, (1 << 24) // max(N, 1)))
    dtype = np.float32 if S_q.dtype == np.float32 else np.float64
    for i0 in range(0, M, block):
        i1 = min(M, i0 + block)
        nodes = order[segptr[i0]:segptr[i1]]
        if nodes.size == 0:
            continue
        X = shat_block(i0, i1, 0, N)
        r, c = prob.rows[nodes] - i0, prob.cols[nodes]
        x = X[r, c]
        G = (X.astype(dtype) @ S_q.T)[r, c]
        F[nodes] = (G - lo * X.sum(axis=1)[r]) / s - diag[c] * x
        if excl:
            X2 = X * X
            r2 = X2.sum(axis=1)[r]
            G2 = (X2.astype(dtype) @ S_q.T)[r, c]
            E[nodes] = (r2 - x * x) - ((G2 - lo * r2) / s - diag[c] * x * x)
    return F, E


# ----------------------------------------------------------------------------- descriptors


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


# -------------------------------------------------------------------------- the device side


def stepper_bytes(prob: Problem, params: Params) -> int:
    """Device bytes of a candidate run's buffers (CandidateStepper): per node the iterate, the
    update, y (y2), the constants, the sums, the line sums and references, and each side."""
    nnz = prob.nnz
    words = 11 + bool(params.accelerate) + (params.method == "mul")
    if params.seq:
        pr, _, pos, _ = line_positions(params.L, params.causal)
        words += pos.shape[0] + pr.size
    total = 4 * nnz * words
    for side in prob.sides:
        count = int(side.segptr[-1])
        total += 4 * (side.segptr.size + 3 * count)
        if side.kind == "pairs":
            total += 4 * int(side.wptr[-1]) + 8 * side.wptr.size + 4 * 3 * count
        else:
            total += side.X.nbytes + 4 * side.X.shape[0]
    return total


def check_stepper_memory(handle, prob: Problem, params: Params) -> int:
    """Fail up front, naming the bytes, where the candidate run's buffers exceed the device's
    memory (or, on CPU devices, whose buffers are host memory, the available host memory)."""
    need = stepper_bytes(prob, params)
    dev, gib = handle.device, 2.0 ** 30
    if need > dev.global_mem_size:
        raise DeviceMemoryError(f"candidate ICM with {prob.nnz} candidates needs {need / gib:.2f} GiB "
                                f"of device memory but {dev.name} has {dev.global_mem_size / gib:.2f} "
                                "GiB: use fewer candidates")
    avail = available_host_memory() if handle.is_cpu else None
    if avail is not None and need > avail:
        raise DeviceMemoryError(f"candidate ICM with {prob.nnz} candidates needs {need / gib:.2f} GiB "
                                f"of host memory (device buffers on {dev.name}) but only "
                                f"{avail / gib:.2f} GiB is available: use fewer candidates")
    return need


class CandidateStepper:
    """The device state of a candidate run (the loop of prcl.icm.loop.run_icm drives it): the
    nnz candidates' iterate P, the update S, y / y2, the per-node constants and the sides."""

    def __init__(self, handle, prob: Problem, params: Params):
        self.h, self.prob, self.params = handle, prob, params
        cl = handle.cl
        self.nnz = nnz = prob.nnz
        self.seconds = 0.0
        self._bufs = []
        self.mul = params.method == "mul"
        self.seq = bool(params.seq)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

        def upload(a, dtype, writable=False):
            a = np.ascontiguousarray(a, dtype=dtype).ravel()
            if a.size == 0:
                a = np.zeros(1, dtype=dtype)
            flags = (cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR) if writable else ro
            buf = cl.Buffer(handle.context, flags, hostbuf=a)
            self._bufs.append(buf)
            return buf

        def scratch(n):
            buf = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4 * max(1, n))
            self._bufs.append(buf)
            return buf

        check_stepper_memory(handle, prob, params)
        try:
            self.shat = upload(prob.shat, np.float32)
            self.P, self.S = scratch(nnz), scratch(nnz)
            self.H = scratch(nnz) if params.accelerate else None
            self.y = scratch(nnz)
            self.y2 = scratch(nnz) if self.mul else self.y
            self.nbase = upload(prob.nbase, np.float32)
            self.dbase = upload(prob.dbase, np.float32)
            self.rows = upload(prob.rows, np.int32)
            self.cols = upload(prob.cols, np.int32)
            self.indptr = upload(prob.indptr, np.int32)
            self.delta_bits = scratch(1)
            sides = prob.sides
            self.sums = bool(sides)
            self.acc_num = scratch(nnz) if self.sums else self.nbase
            self.acc_den = scratch(nnz) if self.sums else self.dbase
            base = {"PRCL_CAND_ITER": 1, "PRCL_CAND_MUL": int(self.mul),
                    "PRCL_CAND_SUMS": int(self.sums),
                    "PRCL_CAND_MEAN": int(params.seq_target == "mean")}
            if self.seq:
                base.update(line_defines(params.L, params.causal))
                self.lsum = upload(prob.lsum, np.float32)
                self.refs = scratch(nnz * base["PRCL_CAND_U"])
                if nnz:
                    refs = handle.launcher(KERNEL_FILE, "prcl_cand_refs", base, "iiibbbb")
                    refs((nnz,), nnz, prob.M, prob.N, self.rows, self.cols, self.indptr, self.refs)
            else:
                self.lsum = self.refs = self.nbase
            self.k_prep = handle.launcher(KERNEL_FILE, "prcl_cand_prep", base, "ibbbb")
            self.k_update = handle.launcher(KERNEL_FILE, "prcl_cand_update", base,
                                            "iiibbbbbbbbbbfbbb", want=64 if handle.is_cpu else 256,
                                            local_bytes_per_item=4)
            if params.accelerate:
                self.k_extrap = handle.launcher(KERNEL_FILE, "prcl_cand_extrapolate", base, "ifbb")
            self.side_calls = []
            # the first side over a node writes its sums, later ones add: the database side
            # covers every node; the query side's parts cover disjoint rows
            for k, side in enumerate(sides):
                first = k == 0 or (prob.db is None)
                self.side_calls.append(self._side(side, base, first, upload))
        except BaseException:
            self.close()
            raise
        self._host_bits = np.zeros(1, dtype=np.int32)

    def _side(self, side: SideData, base, first, upload):
        """The launch of one side's sums (its buffers uploaded, pair weights made on the device
        from the descriptors where the side has no host W)."""
        h, cl = self.h, self.h.cl
        identity = side.members is None
        defines = {**base, "PRCL_CAND_FIRST": int(first), "PRCL_CAND_IDENTITY": int(identity),
                   "PRCL_CAND_LOOP": int(side.c_loop > 0), "PRCL_CAND_EXCL": int(side.c_excl > 0)}
        count = int(side.segptr[-1])
        nseg = side.segptr.size - 1
        segptr = upload(side.segptr, np.int32)
        members = upload(side.members if not identity else np.zeros(1), np.int32)
        if side.kind == "pairs":
            seg = (self.cols if identity else
                   upload(np.repeat(np.arange(nseg), side.sizes), np.int32))
            wptr = upload(side.wptr, np.int64)
            if side.W is not None:
                W = upload(side.W, np.float32)
            else:                           # from the side's descriptors, on the device
                W = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, int(side.wptr[-1])))
                self._bufs.append(W)
                uidx = upload(side.uidx, np.int32)
                X = upload(side.X, np.float32)
                kw = h.launcher(KERNEL_FILE, "prcl_cand_pairw", {"PRCL_SETUP_DV": side.dv},
                                "ibbbbbffb")
                if count:
                    kw((count,), count, seg, segptr, wptr, uidx, X, np.float32(side.lo),
                       np.float32(1.0 / side.s), W)
                    h.queue.finish()
                for buf in (uidx, X):       # only the weights stay
                    self._bufs.remove(buf)
                    buf.release()
            k = h.launcher(KERNEL_FILE, "prcl_cand_pairs", defines, "ibbbbbbbbffbb")
            consts = (np.float32(side.c_loop), np.float32(side.c_excl))
            if identity:
                return lambda: k((count,), count, seg, segptr, wptr, W, members, self.P, self.y,
                                 self.y2, *consts, self.acc_num, self.acc_den)
            pq = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count))
            yq = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count))
            y2q = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count)) if self.mul else yq
            self._bufs += [pq, yq] + ([y2q] if self.mul else [])
            kg = h.launcher(KERNEL_FILE, "prcl_cand_gather", defines, "ibbbbbbb")

            def call():
                kg((count,), count, members, self.P, self.y, self.y2, pq, yq, y2q)
                k((count,), count, seg, segptr, wptr, W, members, pq, yq, y2q, *consts,
                  self.acc_num, self.acc_den)
            return call
        defines["PRCL_DV"] = side.dv
        uidx = upload(side.uidx, np.int32)
        X = upload(side.X, np.float32)
        gself = upload(side.gself, np.float32)
        order = upload(np.arange(count), np.int32, writable=True)
        k = h.launcher(KERNEL_FILE, "prcl_cand_lowrank", defines, "ibbbbbbbbffffbbb",
                       want=LOWRANK_GROUP if h.is_cpu else 64)
        consts = (np.float32(side.lo), np.float32(1.0 / side.s), np.float32(side.c_loop),
                  np.float32(side.c_excl))
        return lambda: k((nseg,), nseg, segptr, members, uidx, X, gself, self.P, self.y, self.y2,
                         *consts, order, self.acc_num, self.acc_den)

    def reset(self):
        if self.nnz:
            self.h.cl.enqueue_copy(self.h.queue, self.P, self.shat, byte_count=4 * self.nnz)

    def step(self, w_seq: float) -> float:
        if self.nnz == 0:
            return 0.0
        t = time.perf_counter()
        cl, q = self.h.cl, self.h.queue
        n = self.nnz
        self.k_prep((n,), n, self.P, self.shat, self.y, self.y2)
        for call in self.side_calls:
            call()
        cl.enqueue_fill_buffer(q, self.delta_bits, np.int32(0), 0, 4)
        local = self.k_update.local
        self.k_update((n,), n, self.prob.M, self.prob.N, self.rows, self.cols, self.P, self.y,
                      self.nbase, self.dbase, self.acc_num, self.acc_den, self.lsum, self.refs,
                      np.float32(w_seq if self.seq else 0.0), self.S, self.delta_bits,
                      cl.LocalMemory(4 * local))
        cl.enqueue_copy(q, self._host_bits, self.delta_bits)
        self.seconds += time.perf_counter() - t
        return float(self._host_bits.view(np.float32)[0])

    def commit(self):
        if self.H is not None:
            self.H, self.P, self.S = self.P, self.S, self.H
        else:
            self.P, self.S = self.S, self.P

    def extrapolate(self, omega: float):
        """accelerate: the next iterate omega S + (1 - omega) H in H's buffer."""
        if self.nnz:
            self.k_extrap((self.nnz,), self.nnz, np.float32(omega), self.S, self.H)
        self.H, self.P = self.P, self.H

    def read(self, which="P") -> np.ndarray:
        out = np.empty(max(1, self.nnz), dtype=np.float32)
        if self.nnz:
            self.h.cl.enqueue_copy(self.h.queue, out, getattr(self, which))
        return out[:self.nnz]

    def result(self):
        return self.prob.indptr, self.prob.rows, self.read("P")

    def close(self):
        for buf in self._bufs:
            buf.release()
        self._bufs = []
