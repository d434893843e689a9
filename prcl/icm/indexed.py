"""Pass-free candidate ICM (SPEC.md section 9) from the caller's candidate lists and ranges:
``prcl.optimize_descriptors(X_db, X_q, candidates=prcl.ann.CandidateLists(rows, s_range, ...))``.

The streaming pass of prcl.icm.candidates (every M x N block of S = X_db X_q^T, 2 M N d GEMM
flops, 6 M N d for `mul`) exists to find the candidates, S's min / max and the `mul` exclusion
sums over the frozen nodes. Here the candidates and S's range come with the lists (from a
nearest-neighbour index: prcl.ann.candidate_lists), and everything else is exact algebra on the
descriptors, O(nnz d L + d^3 (M + N)):

- **The nodes.** T = x_i . y_j at every node and, per slope, the raw sum of T over the node's
  SeqConv line (SPEC 3) and the count of its in-range positions: per-node dot products on the
  device (kernels/indexed.cl, prcl_idx_lines; the border rule of prcl_cand_lines).
- **The loop sums** are low-rank as in build_descriptors (G = X^T X).
- **The `mul` exclusion sums** need, for every query j, V2_j = sum_k [x_k, 1] (x_k . y_j - lo)^2
  over ALL database rows (and U2_i alike over all queries for every database row i). With
  x' = [x, 1] and y' = [y, -lo], x'_k . y'_j = T_kj - lo, so V2_j = T3(y'_j, y'_j) with the
  third-moment tensor T3 = sum_k x'_k (x) x'_k (x) x'_k (symmetric: its e(e+1)/2 x e upper-
  triangle form, e = d + 1): T3 = KR(X')^T X' with the Khatri-Rao rows KR(x')_{pq} = x'_p x'_q,
  p <= q (float32 GEMMs over row chunks, added in float64), and V2 = KR(Y') T3w (T3w: the rows
  p < q doubled; float32 GEMMs in row chunks). 2 e^3 (M + N) flops per side instead of 4 M N d.
  `min` needs none of it (SPEC 9: frozen nodes add nothing to its comparison sums).
- **Only the rows that own nodes.** V2 (and the loop sums' per-row vectors) are formed only for
  the rows of the other set that own a candidate node (owned_rows; a 10^6-row database with
  10^4 queries: at most N K of them), and use_direct weighs the two routes for that count.
- **The ranges.** SPEC 1 normalises by the global min / max: s_range of S must be given (or it
  is found with one blocked GEMM pass over S, 2 M N d flops, without the accumulations). A
  missing db_range / q_range is computed exactly by a blocked pass over X X^T
  (prcl.icm.candidates.gram_range, O(n^2 d), as the streaming path does); the max alone is
  max_i |x_i|^2 (Cauchy-Schwarz, diagonal included), which prcl.ann uses, so only the min
  needs a search (prcl.ann: -X in X's own index) or the caller's value.

The Problem is the class prcl.icm.candidates builds, so CandidateStepper and _device_run run it
unchanged. Memory (host): the descriptors once (float32, zero-padded to whole float8 vectors
where d % 8 != 0), per node ~60 bytes (rows, columns, S_hat, nbase, dbase, the line sums in
float32), one (N or M) x (d + 1) float32 sum matrix at a time, chunks of e(e+1)/2 floats per
row; the stepper's device buffers ~184 bytes per node (stepper_bytes).
"""
from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np

from .. import persist
from ..ann import CandidateLists
from ..device import get_handle
from ..errors import InputError
from ..params import Params
from ..reference.candidates import CandidateReferenceStepper, lists_mask
from ..validate import check_backend, descriptor_pair
from . import checkpoint as checkpoints
from .candidates import (PAIR_BYTES, Problem, SideData, _check_params, _device_run, _lists_rows,
                         _saved_problem, _side_used, _sparse_result, _split_side, gram_range,
                         line_positions)
from .loop import run_icm
from .moments import (DIRECT_BLOCK_FLOATS, DIRECT_ROW_CHUNK, contract, direct_moment,
                      direct_moment_flops, take_rows, third_moment, use_direct)
from .nodes import _DeviceRows, _lines, _padded

# ------------------------------------------------------------------------------ the problem


