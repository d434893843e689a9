"""The sequence baselines of SPEC.md section 7 on the device (kernels/baselines.cl).

- :func:`seqslam`: SeqSLAM (Milford & Wyeth 2012): OpenSeqSLAM's local contrast enhancement
  along the database axis, then SeqConv's line search on -DD (the mean, -min over slopes);
- :func:`delta` / :func:`delta_descriptors`: Delta descriptors (Garg et al. 2020) from the raw
  dot-product matrices S, S_db, S_q, or from the descriptors;
- :func:`diagonal`: the mean of norm(S) along the slope-1 diagonal over the trailing L frames.

Each returns a float32 M x N matrix, higher = more similar, so SPEC 6's metric applies.
``backend="numpy"`` runs the float64 reference (prcl/reference.py) instead of the kernels.

How the device computes them (never an M x M or N x N matrix, every pass O(M N window)):
- the contrast enhancement writes Z = -DD (before DD's global shift, which only moves the
  result by a constant: SeqConv(-DD) = SeqConv(Z) - max Z, norm(-DD) = norm(Z)), one
  work-item per entry over its window of up to R + 1 rows; min / max are a device reduction;
- SeqSLAM's line search and the Diagonal are SeqConv's line kernel (kernels/seqconv.cl with
  the exact offset table, prcl.seqconv.seq_defines; the Diagonal with the single slope 1.0,
  causal) through an affine map;
- Delta's K S K^T is two 1-D passes: the row pass K_db S on the host in float64 (prefix sums
  in row blocks, O(M N), :func:`delta_rows`), each row's mean subtracted before the single
  rounding to float32, then the column pass on the device fused with the cosine (the exact
  term mean_i (K_q 1)_u added back); the norms in float64 on the host from the band of
  S_db / S_q within L - 1 of the diagonal (O(M L^2), :func:`delta_sq_norms`). Dot products
  of descriptors that are not centred are large, nearly equal sums: K S K^T of S rounded to
  float32 lost up to 0.14 in the cosines for descriptors with an offset of 10 (see
  tests/test_baselines.py::test_delta_keeps_its_precision_for_offset_and_stationary_descriptors).
:func:`delta_descriptors` applies the same float64 row pass to the descriptors
(O((M + N) d)); the cosine similarities of the M x d and N x d results (an M x N x d product)
are computed by the host BLAS in float32, as in prcl's descriptor mode (no kernel runs).
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .optimize import check_backend, check_memory
from .params import SLOPES_TENTHS, _number
from .validate import as_matrix, check_square, min_max_finite, normalization

KERNEL_FILE = "baselines.cl"
BACKENDS = ("opencl", "numpy")
#: OpenSeqSLAM's contrast-enhancement window (R_window): rows i - R//2 .. i + R//2.
SEQSLAM_R = 10
#: The Diagonal baseline's single slope, in tenths (v = 1.0).
DIAGONAL_SLOPES = (10,)
#: Consecutive columns per work-item on CPU devices (one float vector; 1 on GPUs).
CPU_VEC = 8
#: Work-items of the min / max reduction (each scans a strided share; the host combines).
MINMAX_ITEMS = 4096


# ------------------------------------------------------------------------------ checks

def _count(name, value) -> int:
    """An integer >= 1 (prcl.params' check)."""
    return _number(name, value, integer=True, minimum=1)


def _seq_length(L, causal) -> int:
    L = _count("L", L)
    if not causal and L % 2 == 0:
        raise InputError(f"L must be odd for a centred window (L // 2 samples each side), got {L}; "
                         "causal=True takes any L >= 1")
    return L


# ------------------------------------------------------------------------------ Delta on the host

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


# ------------------------------------------------------------------------------ device steps

def _handle(device):
    from .device import get_handle
    return get_handle(device)


def _vec(h) -> int:
    return CPU_VEC if h.is_cpu else 1


def _kernel(h, name):
    """A kernel of baselines.cl (its vector width is the only build option)."""
    return h.kernel([KERNEL_FILE], name, {"PRCL_VEC": _vec(h)})


def _grid(h, kern, n0, n1, want=64):
    """(global, local) for n0 x n1 work-items, n0 rounded up to the work-group size."""
    l0 = h.local_size(kern, want)
    return (-(-n0 // l0) * l0, n1), (l0, 1)


def new_matrix(h, M: int, N: int):
    """An M x N float32 device matrix whose contents the caller overwrites (only the slack
    after it is zeroed, see prcl.reduce.SLACK_FLOATS)."""
    from .reduce import SLACK_FLOATS, _alloc
    buf = _alloc(h, M * N + SLACK_FLOATS)
    h.cl.enqueue_fill_buffer(h.queue, buf, np.float32(0), 4 * M * N, 4 * SLACK_FLOATS)
    return buf


def zscore(h, X, M: int, N: int, R: int = SEQSLAM_R):
    """Z = -DD before its global shift (kernels/baselines.cl prcl_zscore) of the M x N device
    matrix X (norm(S) or S) into a new device matrix; the caller releases it."""
    kern = _kernel(h, "prcl_zscore")
    Z = new_matrix(h, M, N)
    try:
        g, l = _grid(h, kern, -(-N // _vec(h)), M)
        kern(h.queue, g, l, np.int32(M), np.int32(N), np.int32(R // 2), X, Z)
    except BaseException:
        Z.release()
        raise
    return Z


def minmax(h, X, n: int):
    """(min, max) of the first n floats of the device buffer X (a device reduction to
    MINMAX_ITEMS partial pairs, combined on the host)."""
    cl = h.cl
    kern = _kernel(h, "prcl_minmax")
    if _vec(h) > 1:     # CPUs: contiguous chunks, a few per compute unit
        l0 = 1
        G = min(8 * int(h.device.max_compute_units), max(1, n // 4096))
    else:               # GPUs: strided over many work-items
        l0 = h.local_size(kern, 64)
        G = -(-MINMAX_ITEMS // l0) * l0
    chunk = -(-n // G)
    part = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 8 * G)
    try:
        kern(h.queue, (G,), (l0,), np.int64(n), np.int64(chunk), X, part)
        host = np.empty(2 * G, dtype=np.float32)
        cl.enqueue_copy(h.queue, host, part)
    finally:
        part.release()
    return float(host[0::2].min()), float(host[1::2].max())


def affine(h, X, n: int, lo: float, scale: float):
    """X = (X - lo) * scale in place on the device (the first n floats)."""
    kern = _kernel(h, "prcl_affine")
    l0 = h.local_size(kern, 64)
    items = -(-n // _vec(h))
    kern(h.queue, (-(-items // l0) * l0,), (l0,), np.int64(n), np.float32(lo), np.float32(scale), X)


def seq_affine(h, P, out, M: int, N: int, L: int, causal: bool, slopes=SLOPES_TENTHS,
               lo: float = 0.0, scale: float = 1.0):
    """out = (SeqConv(P) - lo) * scale: SeqConv's line mean (kernels/seqconv.cl) over the given
    slopes, max over slopes, through an affine map."""
    from .seqconv import KERNEL_FILE as SEQ_FILE, seq_defines
    width = _vec(h)
    defines = seq_defines(L, True, causal, slopes)
    if width > 1:
        defines["PRCL_SEQ_VEC"] = width
    kern = h.kernel([SEQ_FILE, KERNEL_FILE], "prcl_seq_affine", defines)
    g, l = _grid(h, kern, -(-N // width), M)
    kern(h.queue, g, l, np.int32(M), np.int32(N), P, np.float32(lo), np.float32(scale), out)


def upload_normalized(h, S, lo: float, scale: float):
    """norm(S) = (S - lo) * scale as a new device matrix. A float32 S is copied as it is and
    normalised on the device (the copy is the cheap part of an upload); any other dtype is
    normalised on the host in float64 on the way, before its float32 rounding (which would
    otherwise lose what distinguishes nearby values far from 0)."""
    from .reduce import device_matrix
    if S.dtype != np.float32:
        return device_matrix(h, S, read_only=False, lo=lo, scale=scale)
    X = device_matrix(h, S, read_only=False)
    try:
        affine(h, X, S.shape[0] * S.shape[1], lo, scale)
    except BaseException:
        X.release()
        raise
    return X


def read_matrix(h, buf, M: int, N: int) -> np.ndarray:
    out = np.empty((M, N), dtype=np.float32)
    h.cl.enqueue_copy(h.queue, out, buf)
    return out


def enhance_buffer(h, X, M: int, N: int, enhance: str, L: int = 11, causal: bool = False,
                   R: int = SEQSLAM_R):
    """ICM's S_hat with enhance= (SPEC 7), computed in device memory from the M x N device
    matrix X (norm(S), or S: both give the same result): "contrast" norm(-DD), "seqslam"
    norm(seqslam(S)) (SeqConv's lines with the run's L and causal). Takes X over (it is only
    read, then released, so it may be a read-only buffer) and returns a new buffer holding
    S_hat; on failure everything is released. InputError if the result is constant."""
    bufs = [X]
    try:
        if enhance not in ("contrast", "seqslam"):
            raise InputError(f"enhance must be 'contrast' or 'seqslam', got {enhance!r}")
        Z = zscore(h, X, M, N, R)
        bufs.append(Z)
        bufs.remove(X)
        X.release()
        if enhance == "contrast":          # -DD = Z - max Z: norm(-DD) = norm(Z)
            out, what = Z, "S after contrast enhancement (-DD)"
        else:                              # SeqConv(Z) = seqslam(S) + max Z
            out, what = new_matrix(h, M, N), "seqslam(S)"
            bufs.append(out)
            seq_affine(h, Z, out, M, N, L, causal)
            bufs.remove(Z)
            Z.release()
        lo, hi = minmax(h, out, M * N)
        if not hi > lo:
            raise InputError(f"{what} is constant (every value is {lo:g}): it cannot be min-max "
                             "normalised (every contrast window along the database axis is "
                             f"constant{': S has one row' if M == 1 else ''})")
        affine(h, out, M * N, lo, 1.0 / (hi - lo))
        return out
    except BaseException:
        for b in bufs:
            b.release()
        raise


def _check_memory(h, M, N):
    check_memory(h, M, N, 0)


# ------------------------------------------------------------------------------ the baselines

def seqslam(S, L: int = 11, R: int = SEQSLAM_R, causal: bool = False, device=None,
            backend: str = "opencl") -> np.ndarray:
    """SeqSLAM (SPEC 7): D = 1 - norm(S); per column, DD = (D - mean) / std over the rows
    i - R//2 .. i + R//2 (cut at the borders; 0 where the std is 0), DD - min DD; then
    -min over slopes of the mean of DD along SeqConv's lines (L odd, centred; ``causal``
    as in SeqConv). Returns float32 M x N, higher = more similar."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    causal = bool(causal)
    L = _seq_length(L, causal)
    R = _count("R", R)
    lo, scale = normalization(S, "S", True, purpose="SeqSLAM (D = 1 - norm(S))")
    if backend == "numpy":
        from . import reference
        return reference.seqslam(S, L, R, causal).astype(np.float32)
    h = _handle(device)
    M, N = S.shape
    _check_memory(h, M, N)
    X = upload_normalized(h, S, lo, scale)
    Z = None
    try:
        Z = zscore(h, X, M, N, R)
        _, zmax = minmax(h, Z, M * N)
        seq_affine(h, Z, X, M, N, L, causal, lo=zmax)     # SeqConv(-DD) = SeqConv(Z) - max Z
        return read_matrix(h, X, M, N)
    finally:
        for b in (X, Z):
            if b is not None:
                b.release()


def diagonal(S, L: int = 11, device=None, backend: str = "opencl") -> np.ndarray:
    """Diagonal (SPEC 7): the mean of norm(S) along the slope-1 diagonal over the trailing L
    frames (SeqConv with the single slope 1.0, causal; any L >= 1). float32 M x N."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    L = _count("L", L)
    lo, scale = normalization(S, "S", True, purpose="Diagonal")
    if backend == "numpy":
        from . import reference
        return reference.diagonal(S, L).astype(np.float32)
    h = _handle(device)
    M, N = S.shape
    _check_memory(h, M, N)
    X = upload_normalized(h, S, lo, scale)
    out = None
    try:
        out = new_matrix(h, M, N)
        seq_affine(h, X, out, M, N, L, True, DIAGONAL_SLOPES)
        return read_matrix(h, out, M, N)
    finally:
        for b in (X, out):
            if b is not None:
                b.release()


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
        from . import reference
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
        if h.is_cpu:                             # host memory: fill it in place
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
        cols = _kernel(h, "prcl_delta_cols")
        g, l = _grid(h, cols, -(-N // _vec(h)), M)
        cols(h.queue, g, l, np.int32(M), np.int32(N), np.int32(L), np.float32(w), T, *bufs[1:4], out)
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
        from . import reference
        return reference.delta_descriptors(X_db, X_q, L).astype(np.float32)
    unit = []
    for X in (X_db, X_q):
        A, _ = delta_rows(X, L)                       # K X / w: the scale cancels in the cosine
        inv = _inverse(np.einsum("ij,ij->i", A, A))
        unit.append((A * inv[:, None]).astype(np.float32))
    return unit[0] @ unit[1].T                   # the cosines: host BLAS, float32


__all__ = ["seqslam", "delta", "delta_descriptors", "diagonal", "SEQSLAM_R", "BACKENDS"]
