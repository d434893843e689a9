"""Descriptor-space mode: exact ICM from database / query descriptors in O(M N d) per iteration.

Rows are L2-normalised; S = X_db X_q^T, S_db = X_db X_db^T, S_q = X_q X_q^T; then exactly
SPEC.md, i.e. the result equals ``prcl.optimize(S, S_db, S_q, ...)`` within float32 tolerance,
but no M x M or N x N matrix is ever formed (memory grows with M N and (M + N) d only).

The algebra, for one side with descriptors X (n x d), G = X X^T, lo = min G, hi = max G (global,
diagonal included: one blocked pass, never stored), s = hi - lo (lo = 0, s = 1 with
``normalize=False``), g_i = (x_i . x_i - lo) / s, D0 = (G - lo) / s with zero diagonal:

- D0 Y = (X (X^T Y) - lo 1 (1^T Y)) / s - g o Y     (two skinny GEMMs; Y = 1 gives the row sums)
- loop sum = D0 P
- `mul` exclusion: sum_{k!=i} (1 - D_ik) p_kj^2 = (colsum(P^2)_j - p_ij^2) - (D0 P^2)_ij
- `min` exclusion: sum_{k: p_kj > p_ij} (1 - D_ik) = c_ij (1 + lo/s) - (x_i . C_j(c_ij)) / s with
  c_ij = #{k: p_kj > p_ij} and C_j(c) the sum of the descriptors of the c largest entries of
  column j (kernels/lowrank.cl: sort each column, scan it from the top keeping the running sum).
The query side is the same along the rows of P with X_q.

Every rank-one term (the lo corrections, colsum(P^2), 1 + a_db_i + a_q_j) is folded into the
GEMM factors, and so is S_hat itself (norm(X_db X_q^T) has rank d + 1: no S_hat buffer), so each
iteration is (LowRankStepper, the default "panel" layout): two "compress" GEMMs on the whole
mapped P, (X_db^T P, P X_q; `mul`: the same on P^2, written into the num buffer as scratch),
one (mul: two) "expand" GEMM straight into the mapped num / den buffers, and the update kernel
(kernels/update.cl, PRCL_LOWRANK), which adds the elementwise terms -P o (alpha_i + beta_j)
(and -P^2 o (alpha2_i + beta2_j)) in the same pass as the update. Flops per iteration:
16 M N d (mul), 8 M N d + the `min` scans (2 M N d) and sorts (M N log M + M N log N) for `min`.
The earlier "blocks" layout (row blocks of <= 16 MB, elementwise terms in numpy, S_hat in a
buffer, the dense path's update kernel) is kept for comparison (LAYOUT, benchmarks).
"""
from __future__ import annotations

import functools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .errors import DeviceMemoryError, InputError
from .reduce import SLACK_FLOATS, empty_matrix, map_matrix, unmap_matrix
from .validate import as_matrix, fill_normalized, min_max_finite, normalization

KERNEL_FILE = "lowrank.cl"
#: Seconds per phase of the last LowRankReducer run (the GEMMs, square, update, pack, sort,
#: scan, ...): the live dict while it runs, then a copy with its number of calls when the
#: reducer is released (for benchmarks/bench_descriptors.py).
last_timings: dict = {}
MODES = ("lowrank", "dense")
#: Rows of P per block of the host GEMM passes (bounded to ~32 MB per temporary).
BLOCK_FLOATS = 1 << 23
#: Sort-key chunk of the `min` pass: at most this many 64-bit keys at once (256 MB).
KEY_CHUNK = 1 << 25
#: Rows per block of the lo/hi pass over the Gram matrix (at most, and at most 16 MB a block).
GRAM_BLOCK = 1024
GRAM_FLOATS = 1 << 22
#: "panel" (LowRankStepper: whole-matrix GEMMs, S_hat folded in, elementwise terms fused into
#: the update kernel) or "blocks" (the earlier layout, kept for the benchmarks' comparison).
LAYOUTS = ("panel", "blocks")
LAYOUT = "panel"
#: How the panel layout squares P (mul): "opencl" (a kernel, all device threads), "numpy" (one
#: host thread) or "threads" (numpy on row halves in two host threads).
SQUARE = "opencl"


