"""The descriptor-form factors that descriptor mode (prcl.icm.descriptors), its reducer
(prcl.icm.lowrank) and the online descriptor paths share: Side (one intra-set side, database or
query, as its Gram range and GEMM factors), reduce_rank (a side with d > n on n dimensions),
and S_hat = norm(X_db X_q^T) as a range and a right factor (shat_factor). It sits below every
module that uses it, so that none of them imports another for these types.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..validate import fill_normalized, normalization

#: Rows per block of the lo/hi pass over the Gram matrix (at most, and at most 16 MB a block).
GRAM_BLOCK = 1024
GRAM_FLOATS = 1 << 22


def gram_range(X: np.ndarray, block: int | None = None):
    """(min, max) of X X^T over all pairs, diagonal included, in one blocked pass (float32
    products, like the dense S_db = X X^T); only the upper block triangle is computed."""
    lo, hi = math.inf, -math.inf
    n = X.shape[0]
    if block is None:
        block = max(1, min(GRAM_BLOCK, GRAM_FLOATS // n))
    for r0 in range(0, n, block):
        G = X[r0:r0 + block] @ X[r0:].T
        lo = min(lo, float(G.min()))
        hi = max(hi, float(G.max()))
        del G                                   # one block alive at a time
    return lo, hi

def similarity_range(A: np.ndarray, B: np.ndarray, block: int | None = None):
    """(min, max) of A B^T in one blocked pass (float32 products, as similarity_matrix)."""
    lo, hi = math.inf, -math.inf
    if block is None:
        block = max(1, min(GRAM_BLOCK, GRAM_FLOATS // B.shape[0]))
    for r0 in range(0, A.shape[0], block):
        S = A[r0:r0 + block] @ B.T
        lo = min(lo, float(S.min()))
        hi = max(hi, float(S.max()))
        del S
    return lo, hi

def shat_scale(A: np.ndarray, B: np.ndarray, normalize: bool):
    """(lo, 1 / (hi - lo)) of S = A B^T for SPEC 1 (0, 1 with normalize=False); a constant S
    is an InputError."""
    if not normalize:
        return 0.0, 1.0
    lo, hi = similarity_range(A, B)
    if hi == lo:
        raise InputError(f"S = X_db X_q^T is constant (every value is {lo:g}): it cannot be "
                         "min-max normalised")
    return lo, 1.0 / (hi - lo)

def similarity_matrix(A: np.ndarray, B: np.ndarray, normalize: bool) -> np.ndarray:
    """S_hat = norm(A B^T) as one float32 M x N array, normalised in place block by block
    (SPEC 1 as validate.normalization / fill_normalized do it for a given S)."""
    S = A @ B.T
    lo, scale = normalization(S, "S = X_db X_q^T", normalize)
    if scale is not None:
        fill_normalized(S, S, lo, scale)
    return S

def reduce_rank(X: np.ndarray) -> np.ndarray:
    """An n x n factor F with F F^T = X X^T (float64: the Cholesky factor of the Gram matrix,
    or, where that is not positive definite, R^T of the reduced QR X^T = Q R).

    Only the Gram matrix of a side enters the per-iteration sums, so a side with more
    dimensions than images (d > n) can run on n dimensions: every product costs n / d less.
    (Cholesky first: LAPACK's tall QR of X^T took 1-5 s for 2048 x 300 with two OpenBLAS threads
    on the loaded 2-core machine, 0.1 s single-threaded; the Gram matrix and its Cholesky
    factor take milliseconds.)"""
    X64 = X.astype(np.float64)
    try:
        F = np.linalg.cholesky(X64 @ X64.T)
        if np.isfinite(F).all():
            return np.ascontiguousarray(F, dtype=np.float32)
    except np.linalg.LinAlgError:
        pass
    _, R = np.linalg.qr(X64.T, mode="reduced")
    return np.ascontiguousarray(R.T, dtype=np.float32)


def row_moments(X: np.ndarray):
    """(diag(X X^T), X X^T 1) in float64: the two O(M d) sums Side's factors come from (the
    normalisation's lo and s are applied after, so a saved map stores these)."""
    X64 = X.astype(np.float64)
    return np.einsum("ij,ij->i", X64, X64), X64 @ X64.sum(axis=0)


