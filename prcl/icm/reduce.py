"""Loop and exclusion sums on the device (kernels/reduce.cl), behind one small interface.

A *reducer* owns the intra-set data of a run and, given the current iterate P on the device,
writes num = -b/2 and den = a of the prior and intra-set factors for every node (SPEC 2).
:class:`DenseReducer` holds normalised S_db / S_q; a descriptor-space (low-rank) reducer can
stand in for it by offering the same ``has_sums`` / ``nbytes`` / ``__call__`` / ``release``.

Two paths compute the same numbers (tests/test_reduce.py holds both to the float64 reference):

- ``"opencl"``: everything in the register-blocked kernels of kernels/reduce.cl (any device);
- ``"blas"``: the GEMM-shaped sums in the host BLAS (numpy / scipy) on the mapped device
  buffers (prcl/blas.py); for `min` only D0 @ P, the comparison sums and the query side's
  loop sum in OpenCL (panel kernels). Zero-copy only on CPU devices, where it is the default
  for `mul` because it measured faster (benchmarks/README.md); `min` defaults to ``opencl``.

The path is chosen by the ``path`` argument, else the environment variable ``PRCL_REDUCE_PATH``
(``opencl`` / ``blas``), else :func:`default_path`. ``storage="half"`` (Params.storage) holds
S_db / S_q as IEEE half on the device and runs the ``opencl`` path (the host BLAS needs
float32). The register blocking is a per-device :class:`Plan` from :data:`PLAN_TABLE`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..memory import SLACK_FLOATS, _alloc, _fill, map_matrix, unmap_matrix
from ..validate import fill_normalized, normalization, warn_if_asymmetric
from .blas import HostSums


KERNEL_FILE = "reduce.cl"
PATHS = ("opencl", "blas")
PATH_ENV = "PRCL_REDUCE_PATH"


@dataclass(frozen=True)
class Plan:
    """Register blocking of the reduce kernels: a per-device choice.

    vec: columns per work-item (float vector width); rows: rows per work-item; local0:
    work-items per group along the columns; panel: read the vector operand (P for the
    database side, Q0^T for the query side) from a packed panel layout (kernels/reduce.cl,
    prcl_reduce with PRCL_PANEL) instead of row-major. :meth:`for_device` looks the device up
    in :data:`PLAN_TABLE` (measured with benchmarks/tune_plan.py, see benchmarks/README.md).
    """
    vec: int = 16
    rows: int = 8
    local0: int = 4
    panel: bool = True

    @staticmethod
    def for_device(handle, method: str = "mul") -> "Plan":
        return lookup_plan(device_kind(handle), _platform_version(handle),
                           _native_float_width(handle), method)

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


#: The per-device plan table: the first row whose device kind, platform-version substring,
#: minimum native float vector width and method ("*" = any) match gives the Plan. A driver
#: or method measured to want another plan gets its own row above the general one (e.g.
#: ("CPU", "PoCL 3.1", 16, "min", Plan(...))); there is none today because none measured so:
#:
#: - CPUs with 512-bit vectors (native float width 16): float16 x 8 rows, panels. Measured with
#:   benchmarks/tune_plan.py --size 2133x2253 --devices 0:0,1:0 (GFLOP per CPU-second of the
#:   pure-OpenCL reducer, 2-core AVX-512 Xeon, benchmarks/README.md) on Debian's PoCL 3.1
#:   (LLVM 15) and the PyPI wheel's PoCL 3.0-rc2 (LLVM 14): with the kernels of
#:   kernels/reduce.cl (unrolled rows, no built-in calls in the k loop) both peak there for
#:   both methods (3.1: mul 67-72, min 78-80; 3.0-rc2: mul 76-79, min 84-85; float8 rows lose
#:   15-30 %, row-major 85-97 %). Other OpenCL CPU drivers with such vectors: not measured.
#: - CPUs with narrower native vectors (AVX2: 16 256-bit registers): float8 x 3 rows, 8
#:   work-items per group, panels. Measured 2026-12-17 on a 2-core AMD EPYC (AVX2, KVM),
#:   tune_plan.py --size 2133x2253 --devices 0:0,1:0, wall s of one pure-OpenCL reducer call,
#:   PoCL 3.1 / 3.0-rc2: min 16x3 (the plan before, from a Zen 1 with older kernels) 1.08 /
#:   1.07, 8x3 0.62 / 0.64, 8x4 0.59 / 1.07, 8x4 with 16 per group 0.57 / 1.06, 8x8 0.97 /
#:   0.97, 8x2 0.90 / 0.91; mul 16x3 1.05 / 1.02, 8x3 0.78 / 0.74, 8x4 0.79 / 0.70. 8x3 is
#:   within 10 % of the best on both builds for both methods (8x4 loses 40 % on the wheel).
#: - GPUs and the rest: narrow vectors so neighbouring work-items read neighbouring memory
#:   (coalesced), many work-items per group (not measured on this project's machines).
PLAN_TABLE = (
    # (kind, platform version contains, min native float width, method, plan)
    ("CPU", "*", 16, "*", Plan(vec=16, rows=8, local0=4, panel=True)),
    ("CPU", "*", 0, "*", Plan(vec=8, rows=3, local0=8, panel=True)),
    ("*", "*", 0, "*", Plan(vec=4, rows=4, local0=64, panel=False)),
)


def device_kind(handle) -> str:
    """'CPU', 'GPU' or 'ACC' (accelerators and anything else are planned like GPUs)."""
    if handle.is_cpu:
        return "CPU"
    cl = handle.cl
    return "GPU" if handle.device.type & cl.device_type.GPU else "ACC"


def _platform_version(handle) -> str:
    return str(getattr(handle.device.platform, "version", "") or "")


def _native_float_width(handle) -> int:
    try:
        return int(handle.device.native_vector_width_float)
    except Exception:          # noqa: BLE001 - a driver without the query
        return 0


def lookup_plan(kind: str, version: str, native_width: int, method: str, table=None) -> Plan:
    """The first PLAN_TABLE (or ``table``) row that matches (the last row matches all)."""
    for k, v, width, m, plan in PLAN_TABLE if table is None else table:
        if (k in ("*", kind) and (v == "*" or v in version) and native_width >= width
                and m in ("*", method)):
            return plan
    raise AssertionError("PLAN_TABLE has no catch-all row")    # pragma: no cover


def default_path(handle, method: str = "mul") -> str:
    """``blas`` for `mul` on CPU devices (zero-copy maps, tuned host GEMM), else ``opencl``:
    for `min` the fused kernels (loop and comparison sums of a side in one pass) beat the
    BLAS loop sums + comparison kernels on both PoCL builds (benchmarks/README.md)."""
    env = os.environ.get(PATH_ENV, "").strip().lower()
    if env:
        if env not in PATHS:
            raise InputError(f"{PATH_ENV} must be one of {', '.join(PATHS)}, got {env!r}")
        return env
    return "blas" if handle.unified and method == "mul" else "opencl"


def panels_aligned(handle, vec: int) -> bool:
    """Whether every buffer starts aligned for float``vec`` (the kernels then read panels by an
    aligned vector dereference instead of the vloadN built-in)."""
    return int(handle.device.mem_base_addr_align) >= 32 * vec


class _Side:
    """One intra-set matrix: device buffer (+ a host view when the BLAS path needs it)."""

    def __init__(self, handle, A, name, normalize, transpose_if_asym, want_host, complement=False):
        """complement: hold W = 1 - X (diagonal 1) instead of X, for the database side of `min`
        on the opencl path (kernels/reduce.cl, PRCL_DB_W); rowsum is still that of X."""
        cl = handle.cl
        n = A.shape[0]
        lo, scale = normalization(A, name, normalize)
        transpose = bool(transpose_if_asym and warn_if_asymmetric(A, name))
        self.buf = _alloc(handle, n * n + SLACK_FLOATS, read_only=False)
        self.host = None
        self._hostcopy = None
        if handle.unified:
            flat, _ = cl.enqueue_map_buffer(handle.queue, self.buf,
                                            cl.map_flags.WRITE_INVALIDATE_REGION,
                                            0, (n * n + SLACK_FLOATS,), np.float32)
            X = flat[:n * n].reshape(n, n)
        else:
            flat = np.empty(n * n + SLACK_FLOATS, dtype=np.float32)
            X = flat[:n * n].reshape(n, n)
        _fill(X, A, lo, scale, transpose)
        flat[n * n:] = 0.0
        np.fill_diagonal(X, 0.0)
        # row sums of the original orientation: rowsum(D0) for S_db, rowsum(Q0)_j = column sums
        # of the stored QT when transposed, else its row sums (symmetric)
        self.rowsum = (X.sum(axis=0, dtype=np.float64) if transpose
                       else X.sum(axis=1, dtype=np.float64))
        if complement:
            for r0 in range(0, n, 1024):           # in place, row blocks: no temporary
                np.subtract(np.float32(1.0), X[r0:r0 + 1024], out=X[r0:r0 + 1024])
        if handle.unified:
            flat.base.release(handle.queue)
            if want_host:
                # the host BLAS's view stays mapped for reading only: kernels read this buffer
                # too, and a kernel's view of a buffer mapped for writing is undefined (OpenCL
                # 1.2, 5.4.2.1; Oclgrind reports every such read). Zero-copy on CPU devices.
                flat, _ = cl.enqueue_map_buffer(handle.queue, self.buf, cl.map_flags.READ,
                                                0, (n * n + SLACK_FLOATS,), np.float32)
                self.host = flat[:n * n].reshape(n, n)
                self._map = flat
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
        if self.host is not None and self._hostcopy is None:
            self._map.base.release(handle.queue)
            self._map = None
        self.host = self._hostcopy = None
        self.buf.release()


#: Largest finite IEEE half.
HALF_MAX = 65504.0


class _HalfSide:
    """One intra-set matrix in half precision (storage="half"), filled in row blocks straight
    into the device layout: row-major half (the database side; the query side without panels)
    or, with ``panels_vec``, panels of packed half pairs (kernels/reduce.cl, PRCL_HALF).
    rowsum is that of the half-rounded matrix the kernels see (1 - W for the complement)."""

    host = None

    def __init__(self, handle, A, name, normalize, transpose_if_asym, complement=False,
                 panels_vec=None):
        cl = handle.cl
        n = A.shape[0]
        lo, scale = normalization(A, name, normalize)
        if scale is None:
            big = max(abs(float(np.min(A))), abs(float(np.max(A))))
            if big > HALF_MAX:
                raise InputError(f"{name} has values up to {big:g}: storage='half' holds at most "
                                 f"{HALF_MAX:g} (normalise it, or use storage='float')")
        transpose = bool(transpose_if_asym and warn_if_asymmetric(A, name))
        if panels_vec:
            nb = -(-n // panels_vec)
            count, dtype = nb * n * (panels_vec // 2), np.uint32
        else:
            count, dtype = n * n, np.uint16
        total = count + 2 * SLACK_FLOATS
        nbytes = total * np.dtype(dtype).itemsize
        self.buf = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE | (
            cl.mem_flags.ALLOC_HOST_PTR if handle.unified else 0), nbytes)
        try:
            if handle.unified:
                flat, _ = cl.enqueue_map_buffer(handle.queue, self.buf,
                                                cl.map_flags.WRITE_INVALIDATE_REGION,
                                                0, (total,), dtype)
            else:
                flat = np.empty(total, dtype=dtype)
            flat[count:] = 0
            rowsum = np.zeros(n, dtype=np.float64)
            rows = max(1, min(n, (1 << 20) // max(n, 1)))      # ~4 MB float32 blocks
            for r0 in range(0, n, rows):
                r1 = min(n, r0 + rows)
                blk = np.empty((r1 - r0, n), dtype=np.float32)
                fill_normalized(blk, A[:, r0:r1] if transpose else A[r0:r1], lo, scale, transpose)
                blk[np.arange(r1 - r0), np.arange(r0, r1)] = 0.0
                if complement:
                    np.subtract(np.float32(1.0), blk, out=blk)
                h = blk.astype(np.float16)
                eff = blk
                eff[...] = h                          # the half values, exactly, as float32
                if complement:
                    np.subtract(np.float32(1.0), eff, out=eff)   # exact: 1 - W with W in [0, 1]
                if transpose:
                    rowsum += eff.sum(axis=0, dtype=np.float64)
                else:
                    rowsum[r0:r1] = eff.sum(axis=1, dtype=np.float64)
                bits = h.view(np.uint16)
                if panels_vec:
                    v, half = panels_vec, panels_vec // 2
                    pad = np.zeros((r1 - r0, nb * v), dtype=np.uint32)
                    pad[:, :n] = bits
                    pad = pad.reshape(r1 - r0, nb, v)
                    packed = pad[:, :, :half] | (pad[:, :, half:] << 16)
                    flat[:count].reshape(nb, n, half)[:, r0:r1, :] = packed.transpose(1, 0, 2)
                else:
                    flat[:count].reshape(n, n)[r0:r1] = bits
            self.rowsum = rowsum
            if handle.unified:
                flat.base.release(handle.queue)
            else:
                cl.enqueue_copy(handle.queue, self.buf, flat)
                handle.queue.finish()
        except BaseException:
            self.buf.release()
            raise

    def release(self, handle):
        self.buf.release()


class DenseReducer:
    """Dense S_db / S_q: O(M N (M + N)) work per iteration, M^2 + N^2 floats."""

    def __init__(self, handle, M, N, S_db, S_q, params, plan: Plan | None = None,
                 path: str | None = None, use_scipy: bool | None = None, shat_norm=None):
        """shat_norm: (lo, scale) where the S_hat buffer given to __call__ holds the raw S
        (borrow_matrix): S_hat = (S - lo) * scale is then computed on the fly, in float32."""
        self.handle, self.M, self.N, self.params = handle, M, N, params
        lo, scale = (0.0, 1.0) if shat_norm is None else shat_norm
        self.shat_norm = None if shat_norm is None else (np.float32(lo), np.float32(scale))
        self._shat_args = (np.float32(lo), np.float32(1.0 if scale is None else scale))
        half = getattr(params, "storage", "float") == "half"
        if path is None and half:
            path = "opencl"     # half storage: the host BLAS would need float32 (and
            #                     PRCL_REDUCE_PATH is a default for float storage only)
        self.path = default_path(handle, params.method) if path is None else path
        if self.path not in PATHS:
            raise InputError(f"path must be one of {', '.join(PATHS)}, got {self.path!r}")
        if half and S_db is None and S_q is None:
            raise InputError("storage='half' holds S_db / S_q in half precision, and this run has "
                             "neither: give S_db or S_q, or use storage='float'")
        if half and self.path != "opencl":
            raise InputError("storage='half' needs path='opencl': the host BLAS of path "
                             f"{self.path!r} reads float32")
        self.half = half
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
            # the host BLAS reads D0 (and for `mul` Q0^T); `min` sums S_q's loop in the kernel
            host = blas and (kname == "db" or not is_min)
            if self.half:
                side = _HalfSide(handle, A, name, params.normalize, name == "S_q",
                                 complement=is_min and kname == "db",
                                 panels_vec=self.plan.vec if self.plan.panel and kname == "q" else None)
            else:
                side = _Side(handle, A, name, params.normalize, name == "S_q", want_host=host,
                             complement=is_min and not blas and kname == "db")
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
        db = next((s for s in self.sides if s[0] == "db"), None)
        q = None if is_min else next((s for s in self.sides if s[0] == "q"), None)
        if blas and (db is not None or q is not None):
            self._host = HostSums(
                M, N,
                None if db is None else db[1].host, None if db is None else db[5],
                0.0 if db is None else db[3], 0.0 if db is None else db[4],
                None if q is None else q[1].host, None if q is None else q[5],
                0.0 if q is None else q[3], 0.0 if q is None else q[4],
                excl=not is_min, use_scipy=use_scipy, shat_norm=self._shat_args)
        # kernels: every side on the opencl path; on the blas path for `min` the comparison
        # sums, and the query side's loop sum too (fused: cheaper than its GEMM, and S_q is
        # then held once, as panels)
        self.panel = self.plan.panel and (not blas or is_min)
        aligned = int(panels_aligned(handle, self.plan.vec))
        if not blas or is_min:
            for idx, (kname, *_rest) in enumerate(self.sides):
                defines = {"PRCL_VEC": self.plan.vec, "PRCL_ROWS": self.plan.rows,
                           "PRCL_MIN": int(is_min), "PRCL_FIRST": int(idx == 0),
                           "PRCL_LOOP": int(not blas or kname == "q"),
                           "PRCL_SIDE_Q": int(kname == "q"), "PRCL_PANEL": int(self.panel),
                           "PRCL_ALIGNED": aligned,
                           "PRCL_DB_W": int(is_min and not blas and kname == "db"),
                           "PRCL_HALF": int(self.half)}
                # M, N, K, A, B, P, shat, a_vec, c_loop, c_excl, num, den, shat_lo, shat_scale;
                # panels: work-groups along the columns (dimension 1)
                self._kernels.append(handle.launcher(KERNEL_FILE, "prcl_reduce", defines,
                                                     "iiibbbbbffbbff", want=self.plan.local0,
                                                     axis=1 if self.panel else 0))
                self._defines = defines
        if self.panel and self.sides:
            self._setup_panels()

    def _setup_panels(self):
        h, pl = self.handle, self.plan
        self._pack = h.launcher(KERNEL_FILE, "prcl_pack_panels", self._defines, "iibb",
                                want=None)                                    # same program
        nb = -(-self.N // pl.vec)
        for kname, side, *_rest in self.sides:
            if kname == "db":
                self._panels = _alloc(h, nb * pl.vec * self.M + SLACK_FLOATS)
            elif not self.half:   # Q0^T is constant: pack it once, keep only the panels
                qp = _alloc(h, nb * pl.vec * self.N + SLACK_FLOATS, read_only=False)
                self._pack((nb, self.N), self.N, self.N, side.buf, qp)
                h.queue.finish()
                side.replace_buffer(h, qp)       # (the host BLAS never reads Q0^T here)

    @property
    def has_sums(self) -> bool:
        return bool(self.sides)

    @property
    def description(self) -> str:
        if self.path == "blas" and self._host is not None:
            extra = " + OpenCL comparison sums and S_q loop sums" if self._kernels else ""
            return f"blas ({self._host.backend}{extra})"
        p = self.plan
        return (f"opencl (vec={p.vec}, rows={p.rows}, local0={p.local0}"
                f"{', panels' if self.panel else ''}{', half S_db / S_q' if self.half else ''})")

    @staticmethod
    def nbytes(M, N, has_db, has_q, storage: str = "float") -> int:
        """Device bytes this reducer holds at most (the matrices, their row-sum vectors, and
        the packed iterate of the panel plan; S_q counts twice in float: while it is packed
        into panels the row-major copy is still alive; half storage packs it on the host)."""
        pad = -(-N // SLACK_FLOATS) * SLACK_FLOATS
        if storage == "half":
            return (2 * (M * M + 2 * SLACK_FLOATS) + 4 * M) * bool(has_db) \
                + (2 * (N * pad + 2 * SLACK_FLOATS) + 4 * N) * bool(has_q) \
                + 4 * (M * pad + SLACK_FLOATS) * bool(has_db or has_q)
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
        pl, M, N = self.plan, self.M, self.N
        g0 = -(-N // pl.vec)
        g1 = -(-M // pl.rows)
        for kern, (kname, side, abuf, c_loop, c_excl, _a) in zip(self._kernels, self.sides):
            if kname == "db":              # A = D0 (M x M), B = P
                A, K = side.buf, M
                if self.panel:
                    self._pack((g0, M), M, N, P, self._panels)
                B = self._panels if self.panel else P
            else:                           # A = P, B = Q0^T (N x N)
                A, K = P, N
                B = side.buf
            kern((g1, g0) if self.panel else (g0, g1), M, N, K, A, B, P, shat, abuf, c_loop,
                 c_excl, num, den, *self._shat_args)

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
