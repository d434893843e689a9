"""Loop and exclusion sums on the device (kernels/reduce.cl), behind one small interface.

A *reducer* owns the intra-set data of a run and, given the current iterate P on the device,
writes num = -b/2 and den = a of the prior and intra-set factors for every node (SPEC 2).
:class:`DenseReducer` holds normalised S_db / S_q; a descriptor-space (low-rank) reducer can
stand in for it by offering the same ``nbytes`` / ``__call__`` / ``release``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validate import normalized_float32, warn_if_asymmetric

KERNEL_FILE = "reduce.cl"
#: Every matrix buffer gets this many zeroed floats past its end: the last column block of
#: a kernel may load a full vector across a row end (never storing those lanes).
SLACK_FLOATS = 16


@dataclass(frozen=True)
class Plan:
    """Register blocking of the reduce kernels: a per-device choice."""
    vec: int = 8          # columns per work-item (float vector width)
    rows: int = 8         # rows per work-item
    local0: int = 8       # work-items per group along the columns

    @staticmethod
    def for_device(handle) -> "Plan":
        if handle.is_cpu:
            return Plan(vec=8, rows=8, local0=8)
        # GPUs: narrow vectors so neighbouring work-items read neighbouring memory (coalesced),
        # many work-items per group; the D / Q scalar of a row is a broadcast.
        return Plan(vec=4, rows=4, local0=64)


def device_matrix(handle, A: np.ndarray):
    """Upload a float32 matrix with SLACK_FLOATS zeroed floats after it."""
    cl = handle.cl
    flat = np.zeros(A.size + SLACK_FLOATS, dtype=np.float32)
    flat[:A.size] = A.reshape(-1)
    return cl.Buffer(handle.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=flat)


def empty_matrix(handle, M: int, N: int):
    """A zero-filled M x N float32 device matrix with slack."""
    cl = handle.cl
    nbytes = 4 * (M * N + SLACK_FLOATS)
    buf = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, nbytes)
    cl.enqueue_fill_buffer(handle.queue, buf, np.float32(0), 0, nbytes)
    return buf


def _side_matrix(A, name, normalize, transpose):
    """Normalised float32 intra-set matrix with zero diagonal, and its row sums (float64)."""
    X = normalized_float32(A, name, normalize)
    np.fill_diagonal(X, 0.0)
    rowsum = X.sum(axis=1, dtype=np.float64)
    if warn_if_asymmetric(A, name) and transpose:
        X = np.ascontiguousarray(X.T)
    return X, rowsum


class DenseReducer:
    """Dense S_db / S_q on the device: O(M N (M + N)) work per iteration, M^2 + N^2 floats."""

    def __init__(self, handle, M, N, S_db, S_q, params, plan: Plan | None = None):
        self.handle, self.M, self.N, self.params = handle, M, N, params
        self.plan = plan or Plan.for_device(handle)
        self.sides = []          # (kernel name, matrix buffer, a-vector buffer, c_loop, c_excl)
        cl = handle.cl
        for name, A, kname, w_loop, w_excl, n in (
                ("S_db", S_db, "prcl_reduce_db", params.w_loop_db, params.w_excl_db, M),
                ("S_q", S_q, "prcl_reduce_q", params.w_loop_q, params.w_excl_q, N)):
            if A is None:
                continue
            X, rowsum = _side_matrix(A, name, params.normalize, transpose=(name == "S_q"))
            c_loop = w_loop / (n - 1)
            a_vec = (c_loop * rowsum).astype(np.float32)
            mbuf = device_matrix(handle, X)
            abuf = cl.Buffer(handle.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                             hostbuf=a_vec)
            del X
            self.sides.append((kname, mbuf, abuf, np.float32(c_loop), np.float32(w_excl / (n - 1))))
        self._kernels = []
        for idx, (kname, *_rest) in enumerate(self.sides):
            defines = {"PRCL_VEC": self.plan.vec, "PRCL_ROWS": self.plan.rows,
                       "PRCL_MIN": int(params.method == "min"), "PRCL_FIRST": int(idx == 0)}
            self._kernels.append(handle.kernel([KERNEL_FILE], kname, defines))

    @property
    def has_sums(self) -> bool:
        return bool(self.sides)

    @staticmethod
    def nbytes(M, N, has_db, has_q) -> int:
        """Device bytes this reducer holds (the matrices and their row-sum vectors)."""
        return 4 * ((M * M + M + SLACK_FLOATS) * bool(has_db) + (N * N + N + SLACK_FLOATS) * bool(has_q))

    def __call__(self, P, shat, num, den):
        """Enqueue the side reductions of iterate P into num / den (in-order queue)."""
        pl = self.plan
        g0 = -(-self.N // pl.vec)
        g1 = -(-self.M // pl.rows)
        for kern, (kname, mbuf, abuf, c_loop, c_excl) in zip(self._kernels, self.sides):
            l0 = self.handle.local_size(kern, pl.local0)
            gsize = (-(-g0 // l0) * l0, g1)
            kern(self.handle.queue, gsize, (l0, 1), np.int32(self.M), np.int32(self.N),
                 mbuf, P, shat, abuf, c_loop, c_excl, num, den)

    def release(self):
        for _, mbuf, abuf, _, _ in self.sides:
            mbuf.release()
            abuf.release()
        self.sides = []
