"""Online ICM's database side from a dense S_db (kernels/dense_side.cl): the loop and
exclusion sums of the active columns, one pass over the normalised D per sweep (SPEC 2's
database factors are column-local)."""
from __future__ import annotations

import numpy as np

from ..validate import fill_normalized
from .kernels import Buffers, Launcher

KERNEL_FILE = "dense_side.cl"


class DenseSide:
    """D = norm(S_db) with a zero diagonal in device memory, rows of ``ms`` floats (the
    window's row stride) starting at ``pad`` (padding 1: a padded k adds nothing).
    ``defines``: the window's PRCL_V, PRCL_PADL and PRCL_MIN; ``cols``: the active columns
    one work-item owns (register blocking, at most 6)."""

    def __init__(self, h, defines: dict, cols: int):
        self.h = h
        self.bufs = Buffers(h)
        rows = 2 if h.is_cpu else 1
        cols = cols if h.is_cpu and defines["PRCL_V"] > 1 else 1
        self.rows, self.cols = rows, cols
        self.k_db = Launcher.build(h, KERNEL_FILE, "prcl_online_db",
                             dict(defines, PRCL_DB_ROWS=rows, PRCL_DB_COLS=cols),
                             want=8 if h.is_cpu else 64)
        # fewer active columns than the blocking (the first arrivals of a warm-up): one column
        # a work-item, so that 1 column costs one column's work, not cols columns' (min's first
        # add() was 4-5x the median with the blocked kernel)
        self.k_db1 = self.k_db if cols == 1 else Launcher.build(
            h, KERNEL_FILE, "prcl_online_db", dict(defines, PRCL_DB_ROWS=rows, PRCL_DB_COLS=1),
            want=8 if h.is_cpu else 64)
        self.scan = None

    def allocate(self, S_db, lo, scale, M: int, ms: int, pad: int, params, adb, gdb):
        """Upload D; adb[:M] = 1 + c_loop_db rowsum(D0) (gdb stays 0)."""
        cl = self.h.cl
        self.M, self.ms = M, ms
        self.c_loop = params.w_loop_db / (M - 1)
        self.c_excl = params.w_excl_db / (M - 1)
        idx = np.arange(M)
        Dp = np.ones((M, ms), dtype=np.float32)             # padding 1: adds nothing
        view = Dp[:, pad:pad + M]
        fill_normalized(view, S_db, lo, scale)
        view[idx, idx] = 0.0
        rowsum = view.sum(axis=1, dtype=np.float64)
        self.D = self.bufs.keep(cl.Buffer(self.h.context,
                                          cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                          hostbuf=Dp))
        del Dp, view
        adb[:M] = 1.0 + self.c_loop * rowsum

    def sums(self, pa, na: int, dbv):
        """dbv rows 0..na-1: sum_k D_ik p_k; rows na..2na-1: the exclusion sums."""
        if na < self.cols:
            self.k_db1((-(-self.M // self.rows), na), M=self.M, ms=self.ms, na=na, D=self.D,
                       pa=pa, dbv=dbv)
            return
        self.k_db((-(-self.M // self.rows), -(-na // self.cols)), M=self.M, ms=self.ms, na=na,
                  D=self.D, pa=pa, dbv=dbv)

    def aux(self, na: int):
        """No descriptor-mode colsum(P^2): a placeholder (buffer, offset)."""
        return self.D, 0

    def launchers(self) -> list:
        return [self.k_db] if self.k_db1 is self.k_db else [self.k_db, self.k_db1]

    def release(self):
        self.bufs.release()
