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
- Delta's K S K^T is two 1-D passes (along the rows, then along the columns fused with the
  cosine), the norms come from the (2L - 1)-wide band of S_db / S_q (O(M L^2)).
:func:`delta_descriptors` applies the same row pass to the descriptors (O((M + N) d L)); the
cosine similarities of the M x d and N x d results (an M x N x d product) are computed by the
host BLAS in float32, as in prcl's descriptor mode.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .params import SLOPES_TENTHS
from .validate import as_matrix, min_max_finite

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

def _check_backend(backend):
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


def _integer(name, value, minimum=1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if not (isinstance(value, (float, np.floating)) and float(value).is_integer()):
            raise InputError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value}")
    return value


def _seq_length(L, causal) -> int:
    L = _integer("L", L)
    if not causal and L % 2 == 0:
        raise InputError(f"L must be odd for a centred window (L // 2 samples each side), got {L}; "
                         "causal=True takes any L >= 1")
    return L


def _normalization(S, what):
    """(lo, scale) of norm(S) (SPEC 1), checking finiteness and that S is not constant."""
    lo, hi = min_max_finite(S, "S")
    if hi == lo:
        raise InputError(f"S is constant (every value is {lo:g}): {what} needs norm(S), which a "
                         "constant matrix does not have")
    return lo, 1.0 / (hi - lo)


def _square(A, name, n, side, shape):
    A = as_matrix(A, name)
    if A.shape != (n, n):
        raise InputError(f"{name} must be {side} = {n} x {n} (S is {shape[0]} x {shape[1]}), "
                         f"got {A.shape[0]} x {A.shape[1]}")
    return A


def band(A, L: int) -> np.ndarray:
    """The (2L - 1)-wide band of the n x n matrix A as float32: B[m, e] = A[m, m + e - (L - 1)]
    (0 outside A); the only part of S_db / S_q that Delta's norms read."""
    n = A.shape[0]
    e = np.arange(2 * L - 1) - (L - 1)
    cols = np.arange(n)[:, None] + e[None, :]
    inside = (cols >= 0) & (cols < n)
    rows = np.broadcast_to(np.arange(n)[:, None], cols.shape)
    B = np.zeros(cols.shape, dtype=np.float64)
    B[inside] = np.asarray(A[rows[inside], cols[inside]], dtype=np.float64)
    return B.astype(np.float32)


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
    from .optimize import check_memory
    check_memory(h, M, N, 0)


# ------------------------------------------------------------------------------ the baselines

def seqslam(S, L: int = 11, R: int = SEQSLAM_R, causal: bool = False, device=None,
            backend: str = "opencl") -> np.ndarray:
    """SeqSLAM (SPEC 7): D = 1 - norm(S); per column, DD = (D - mean) / std over the rows
    i - R//2 .. i + R//2 (cut at the borders; 0 where the std is 0), DD - min DD; then
    -min over slopes of the mean of DD along SeqConv's lines (L odd, centred; ``causal``
    as in SeqConv). Returns float32 M x N, higher = more similar."""
    _check_backend(backend)
    S = as_matrix(S, "S")
    causal = bool(causal)
    L = _seq_length(L, causal)
    R = _integer("R", R)
    lo, scale = _normalization(S, "SeqSLAM (D = 1 - norm(S))")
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
    _check_backend(backend)
    S = as_matrix(S, "S")
    L = _integer("L", L)
    lo, scale = _normalization(S, "Diagonal")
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


def _delta_weight(L):
    return 2.0 / L


def _upload_vector(h, v):
    cl = h.cl
    return cl.Buffer(h.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                     hostbuf=np.ascontiguousarray(v, dtype=np.float32))