def l2_normalize_rows(X, name: str) -> np.ndarray:
    X = as_matrix(X, name)
    min_max_finite(X, name)
    X = np.asarray(X, dtype=np.float32)
    norms = np.linalg.norm(X.astype(np.float64), axis=1)
    zero = np.flatnonzero(norms == 0)
    if zero.size:
        raise InputError(f"{name} has {zero.size} all-zero descriptor row(s) (first: row {zero[0]}); "
                         "they cannot be L2-normalised")
    return (X / norms[:, None]).astype(np.float32)


def _normalized_pair(X_db, X_q):
    A = l2_normalize_rows(X_db, "X_db")
    B = l2_normalize_rows(X_q, "X_q")
    if A.shape[1] != B.shape[1]:
        raise InputError(f"X_db and X_q must have the same descriptor length, got {A.shape[1]} "
                         f"and {B.shape[1]}")
    return A, B


def similarities(X_db, X_q):
    """(S, S_db, S_q) of L2-normalised descriptors, float32 (dense, O(M N d + M^2 d + N^2 d))."""
    A, B = _normalized_pair(X_db, X_q)
    return A @ B.T, A @ A.T, B @ B.T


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


#: prcl_min_scan on CPU devices: prefetch the descriptor row this many elements ahead in the
#: sorted order (measured at M = 27,600, d = 256, 8 columns: 18 -> 9-12 ms with PoCL 3.1,
#: 30-34 -> 19-20 ms with PoCL 3.0-rc2; 6 and 12 no better). Only on PoCL CPU devices (clang's
#: builtin; other compilers need not have it).
SCAN_PREFETCH = 8


def scan_defines(handle, dv: int) -> dict:
    """-D switches of prcl_min_scan for descriptors of dv float8 vectors on this device."""
    d = {"PRCL_DV": dv}
    if handle.is_cpu and handle.is_pocl:
        d["PRCL_PREFETCH"] = SCAN_PREFETCH
    return d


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


class Side:
    """One intra-set side (database or query) in descriptor form.

    With D = (X X^T - lo) / s, g = diag(D), D0 = D - diag(g):
      loop  = D0 Y  = Lb (Xa^T Y) - g o Y          (Xa = [X, 1],  Lb = [X / s, -lo / s])
      mul   = colsum(Y^2) - Y^2 - D0 Y^2 = -(Le (Xa^T Y^2)) - (1 - g) o Y^2   (Le = [X / s, -lo / s - 1])
    """

    def __init__(self, X: np.ndarray, name: str, w_loop: float, w_excl: float, normalize: bool):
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
            lo, hi = gram_range(X)
            if hi == lo:
                raise InputError(f"{name} {name}^T is constant (every value is {lo:g}): it cannot "
                                 "be min-max normalised (are all descriptors identical?)")
            s = hi - lo
        else:
            lo, s = 0.0, 1.0
        self.lo, self.s = lo, s
        X64 = X.astype(np.float64)
        diag = np.einsum("ij,ij->i", X64, X64)
        self.g = (diag - lo) / s                                  # normalised diagonal, float64
        self.rowsum = (X64 @ X64.sum(axis=0) - lo * n) / s - self.g   # sum_{k != i} D_ik
        self.c_loop = w_loop / (n - 1)
        self.c_excl = w_excl / (n - 1)
        self.a = self.c_loop * self.rowsum                        # a_loop per image, float64
        ones = np.ones((n, 1), dtype=np.float32)
        self.Xa = np.ascontiguousarray(np.hstack([X, ones]))      # n x (d + 1)
        self.Lb = np.hstack([X / s, np.full((n, 1), -lo / s)])    # float64, scaled below
        self.Le = np.hstack([X / s, np.full((n, 1), -lo / s - 1.0)])