class Side:
    """One intra-set side (database or query) in descriptor form.

    With D = (X X^T - lo) / s, g = diag(D), D0 = D - diag(g):
      loop  = D0 Y  = Lb (Xa^T Y) - g o Y          (Xa = [X, 1],  Lb = [X / s, -lo / s])
      mul   = colsum(Y^2) - Y^2 - D0 Y^2 = -(Le (Xa^T Y^2)) - (1 - g) o Y^2   (Le = [X / s, -lo / s - 1])
    """

    def __init__(self, X: np.ndarray, name: str, w_loop: float, w_excl: float, normalize: bool,
                 gram=None, moments=None):
        # gram: (min, max) of X X^T where already known (prcl.Online.prepare: a saved map)
        n, d = X.shape
        if n < 2:
            raise InputError(f"{name} needs at least 2 descriptors (its factors divide by n - 1), got {n}")
        self.reduced = d > n
        if self.reduced:
            X = reduce_rank(X)
            d = n
        self.name, self.n, self.d = name, n, d
        self.X = X
        if normalize:
            lo, hi = gram_range(X) if gram is None or self.reduced else gram
            if hi == lo:
                raise InputError(f"{name} {name}^T is constant (every value is {lo:g}): it cannot "
                                 "be min-max normalised (are all descriptors identical?)")
            s = hi - lo
        else:
            lo, s = 0.0, 1.0
        self.lo, self.s = lo, s
        # moments: row_moments(X) where already known (a saved map: no float64 copy of X)
        diag, xdot = row_moments(X) if moments is None or self.reduced else moments
        self.g = (diag - lo) / s                                  # normalised diagonal, float64
        self.rowsum = (xdot - lo * n) / s - self.g                # sum_{k != i} D_ik
        self.c_loop = w_loop / (n - 1)
        self.c_excl = w_excl / (n - 1)
        self.a = self.c_loop * self.rowsum                        # a_loop per image, float64
        self._panels = {}

    # the panels, made at their first use (the online candidate mode needs none of them, the
    # online dense mode not Le: ~0.4 s of a restart at 100k x 256)
    def _panel(self, name, make):
        if self._panels.get(name) is None:
            self._panels[name] = make()
        return self._panels[name]

    @property
    def Xa(self) -> np.ndarray:
        """[X, 1] (float32, n x (d + 1))."""
        return self._panel("Xa", lambda: np.ascontiguousarray(
            np.hstack([self.X, np.ones((self.n, 1), dtype=np.float32)])))

    @property
    def Lb(self) -> np.ndarray:
        """[X / s, -lo / s] (float64)."""
        return self._panel("Lb", lambda: np.hstack([self.X / self.s,
                                                    np.full((self.n, 1), -self.lo / self.s)]))

    @property
    def Le(self) -> np.ndarray:
        """[X / s, -lo / s - 1] (float64)."""
        return self._panel("Le", lambda: np.hstack([self.X / self.s,
                                                    np.full((self.n, 1), -self.lo / self.s - 1.0)]))

    @Xa.setter
    def Xa(self, value):
        self._panels["Xa"] = value

    @Lb.setter
    def Lb(self, value):
        self._panels["Lb"] = value

    @Le.setter
    def Le(self, value):
        self._panels["Le"] = value


def shat_factor(A: np.ndarray, B: np.ndarray, normalize: bool) -> np.ndarray:
    """R (d + 1) x N with [A, 1] @ R = norm(A B^T) (SPEC 1; A B^T itself with normalize=False)."""
    lo, scale = shat_scale(A, B, normalize)
    R = np.empty((A.shape[1] + 1, B.shape[0]), dtype=np.float32)
    R[:-1] = B.T * np.float32(scale)
    R[-1] = -lo * scale
    return R
