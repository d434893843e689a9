"""Loop and exclusion sums on the device (kernels/reduce.cl), behind one small interface.

A *reducer* owns the intra-set data of a run and, given the current iterate P on the device,
writes num = -b/2 and den = a of the prior and intra-set factors for every node (SPEC 2).
:class:`DenseReducer` holds normalised S_db / S_q; a descriptor-space (low-rank) reducer can
stand in for it by offering the same ``has_sums`` / ``nbytes`` / ``__call__`` / ``release``.

Two paths compute the same numbers (tests/test_reduce.py holds both to the float64 reference):

- ``"opencl"``: everything in the register-blocked kernels of kernels/reduce.cl (any device);
- ``"blas"``: the GEMM-shaped sums in the host BLAS (numpy / scipy) on the mapped device
  buffers (prcl/blas.py), the `min` comparison sums in OpenCL (panel kernel). Zero-copy only
  on CPU devices, where it is the default for both methods because it measured faster
  (benchmarks/README.md).

The path is chosen by the ``path`` argument, else the environment variable ``PRCL_REDUCE_PATH``
(``opencl`` / ``blas``), else :func:`default_path`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .validate import fill_normalized, normalization, warn_if_asymmetric

KERNEL_FILE = "reduce.cl"
#: Every matrix buffer gets this many zeroed floats past its end: the last column block of
#: a kernel may load a full vector across a row end (never storing those lanes).
SLACK_FLOATS = 16
PATHS = ("opencl", "blas")
PATH_ENV = "PRCL_REDUCE_PATH"


@dataclass(frozen=True)
class Plan:
    """Register blocking of the reduce kernels: a per-device choice.

    vec: columns per work-item (float vector width); rows: rows per work-item; local0:
    work-items per group along the columns; panel: read the vector operand (P for the
    database side, Q0^T for the query side) from a packed panel layout (kernels/reduce.cl,
    prcl_reduce with PRCL_PANEL) instead of row-major. for_device's CPU choice is the winner of
    benchmarks/tune_plan.py on PoCL (see benchmarks/README.md for the table).
    """
    vec: int = 16
    rows: int = 3
    local0: int = 4
    panel: bool = True

    @staticmethod
    def for_device(handle, method: str = "mul") -> "Plan":
        if handle.is_cpu:
            # measured (benchmarks/README.md): float16 x 3 rows wins on PoCL >= 3.1 (LLVM 15);
            # the PyPI wheel's PoCL 3.0-rc2 (LLVM 14) runs float16 2.4x slower than float8 x 4
            import re
            m = re.search(r"PoCL (\d+)\.(\d+)", str(getattr(handle.device.platform, "version", "")))
            if m and (int(m.group(1)), int(m.group(2))) < (3, 1):
                return Plan(vec=8, rows=4, local0=8, panel=True)
            return Plan(vec=16, rows=3, local0=4, panel=True)
        # GPUs: narrow vectors so neighbouring work-items read neighbouring memory (coalesced),
        # many work-items per group; the D / Q scalar of a row is a broadcast.
        return Plan(vec=4, rows=4, local0=64, panel=False)

    def check(self):
        if self.vec not in (2, 4, 8, 16):
            raise InputError(f"Plan.vec must be 2, 4, 8 or 16, got {self.vec}")
        if not 1 <= self.rows <= 16:
            raise InputError(f"Plan.rows must be in 1..16, got {self.rows}")
        if self.local0 < 1:
            raise InputError(f"Plan.local0 must be >= 1, got {self.local0}")
        if self.vec > SLACK_FLOATS:
            raise InputError(f"Plan.vec {self.vec} exceeds the buffer slack {SLACK_FLOATS}")
        return self


def default_path(handle, method: str = "mul") -> str:
    """``blas`` on CPU devices (zero-copy maps, tuned host GEMM; for `min` the loop sums in BLAS
    and the comparison sums in the panel kernel: 1.83x vs 2.13x the numpy `mul` iteration for
    the fused OpenCL kernel at 2133 x 2253, benchmarks/README.md), else ``opencl``."""
    env = os.environ.get(PATH_ENV, "").strip().lower()
    if env:
        if env not in PATHS:
            raise InputError(f"{PATH_ENV} must be one of {', '.join(PATHS)}, got {env!r}")
        return env
    return "blas" if handle.is_cpu else "opencl"


def _alloc(handle, nfloats, read_only=False):
    cl = handle.cl
    flags = cl.mem_flags.READ_ONLY if read_only else cl.mem_flags.READ_WRITE
    if handle.is_cpu:
        flags |= cl.mem_flags.ALLOC_HOST_PTR        # host memory: maps are zero-copy
    return cl.Buffer(handle.context, flags, 4 * nfloats)


def map_matrix(handle, buf, M, N, write=True, read=True):
    """Map the M x N head of a matrix buffer (blocking); release with ``arr.base.release()``."""
    cl = handle.cl
    flags = 0
    if read:
        flags |= cl.map_flags.READ
    if write:
        flags |= cl.map_flags.WRITE if read else cl.map_flags.WRITE_INVALIDATE_REGION
    arr, _ = cl.enqueue_map_buffer(handle.queue, buf, flags, 0, (M, N), np.float32)
    return arr


def unmap_matrix(handle, arr):
    """Release a map made by map_matrix."""
    arr.base.release(handle.queue)


def device_matrix(handle, A: np.ndarray, read_only=True, lo=0.0, scale=None):
    """Upload a matrix as float32, (A - lo) * scale if scale is given, with SLACK_FLOATS zeroed
    floats after it. On CPU devices the buffer is mapped and filled in row blocks: the device
    buffer is the only float32 copy (a memory-mapped input is read block by block)."""
    cl = handle.cl
    M, N = A.shape
    if handle.is_cpu:
        buf = _alloc(handle, M * N + SLACK_FLOATS, read_only=False)
        flat, _ = cl.enqueue_map_buffer(handle.queue, buf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                        0, (M * N + SLACK_FLOATS,), np.float32)
        fill_normalized(flat[:M * N].reshape(M, N), A, lo, scale)
        flat[M * N:] = 0.0
        flat.base.release(handle.queue)
        return buf
    A32 = np.empty((M, N), dtype=np.float32)
    fill_normalized(A32, A, lo, scale)
    buf = cl.Buffer(handle.context, cl.mem_flags.READ_ONLY if read_only else cl.mem_flags.READ_WRITE,
                    4 * (M * N + SLACK_FLOATS))
    cl.enqueue_copy(handle.queue, buf, A32)
    cl.enqueue_fill_buffer(handle.queue, buf, np.float32(0), 4 * M * N, 4 * SLACK_FLOATS)
    return buf


def empty_matrix(handle, M: int, N: int):
    """A zero-filled M x N float32 device matrix with slack (host memory on CPU devices)."""
    cl = handle.cl
    nbytes = 4 * (M * N + SLACK_FLOATS)
    buf = _alloc(handle, M * N + SLACK_FLOATS)
    cl.enqueue_fill_buffer(handle.queue, buf, np.float32(0), 0, nbytes)
    return buf


class _Side:
    """One intra-set matrix: device buffer (+ a host view when the BLAS path needs it)."""

    def __init__(self, handle, A, name, normalize, transpose_if_asym, want_host):
        cl = handle.cl
        n = A.shape[0]
        lo, scale = normalization(A, name, normalize)
        transpose = bool(transpose_if_asym and warn_if_asymmetric(A, name))
        self.buf = _alloc(handle, n * n + SLACK_FLOATS, read_only=False)
        self.host = None
        self._hostcopy = None
        self.panels = None          # packed copy of the matrix, where a second layout is needed
        if handle.is_cpu:
            flat, _ = cl.enqueue_map_buffer(handle.queue, self.buf,
                                            cl.map_flags.READ | cl.map_flags.WRITE,
                                            0, (n * n + SLACK_FLOATS,), np.float32)
            X = flat[:n * n].reshape(n, n)
        else:
            flat = np.empty(n * n + SLACK_FLOATS, dtype=np.float32)
            X = flat[:n * n].reshape(n, n)
        fill_normalized(X, A, lo, scale, transpose)
        flat[n * n:] = 0.0
        np.fill_diagonal(X, 0.0)
        # row sums of the original orientation: rowsum(D0) for S_db, rowsum(Q0)_j = column sums
        # of the stored QT when transposed, else its row sums (symmetric)
        self.rowsum = (X.sum(axis=0, dtype=np.float64) if transpose
                       else X.sum(axis=1, dtype=np.float64))
        if handle.is_cpu:
            if want_host:
                self.host = X                 # stays mapped (kernels only read the buffer)
                self._map = flat
            else:
                flat.base.release(handle.queue)
        else:
            cl.enqueue_copy(handle.queue, self.buf, flat)
            if want_host:
                self.host = X
                self._hostcopy = flat
            handle.queue.finish()

    def replace_buffer(self, handle, buf):
        """Swap in another device layout of the same matrix (only for sides without a host view)."""
        self.buf.release()
        self.buf = buf

    def release(self, handle):
        if self.panels is not None:
            self.panels.release()
            self.panels = None
        if self.host is not None and self._hostcopy is None:
            self._map.base.release(handle.queue)
            self._map = None
        self.host = self._hostcopy = None
        self.buf.release()


class DenseReducer:
    """Dense S_db / S_q: O(M N (M + N)) work per iteration, M^2 + N^2 floats."""

    def __init__(self, handle, M, N, S_db, S_q, params, plan: Plan | None = None,
                 path: str | None = None, use_scipy: bool | None = None):
        self.handle, self.M, self.N, self.params = handle, M, N, params
        self.path = default_path(handle, params.method) if path is None else path
        if self.path not in PATHS:
            raise InputError(f"path must be one of {', '.join(PATHS)}, got {self.path!r}")
        self.plan = (plan or Plan.for_device(handle, params.method)).check()
        self.sides = []   # (side tag 'db' / 'q', _Side, a-vector buffer, c_loop, c_excl, a-vector host)
        self._host = self._panels = self._pack = None
        self._kernels = []
        try:
            self._build(S_db, S_q, use_scipy)
        except BaseException:          # nothing half-built stays allocated or mapped
            self.release()
            raise

    def _build(self, S_db, S_q, use_scipy):
        handle, M, N, params = self.handle, self.M, self.N, self.params
        is_min = params.method == "min"
        blas = self.path == "blas"
        cl = handle.cl
        for name, A, kname, w_loop, w_excl, n in (
                ("S_db", S_db, "db", params.w_loop_db, params.w_excl_db, M),
                ("S_q", S_q, "q", params.w_loop_q, params.w_excl_q, N)):
            if A is None:
                continue
            side = _Side(handle, A, name, params.normalize, name == "S_q", want_host=blas)
            c_loop = w_loop / (n - 1)
            a_vec = (c_loop * side.rowsum).astype(np.float32)
            try:
                abuf = cl.Buffer(handle.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                 hostbuf=a_vec)
            except BaseException:
                side.release(handle)
                raise
            self.sides.append((kname, side, abuf, np.float32(c_loop),
                               np.float32(w_excl / (n - 1)), a_vec))
        if blas and self.sides:
            from .blas import HostSums
            db = next((s for s in self.sides if s[0] == "db"), None)
            q = next((s for s in self.sides if s[0] == "q"), None)
            self._host = HostSums(
                M, N,
                None if db is None else db[1].host, None if db is None else db[5],
                0.0 if db is None else db[3], 0.0 if db is None else db[4],
                None if q is None else q[1].host, None if q is None else q[5],
                0.0 if q is None else q[3], 0.0 if q is None else q[4],
                excl=not is_min, use_scipy=use_scipy)
        # kernels: every side on the opencl path; only the comparison sums on the blas path
        self.panel = self.plan.panel and (not blas or is_min)
        if not blas or is_min:
            for idx, (kname, *_rest) in enumerate(self.sides):
                defines = {"PRCL_VEC": self.plan.vec, "PRCL_ROWS": self.plan.rows,
                           "PRCL_MIN": int(is_min), "PRCL_FIRST": int(idx == 0),
                           "PRCL_LOOP": int(not blas), "PRCL_SIDE_Q": int(kname == "q"),
                           "PRCL_PANEL": int(self.panel)}
                self._kernels.append(handle.kernel([KERNEL_FILE], "prcl_reduce", defines))
                self._defines = defines
        if self.panel and self.sides:
            self._setup_panels()

    def _setup_panels(self):
        h, pl = self.handle, self.plan
        self._pack = h.kernel([KERNEL_FILE], "prcl_pack_panels", self._defines)   # same program
        nb = -(-self.N // pl.vec)
        for kname, side, *_rest in self.sides:
            if kname == "db":
                self._panels = _alloc(h, nb * pl.vec * self.M + SLACK_FLOATS)
            else:   # Q0^T is constant: pack it once, keep only the panels
                qp = _alloc(h, nb * pl.vec * self.N + SLACK_FLOATS, read_only=False)
                self._pack(h.queue, (nb, self.N), None, np.int32(self.N), np.int32(self.N),
                           side.buf, qp)
                h.queue.finish()
                if side.host is None:
                    side.replace_buffer(h, qp)
                else:       # the host BLAS reads the row-major Q0^T: keep both layouts
                    side.panels = qp

    @property
    def has_sums(self) -> bool:
        return bool(self.sides)

    @property
    def description(self) -> str:
        if self.path == "blas" and self._host is not None:
            extra = " + OpenCL comparison sums" if self._kernels else ""
            return f"blas ({self._host.backend}{extra})"
        p = self.plan
        return f"opencl (vec={p.vec}, rows={p.rows}, local0={p.local0}{', panels' if self.panel else ''})"

    @staticmethod
    def nbytes(M, N, has_db, has_q) -> int:
        """Device bytes this reducer holds at most (the matrices, their row-sum vectors, and
        the packed iterate of the panel plan or the P^2 buffer of the BLAS path; for `min` on
        the BLAS path S_q is held twice, row-major for the BLAS and packed for the kernel)."""
        pad = -(-N // SLACK_FLOATS) * SLACK_FLOATS
        return 4 * ((M * M + M + SLACK_FLOATS) * bool(has_db)
                    + (2 * N * pad + N + SLACK_FLOATS) * bool(has_q)
                    + (M * pad + SLACK_FLOATS) * bool(has_db or has_q))

    def __call__(self, P, shat, num, den):
        """Enqueue the side reductions of iterate P into num / den (in-order queue)."""
        if self._host is not None:
            h, M, N = self.handle, self.M, self.N
            excl = self._host.excl
            views = []
            try:
                views += [map_matrix(h, P, M, N, write=False), map_matrix(h, shat, M, N, write=False),
                          map_matrix(h, num, M, N, read=False)]
                views.append(map_matrix(h, den, M, N, read=False) if excl else None)
                self._host(*views)
            finally:
                for v in views:
                    if v is not None:
                        unmap_matrix(h, v)
        pl, h = self.plan, self.handle
        M, N = np.int32(self.M), np.int32(self.N)
        g0 = -(-self.N // pl.vec)
        g1 = -(-self.M // pl.rows)
        for kern, (kname, side, abuf, c_loop, c_excl, _a) in zip(self._kernels, self.sides):
            l0 = h.local_size(kern, pl.local0)
            if kname == "db":              # A = D0 (M x M), B = P
                A, K = side.buf, M
                if self.panel:
                    self._pack(h.queue, (g0, self.M), None, M, N, P, self._panels)
                B = self._panels if self.panel else P
            else:                           # A = P, B = Q0^T (N x N)
                A, K = P, N
                B = side.buf if side.panels is None else side.panels
            if self.panel:
                grid, local = (g1, -(-g0 // l0) * l0), (1, l0)
            else:
                grid, local = (-(-g0 // l0) * l0, g1), (l0, 1)
            kern(h.queue, grid, local, M, N, K, A, B, P, shat, abuf, c_loop, c_excl, num, den)

    def release(self):
        if getattr(self, "_host", None) is not None:
            self._host.release()
            self._host = None
        for _, side, abuf, *_rest in self.sides:
            side.release(self.handle)
            abuf.release()
        self.sides = []
        if getattr(self, "_panels", None) is not None:
            self._panels.release()
            self._panels = None