def _sqnorms(X) -> np.ndarray:
    out = np.empty(X.shape[0])
    for r0 in range(0, X.shape[0], 1 << 16):
        c = X[r0:r0 + (1 << 16)].astype(np.float64)
        out[r0:r0 + c.shape[0]] = np.einsum("ij,ij->i", c, c)
    return out


def _matvec64(X, v) -> np.ndarray:
    """X @ v in float64, in row chunks (no float64 copy of X)."""
    out = np.empty(X.shape[0])
    for r0 in range(0, X.shape[0], 1 << 16):
        out[r0:r0 + (1 << 16)] = X[r0:r0 + (1 << 16)].astype(np.float64) @ v
    return out


def _colsum64(X) -> np.ndarray:
    out = np.zeros(X.shape[1])
    for r0 in range(0, X.shape[0], 1 << 16):
        out += X[r0:r0 + (1 << 16)].astype(np.float64).sum(axis=0)
    return out


def _gram64(X) -> np.ndarray:
    """X^T X, float32 GEMMs over row chunks added in float64."""
    out = np.zeros((X.shape[1], X.shape[1]))
    for r0 in range(0, X.shape[0], 1 << 16):
        c = X[r0:r0 + (1 << 16)]
        out += c.T @ c
    return out


def owned_rows(seg: np.ndarray, n: int):
    """(used, seg_u): the sorted distinct rows of 0..n-1 in seg (the rows that own a candidate
    node) and each node's position among them; (None, seg) where every row owns one. The
    per-row sums of build_indexed are formed for these rows only (at 10^6 database rows x
    10^4 queries the query side needs them for at most N K of the 10^6)."""
    flag = np.zeros(n, dtype=bool)
    flag[seg] = True
    used = np.flatnonzero(flag)
    if used.size == n:
        return None, seg
    pos = np.zeros(n, dtype=np.int32)
    pos[used] = np.arange(used.size, dtype=np.int32)
    return used, pos[seg]


