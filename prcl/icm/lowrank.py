"""Descriptor-space loop and exclusion sums (kernels/lowrank.cl + the host BLAS on mapped
buffers): :class:`LowRankReducer` stands in for prcl.icm.reduce.DenseReducer in descriptor
mode (the algebra is in prcl/icm/descriptors.py's docstring)."""
from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..memory import SLACK_FLOATS, empty_matrix, map_matrix, unmap_matrix

if TYPE_CHECKING:
    from .factors import Side


KERNEL_FILE = "lowrank.cl"


#: Rows of P per block of the host GEMM passes (bounded to ~32 MB per temporary).
BLOCK_FLOATS = 1 << 23


#: Sort-key chunk of the `min` pass: at most this many 64-bit keys at once (256 MB).
KEY_CHUNK = 1 << 25


#: How the panel layout squares P (mul), LowRankReducer(square=): "opencl" (a kernel, all device
#: threads, the default), "numpy" (one host thread) or "threads" (numpy on row halves in two
#: host threads).
SQUARES = ("opencl", "numpy", "threads")


#: prcl_min_scan on CPU devices: prefetch the descriptor row this many elements ahead in the
#: sorted order (measured at M = 27,600, d = 256, 8 columns: 18 -> 9-12 ms with PoCL 3.1,
#: 30-34 -> 19-20 ms with PoCL 3.0-rc2; 6 and 12 no better). Only on PoCL CPU devices (clang's
#: builtin; other compilers need not have it).
SCAN_PREFETCH = 8


def min_scan_kernel(handle, dv: int, prefetch: int = SCAN_PREFETCH, **switches):
    """The typed launcher of kernels/lowrank.cl's prcl_min_scan (`min`'s comparison sums from
    sorted keys; also the online X_db mode's): descriptors of dv float8 vectors, the other
    -D switches (PRCL_FIRST, PRCL_OUT_T, ...) as given. Arguments: n, nseg, seg0, keys, X,
    a_elem, a_seg, c_cnt, c_dot, seg_stride, elem_stride, out; one segment per work-item."""
    return handle.launcher(KERNEL_FILE, "prcl_min_scan",
                           {**switches, **scan_defines(handle, dv, prefetch)}, "iiibbbbffllb",
                           want=1 if handle.is_cpu else 64)


def scan_defines(handle, dv: int, prefetch: int = SCAN_PREFETCH) -> dict:
    """-D switches of prcl_min_scan for descriptors of dv float8 vectors on this device."""
    d = {"PRCL_DV": dv}
    if prefetch and handle.is_cpu and handle.is_pocl:
        d["PRCL_PREFETCH"] = prefetch
    return d