def _check_pair(A, B):
    M, N = A.shape[0], B.shape[0]
    if M < 2:
        raise InputError(f"X_db needs M >= 2 descriptors (the database factors divide by M - 1), got {M}")
    if N < 2:
        raise InputError(f"X_q needs N >= 2 descriptors (the query factors divide by N - 1), got {N}")
    return M, N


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
                 shat_factor: np.ndarray | None = None, square: str | None = None):
        self.h, self.db, self.q, self.params = handle, db, q, params
        self.fused, self.shat_factor = fused, shat_factor
        self.square = square or SQUARE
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
        global last_timings
        last_timings = self.timings          # live while the run goes (benchmarks), then a copy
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
                self.k_square = self.h.kernel([KERNEL_FILE], "prcl_square", base)
                self.l_square = self.h.local_size(self.k_square, 64 if self.h.is_cpu else 256)
                if self.params.accelerate:
                    self.k_extrap_square = self.h.kernel([KERNEL_FILE], "prcl_extrapolate_square", base)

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
            n, ls = self.M * self.N, self.l_square
            self.k_square(self.h.queue, (-(-n // ls) * ls,), (ls,), np.int64(n), P, num)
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
        n, ls = self.M * self.N, self.l_square
        self.k_extrap_square(self.h.queue, (-(-n // ls) * ls,), (ls,), np.int64(n),
                             np.float32(omega), S, H)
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
            self.k_pack_cols = h.kernel([KERNEL_FILE], "prcl_pack_cols", base)
            self.k_store_t = h.kernel([KERNEL_FILE], "prcl_store_transposed", base)
            if tile == 1 or all(h.local_size(k, tile * tile) >= tile * tile
                                for k in (self.k_pack_cols, self.k_store_t)):
                break
            tile //= 2
        self.tile = tile
        self.k_pack_rows = h.kernel([KERNEL_FILE], "prcl_pack_rows", base)
        self.k_scan_db = h.kernel([KERNEL_FILE], "prcl_min_scan",
                                  {**base, **scan_defines(h, dv_db)})
        self.k_scan_q = h.kernel([KERNEL_FILE], "prcl_min_scan",
                                 {**base, **scan_defines(h, dv_q), "PRCL_FIRST": 0, "PRCL_OUT_T": 0})
        self.l_scan = h.local_size(self.k_scan_db, 1 if h.is_cpu else 64)
        self.l_scan_q = h.local_size(self.k_scan_q, 1 if h.is_cpu else 64)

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
        i32 = np.int32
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
        up = lambda a: -(-a // T) * T
        lp = h.local_size(self.k_pack_rows, 64)
        tile_mem = cl.LocalMemory(4 * T * (T + 1))
        for g0 in range(0, total, chunk):
            ns = min(chunk, total - g0)
            t = time.perf_counter()
            if side == "db":
                self.k_pack_cols(h.queue, (up(ns), up(M)), (T, T), i32(M), i32(N), i32(g0),
                                 i32(ns), P, self.keys, tile_mem)
            else:
                self.k_pack_rows(h.queue, (-(-N // lp) * lp, ns), (lp, 1), i32(M), i32(N), i32(g0),
                                 i32(ns), P, self.keys)
            h.queue.finish()
            self._tick("pack", t)
            t = time.perf_counter()
            self._sort_keys(ns, n)
            self._tick("sort", t)
            t = time.perf_counter()
            ls = self.l_scan if side == "db" else self.l_scan_q
            kern(h.queue, (-(-ns // ls) * ls,), (ls,), i32(n), i32(ns), i32(g0), self.keys, X,
                 a_elem, a_seg, c_cnt, c_dot, np.int64(N), np.int64(1), out)
            if side == "db":
                self.k_store_t(h.queue, (up(ns), up(M)), (T, T), i32(M), i32(N), i32(g0), i32(ns),
                               self.scratch, den, tile_mem)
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
        global last_timings
        last_timings = dict(self.timings, calls=self.calls)
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None
        for name in ("xdb", "xq", "adb", "aq", "keys", "scratch"):
            buf = getattr(self, name, None)
            if buf is not None:
                buf.release()
                setattr(self, name, None)


@functools.lru_cache(maxsize=None)
def _stepper_class():
    from .optimize import UPDATE_FILE, OpenCLStepper, update_defines
    from .seqconv import KERNEL_FILE as SEQ_FILE

    class LowRankStepper(OpenCLStepper):
        """The device state of a descriptor-mode run (panel layout): P, S (num's GEMM part, then
        s in place), den, and with accelerate=True H (the iterate before P); S_hat is a term of
        the num GEMM (reducer.shat_factor), or a buffer of its own where enhance= made it (or a
        rank-reduced database side keeps it from being) low-rank. Three M x N buffers (four with
        accelerate, +1 for a stored S_hat). The update kernel is kernels/update.cl's
        prcl_update_lowrank (the elementwise terms of the algebra fused into the update)."""

        #: consecutive nodes per work-item of the update kernel on CPU devices
        vec = 16

        def __init__(self, handle, reducer, params, shat=None):
            cl = handle.cl
            self.h, self.params, self.reducer = handle, params, reducer
            self.P = self.S = self.den = self.delta_bits = self.shat = self.H = None
            self.vecs = []
            self.M, self.N = M, N = reducer.M, reducer.N
            self.timings = reducer.timings
            try:
                self.P = empty_matrix(handle, M, N)
                self.S = empty_matrix(handle, M, N)
                self.den = empty_matrix(handle, M, N)
                self.H = empty_matrix(handle, M, N) if params.accelerate else None
                self.delta_bits = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4)
                ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
                for v in reducer.vectors():
                    if v is None:
                        v = np.zeros(1, dtype=np.float32)
                    padded = np.zeros(v.size + SLACK_FLOATS, dtype=np.float32)
                    padded[:v.size] = v
                    self.vecs.append(cl.Buffer(handle.context, ro, hostbuf=padded))
                self.cols = self.vec if handle.is_cpu else 1
                defines = update_defines(params, self.cols, PRCL_HAS_SUMS=1,
                                         PRCL_LOWRANK=2 if params.method == "mul" else 1,
                                         PRCL_LOWRANK_SHAT=int(shat is not None))
                self.update = handle.kernel([SEQ_FILE, UPDATE_FILE], "prcl_update_lowrank", defines)
                self.l0 = handle.local_size(self.update, 64 if handle.is_cpu else 256,
                                            local_bytes_per_item=4)
                self._build_extrapolate(defines)
            except BaseException:
                self._release_buffers()
                raise
            self.shat = shat
            self._host_bits = np.zeros(1, dtype=np.int32)
            # accelerate, mul: the extrapolation waits for the next step, fused with the square
            self._fused_extrap = bool(params.accelerate and hasattr(reducer, "k_extrap_square"))
            self._pending = None

        @staticmethod
        def nbytes(M, N, accelerate=False, stored_shat=False) -> int:
            return 4 * (M * N + SLACK_FLOATS) * (3 + bool(accelerate) + bool(stored_shat))

        def reset(self):
            self._pending = None
            if self.shat is not None:
                super().reset()
            else:
                self.reducer.write_shat(self.P)

        def _materialize(self):
            """The pending extrapolated iterate into P's buffer (and its square into S)."""
            if self._pending is not None:
                t = time.perf_counter()
                self.reducer.extrapolate_square(self._pending, self.S, self.P)
                self._pending = None
                self.reducer._tick("extrapolate", t)
                return True
            return False

        def step(self, w_seq: float) -> float:
            cl, q = self.h.cl, self.h.queue
            squared = self._materialize()
            self.reducer(self.P, self.shat, self.S, self.den, squared=squared)
            t = time.perf_counter()
            cl.enqueue_fill_buffer(q, self.delta_bits, np.int32(0), 0, 4)
            width = -(-self.N // self.cols)
            a, b, a2, b2 = self.vecs
            self.update(q, (-(-width // self.l0) * self.l0, self.M), (self.l0, 1),
                        np.int32(self.M), np.int32(self.N), self.P,
                        self.shat if self.shat is not None else self.P, self.S, self.den,
                        a, b, a2, b2, np.float32(w_seq), self.delta_bits,
                        cl.LocalMemory(4 * self.l0))
            cl.enqueue_copy(q, self._host_bits, self.delta_bits)      # blocking: one scalar
            self.reducer._tick("update", t)
            return float(self._host_bits.view(np.float32)[0])

        def extrapolate(self, omega: float):
            if self._fused_extrap:     # omega S + (1 - omega) H goes into H's buffer at the next step
                self._pending = float(omega)
                self.H, self.P = self.P, self.H
                return
            t = time.perf_counter()
            super().extrapolate(omega)
            self.h.queue.finish()
            self.reducer._tick("extrapolate", t)

        def commit(self):
            self._materialize()
            super().commit()

        def load(self, P):
            self._pending = None
            super().load(P)

        def read(self, which: str = "P") -> np.ndarray:
            self._materialize()             # S is scratch after an extrapolation
            return super().read(which)

        def _release_buffers(self):
            super()._release_buffers()
            for buf in self.vecs:
                buf.release()
            self.vecs = []

    return LowRankStepper


def __getattr__(name):          # LowRankStepper subclasses prcl.optimize's stepper (imported late)
    if name == "LowRankStepper":
        return _stepper_class()
    raise AttributeError(name)


def shat_factor(A: np.ndarray, B: np.ndarray, normalize: bool) -> np.ndarray:
    """R (d + 1) x N with [A, 1] @ R = norm(A B^T) (SPEC 1; A B^T itself with normalize=False)."""
    lo, scale = shat_scale(A, B, normalize)
    R = np.empty((A.shape[1] + 1, B.shape[0]), dtype=np.float32)
    R[:-1] = B.T * np.float32(scale)
    R[-1] = -lo * scale
    return R


def estimate_bytes(M, N, d, method="mul", accelerate=False, stored_shat=False,
                   layout=None) -> dict:
    """Memory of one descriptor-mode run: device (the stepper's M x N float32 buffers + the
    `min` key chunk and descriptors) and host (factors and block temporaries), in bytes.
    Panel layout: 3 M x N buffers (+1 with accelerate, +1 for a stored S_hat); blocks: 4."""
    from .optimize import OpenCLStepper
    red = LowRankReducer.nbytes(M, N, d, method)
    if (layout or LAYOUT) == "blocks":
        stepper = OpenCLStepper.nbytes(M, N, True)
    else:
        stepper = 4 * (M * N + SLACK_FLOATS) * (3 + bool(accelerate) + bool(stored_shat))
        stepper += 4 * 4 * (max(M, N) + SLACK_FLOATS)
    return {"device": stepper + red["device"],
            "host": red["host"] + 4 * (M + N) * d + 4 * (d + 1) * N,
            "flops_per_iteration": (16 if method == "mul" else 10) * M * N * d}


def _check_memory(handle, M, N, d, method, accelerate=False, stored_shat=False, layout=None):
    """Fail up front, naming the bytes, when a descriptor-mode run cannot fit the device (or,
    on CPU devices, whose buffers live in host memory, the host); never quadratic in M or N."""
    from .optimize import available_host_memory, check_memory
    est = estimate_bytes(M, N, d, method, accelerate, stored_shat, layout)
    if (layout or LAYOUT) == "blocks":
        check_memory(handle, M, N, LowRankReducer.nbytes(M, N, d, method)["device"],
                     host_extra=est["host"])
        return est
    dev, gib = handle.device, 2.0 ** 30
    biggest = 4 * (M * N + SLACK_FLOATS)
    if biggest > dev.max_mem_alloc_size:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs single buffers of {biggest / gib:.2f} GiB but {dev.name} "
            f"allows at most {dev.max_mem_alloc_size / gib:.2f} GiB per buffer")
    if est["device"] > dev.global_mem_size:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {est['device'] / gib:.2f} GiB of device memory but {dev.name} "
            f"has {dev.global_mem_size / gib:.2f} GiB")
    # host: the factors (+ the device buffers on a CPU device; + the host S_hat while a stored
    # one is uploaded)
    host = est["host"] + (est["device"] if handle.is_cpu else 0) + (biggest if stored_shat else 0)
    avail = available_host_memory()
    if avail is not None and host > avail:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {host / gib:.2f} GiB of host memory "
            f"({'device buffers in host memory on ' + dev.name + ' plus ' if handle.is_cpu else ''}"
            f"factors) but only {avail / gib:.2f} GiB is available")
    return est


def optimize_descriptors(X_db, X_q, *, method="mul", seq=True, w_seq=None, w_loop_db=1.0,
                         w_excl_db=20.0, w_loop_q=1.0, w_excl_q=20.0, max_iter=200, tol=1e-4,
                         normalize=True, seq_target="sum", causal=False, L=11, backend="opencl",
                         device=None, progress=None, mode="lowrank", enhance=None,
                         on_stall="stop", storage="float", accelerate=False):
    """ICM on the descriptors X_db (M x d, database) and X_q (N x d, queries).

    Rows are L2-normalised; the result equals ``prcl.optimize(S, S_db, S_q)`` on their cosine
    similarities (SPEC.md) within float32 tolerance. ``mode="lowrank"`` (default) never forms
    S_db or S_q: O(M N d) work and O(M N + (M + N) d) memory per iteration. ``mode="dense"``
    builds the three similarity matrices and calls prcl.optimize (also what backend="numpy"
    does: the float64 reference). ``accelerate=True``: as in prcl.optimize (prcl/accelerate.py).
    """
    from .optimize import check_backend, make_stepper, optimize, run_stepper
    from .reduce import device_matrix
    from .params import make_params

    params = make_params(method=method, seq=seq, w_seq=w_seq, w_loop_db=w_loop_db,
                         w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q,
                         max_iter=max_iter, tol=tol, normalize=normalize,
                         seq_target=seq_target, causal=causal, L=L, enhance=enhance,
                         on_stall=on_stall, storage=storage, accelerate=accelerate)
    check_backend(backend, progress)
    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if params.storage == "half" and mode == "lowrank" and backend == "opencl":
        raise InputError("storage='half' holds S_db / S_q in half precision; descriptor mode "
                         "holds neither (only X_db, X_q): use storage='float', or mode='dense'")
    A, B = _normalized_pair(X_db, X_q)
    M, N = _check_pair(A, B)
    kwargs = params.as_dict()
    if mode == "dense" or backend == "numpy":
        S, S_db, S_q = A @ B.T, A @ A.T, B @ B.T
        del A, B
        return optimize(S, S_db, S_q, backend=backend, device=device, progress=progress, **kwargs)
    t0 = time.perf_counter()
    from .device import get_handle
    handle = get_handle(device)
    if LAYOUT not in LAYOUTS:
        raise InputError(f"prcl.descriptors.LAYOUT must be one of {', '.join(LAYOUTS)}, got {LAYOUT!r}")
    # S_hat is a term of the num GEMM unless it is not low-rank on [X_db, 1]: enhanced, or
    # the database side runs on its rank-reduced factor (d > M)
    stored = LAYOUT == "blocks" or params.enhance is not None or A.shape[1] > M
    _check_memory(handle, M, N, A.shape[1], params.method, params.accelerate, stored)
    db = Side(A, "X_db", params.w_loop_db, params.w_excl_db, params.normalize)
    q = Side(B, "X_q", params.w_loop_q, params.w_excl_q, params.normalize)
    shat = factor = None
    if stored:     # upload S_hat first: its host copy is gone before the other buffers exist
        shat = device_matrix(handle, similarity_matrix(A, B, params.normalize))
        if params.enhance is not None:   # SPEC 7: norm(-DD) / norm(seqslam(S)), in device memory
            from .baselines import enhance_buffer
            shat = enhance_buffer(handle, shat, M, N, params.enhance, params.L, params.causal)
    else:
        factor = shat_factor(A, B, params.normalize)
    del A, B
    try:
        if LAYOUT == "blocks":
            stepper = make_stepper(handle, shat, lambda: LowRankReducer(handle, db, q, params),
                                   params, shape=(M, N))
        else:
            reducer = LowRankReducer(handle, db, q, params, fused=True, shat_factor=factor)
            try:
                stepper = _stepper_class()(handle, reducer, params, shat=shat)
            except BaseException:
                reducer.release()
                raise
    except BaseException:
        if shat is not None:
            shat.release()
        raise
    return run_stepper(stepper, params, progress, "opencl", handle.description, t0)
