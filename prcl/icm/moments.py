"""The third-moment tensor of descriptors: `mul`'s exclusion sums over every node in
O(d^3 (M + N)) instead of O(M N d) (prcl.icm.indexed's pass-free path; prcl.icm.candidates'
streaming pass where it is the cheaper route).

For x' = [x, 1] and y' = [y, -lo], x'_k . y'_j = T_kj - lo, so V2_j = sum_k x'_k (T_kj - lo)^2
= T3(y'_j, y'_j) with T3 = sum_k x'_k (x) x'_k (x) x'_k, held as its e(e+1)/2 x e upper-triangle
form (e = d + 1): T3 = KR(X')^T X' with the Khatri-Rao rows KR(x')_{pq} = x'_p x'_q, p <= q
(float32 GEMMs over row chunks, added in float64), and V2 = KR(Y') T3w (T3w: the rows p < q
doubled; float32 GEMMs in row chunks): 2 e^3 (M + N) flops per side.

Where the tensor would exceed T3_BYTES or cost more flops (:func:`use_direct`), the same sums
are formed directly in GEMM blocks (:func:`direct_moment`, O(M N d)).
"""
from __future__ import annotations

import numpy as np

#: Rows per chunk of the third-moment GEMMs (their Khatri-Rao chunk is rows x e(e+1)/2 floats).
KR_FLOATS = 1 << 26


def _kr_offsets(e: int) -> np.ndarray:
    """Where row p of the upper triangle starts in a Khatri-Rao row (p <= q, row-major)."""
    return np.concatenate([[0], np.cumsum(np.arange(e, 0, -1))]).astype(np.int64)


