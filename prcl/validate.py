"""Input checks at the API boundary: every problem becomes an InputError naming the argument."""
from __future__ import annotations

import warnings

import numpy as np

from .errors import InputError

#: Rows per block when a large matrix is scanned or converted, to bound temporary memory.
BLOCK_ROWS = 512
#: Rows per block of l2_normalize_rows.
NORM_ROWS = 1 << 16


class AsymmetryWarning(UserWarning):
    """S_db or S_q is not symmetric; its rows are used as given (Q_jl with j the row)."""


def as_matrix(X, name: str) -> np.ndarray:
    """Return X as a 2-D real array without copying where possible (memmaps stay memmaps)."""
    if isinstance(X, np.ndarray):
        A = X
    else:
        try:
            A = np.asarray(X)
        except Exception as e:
            raise InputError(f"{name} cannot be read as an array: {e}") from None
    if A.dtype.kind not in "fiu":
        what = {"c": "complex", "b": "boolean", "O": "object", "U": "string", "S": "bytes"}.get(
            A.dtype.kind, str(A.dtype))
        raise InputError(f"{name} must hold real numbers, got a {what} array (dtype {A.dtype})")
    if A.ndim != 2:
        raise InputError(f"{name} must be a 2-D matrix, got {A.ndim}-D with shape {A.shape}")
    if A.shape[0] == 0 or A.shape[1] == 0:
        raise InputError(f"{name} is empty (shape {A.shape})")
    return A


def as_ground_truth(G, name: str, shape=None) -> np.ndarray:
    """A ground-truth matrix (booleans, or numbers that are all 0 or 1) as a boolean array;
    InputError naming ``name`` and the first offending value, or a shape other than ``shape``."""
    G = np.asarray(G)
    if G.ndim != 2:
        raise InputError(f"{name}: ground truth must be a 2-D matrix, got {G.ndim}-D with shape {G.shape}")
    if shape is not None and G.shape != tuple(shape):
        raise InputError(f"{name} must have the shape of S {tuple(shape)}, got {G.shape}")
    if G.dtype == bool:
        return G
    if G.dtype.kind not in "iuf":
        raise InputError(f"{name}: ground truth must be boolean or 0/1, got dtype {G.dtype}")
    ok = np.isin(G, (0, 1))
    if not ok.all():
        i, j = np.argwhere(~ok)[0]
        raise InputError(f"{name}: ground truth must be boolean or 0/1, found {G[i, j].item()!r} "
                         f"at [{i}, {j}]")
    return G.astype(bool)


def min_max_finite(A: np.ndarray, name: str):
    """One blocked pass: (min, max) of A, or InputError with the count and first non-finite index."""
    lo, hi = np.inf, -np.inf
    bad, first = 0, None
    for r0 in range(0, A.shape[0], BLOCK_ROWS):
        blk = np.asarray(A[r0:r0 + BLOCK_ROWS])
        if A.dtype.kind == "f":
            fin = np.isfinite(blk)
            if not fin.all():
                nb = int(blk.size - np.count_nonzero(fin))
                if first is None:
                    i, j = np.argwhere(~fin)[0]
                    first = (int(i) + r0, int(j), blk[i, j])
                bad += nb
                continue
        lo = min(lo, float(blk.min()))
        hi = max(hi, float(blk.max()))
    if bad:
        i, j, v = first
        raise InputError(f"{name} has {bad} non-finite value{'s' if bad > 1 else ''} "
                         f"(NaN/inf); the first is {v} at [{i}, {j}]")
    return lo, hi


def normalization(A: np.ndarray, name: str, normalize: bool, purpose: str | None = None):
    """SPEC 1: (lo, scale) with norm(A) = (A - lo) * scale, or (0, None) without normalisation;
    checks the values on the way (non-finite, constant; purpose: what needs norm(A), for the
    message)."""
    lo, hi = min_max_finite(A, name)
    if not normalize:
        return 0.0, None
    if hi == lo:
        raise InputError(f"{name} is constant (every value is {lo:g}): it cannot be "
                         "min-max normalised" + (f" ({purpose} needs norm({name}))" if purpose else ""))
    return lo, 1.0 / (hi - lo)


def fill_normalized(dst: np.ndarray, A: np.ndarray, lo=0.0, scale=None, transpose=False):
    """dst[...] = (A - lo) * scale (or A; A^T with transpose) in row blocks, computed in
    float64 and stored in dst's dtype: no full-size temporary, memmaps read block by block."""
    rows = dst.shape[0]
    for r0 in range(0, rows, BLOCK_ROWS):
        r1 = min(rows, r0 + BLOCK_ROWS)
        src = A[:, r0:r1].T if transpose else A[r0:r1]
        if scale is None:
            dst[r0:r1] = src
        else:
            dst[r0:r1] = (np.asarray(src, dtype=np.float64) - lo) * scale