def _inverse_norms(h, B, L):
    """Device vector of 1 / |Delta_i| (0 for a zero norm) from a band (see :func:`band`)."""
    cl = h.cl
    n = B.shape[0]
    kern = _kernel(h, "prcl_delta_norms")
    bbuf = _upload_vector(h, B)
    inv = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * n)
    try:
        l0 = h.local_size(kern, 64)
        kern(h.queue, (-(-n // l0) * l0,), (l0,), np.int32(n), np.int32(L),
             np.float32(_delta_weight(L)), bbuf, inv)
        h.queue.finish()
    except BaseException:
        inv.release()
        raise
    finally:
        bbuf.release()
    return inv


def delta(S, S_db, S_q, L: int = 16, device=None, backend: str = "opencl") -> np.ndarray:
    """Delta descriptors (SPEC 7) from the raw dot products S = X_db X_q^T (M x N),
    S_db = X_db X_db^T (M x M), S_q = X_q X_q^T (N x N), not normalised: the cosine of
    K_db X_db and K_q X_q, num = K_db S K_q^T, norms from the diagonal of K S_db K^T
    (only S_db's and S_q's band within L - 1 of the diagonal is read). 0 where a norm is 0.
    Any L >= 1 (default 16). float32 M x N."""
    _check_backend(backend)
    S = as_matrix(S, "S")
    M, N = S.shape
    if S_db is None or S_q is None:
        missing = " and ".join(n for n, A in (("S_db", S_db), ("S_q", S_q)) if A is None)
        raise InputError(f"Delta needs S_db (M x M) and S_q (N x N) dot products: {missing} "
                         "not given (or use delta_descriptors with the descriptors)")
    S_db = _square(S_db, "S_db", M, "M x M", S.shape)
    S_q = _square(S_q, "S_q", N, "N x N", S.shape)
    L = _integer("L", L)
    for A, name in ((S, "S"), (S_db, "S_db"), (S_q, "S_q")):
        min_max_finite(A, name)     # all of it (one blocked read), though only a band is used
    if backend == "numpy":
        from . import reference
        return reference.delta(S, S_db, S_q, L).astype(np.float32)
    from .reduce import device_matrix
    h = _handle(device)
    _check_memory(h, M, N)
    w = np.float32(_delta_weight(L))
    bufs = []
    try:
        bufs.append(_inverse_norms(h, band(S_db, L), L))
        bufs.append(_inverse_norms(h, band(S_q, L), L))
        X = device_matrix(h, S, read_only=False)
        bufs.append(X)
        T = new_matrix(h, M, N)
        bufs.append(T)
        rows = _kernel(h, "prcl_delta_rows")
        g, l = _grid(h, rows, -(-N // _vec(h)), M)
        rows(h.queue, g, l, np.int32(M), np.int32(N), np.int32(L), w, X, T)      # K_db S
        cols = _kernel(h, "prcl_delta_cols")
        g, l = _grid(h, cols, -(-N // _vec(h)), M)
        cols(h.queue, g, l, np.int32(M), np.int32(N), np.int32(L), w, T, bufs[0], bufs[1], X)
        return read_matrix(h, X, M, N)
    finally:
        for b in bufs:
            b.release()


def delta_descriptors(X_db, X_q, L: int = 16, device=None, backend: str = "opencl") -> np.ndarray:
    """Delta descriptors (SPEC 7) from the descriptors X_db (M x d) and X_q (N x d), as given
    (not L2-normalised): the cosine similarity of K X_db and K X_q (0 where a norm is 0).
    Equals delta(X_db X_q^T, X_db X_db^T, X_q X_q^T). float32 M x N."""
    _check_backend(backend)
    X_db, X_q = as_matrix(X_db, "X_db"), as_matrix(X_q, "X_q")
    if X_db.shape[1] != X_q.shape[1]:
        raise InputError(f"X_db and X_q must have the same descriptor length, got {X_db.shape[1]} "
                         f"and {X_q.shape[1]}")
    L = _integer("L", L)
    min_max_finite(X_db, "X_db")
    min_max_finite(X_q, "X_q")
    if backend == "numpy":
        from . import reference
        return reference.delta_descriptors(X_db, X_q, L).astype(np.float32)
    from .reduce import device_matrix
    h = _handle(device)
    rows = _kernel(h, "prcl_delta_rows")
    w = np.float32(_delta_weight(L))
    d = X_db.shape[1]
    unit = []
    for X in (X_db, X_q):                      # Delta = K X on the device, O(n d L)
        n = X.shape[0]
        src = device_matrix(h, X)
        dst = None
        try:
            dst = new_matrix(h, n, d)
            g, l = _grid(h, rows, -(-d // _vec(h)), n)
            rows(h.queue, g, l, np.int32(n), np.int32(d), np.int32(L), w, src, dst)
            A = read_matrix(h, dst, n, d)
        finally:
            for b in (src, dst):
                if b is not None:
                    b.release()
        sq = np.einsum("ij,ij->i", A, A, dtype=np.float64)
        inv = np.where(sq > 0, 1.0 / np.sqrt(np.where(sq > 0, sq, 1.0)), 0.0)
        unit.append((A * inv[:, None].astype(np.float32)).astype(np.float32, copy=False))
    return unit[0] @ unit[1].T                   # the cosines: host BLAS, float32


__all__ = ["seqslam", "delta", "delta_descriptors", "diagonal", "SEQSLAM_R", "BACKENDS"]
