"""The problem from dense S, S_db, S_q (phase 2 where no descriptors exist): one streaming pass
over S, then the frozen loop and exclusion sums at every node from GEMM blocks S_db S_hat[:, J]
and S_hat[I, :] S_q^T, and each side's pair weights taken from S_db / S_q.
"""
from __future__ import annotations

import time

import numpy as np

from ...baselines.contrast import new_matrix, seq_affine, zscore
from ...errors import DeviceMemoryError
from ...memory import SLACK_FLOATS, _alloc, available_host_memory
from ...params import SEQSLAM_R, Params
from ...seqlines import line_offsets
from ...validate import normalization
from .problem import Problem, SideData, _side_used, _tick
from .stream import _Pass, _affine, _range_of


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
        lo_d, s_d, c_loop, c_excl = _frozen_side_sums(
            S_db, "S_db", params.w_loop_db, params.w_excl_db, prob.rows, _dense_db_sums, params,
            prob, shat_block, mul)
        side = SideData("db", prob.indptr, None, prob.rows, c_loop, c_excl)
        if _side_used(side):
            _check_pairs(side, "S_db")
            side.set_pairs(lambda idx: (S_db[idx[:, :, None], idx[:, None, :]] - lo_d) / s_d)
            prob.db = side
        t = _tick(timings, "precompute: database side", t)
    if S_q is not None:
        lo_q, s_q, c_loop, c_excl = _frozen_side_sums(
            S_q, "S_q", params.w_loop_q, params.w_excl_q, prob.cols, _dense_q_sums, params,
            prob, shat_block, mul)
        segptr, order, ucols = prob.row_side_order()
        side = SideData("query", segptr, order, ucols, c_loop, c_excl)
        if _side_used(side):
            _check_pairs(side, "S_q")
            side.set_pairs(lambda idx: (S_q[idx[:, :, None], idx[:, None, :]] - lo_q) / s_q)
            prob.q = side
        t = _tick(timings, "precompute: query side", t)
    prob.timings = timings
    return prob


def _frozen_side_sums(A, name, w_loop, w_excl, at, sums, params, prob, shat_block, mul):
    """One side's part of every node's sums from its dense matrix A (n x n, S_db or S_q): SPEC
    1's range, the loop factor's row sums (in prob.dbase, at each node's row of A: ``at``) and
    the frozen nodes' loop and `mul` exclusion sums (``sums``: _dense_db_sums or
    _dense_q_sums, into prob.nbase / prob.dbase). Returns (lo, s, c_loop, c_excl)."""
    n = A.shape[0]
    lo, s = _side_range(A, name, params.normalize)
    diag = (np.diagonal(A).astype(np.float64) - lo) / s
    rowsum = (_row_sums(A) - n * lo) / s - diag
    c_loop, c_excl = w_loop / (n - 1), w_excl / (n - 1)
    prob.dbase += c_loop * rowsum[at]
    F, E = sums(A, lo, s, diag, prob, shat_block, mul and c_excl > 0)
    prob.nbase += c_loop * F
    if E is not None:
        prob.dbase += c_excl * E
    return lo, s, c_loop, c_excl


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