class LowRankReducer:
    """Exact loop / exclusion sums from the descriptors (the reducer interface of prcl.reduce).

    The GEMMs run on the host (numpy BLAS) over mapped device buffers: zero-copy on CPU
    devices (PoCL). The `min` exclusion packs and scans on the device (kernels/lowrank.cl);
    the per-segment sort runs on the host.

    ``fused=False`` (the "blocks" layout): num = -b/2 and den = a complete, in row blocks, for
    the dense path's update kernel. ``fused=True`` (the "panel" layout, LowRankStepper): whole-
    matrix GEMMs and only their low-rank parts in num / den; the update kernel adds
    -P o (alpha_i + beta_j) to num and, for `mul`, -P^2 o (alpha2_i + beta2_j) to den. With
    ``shat_factor`` (the (d + 1) x N right factor of S_hat on [X_db, 1]) S_hat is a term of the
    num GEMM, else the kernel adds the S_hat buffer.
    """

    has_sums = True

    def __init__(self, handle, db: Side, q: Side, params, block_floats: int = BLOCK_FLOATS,
                 key_chunk: int = KEY_CHUNK, threads: int | None = None, fused: bool = False,
                 shat_factor: np.ndarray | None = None, square: str = "opencl",
                 prefetch: int = SCAN_PREFETCH):
        """prefetch: the `min` scan's row prefetch distance (scan_defines; 0: off)."""
        self.h, self.db, self.q, self.params = handle, db, q, params
        self.prefetch = prefetch
        self.fused, self.shat_factor = fused, shat_factor
        if square not in SQUARES:
            raise InputError(f"square must be one of {', '.join(SQUARES)}, got {square!r}")
        self.square = square
        self.pool = None
        try:
            self._build(block_floats, key_chunk, threads)
        except BaseException:          # nothing half-built stays allocated
            self.release()
            raise

    def _build(self, block_floats, key_chunk, threads):
        db, q, params = self.db, self.q, self.params
        self.M, self.N = M, N = db.n, q.n
        self.method = params.method
        self.rows = max(1, min(M, block_floats // N))
        self.key_chunk = key_chunk
        self.threads = threads = max(1, threads or min(8, os.cpu_count() or 1))
        pooled = self.method == "min" or (self.fused and self.square == "threads")
        self.pool = ThreadPoolExecutor(threads) if threads > 1 and pooled else None
        self.timings = {}
        self.calls = 0
        if self.method != "mul":
            self._setup_min()
        if self.fused:
            self._build_panel()
            return
        f32 = np.float32
        K, Kq = db.d + 1, q.d + 1        # the sides may differ in rank (reduce_rank)
        KK = K + Kq
        # num = shat + [c_ldb Lb_db | Y] @ [Z ; c_lq Lb_q^T] - P o (c_ldb g_db_i + c_lq g_q_j)
        self.Lnum = np.empty((M, KK), dtype=f32)
        self.Lnum[:, :K] = db.c_loop * db.Lb
        self.Rnum = np.empty((KK, N), dtype=f32)
        self.Rnum[K:] = (q.c_loop * q.Lb).T
        self._elementwise_and_den_factors(K, KK)
        R = self.rows
        self.t1 = np.empty((R, N), dtype=f32)
        self.t2 = np.empty((R, N), dtype=f32)
        self.zt = np.empty((K, N), dtype=f32)

    def _elementwise_and_den_factors(self, K, KK):
        """Both layouts: the elementwise coefficients of the update kernel, and for `mul`
            den = [-c_edb Le_db | -Y2 | 1 + a_db | 1] @ [Z2 ; c_eq Le_q^T ; 1 ; a_q]
                  - P^2 o (c_edb (1 - g_db_i) + c_eq (1 - g_q_j))."""
        db, q, M, N, f32 = self.db, self.q, self.M, self.N, np.float32
        self.alpha = (db.c_loop * db.g).astype(f32)
        self.beta = (q.c_loop * q.g).astype(f32)
        if self.method == "mul":
            self.Lden = np.empty((M, KK + 2), dtype=f32)
            self.Lden[:, :K] = -db.c_excl * db.Le
            self.Lden[:, KK] = 1.0 + db.a
            self.Lden[:, KK + 1] = 1.0
            self.Rden = np.empty((KK + 2, N), dtype=f32)
            self.Rden[K:KK] = (q.c_excl * q.Le).T
            self.Rden[KK] = 1.0
            self.Rden[KK + 1] = q.a
            self.alpha2 = (db.c_excl * (1.0 - db.g)).astype(f32)
            self.beta2 = (q.c_excl * (1.0 - q.g)).astype(f32)

    def _build_panel(self):
        """Factors of the panel layout (whole-matrix GEMMs on the mapped buffers):
            num_gemm = [Xa_db | Y] @ [Xs_db^T P (+ Rshat) ; c_lq Lb_q^T],  Y = P Xa_q
            den_gemm = [-c_edb Le_db | -Y2 | 1 + a_db | 1] @ [Xa_db^T P^2 ; c_eq Le_q^T ; 1 ; a_q],
                       Y2 = P^2 Xa_q  (mul)
        with Xs_db = Xa_db scaled by column (c_ldb / s_db, last column -c_ldb lo_db / s_db), so
        that Xa_db @ (Xs_db^T P) = c_ldb (G_db - lo_db) / s_db @ P."""
        db, q = self.db, self.q
        M, N = self.M, self.N
        f32 = np.float32
        K, Kq = db.d + 1, q.d + 1
        KK = K + Kq
        self.Lnum = np.empty((M, KK), dtype=f32)
        self.Lnum[:, :K] = db.Xa
        self.Rnum = np.empty((KK, N), dtype=f32)
        self.Rnum[K:] = (q.c_loop * q.Lb).T
        zs = np.full(K, db.c_loop / db.s)
        zs[-1] = -db.c_loop * db.lo / db.s
        self.Xs_db = np.ascontiguousarray(db.Xa * zs[None, :], dtype=f32)
        if self.shat_factor is not None:
            assert self.shat_factor.shape == (K, N)
        self._elementwise_and_den_factors(K, KK)
        if self.method == "mul":
            self.neg_Xa_q = np.ascontiguousarray(-q.Xa)
            if self.square == "opencl":
                base = {"PRCL_DV": 1, "PRCL_TILE": 1, "PRCL_FIRST": 1, "PRCL_OUT_T": 1}
                want = 64 if self.h.is_cpu else 256
                self.k_square = self.h.launcher(KERNEL_FILE, "prcl_square", base, "lbb", want)
                if self.params.accelerate:
                    self.k_extrap_square = self.h.launcher(KERNEL_FILE, "prcl_extrapolate_square",
                                                           base, "lfbb", want)

    def vectors(self):
        """(alpha, beta, alpha2, beta2) of the update kernel (None for the unused `min` pair)."""
        mul = self.method == "mul"
        return (self.alpha, self.beta, self.alpha2 if mul else None, self.beta2 if mul else None)

    def write_shat(self, P):
        """P = S_hat = Xa_db @ shat_factor, straight into the mapped device buffer P."""
        h = self.h
        t = time.perf_counter()
        Pm = map_matrix(h, P, self.M, self.N, read=False)
        try:
            np.matmul(self.db.Xa, self.shat_factor, out=Pm)
        finally:
            unmap_matrix(h, Pm)
        self._tick("reset", t)

    def _square(self, P, num, Pm=None, Nm=None):
        """num = P o P (the num buffer is scratch until the num GEMM): the OpenCL kernel on the
        unmapped buffers, or numpy on the maps Pm, Nm (one thread, or row blocks in the pool)."""
        if self.square == "opencl":
            n = self.M * self.N
            self.k_square((n,), n, P, num)
            self.h.queue.finish()
        elif self.square == "threads" and self.pool is not None:
            cuts = np.linspace(0, self.M, self.threads + 1).astype(int)
            list(self.pool.map(lambda ab: np.multiply(Pm[ab[0]:ab[1]], Pm[ab[0]:ab[1]],
                                                      out=Nm[ab[0]:ab[1]]),
                               zip(cuts[:-1], cuts[1:])))
        else:
            np.multiply(Pm, Pm, out=Nm)

    def extrapolate_square(self, omega, S, H):
        """H = omega S + (1 - omega) H and S = H^2 in one pass (LowRankStepper.extrapolate)."""
        n = self.M * self.N
        self.k_extrap_square((n,), n, omega, S, H)
        self.h.queue.finish()

    def _call_panel(self, P, num, den, squared=False):
        h = self.h
        M, N = self.M, self.N
        db, q = self.db, self.q
        K, KK = db.d + 1, db.d + q.d + 2
        mul = self.method == "mul"
        t = time.perf_counter()
        on_device = mul and self.square == "opencl"
        if on_device and not squared:                  # P^2 into num, before anything is mapped
            self._square(P, num)
            t = self._tick("square", t)
        views = []
        try:
            views += [map_matrix(h, P, M, N, write=False), map_matrix(h, num, M, N)]
            views.append(map_matrix(h, den, M, N, read=False) if mul else None)
            Pm, Nm, Dm = views
            t = self._tick("map", t)
            np.matmul(self.Xs_db.T, Pm, out=self.Rnum[:K])            # (K x M) (M x N)
            if self.shat_factor is not None:
                self.Rnum[:K] += self.shat_factor
            t = self._tick("gemm_Z", t)
            np.matmul(Pm, q.Xa, out=self.Lnum[:, K:])                 # (M x N) (N x Kq)
            t = self._tick("gemm_Y", t)
            if mul:
                if not on_device:
                    self._square(P, num, Pm, Nm)                      # P^2 in the num buffer
                    t = self._tick("square", t)
                np.matmul(db.Xa.T, Nm, out=self.Rden[:K])
                t = self._tick("gemm_Z2", t)
                np.matmul(Nm, self.neg_Xa_q, out=self.Lden[:, K:KK])
                t = self._tick("gemm_Y2", t)
                np.matmul(self.Lden, self.Rden, out=Dm)                # (M x 2K+2) (2K+2 x N)
                t = self._tick("gemm_den", t)
            np.matmul(self.Lnum, self.Rnum, out=Nm)                    # (M x 2K) (2K x N)
            t = self._tick("gemm_num", t)
        finally:
            for arr in views:
                if arr is not None:
                    unmap_matrix(h, arr)
        self._tick("map", t)

    # -- min: device buffers and kernels ---------------------------------------------------
    def _setup_min(self):
        h, cl = self.h, self.h.cl
        db, q = self.db, self.q
        dv_db, dv_q = -(-db.d // 8), -(-q.d // 8)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

        def padded(X, dv):
            out = np.zeros((X.shape[0], 8 * dv), dtype=np.float32)
            out[:, :X.shape[1]] = X
            return cl.Buffer(h.context, ro, hostbuf=out)

        def vec(v):
            return cl.Buffer(h.context, ro, hostbuf=np.ascontiguousarray(v, dtype=np.float32))

        self.xdb, self.xq = padded(db.X, dv_db), padded(q.X, dv_q)
        self.adb, self.aq = vec(db.a), vec(q.a)
        M, N = self.M, self.N
        self.seg_db = max(1, min(N, self.key_chunk // M))        # columns per chunk
        self.seg_q = max(1, min(M, self.key_chunk // N))         # rows per chunk
        nkeys = max(self.seg_db * M, self.seg_q * N)
        self.keys = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 8 * nkeys)
        self.scratch = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * self.seg_db * M)
        # Square tiles for the two transposing kernels: the largest side <= 16 that the device
        # and the built kernels allow (PoCL CPU: 16; a small-work-group device gets less).
        tile = 16
        while True:
            base = {"PRCL_DV": 1, "PRCL_TILE": tile, "PRCL_FIRST": 1, "PRCL_OUT_T": 1}
            # M, N, j0, ncols, P (resp. T), keys (resp. den), tile: work-groups of tile x tile
            self.k_pack_cols = h.launcher(KERNEL_FILE, "prcl_pack_cols", base, "iiiibbb",
                                          want=tile * tile)
            self.k_store_t = h.launcher(KERNEL_FILE, "prcl_store_transposed", base, "iiiibbb",
                                        want=tile * tile)
            if tile == 1 or all(k.local >= tile * tile for k in (self.k_pack_cols, self.k_store_t)):
                break
            tile //= 2
        self.tile = tile
        self.k_pack_rows = h.launcher(KERNEL_FILE, "prcl_pack_rows", base, "iiiibb", want=64)
        self.k_scan_db = min_scan_kernel(h, dv_db, self.prefetch, **base)
        self.k_scan_q = min_scan_kernel(h, dv_q, self.prefetch,
                                        **{**base, "PRCL_FIRST": 0, "PRCL_OUT_T": 0})

    def _sort_keys(self, nseg, n):
        """Sort each of the nseg segments (rows of n keys) of the key buffer, on the host."""
        h = self.h
        arr, _ = h.cl.enqueue_map_buffer(h.queue, self.keys,
                                         h.cl.map_flags.READ | h.cl.map_flags.WRITE, 0,
                                         (nseg, n), np.uint64, is_blocking=True)
        try:
            if self.pool is not None and nseg > 1:
                cuts = np.linspace(0, nseg, min(nseg, self.threads) + 1).astype(int)
                parts = [arr[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
                list(self.pool.map(lambda part: part.sort(axis=1), parts))   # numpy drops the GIL
            else:
                arr.sort(axis=1)
        finally:
            arr.base.release(h.queue)

    def _min_side(self, P, den, side):
        h, cl = self.h, self.h.cl
        M, N, T = self.M, self.N, self.tile
        if side == "db":
            n, total, chunk = M, N, self.seg_db
            X, a_elem, a_seg, kern = self.xdb, self.adb, self.aq, self.k_scan_db
            s, out = self.db, self.scratch
        else:
            n, total, chunk = N, M, self.seg_q
            X, a_elem, a_seg, kern = self.xq, self.aq, self.adb, self.k_scan_q
            s, out = self.q, den
        c_cnt = np.float32(s.c_excl * (1.0 + s.lo / s.s))
        c_dot = np.float32(s.c_excl / s.s)
        tile_mem = cl.LocalMemory(4 * T * (T + 1))
        for g0 in range(0, total, chunk):
            ns = min(chunk, total - g0)
            t = time.perf_counter()
            if side == "db":
                self.k_pack_cols((ns, M), M, N, g0, ns, P, self.keys, tile_mem, local=(T, T))
            else:
                self.k_pack_rows((N, ns), M, N, g0, ns, P, self.keys)
            h.queue.finish()
            self._tick("pack", t)
            t = time.perf_counter()
            self._sort_keys(ns, n)
            self._tick("sort", t)
            t = time.perf_counter()
            kern((ns,), n, ns, g0, self.keys, X, a_elem, a_seg, c_cnt, c_dot, N, 1, out)
            if side == "db":
                self.k_store_t((ns, M), M, N, g0, ns, self.scratch, den, tile_mem, local=(T, T))
            h.queue.finish()
            self._tick("scan", t)

    def _tick(self, key, t0):
        t = time.perf_counter()
        self.timings[key] = self.timings.get(key, 0.0) + t - t0
        return t

    # -- the reducer interface -------------------------------------------------------------
    @staticmethod
    def nbytes(M, N, d, method="mul", block_floats=BLOCK_FLOATS, key_chunk=KEY_CHUNK) -> dict:
        """Bytes this reducer holds beyond the stepper's M x N buffers: {'host': , 'device': }."""
        K = d + 1
        rows = max(1, min(M, block_floats // N))
        host = 4 * (2 * rows * N + K * N)                        # two block temporaries, one Z temp
        host += 4 * (M * 2 * K + 2 * K * N) + 4 * (M + N) * 3 * K   # num factors, Xa / Lb / Le
        host += 4 * (2 * K * N + 2 * M * K)                      # Z, Z2, Y, Y2
        device = 0
        if method == "mul":
            host += 4 * (M * (2 * K + 2) + (2 * K + 2) * N)
        else:
            dpad = 8 * -(-d // 8)
            nkeys = max(max(1, min(N, key_chunk // M)) * M, max(1, min(M, key_chunk // N)) * N)
            device = 4 * (M + N) * (dpad + 1) + 8 * nkeys + 4 * max(1, min(N, key_chunk // M)) * M
        return {"host": host, "device": device}

    def __call__(self, P, shat, num, den, squared=False):
        """squared (panel layout, `mul`): num already holds P^2 (prcl_extrapolate_square)."""
        if self.fused:
            self.calls += 1
            self._call_panel(P, num, den, squared)
            if self.method != "mul":
                self._min_side(P, den, "db")
                self._min_side(P, den, "q")
            return
        h = self.h
        M, N, R = self.M, self.N, self.rows
        db, q = self.db, self.q
        K, KK = db.d + 1, db.d + q.d + 2
        mul = self.method == "mul"
        self.calls += 1
        t = time.perf_counter()
        views = []
        try:
            views += [map_matrix(h, P, M, N, write=False), map_matrix(h, shat, M, N, write=False),
                      map_matrix(h, num, M, N, read=False)]
            views.append(map_matrix(h, den, M, N, read=False) if mul else None)
            Pm, Sm, Nm, Dm = views
            # compress: Z = Xa_db^T P, Y = P Xa_q (and of P^2 for mul), by row blocks
            Z = self.Rnum[:K]
            Z[...] = 0.0
            Y = self.Lnum[:, K:]
            if mul:
                Z2 = self.Rden[:K]
                Z2[...] = 0.0
                Y2 = self.Lden[:, K:KK]
            for r0 in range(0, M, R):
                r1 = min(M, r0 + R)
                Pb = Pm[r0:r1]
                np.matmul(db.Xa[r0:r1].T, Pb, out=self.zt)
                Z += self.zt
                Y[r0:r1] = Pb @ q.Xa
                if mul:
                    P2 = np.multiply(Pb, Pb, out=self.t1[:r1 - r0])
                    np.matmul(db.Xa[r0:r1].T, P2, out=self.zt)
                    Z2 += self.zt
                    Y2[r0:r1] = P2 @ q.Xa
            if mul:
                Y2 *= -1.0
            self._tick("compress", t)
            t = time.perf_counter()
            # expand: straight into the mapped num / den blocks
            for r0 in range(0, M, R):
                r1 = min(M, r0 + R)
                rb = r1 - r0
                Pb = Pm[r0:r1]
                nb = Nm[r0:r1]
                np.matmul(self.Lnum[r0:r1], self.Rnum, out=nb)
                nb += Sm[r0:r1]
                T = np.add(self.alpha[r0:r1, None], self.beta[None, :], out=self.t2[:rb])
                T *= Pb
                nb -= T
                if mul:
                    db_ = Dm[r0:r1]
                    np.matmul(self.Lden[r0:r1], self.Rden, out=db_)
                    P2 = np.multiply(Pb, Pb, out=self.t1[:rb])
                    T = np.add(self.alpha2[r0:r1, None], self.beta2[None, :], out=self.t2[:rb])
                    T *= P2
                    db_ -= T
            self._tick("expand", t)
        finally:
            for arr in views:
                if arr is not None:
                    unmap_matrix(h, arr)
        if not mul:
            self._min_side(P, den, "db")
            self._min_side(P, den, "q")

    def release(self):
        self.timings["calls"] = self.calls       # Result.timings of the run (benchmarks)
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None
        for name in ("xdb", "xq", "adb", "aq", "keys", "scratch"):
            buf = getattr(self, name, None)
            if buf is not None:
                buf.release()
                setattr(self, name, None)
