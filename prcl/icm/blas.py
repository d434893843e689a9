"""The host-BLAS path of the dense reducer: the four GEMMs of an iteration through numpy's BLAS.

On a CPU OpenCL device (PoCL) device buffers live in host memory and map without a copy, so
the GEMM-shaped part of the ICM update (D0 @ P, D0 @ P^2, P @ Q0^T, P^2 @ Q0^T: all of the
4 M N (M + N) flops of a `mul` iteration) can run in a tuned host BLAS on the mapped buffers,
while the sequence term, the update and the max |delta| reduction stay on the OpenCL device.
This is the default on CPU devices because it measured faster than every OpenCL kernel tried
(benchmarks/README.md). For `min` only the loop sums go through BLAS; the comparison sums
stay in OpenCL (kernels/reduce.cl with PRCL_LOOP=0).

With scipy installed its ``sgemm`` accumulates into num / den in place (C = alpha A B + beta C),
so the path needs no M x N buffer of its own (num holds P^2 until it gets its value); without
scipy numpy.matmul is used with row-block temporaries.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import InputError


#: ``scipy`` / ``numpy``: which host GEMM the blas path uses (default: scipy where installed).
HOST_BLAS_ENV = "PRCL_HOST_BLAS"
#: Rows per block of the numpy.matmul fallback (large: every call packs the whole right operand).
FALLBACK_BLOCK_ROWS = 1024


def _scipy_sgemm():
    try:
        from scipy.linalg.blas import sgemm
    except Exception:      # scipy is optional
        return None
    return sgemm


class HostSums:
    """num / den of the prior and intra-set factors of one iterate, computed on host arrays.

    D0 (M x M) and QT (N x N, QT[l, j] = Q0[j, l]) are float32 with zero diagonals (either may
    be None). a_row / a_col are c_loop * rowsum(D0) and c_loop * rowsum(Q0) (float32 vectors).
    ``excl=True`` (method `mul`) also writes den; ``excl=False`` (method `min`) writes num only,
    the comparison kernels then write den.
    """

    def __init__(self, M, N, D0, a_row, c_loop_db, c_excl_db, QT, a_col, c_loop_q, c_excl_q,
                 excl: bool, use_scipy: bool | None = None, shat_norm=None):
        """shat_norm: (lo, scale) float32: the shat view given to __call__ holds the raw S,
        S_hat = (S - lo) * scale (float32, as the kernels compute it); None: shat is S_hat."""
        self.M, self.N = M, N
        self.shat_norm = None
        if shat_norm is not None and (shat_norm[0] != 0 or shat_norm[1] != 1):
            self.shat_norm = (np.float32(shat_norm[0]), np.float32(shat_norm[1]))
        self.D0, self.QT = D0, QT
        self.a_row = None if a_row is None else np.asarray(a_row, dtype=np.float32)
        self.a_col = None if a_col is None else np.asarray(a_col, dtype=np.float32)
        self.c_loop_db, self.c_excl_db = float(c_loop_db), float(c_excl_db)
        self.c_loop_q, self.c_excl_q = float(c_loop_q), float(c_excl_q)
        self.excl = excl
        if use_scipy is None:
            env = os.environ.get(HOST_BLAS_ENV, "").strip().lower()
            if env not in ("", "scipy", "numpy"):
                raise InputError(f"{HOST_BLAS_ENV} must be scipy or numpy, got {env!r}")
            use_scipy = None if env == "" else env == "scipy"
        sgemm = _scipy_sgemm() if use_scipy in (None, True) else None
        if use_scipy and sgemm is None:
            raise ImportError("scipy.linalg.blas is not available")
        self._sgemm = sgemm
        self._tmp = None

    @property
    def backend(self) -> str:
        return "scipy sgemm (beta=1)" if self._sgemm is not None else "numpy.matmul"

    @property
    def nbytes(self) -> int:
        return 0 if self._tmp is None else sum(t.nbytes for t in self._tmp)

    # -- the GEMMs: C += alpha * A @ B on C-ordered arrays ---------------------------------
    def _gemm_acc(self, alpha, A, B, C):
        """C += alpha * (A @ B), in place, all float32 C-contiguous."""
        if self._sgemm is not None:
            # C-ordered X is the Fortran-ordered X^T: C^T = alpha B^T A^T + C^T, no copies.
            out = self._sgemm(alpha, B.T, A.T, beta=1.0, c=C.T, overwrite_c=1)
            if not np.shares_memory(out, C):      # f2py copied (should not happen)
                C[...] = out.T
            return
        rows = A.shape[0]
        block = min(rows, FALLBACK_BLOCK_ROWS)
        if self._tmp is None or self._tmp[0].shape[0] < block or self._tmp[0].shape[1] != C.shape[1]:
            self._tmp = [np.empty((block, C.shape[1]), dtype=np.float32)]
        tmp = self._tmp[0]
        for r0 in range(0, rows, block):
            r1 = min(rows, r0 + block)
            t = tmp[:r1 - r0]
            np.matmul(A[r0:r1], B, out=t)
            t *= np.float32(alpha)
            C[r0:r1] += t

    def __call__(self, P, shat, num, den):
        """Write num (and den with excl) for iterate P; all arguments are M x N float32 views.

        num doubles as the P^2 scratch of the exclusion sums before it receives its own
        value, so the path needs no M x N buffer of its own.
        """
        f32 = np.float32
        if self.excl:
            T = num
            np.multiply(P, P, out=T)
            e_db = self.c_excl_db if self.D0 is not None else 0.0
            e_q = self.c_excl_q if self.QT is not None else 0.0
            # den = 1 + a_row + a_col + e_db (colsum(P^2) - p^2) + e_q (rowsum(P^2) - p^2)
            #       - e_db (D0 @ P^2) - e_q (P^2 @ Q0^T)
            np.multiply(T, f32(-(e_db + e_q)), out=den)
            col = np.ones(self.N, dtype=f32)
            if self.D0 is not None:
                col += f32(e_db) * T.sum(axis=0, dtype=f32)
            if self.a_col is not None:
                col += self.a_col
            den += col[None, :]
            row = np.zeros(self.M, dtype=f32)
            if self.a_row is not None:
                row += self.a_row
            if self.QT is not None:
                row += f32(e_q) * T.sum(axis=1, dtype=f32)
            den += row[:, None]
            if self.D0 is not None:
                self._gemm_acc(-self.c_excl_db, self.D0, T, den)
            if self.QT is not None:
                self._gemm_acc(-self.c_excl_q, T, self.QT, den)
        if self.shat_norm is None:
            np.copyto(num, shat)
        else:
            np.subtract(shat, self.shat_norm[0], out=num)
            np.multiply(num, self.shat_norm[1], out=num)
        if self.D0 is not None:
            self._gemm_acc(self.c_loop_db, self.D0, P, num)
        if self.QT is not None:
            self._gemm_acc(self.c_loop_q, P, self.QT, num)

    def release(self):
        self._tmp = None
        self.D0 = self.QT = None
