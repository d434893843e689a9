"""Delta descriptors (Garg et al. 2020; SPEC 7) from the raw dot-product matrices S, S_db, S_q,
or from the descriptors (the row pass on the host in float64, the column pass + cosine on the
device: see prcl/baselines/__init__.py)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..params import _count
from ..reference import baselines as reference
from ..validate import as_matrix, check_backend, check_square, min_max_finite
from . import contrast
from .contrast import _check_memory, _handle, _kernel, new_matrix, read_matrix

KERNEL_FILE = "delta.cl"


def _delta_taps(L):
    """SPEC 7's filter v (+2/L for k < L // 2, -2/L after) and c = (L - 1) // 2."""
    return np.where(np.arange(L) < L // 2, 2.0 / L, -2.0 / L), (L - 1) // 2


def delta_rows(X, L: int, out=None, centre=False, block_bytes=1 << 20):
    """K X / w along axis 0 (SPEC 7's K, w = 2/L) in float64, by prefix sums over row blocks
    of about block_bytes (a sum never runs over more than block + L rows: its rounding stays
    that of a short sum). Written into out (any float dtype: one rounding, from float64), a
    new float64 array by default. With centre=True each output row has its mean r_i
    subtracted first; returns (out, r) (r None without centre). X may be a memmap (read block
    by block). Row t is sum_k s_k X[t + c - k] (s = +1 for k < L // 2, -1 after, in-range rows):
    P[a] - 2 P[b] + P[e] with the prefix sums P and a = t + c + 1, b = t + c - L // 2 + 1,
    e = t + c - L + 1 clipped to 0..n (empty windows are differences of equal sums)."""
    n, m = X.shape
    h, c = L // 2, (L - 1) // 2
    if out is None:
        out = np.empty((n, m), dtype=np.float64)
    r = np.empty(n) if centre else None
    B = max(1, block_bytes // (8 * max(m, 1)))
    P = np.empty((min(B, n) + L, m))
    T = np.empty((min(B, n), m))
    for t0 in range(0, n, B):
        t1 = min(n, t0 + B)
        b = t1 - t0
        k0, k1 = t0 + c - L + 1, t1 + c          # P[k - k0] = sum of X[max(0, k0) .. k - 1]
        r0, r1 = max(0, k0), min(n, k1)
        Pk = P[:k1 - k0 + 1]
        Pk[:r0 - k0 + 1] = 0.0
        if m >= 64:          # row by row: faster than cumsum along axis 0 for wide rows
            Xb, j = X[r0:r1], r0 - k0
            for k in range(r1 - r0):
                np.add(Pk[j + k], Xb[k], out=Pk[j + k + 1])
        else:
            np.cumsum(X[r0:r1], axis=0, dtype=np.float64, out=Pk[r0 - k0 + 1:r1 - k0 + 1])
        if r1 < k1:                              # past the last row: the sum stays
            Pk[r1 - k0 + 1:] = Pk[r1 - k0]
        Tb = T[:b]
        np.add(Pk[L:L + b], Pk[:b], out=Tb)
        Tb -= Pk[L - h:L - h + b]
        Tb -= Pk[L - h:L - h + b]
        if centre:
            r[t0:t1] = Tb.mean(axis=1)
            np.subtract(Tb, r[t0:t1, None], out=out[t0:t1])
        else:
            out[t0:t1] = Tb
    return out, r


def delta_sq_norms(A, L: int) -> np.ndarray:
    """|Delta_i|^2 = (K A K^T)_ii in float64 from the dot products A = X X^T (n x n):
    sum over k, k' of v_k v_k' A[m_k, m_k'] with m_k = i + c - k over the in-range rows,
    O(n L^2). Only A's band is read: B[m, j] = A[m, m + j - (L - 1)] (0 outside A), so
    sum_k' v_k' A[m_k, m_k'] = (B U^T)[m_k, k] with U[k, j] = v[k + L - 1 - j]."""
    n = A.shape[0]
    v, c = _delta_taps(L)
    cols = np.arange(n)[:, None] + (np.arange(2 * L - 1) - (L - 1))[None, :]
    inside = (cols >= 0) & (cols < n)
    B = np.zeros(cols.shape)
    B[inside] = A[np.broadcast_to(np.arange(n)[:, None], cols.shape)[inside], cols[inside]]
    kk = np.arange(L)[:, None] + (L - 1) - np.arange(2 * L - 1)[None, :]       # k' of U[k, j]
    U = np.where((kk >= 0) & (kk < L), v[np.clip(kk, 0, L - 1)], 0.0)
    Y = np.einsum("mj,kj->mk", B, U)          # n x L (einsum: BLAS is slow on this tall shape)
    m = np.arange(n)[:, None] + c - np.arange(L)[None, :]
    ok = (m >= 0) & (m < n)
    terms = np.where(ok, Y[np.clip(m, 0, n - 1), np.arange(L)[None, :]], 0.0)
    return terms @ v


def _inverse(sq):
    """1 / sqrt(sq), 0 where sq <= 0 (a zero norm: the cosine is 0)."""
    return np.where(sq > 0, 1.0 / np.sqrt(np.where(sq > 0, sq, 1.0)), 0.0)


def _upload_vector(h, v):
    cl = h.cl
    return cl.Buffer(h.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                     hostbuf=np.ascontiguousarray(v, dtype=np.float32))


def delta(S, S_db, S_q, L: int = 16, device=None, backend: str = "opencl") -> np.ndarray:
    """Delta descriptors (SPEC 7) from the raw dot products S = X_db X_q^T (M x N),
    S_db = X_db X_db^T (M x M), S_q = X_q X_q^T (N x N), not normalised: the cosine of
    K_db X_db and K_q X_q, num = K_db S K_q^T, norms from the diagonal of K S_db K^T
    (only S_db's and S_q's band within L - 1 of the diagonal is read). 0 where a norm is 0.
    Any L >= 1 (default 16). float32 M x N. The row pass and the norms run in float64 on the
    host (the dot products of descriptors far from 0 are large, nearly equal sums), the
    column pass and the cosine on the device."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    M, N = S.shape
    if S_db is None or S_q is None:
        missing = " and ".join(n for n, A in (("S_db", S_db), ("S_q", S_q)) if A is None)
        raise InputError(f"Delta needs S_db (M x M) and S_q (N x N) dot products: {missing} "
                         "not given (or use delta_descriptors with the descriptors)")
    S_db = check_square(S_db, "S_db", M, "M x M", S.shape)
    S_q = check_square(S_q, "S_q", N, "N x N", S.shape)
    L = _count("L", L)
    for A, name in ((S, "S"), (S_db, "S_db"), (S_q, "S_q")):
        min_max_finite(A, name)     # all of it (one blocked read), though only a band is used
    if backend == "numpy":
        return reference.delta(S, S_db, S_q, L).astype(np.float32)
    h = _handle(device)
    _check_memory(h, M, N)
    w = 2.0 / L
    inv_db = w * _inverse(delta_sq_norms(S_db, L))       # w: the row pass's weight
    inv_q = _inverse(delta_sq_norms(S_q, L))
    bufs = []
    try:
        T = new_matrix(h, M, N)                  # K_db S / w - r, rounded once to float32
        bufs.append(T)
        if h.unified:                            # host memory: fill it in place
            cl = h.cl
            flat, _ = cl.enqueue_map_buffer(h.queue, T, cl.map_flags.WRITE_INVALIDATE_REGION, 0,
                                            (M * N,), np.float32)
            try:
                _, r = delta_rows(S, L, out=flat.reshape(M, N), centre=True)
            finally:
                flat.base.release(h.queue)
        else:
            host = np.empty((M, N), dtype=np.float32)
            _, r = delta_rows(S, L, out=host, centre=True)
            h.cl.enqueue_copy(h.queue, T, host)
        for v in (r, inv_db, inv_q):
            bufs.append(_upload_vector(h, v))
        out = new_matrix(h, M, N)
        bufs.append(out)
        # M, N, L, w, T, r, inv_db, inv_q, out
        cols = _kernel(h, "prcl_delta_cols", "iiifbbbbb", KERNEL_FILE)
        cols((-(-N // contrast._vec(h)), M), M, N, L, w, T, *bufs[1:4], out)
        return read_matrix(h, out, M, N)
    finally:
        for b in bufs:
            b.release()


def delta_descriptors(X_db, X_q, L: int = 16, device=None, backend: str = "opencl") -> np.ndarray:
    """Delta descriptors (SPEC 7) from the descriptors X_db (M x d) and X_q (N x d), as given
    (not L2-normalised): the cosine similarity of K X_db and K X_q (0 where a norm is 0).
    Equals delta(X_db X_q^T, X_db X_db^T, X_q X_q^T). float32 M x N. K X is O((M + N) d) in
    float64 on the host (:func:`delta_rows`), the M x N x d product of the unit rows is the
    host BLAS in float32: no kernel runs (``device`` is accepted like the other baselines')."""
    check_backend(backend, None)
    X_db, X_q = as_matrix(X_db, "X_db"), as_matrix(X_q, "X_q")
    if X_db.shape[1] != X_q.shape[1]:
        raise InputError(f"X_db and X_q must have the same descriptor length, got {X_db.shape[1]} "
                         f"and {X_q.shape[1]}")
    L = _count("L", L)
    min_max_finite(X_db, "X_db")
    min_max_finite(X_q, "X_q")
    if backend == "numpy":
        return reference.delta_descriptors(X_db, X_q, L).astype(np.float32)
    unit = []
    for X in (X_db, X_q):
        A, _ = delta_rows(X, L)                       # K X / w: the scale cancels in the cosine
        inv = _inverse(np.einsum("ij,ij->i", A, A))
        unit.append((A * inv[:, None]).astype(np.float32))
    return unit[0] @ unit[1].T                   # the cosines: host BLAS, float32
