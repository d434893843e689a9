"""Online ICM's database side from descriptors X_db (kernels/descriptor_side.cl): the loop and
exclusion sums of the active columns through the low-rank identities of descriptor mode
(prcl/icm/factors.py's Side: O(M d) per column), `min`'s comparison sums by a per-column
sort (host, on the mapped keys) and kernels/lowrank.cl's scan (prcl.icm.lowrank's launcher),
and the new query's similarities s and s_q as dot products on the device (X_db and a ring of
the window's query descriptors)."""
from __future__ import annotations

import numpy as np

from ..icm.factors import Side
from ..icm import lowrank
from .kernels import Buffers, Launcher

KERNEL_FILE = "descriptor_side.cl"

#: Database images per chunk of the compress pass (one partial sum per chunk and row).
CHUNK = 512


class DescriptorSide:
    """The database factors of X (M x d, rows L2-normalised, float32) for one window.
    ``defines``: the window's PRCL_V and PRCL_PADL; ``method``: "mul" ([P; P^2] through the
    low-rank form) or "min" (P through it, the comparison sums by sort + scan); ``capacity``:
    the most active columns; ``active``: those of a steady-state arrival; ``window``: the
    query descriptors kept."""

    def __init__(self, h, X, params, defines: dict, capacity: int, active: int, window: int,
                 gram=None, moments=None):
        self.h = h
        self.bufs = Buffers(h)
        self.side = side = Side(X, "X_db", params.w_loop_db, params.w_excl_db, params.normalize,
                                gram, moments)
        self.min = params.method == "min"
        self.V = defines["PRCL_V"]
        self.Acap, self.W = capacity, window
        self.M, self.d_in = X.shape
        # one group holds the rows of a steady-state sweep: [P; P^2] (mul), P (min)
        self.lr_rows = min(12, active if self.min else 2 * active)
        lr = dict(defines, PRCL_LR_ROWS=self.lr_rows)
        # the compress pass: one work-item per group (PoCL chose one group of kp / V x chunks
        # items when left to the driver: the whole pass on one thread)
        self.k_comp = Launcher.build(h, KERNEL_FILE, "prcl_online_lr_compress", lr, want=1)
        self.k_red = Launcher.build(h, KERNEL_FILE, "prcl_online_lr_reduce", lr)
        self.k_exp = Launcher.build(h, KERNEL_FILE, "prcl_online_lr_expand", lr,
                              want=16 if h.is_cpu else 64)
        self.k_dots = Launcher.build(h, KERNEL_FILE, "prcl_online_dots", lr)
        if self.min:
            self.scan_dv = -(-side.d // 8)
            self.k_scan = Launcher(lowrank.min_scan_kernel(h, self.scan_dv, PRCL_TILE=1,
                                                           PRCL_FIRST=1, PRCL_OUT_T=1),
                                   lowrank.KERNEL_FILE)
            self.k_pack = Launcher.build(h, KERNEL_FILE, "prcl_online_pack", lr)
        self.c_loop, self.c_excl = side.c_loop, side.c_excl

    def allocate(self, X, ms: int, adb, gdb):
        """Upload the descriptor panels; adb[:M] = 1 + a, gdb[:M] = g (Side's factors). Each
        panel is written once, in place into its mapped buffer (no host copy: a restart at
        100k x 256 spent 0.25 s on the padded copies and their uploads); a panel whose layout
        is X itself is uploaded from it."""
        h, cl, side, M, V = self.h, self.h.cl, self.side, self.M, self.V
        self.ms = ms
        K = side.d + 1
        adb[:M] = 1.0 + side.a
        gdb[:M] = side.g
        # dbv = D~ Y = Lb (Xa^T Y) in kernels (compress, reduce, expand): Xa = [X, 1]
        # (M x kp) and Lb = [X / s, -lo / s] (K rows of ms floats), zero-padded
        kp = -(-K // V) * V
        self.K, self.kp = K, kp
        self.chunks = -(-M // CHUNK)
        self.mp = mp = self.chunks * CHUNK
        Xs = side.X
        # panels: XaP[kb, i, t] = Xa[i, kb V + t]
        self.XaP = self.bufs.filled((kp // V, mp, V), lambda a: _xa_panels(a, Xs, M, V))
        nb = -(-M // V)
        # panels: LbP[ib, k, t] = Lb[ib V + t, k]
        self.Lb = self.bufs.filled((nb, K, V), lambda a: _lb_panels(a, Xs, M, V, side.lo, side.s))
        self.part = self.bufs.zeros(self.chunks * 2 * self.Acap * kp)
        self.Zb = self.bufs.zeros(2 * self.Acap * kp)
        # the similarities of a new query: dots with X_db and with the window's query
        # descriptors (a device ring of W rows), zero-padded to dp
        dp = -(-X.shape[1] // V) * V
        self.dp = dp
        self.Xn = self._padded(X, dp)
        self.xq = self.bufs.zeros(self.W * dp)
        self.xbuf = self.bufs.zeros(dp)
        self.scan = None
        if self.min:
            self.scan_X = self._padded(Xs, 8 * self.scan_dv)
            self.scan_a = self.bufs.upload(side.a.astype(np.float32))
            self.scan_zero = self.bufs.upload(np.zeros(self.Acap, dtype=np.float32))
            self.keys = self.bufs.keep(cl.Buffer(
                h.context, cl.mem_flags.READ_WRITE | (cl.mem_flags.ALLOC_HOST_PTR if h.unified else 0),
                8 * self.Acap * M))
            self.scan = self.bufs.zeros(self.Acap * M + 16)
            self.scan_c_cnt = side.c_excl * (1.0 + side.lo / side.s)
            self.scan_c_dot = side.c_excl / side.s

    def _padded(self, X, width: int):
        """X (float32 values) with its rows zero-padded to ``width`` floats, on the device."""
        n, d = X.shape
        if d == width and X.dtype == np.float32 and X.flags.c_contiguous:
            return self.bufs.upload(X)

        def fill(a):
            a[:, :d] = X
            a[:, d:] = 0.0
        return self.bufs.filled((n, width), fill)

    # ---------------------------------------------------------------- the sums of a sweep
    def sums(self, pa, na: int, dbv):
        """dbv = D~ [P; P^2] (`mul`) or D~ P (`min`, then its scan into self.scan)."""
        M, ms = self.M, self.ms
        R = na if self.min else 2 * na
        G = -(-R // self.lr_rows)
        self.k_comp((self.kp // self.V, self.chunks, G), M=M, ms=ms, R=R, mp=self.mp, kp=self.kp,
                    chunk=CHUNK, Y=pa, XaP=self.XaP, part=self.part)
        self.k_red((R * self.kp,), R=R, kp=self.kp, chunks=self.chunks, part=self.part, ZT=self.Zb)
        self.k_exp((-(-M // self.V), G), M=M, ms=ms, R=R, K=self.K, ZT=self.Zb, LbP=self.Lb,
                   dbv=dbv)
        if self.min:
            self._min_scan(pa, na)

    def aux(self, na: int):
        """(buffer, offset) of colsum(P^2) of the active columns for the `mul` exclusion: the
        ones column of Xa in Z, Z[r][d] = sum_i Y_r[i] (rows na.. of [P; P^2]); a placeholder
        for `min`."""
        if not self.min:
            return self.Zb, (self.K - 1) * 2 * na + na
        return self.Zb, 0

    def _min_scan(self, pa, na: int):
        h, cl, M = self.h, self.h.cl, self.M
        self.k_pack((M, na), M=M, ms=self.ms, na=na, pa=pa, keys=self.keys)
        arr, _ = cl.enqueue_map_buffer(h.queue, self.keys, cl.map_flags.READ | cl.map_flags.WRITE,
                                       0, (na, M), np.uint64)
        try:
            arr.sort(axis=1)
        finally:
            arr.base.release(h.queue)
        self.k_scan((na,), n=M, nseg=na, seg0=0, keys=self.keys, X=self.scan_X, a_elem=self.scan_a,
                    a_seg=self.scan_zero, c_cnt=self.scan_c_cnt, c_dot=self.scan_c_dot,
                    seg_stride=M, elem_stride=1, out=self.scan)

    # ---------------------------------------------------------------- a new query
    def similarities(self, x, t: int, out, slot):
        """s = X_db x and s_q = (the window's query descriptors) x on the device, for the
        L2-normalised descriptor x of query t, written to out[0:M] and out[M:M + W] (and read
        back); x joins the ring of query descriptors. slot(col): a column's ring slot.
        Returns (s, s_q) in float64."""
        h, cl, W, M = self.h, self.h.cl, self.W, self.M
        xp = np.zeros(self.dp, dtype=np.float32)
        xp[:x.shape[0]] = x
        self._x_host = xp                   # kept alive: the uploads are not blocking
        cl.enqueue_copy(h.queue, self.xbuf, xp, is_blocking=False)
        # s into out[0:M], the similarities to the ring of query descriptors after it
        self.k_dots((M,), n=M, dp=self.dp, X=self.Xn, x=self.xbuf, out=out, off=0)
        self.k_dots((W,), n=W, dp=self.dp, X=self.xq, x=self.xbuf, out=out, off=M)
        both = np.empty(M + W, dtype=np.float32)
        cl.enqueue_copy(h.queue, both, out)           # one read (blocking) for both
        cl.enqueue_copy(h.queue, self.xq, xp, dst_offset=4 * slot(t) * self.dp,
                        is_blocking=False)
        prev = min(t, W - 1)
        s_q = both[M + np.array([slot(t - prev + k) for k in range(prev)], dtype=np.int64)]
        return both[:M].astype(np.float64), s_q.astype(np.float64)

    def launchers(self) -> list:
        return [self.k_comp, self.k_red, self.k_exp, self.k_dots] + (
            [self.k_scan, self.k_pack] if self.min else [])

    def release(self):
        self.bufs.release()


def _xa_panels(a, X, M: int, V: int):
    """a[kb, i, t] = [X, 1][i, kb V + t], zero beyond (a: kp / V x mp x V, in place)."""
    d = X.shape[1]
    a[:, M:, :] = 0.0
    for kb in range(a.shape[0]):
        c0 = kb * V
        c1 = min(c0 + V, d)
        if c1 > c0:
            a[kb, :M, :c1 - c0] = X[:, c0:c1]
        a[kb, :M, max(c1 - c0, 0):] = 0.0
        if c0 <= d < c0 + V:
            a[kb, :M, d - c0] = 1.0


def _lb_panels(a, X, M: int, V: int, lo, s):
    """a[ib, k, t] = [X / s, -lo / s][ib V + t, k] in float32 (X / s divided as Side.Lb
    divides it), zero beyond row M (a: nb x (d + 1) x V, in place)."""
    d = X.shape[1]
    full = M // V
    if full:
        np.divide(X[:full * V].reshape(full, V, d).transpose(0, 2, 1), s, out=a[:full, :d, :])
        a[:full, d, :] = -lo / s
    if full < a.shape[0]:
        a[full:] = 0.0
        r = M - full * V
        if r:
            np.divide(X[full * V:].T, s, out=a[full, :d, :r])
            a[full, d, :r] = -lo / s