def khatri_rao_t(Yt: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The Khatri-Rao rows of Y transposed, from Yt = Y^T (e x n): e(e+1)/2 x n, row (p, q)
    (p <= q, row-major upper triangle) = Y[:, p] Y[:, q] (contiguous writes: 3x faster than
    n x e(e+1)/2)."""
    e, n = Yt.shape
    off = _kr_offsets(e)
    if out is None:
        out = np.empty((int(off[-1]), n), dtype=Yt.dtype)
    for p in range(e):
        np.multiply(Yt[p:p + 1], Yt[p:], out=out[off[p]:off[p + 1]])
    return out


def khatri_rao(Y: np.ndarray) -> np.ndarray:
    """n x e(e+1)/2: row t holds Y[t, p] Y[t, q] for p <= q (row-major upper triangle)."""
    return khatri_rao_t(np.ascontiguousarray(Y.T)).T


def _chunk_rows(e: int) -> int:
    return max(1, KR_FLOATS // (e * (e + 1) // 2))


def take_rows(Y: np.ndarray, rows: np.ndarray | None, r0: int, r1: int) -> np.ndarray:
    """Y[r0:r1], or Y[rows[r0:r1]] where a row subset is given (gathered one chunk at a time:
    no copy of the whole subset)."""
    return Y[r0:r1] if rows is None else Y[rows[r0:r1]]


def _augmented_t(Y, r0, c, col, buf, rows=None):
    """[Y[r0:r0 + c], col]^T (e x c) in buf's first c columns (contiguous); rows: take_rows'."""
    d = Y.shape[1]
    out = buf[:, :c] if c == buf.shape[1] else np.empty((buf.shape[0], c), dtype=buf.dtype)
    out[:d] = take_rows(Y, rows, r0, r0 + c).T
    if col is not None:
        out[d] = col
    return out


def third_moment(X: np.ndarray, col: float | None = 1.0, chunk: int | None = None) -> np.ndarray:
    """T3w (e(e+1)/2 x e, float64) of the rows x' = [x, col] (col None: x itself): T3w[(p, q), r]
    = w_pq sum_k x'_kp x'_kq x'_kr, w_pq = 2 for p < q and 1 for p = q, so that for any y,
    khatri_rao(y) @ T3w = sum_k x'_k (x'_k . y)^2. float32 GEMMs KR(X')^T X' over row chunks,
    added in float64. (Computing only r >= q by symmetry, in column blocks, measured slower:
    the narrow GEMMs ran at 1/2.5 the rate.)"""
    n, d = X.shape
    e = d + (col is not None)
    D2 = e * (e + 1) // 2
    chunk = min(n, chunk or _chunk_rows(e))
    out = np.zeros((D2, e))
    krt = np.empty((D2, chunk), dtype=np.float32)
    xt = np.empty((e, chunk), dtype=np.float32)
    for r0 in range(0, n, chunk):
        c = min(n, r0 + chunk) - r0
        x1t = _augmented_t(X, r0, c, col, xt)
        k = khatri_rao_t(x1t, krt if c == chunk else None)
        out += k @ x1t.T
    off = _kr_offsets(e)
    w = np.full(D2, 2.0)
    w[off[:-1]] = 1.0                       # the diagonal p = q starts each row of the triangle
    out *= w[:, None]
    return out


def third_moment_dense(X: np.ndarray, col: float | None = 1.0) -> np.ndarray:
    """third_moment without the symmetry (every column against every Khatri-Rao row; tests)."""
    x1 = X if col is None else np.hstack([X, np.full((X.shape[0], 1), col, dtype=X.dtype)])
    e = x1.shape[1]
    out = khatri_rao(x1).astype(np.float64).T @ x1.astype(np.float64)
    off = _kr_offsets(e)
    w = np.full(out.shape[0], 2.0)
    w[off[:-1]] = 1.0
    return out * w[:, None]


def contract(T3w: np.ndarray, Y: np.ndarray, col: float | None, out: np.ndarray | None = None,
             chunk: int | None = None, dtype=np.float32, last: np.ndarray | None = None,
             rows: np.ndarray | None = None) -> np.ndarray:
    """n x e: row j = sum_k x'_k (x'_k . y'_j)^2 with y'_j = [y_j, col] (T3w: third_moment's),
    GEMMs in row chunks (dtype: of the GEMMs, float32 by default, and of out where out is
    None). With last (n floats), out gets the first e - 1 columns (its own width may be larger)
    and last the final one. rows: only Y[rows] (n = rows.size; row j of out is Y[rows[j]]'s)."""
    n, d = Y.shape
    n = n if rows is None else rows.size
    e = T3w.shape[1]
    if e != d + (col is not None):
        raise ValueError("T3w and Y do not match")
    chunk = max(1, min(n, chunk or _chunk_rows(e)))
    if out is None:
        out = np.empty((n, e), dtype=dtype)
    T = np.ascontiguousarray(T3w, dtype=dtype)
    krt = np.empty((T.shape[0], chunk), dtype=dtype)
    yt = np.empty((e, chunk), dtype=dtype)
    for r0 in range(0, n, chunk):
        c = min(n, r0 + chunk) - r0
        y1t = _augmented_t(Y, r0, c, col, yt, rows)
        k = khatri_rao_t(y1t, krt if c == chunk else None)
        res = k.T @ T
        if last is None:
            out[r0:r0 + c, :e] = res
        else:
            out[r0:r0 + c, :e - 1] = res[:, :e - 1]
            last[r0:r0 + c] = res[:, e - 1]
    return out


def third_moment_flops(n_side: int, n_other: int, d: int) -> int:
    """GEMM flops of one side's `mul` exclusion sums (T3 over n_side rows, contracted for
    n_other rows)."""
    e = d + 1
    return 2 * e * (e * (e + 1) // 2) * (n_side + n_other)


# ------------------------------------------------------------------------------ the direct route


#: The third-moment route's float64 tensor may take at most this many bytes; above it (large d:
#: e(e+1)/2 x e doubles, 34 GB at d = 2048) or where the direct sums cost fewer flops, `mul`'s
#: exclusion sums are formed directly (direct_moment).
T3_BYTES = 1 << 30
#: Floats per block of direct_moment's GEMM blocks.
DIRECT_BLOCK_FLOATS = 1 << 24
#: Rows of X per float32 GEMM of direct_moment (each added in float64).
DIRECT_ROW_CHUNK = 1 << 14


def direct_moment_flops(n_side: int, n_other: int, d: int) -> int:
    """GEMM flops of direct_moment (the T - lo blocks and the squared blocks against [X, 1])."""
    return 2 * 2 * n_side * n_other * (d + 1)


def use_direct(n_side: int, n_other: int, d: int) -> bool:
    """The direct sums where the tensor would not fit T3_BYTES or costs more flops (n_other: the
    rows of the other set the sums are formed for, those that own a candidate node)."""
    e = d + 1
    return (8 * e * (e * (e + 1) // 2) > T3_BYTES
            or direct_moment_flops(n_side, n_other, d) < third_moment_flops(n_side, n_other, d))


def direct_moment(X: np.ndarray, Y: np.ndarray, lo: float, out: np.ndarray, last: np.ndarray,
                  rows: np.ndarray | None = None):
    """What contract(third_moment(X, 1.0), Y, -lo, out=out, last=last, rows=rows) gives, summed
    directly in O(n_side n_other d): out[j, :d] = sum_k x_k (x_k . y_j - lo)^2 and last[j] =
    sum_k (x_k . y_j - lo)^2 (y_j = Y[rows[j]] where rows is given), float32 GEMM blocks over
    Y's rows and X's row chunks, added in float64."""
    n, d = X.shape
    m = Y.shape[0] if rows is None else rows.size
    X1 = np.hstack([X, np.ones((n, 1), dtype=np.float32)])
    step = max(1, min(m, DIRECT_BLOCK_FLOATS // max(1, min(n, DIRECT_ROW_CHUNK))))
    for j0 in range(0, m, step):
        j1 = min(m, j0 + step)
        acc = np.zeros((j1 - j0, d + 1))
        Yb = np.empty((j1 - j0, d + 1), dtype=np.float32)
        Yb[:, :d] = take_rows(Y, rows, j0, j1)
        Yb[:, d] = -lo                      # [x, 1] . [y, -lo] = T - lo in the GEMM itself
        for r0 in range(0, n, DIRECT_ROW_CHUNK):
            r1 = min(n, r0 + DIRECT_ROW_CHUNK)
            T = X1[r0:r1] @ Yb.T
            np.square(T, out=T)
            acc += T.T @ X1[r0:r1]
        out[j0:j1, :d] = acc[:, :d]
        last[j0:j1] = acc[:, d]
    return out