def _similarity_range(A, B):
    """(min, max) of A B^T in one blocked float32 GEMM pass (2 M N d flops)."""
    lo, hi = math.inf, -math.inf
    block = max(1, min(B.shape[0], (1 << 24) // max(A.shape[0], 1)))
    for j0 in range(0, B.shape[0], block):
        S = A @ B[j0:j0 + block].T
        lo, hi = min(lo, float(S.min())), max(hi, float(S.max()))
    return lo, hi


def _tick(timings, name, t):
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t
    return time.perf_counter()


def _side_range(given, X, handle, normalize, name, timings):
    """(lo, s) of SPEC 1 on X X^T: the caller's range, or max = max |x|^2 and the exact min
    (gram_range); (0, 1) with normalize=False."""
    if not normalize:
        return 0.0, 1.0
    if given is not None:
        lo, hi = given
    else:
        t = time.perf_counter()
        lo, hi = gram_range(handle, X)
        _tick(timings, f"ranges: {name} Gram min (exact pass)", t)
    if not hi > lo:
        raise InputError(f"{name} {name}^T is constant (every value is {lo:g}): it cannot be "
                         "min-max normalised (are all descriptors identical?)")
    return float(lo), float(hi - lo)


def _lowrank_side(side: SideData, Xp, d, gself, lo, s, sides="auto"):
    """prcl.icm.candidates._descriptor_side without its float64 copy of X: the padded float32
    descriptors shared, gself given."""
    nnz = int(side.segptr[-1])
    cheaper = 4 * side.pairs <= PAIR_BYTES and side.pairs <= nnz * d
    side.kind, side.X, side.dv = "lowrank", Xp, Xp.shape[1] // 8
    side.lo, side.s, side.gself = float(lo), float(s), gself
    if sides == "pairs" or (sides == "auto" and cheaper):
        side.kind = "pairs"
        n = side.sizes
        side.wptr = np.zeros(n.size + 1, dtype=np.int64)
        np.cumsum(n * n, out=side.wptr[1:])


MOMENTS = ("auto", "tensor", "direct")


def build_indexed(handle, A, B, lists: np.ndarray, ranges, params: Params, sides="auto",
                  precision="float32", moment="auto") -> Problem:
    """The Problem from row-normalised float32 descriptors A (M x d), B (N x d), checked N x K'
    lists and ranges = (s_range, db_range, q_range) (raw similarities; s_range None: one
    blocked GEMM pass finds it). precision: of the third-moment contractions ("float64" for
    tests of the float32 error). moment: how `mul`'s exclusion sums over the frozen nodes are
    formed: "tensor" (third moments, O(d^3 (M + N))), "direct" (GEMM blocks, O(M N d)), "auto"
    (use_direct: the direct sums where the tensor exceeds T3_BYTES or costs more)."""
    if moment not in MOMENTS:
        raise InputError(f"moment must be one of {', '.join(MOMENTS)}, got {moment!r}")
    M, d = A.shape
    N = B.shape[0]
    timings = {}
    t = time.perf_counter()
    mul = params.method == "mul"
    c_loop_db, c_excl_db = params.w_loop_db / (M - 1), params.w_excl_db / (M - 1)
    c_loop_q, c_excl_q = params.w_loop_q / (N - 1), params.w_excl_q / (N - 1)
    s_range, db_range, q_range = ranges
    if params.normalize:
        if s_range is None:
            s_range = _similarity_range(A, B)
            t = _tick(timings, "ranges: S (exact pass)", t)
        lo, hi = s_range
        if not hi > lo:
            raise InputError(f"S = X_db X_q^T is constant (every value is {lo:g}): it cannot be "
                             "min-max normalised")
        sc = 1.0 / (hi - lo)
    else:
        lo, sc = 0.0, 1.0
    lo_d, s_d = _side_range(db_range, A, handle, params.normalize, "X_db", timings)
    lo_q, s_q = _side_range(q_range, B, handle, params.normalize, "X_q", timings)
    t = time.perf_counter()
    rows, cnt = _lists_rows(lists)
    indptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(cnt, out=indptr[1:])
    prob = Problem(M, N, indptr, rows, None)
    del rows, cnt
    Ap, Bp = _padded(A), _padded(B)
    t = _tick(timings, "nodes", t)
    dev = _DeviceRows(handle, prob.rows, prob.cols, Ap, Bp)
    try:
        _lines(handle, dev, M, N, params, lo, sc, prob)
        t = _tick(timings, "T and line sums (device dots)", t)
        asum, bsum = _colsum64(A), _colsum64(B)
        n2a, n2b = _sqnorms(A), _sqnorms(B)
        g_d, g_q = (n2a - lo_d) / s_d, (n2b - lo_q) / s_q
        rs_d = (_matvec64(A, asum) - M * lo_d) / s_d - g_d
        rs_q = (_matvec64(B, bsum) - N * lo_q) / s_q - g_q
        r, c, x = prob.rows, prob.cols, prob.shat
        prob.nbase = x.copy()
        prob.dbase = 1.0 + c_loop_db * rs_d[r] + c_loop_q * rs_q[c]
        t = _tick(timings, "loop row sums", t)
        for loop_on, sq_on, X, Y, xsum, n_side, lo_s, s_s, gs, cl_, ce_, by_col in (
                (c_loop_db > 0, mul and c_excl_db > 0, A, B, asum, M, lo_d, s_d, g_d,
                 c_loop_db, c_excl_db, True),
                (c_loop_q > 0, mul and c_excl_q > 0, B, A, bsum, N, lo_q, s_q, g_q,
                 c_loop_q, c_excl_q, False)):
            own = r if by_col else c
            name = "database" if by_col else "query"
            if not (loop_on or sq_on):
                continue
            # the per-row sums only for the rows of Y that own a node (used; seg_u: each node's)
            used, seg_u = owned_rows(c if by_col else r, Y.shape[0])
            n_used = Y.shape[0] if used is None else used.size
            if loop_on:
                # V1[k] = sum over the side of x_m (T_mk - lo) (padded float32) and its count
                Gm = _gram64(X)
                V = np.zeros((n_used, Ap.shape[1]), dtype=np.float32)
                cnt1 = np.empty(n_used)
                for r0 in range(0, n_used, 1 << 16):
                    y = take_rows(Y, used, r0, r0 + (1 << 16)).astype(np.float64)
                    V[r0:r0 + y.shape[0], :d] = y @ Gm - lo * xsum[None, :]
                    cnt1[r0:r0 + y.shape[0]] = y @ xsum - n_side * lo
                dv = dev.dots(by_col, V, None if used is None else seg_u)
                del V
                F = (sc * dv - lo_s * sc * cnt1[seg_u]) / s_s - gs[own] * x
                prob.nbase += cl_ * F
                del F, dv
                t = _tick(timings, f"loop sums, {name} side", t)
            if sq_on:
                V2 = np.zeros((n_used, Ap.shape[1]), dtype=np.float32)
                c2raw = np.empty(n_used)
                if moment == "direct" or (moment == "auto" and use_direct(X.shape[0], n_used, d)):
                    direct_moment(X, Y, lo, V2, c2raw, rows=used)
                    t = _tick(timings, f"mul: direct sums, {name} side", t)
                else:
                    T3w = third_moment(X, 1.0)
                    t = _tick(timings, f"mul: third moment, {name} side", t)
                    dt = np.float64 if precision == "float64" else np.float32
                    contract(T3w, Y, -lo, out=V2, dtype=dt, last=c2raw, rows=used)
                    del T3w
                    t = _tick(timings, f"mul: contraction, {name} side", t)
                dv2 = dev.dots(by_col, V2, None if used is None else seg_u)
                del V2
                c2 = sc * sc * c2raw[seg_u]
                E = (c2 - x * x) - ((sc * sc * dv2 - lo_s * c2) / s_s - gs[own] * x * x)
                prob.dbase += ce_ * E
                del E, dv2, c2
                t = _tick(timings, f"mul: exclusion sums, {name} side", t)
    finally:
        dev.release()
    side = SideData("db", prob.indptr, None, prob.rows, c_loop_db, c_excl_db)
    if _side_used(side):
        _lowrank_side(side, Ap, d, g_d.astype(np.float32), lo_d, s_d, sides)
        prob.db = side
    segptr, order, ucols = prob.row_side_order()
    side = SideData("query", segptr, order, ucols, c_loop_q, c_excl_q)
    if _side_used(side):
        prob.q = side
        gq32 = g_q.astype(np.float32)
        parts = _split_side(side, d) if sides == "auto" else None
        if parts is None:
            _lowrank_side(side, Bp, d, gq32, lo_q, s_q, sides)
        else:
            prob.q_parts = parts
            _lowrank_side(parts[0], Bp, d, gq32, lo_q, s_q, "pairs")
            _lowrank_side(parts[1], Bp, d, gq32, lo_q, s_q, "lowrank")
    _tick(timings, "sides", t)
    prob.timings = {"indexed: " + k: v for k, v in timings.items()}
    return prob


# ---------------------------------------------------------------------------- entry point


def optimize_indexed(X_db, X_q, candidates: CandidateLists, params: Params, *, backend="opencl",
                     device=None, progress=None, sides="auto", checkpoint=None,
                     checkpoint_every=checkpoints.EVERY, resume=False, checkpoint_files=None):
    """SPEC 9 from descriptors and a CandidateLists (prcl.optimize_descriptors dispatches here):
    the lists are the candidates C; S, S_db, S_q are normalised by the lists' ranges (raw
    similarities); a missing s_range is found by one blocked GEMM pass over S (2 M N d flops),
    a missing db_range / q_range has max = max |x|^2 and its min from an exact blocked pass over
    X X^T. No other M x N work. enhance= is not supported here. backend="numpy": the float64
    reference (masked dense) normalised by the same ranges. The checkpoint keywords as in
    prcl.optimize: a checkpoint holds the built problem (a resume does not build it again);
    the lists and ranges join its fingerprint."""
    check_backend(backend, progress)
    _check_params(params)
    if not isinstance(candidates, CandidateLists):
        raise InputError(f"optimize_indexed needs a prcl.ann.CandidateLists, got {type(candidates)}")
    if params.enhance is not None:
        raise InputError("enhance= is not supported with CandidateLists (the pass-free path "
                         "normalises S itself by the given range): pass plain candidate lists "
                         "(an array) for the streaming pass, or enhance=None")
    t0 = time.perf_counter()
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    M, N = A.shape[0], B.shape[0]
    lists = candidates.checked(M, N)
    ranges = (candidates.s_range, candidates.db_range, candidates.q_range)
    if backend == "numpy":
        checkpoints.refuse(checkpoint, "the float64 reference of candidate ICM")
        return reference_indexed(A, B, lists, ranges, params, progress, t0)
    handle = get_handle(device)
    ck = checkpoints.make(checkpoint, checkpoint_every, resume, mode="candidates-index",
                          inputs={"X_db": X_db, "X_q": X_q}, params=params, backend="opencl",
                          device=handle.description, files=checkpoint_files,
                          candidates={"lists": persist.fingerprint(lists),
                                      "ranges": [list(r) if r else None for r in ranges],
                                      "sides": sides})
    prob = _saved_problem(ck)
    if prob is None:
        prob = build_indexed(handle, A, B, lists, ranges, params, sides=sides)
    del A, B
    return _device_run(handle, prob, params, progress, t0, ck)


def reference_indexed(A, B, lists, ranges, params: Params, progress=None, t0=None):
    """The float64 reference (prcl.reference.candidates) on S, S_db, S_q normalised by the given
    ranges (exact min / max where a range is None)."""
    t0 = time.perf_counter() if t0 is None else t0
    A64, B64 = A.astype(np.float64), B.astype(np.float64)

    def norm(X, r):
        if not params.normalize:
            return X
        lo, hi = (float(X.min()), float(X.max())) if r is None else r
        if not hi > lo:
            raise InputError("a similarity matrix is constant: it cannot be min-max normalised")
        return (X - lo) / (hi - lo)

    s_range, db_range, q_range = ranges
    S_hat = norm(A64 @ B64.T, s_range)
    D = norm(A64 @ A64.T, db_range)
    Q = norm(B64 @ B64.T, q_range)
    mask = lists_mask(lists, A.shape[0])
    stepper = CandidateReferenceStepper(S_hat, D, Q, mask, params)
    try:
        run = run_icm(stepper, params, progress)
        arrays = stepper.result()
    finally:
        stepper.close()
    return _sparse_result(S_hat.shape, arrays, run, "numpy", stepper.name + ", indexed", params,
                          t0, None)


def work(M: int, N: int, d: int, nnz: int, method: str, L: int = 11, causal: bool = False,
         seq: bool = True, owned: tuple[int, int] | None = None) -> dict:
    """Flops and bytes of each phase of build_indexed (what a GPU would need): {phase: (flops,
    bytes)}. owned: (queries, database rows) that own a candidate node (default: all); each
    side's `mul` sums take the route use_direct picks for them."""
    e = d + 1
    D2 = e * (e + 1) // 2
    oq, odb = (N, M) if owned is None else owned
    pr, _, pos, _ = line_positions(L, causal)
    U = pr.size if seq else 1
    out = {"T and line sums (device dots)": (2 * nnz * U * d, 4 * nnz * (2 + 1 + 2 * pos.shape[0])
                                            + 4 * (M + N) * d),
           "loop sums (Gram + dots)": (2 * (M + N + oq + odb) * d * d + 2 * 2 * nnz * d,
                                       4 * (M + N + oq + odb) * d + 16 * nnz)}
    if method == "mul":
        for n_side, n_other in ((M, oq), (N, odb)):
            if use_direct(n_side, n_other, d):
                # X re-read once per block of DIRECT_BLOCK_FLOATS / DIRECT_ROW_CHUNK rows of Y
                blocks = -(-n_other // max(1, DIRECT_BLOCK_FLOATS // min(n_side, DIRECT_ROW_CHUNK)))
                phases = {"mul: direct sums": (direct_moment_flops(n_side, n_other, d),
                                               4 * (blocks * n_side + n_other) * (2 * d + 1))}
            else:
                phases = {"mul: third moments": (2 * D2 * e * n_side, 4 * n_side * (d + D2)),
                          "mul: contractions": (2 * D2 * e * n_other, 4 * n_other * (d + D2))}
            for k, (f, b) in phases.items():
                f0, b0 = out.get(k, (0, 0))
                out[k] = (f0 + f, b0 + b)
        out["mul: exclusion dots"] = (2 * 2 * nnz * d, 4 * (oq + odb) * d + 8 * (M + N) * d
                                      + 16 * nnz)
    return out


# ------------------------------------------------------------- SeqConv candidates from a pool


#: Queries per chunk of add_seqconv_candidates (bounds the pool's node arrays).
POOL_QUERIES = 1 << 14


def seqconv_pool(lists: np.ndarray, M: int, L: int = 11, causal: bool = False, j0: int = 0,
                 j1: int | None = None):
    """(indptr, rows) per query j of j0..j1 - 1: the rows i with i + o in the list of query
    j + c for some position (o, c) of SeqConv's lines (the rows whose lines pass through a
    neighbouring query's listed rows), sorted, in 0..M-1."""
    pr, pc, _, _ = line_positions(L, causal)
    N = lists.shape[0]
    j1 = N if j1 is None else j1
    parts_j, parts_i = [], []
    for o, c in zip(pr, pc):
        src = np.arange(j0, j1) + c                 # query j takes query j + c's list
        ok = (src >= 0) & (src < N)
        j = np.repeat(np.flatnonzero(ok) + j0, lists.shape[1])
        got = lists[src[ok]].ravel()
        i = got - o
        keep = (got >= 0) & (i >= 0) & (i < M)
        parts_j.append(j[keep])
        parts_i.append(i[keep])
    key = np.unique(np.concatenate(parts_j).astype(np.int64) * M + np.concatenate(parts_i))
    cols, rows = np.divmod(key, M)
    indptr = np.zeros(j1 - j0 + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols - j0, minlength=j1 - j0), out=indptr[1:])
    return indptr, rows


def add_seqconv_candidates(X_db, X_q, candidates: CandidateLists, K: int, L: int = 11,
                           causal: bool = False, device=None) -> CandidateLists:
    """SPEC 9's candidate rule from an index's lists: each query's listed rows united with the
    K rows of largest SeqConv(S_hat) (SPEC 3's line means; ties to the lower row) among the
    pool of seqconv_pool, SeqConv computed from the descriptors on the pool only
    (prcl_idx_lines: 23 dots per pooled node for L = 11; up to 23 K' pooled rows per query), in
    chunks of POOL_QUERIES queries. SeqConv's ranking needs no range (the normalisation is
    affine with a positive scale). The ranges are kept."""
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    M, N = A.shape[0], B.shape[0]
    lists = candidates.checked(M, N)
    handle = get_handle(device)
    pr, pc, pos, _ = line_positions(L, causal)
    params = Params(L=L, causal=causal, seq=True)
    Ap, Bp = _padded(A), _padded(B)
    extra = np.full((N, K), -1, dtype=np.int64)
    for j0 in range(0, N, POOL_QUERIES):
        j1 = min(N, j0 + POOL_QUERIES)
        indptr, r_ = seqconv_pool(lists, M, L, causal, j0, j1)
        c_ = np.repeat(np.arange(j0, j1), np.diff(indptr))
        node = SimpleNamespace(nnz=int(r_.size))
        dev = _DeviceRows(handle, r_, c_, Ap, Bp)
        try:
            _lines(handle, dev, M, N, params, 0.0, 1.0, node)   # raw line sums
        finally:
            dev.release()
        cnt = np.zeros((node.nnz, pos.shape[0]), dtype=np.float32)
        for s in range(pos.shape[0]):
            for u in pos[s]:
                rr, cc = r_ + pr[u], c_ + pc[u]
                cnt[:, s] += (rr >= 0) & (rr < M) & (cc >= 0) & (cc < N)
        sc = (node.lsum / cnt).max(axis=1).astype(np.float64)
        # per query the K best of the pool, ties to the lower row
        order = np.lexsort((r_, -sc, c_))
        rank = np.arange(node.nnz) - indptr[c_[order] - j0]
        best = order[rank < K]
        extra[c_[best], rank[rank < K]] = r_[best]
    both = np.hstack([lists, extra])
    srt = np.sort(both, axis=1)
    srt[:, 1:][srt[:, 1:] == srt[:, :-1]] = -1
    width = int((srt >= 0).sum(axis=1).max(initial=0))
    out = -np.sort(-srt, axis=1)[:, :max(1, width)]
    return CandidateLists(out, candidates.s_range, candidates.db_range, candidates.q_range, M=M)