def normalized_float32(A: np.ndarray, name: str, normalize: bool) -> np.ndarray:
    """SPEC 1 in float32 on the host (one float32 copy, no float64 temporary)."""
    lo, scale = normalization(A, name, normalize)
    out = np.empty(A.shape, dtype=np.float32)
    fill_normalized(out, A, lo, scale)
    return out


def check_square(A, name: str, n: int, side: str, shape) -> np.ndarray:
    """A as a matrix (as_matrix), which must be n x n: side is "M x M" or "N x N", shape S's."""
    A = as_matrix(A, name)
    if A.shape != (n, n):
        raise InputError(f"{name} must be {side} = {n} x {n} (S is {shape[0]} x {shape[1]}), got "
                         f"{A.shape[0]} x {A.shape[1]}")
    return A


def check_inputs(S, S_db, S_q):
    """Shapes and dtypes of the three inputs; returns the arrays (unconverted) and M, N."""
    S = as_matrix(S, "S")
    M, N = S.shape
    checked = []
    for A, name, n, side, images, letter in ((S_db, "S_db", M, "M x M", "database", "M"),
                                              (S_q, "S_q", N, "N x N", "query", "N")):
        if A is not None:
            A = check_square(A, name, n, side, S.shape)
            if n < 2:
                raise InputError(f"{name} needs {letter} >= 2 {images} images (its factors divide by "
                                 f"{letter} - 1); S has {letter} = {n}: pass {name}=None")
        checked.append(A)
    S_db, S_q = checked
    return S, S_db, S_q, M, N


def warn_if_asymmetric(A: np.ndarray, name: str, stacklevel: int = 4) -> bool:
    """Warn (AsymmetryWarning) when A differs from its transpose beyond float32 rounding."""
    worst = 0.0
    n = A.shape[0]
    for r0 in range(0, n, BLOCK_ROWS):
        blk = np.asarray(A[r0:r0 + BLOCK_ROWS], dtype=np.float64)
        worst = max(worst, float(np.max(np.abs(blk - np.asarray(A[:, r0:r0 + BLOCK_ROWS]).T))))
    scale = max(float(np.max(np.abs(A))), 1e-30)
    if worst > 1e-5 * scale:
        warnings.warn(f"{name} is not symmetric (max |{name} - {name}^T| = {worst:.3g}); "
                      f"row j of {name} is used as the similarities of image j",
                      AsymmetryWarning, stacklevel=stacklevel)
        return True
    return False


#: Every entry point runs on the device ("opencl") or as the float64 reference ("numpy").
BACKENDS = ("opencl", "numpy")


def check_backend(backend, progress=None):
    """backend is one of BACKENDS; progress is None or a callable."""
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if progress is not None and not callable(progress):
        raise InputError("progress must be a callable (iteration, delta, w_seq) or None")


def l2_normalize_rows(X, name: str) -> np.ndarray:
    """Descriptors X (n x d) as float32 with L2-normalised rows (the norms in float64); NaN /
    inf and all-zero rows are InputErrors naming ``name``."""
    X = as_matrix(X, name)
    min_max_finite(X, name)
    out = np.empty(X.shape, dtype=np.float32)
    norms = np.empty(X.shape[0])
    # in row blocks: no float64 copy of X (2 GB at 10^6 x 256)
    for r0 in range(0, X.shape[0], NORM_ROWS):
        c = np.asarray(X[r0:r0 + NORM_ROWS], dtype=np.float32)
        norms[r0:r0 + c.shape[0]] = n = np.linalg.norm(c.astype(np.float64), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):    # a zero row: the error below
            out[r0:r0 + c.shape[0]] = c / n[:, None]
    zero = np.flatnonzero(norms == 0)
    if zero.size:
        raise InputError(f"{name} has {zero.size} all-zero descriptor row(s) (first: row {zero[0]}); "
                         "they cannot be L2-normalised")
    return out


def descriptor_pair(X_db, X_q, min_rows: int = 1):
    """(A, B): X_db and X_q L2-normalised (l2_normalize_rows), checked to have one descriptor
    length; min_rows=2 also needs M, N >= 2 (the factors divide by M - 1, N - 1)."""
    A, B = l2_normalize_rows(X_db, "X_db"), l2_normalize_rows(X_q, "X_q")
    if A.shape[1] != B.shape[1]:
        raise InputError(f"X_db and X_q must have the same descriptor length, got {A.shape[1]} "
                         f"and {B.shape[1]}")
    for n, name, letter in ((A.shape[0], "X_db", "M"), (B.shape[0], "X_q", "N")):
        if n < min_rows:
            raise InputError(f"{name} needs {letter} >= {min_rows} descriptors (its factors divide by "
                             f"{letter} - 1), got {n}")
    return A, B
