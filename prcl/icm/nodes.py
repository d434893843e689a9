"""The pass-free path's per-node device work (kernels/indexed.cl and candidates.cl's
prcl_cand_dots): the descriptors as whole float8 rows, the nodes' rows, columns and both sides'
descriptors on the device, each node's dot with a per-row or per-column vector, and S_hat and
its SeqConv line sums at the nodes (prcl_idx_lines), in chunks of NODE_CHUNK nodes."""
from __future__ import annotations

import numpy as np

from ..params import Params
from .candidates import KERNEL_FILE as CAND_KERNELS, Problem, line_defines, line_positions

KERNEL_FILE = "indexed.cl"
#: Nodes per launch of prcl_idx_lines / per host chunk of the node arrays.
NODE_CHUNK = 1 << 21


def _padded(X: np.ndarray) -> np.ndarray:
    """X itself where its rows are whole float8 vectors (contiguous float32), else a padded copy."""
    d = X.shape[1]
    if d % 8 == 0 and X.dtype == np.float32 and X.flags.c_contiguous:
        return X
    dv = -(-d // 8)
    out = np.zeros((X.shape[0], 8 * dv), dtype=np.float32)
    out[:, :d] = X
    return out


class _DeviceRows:
    """The nodes' rows / columns and both sides' padded descriptors on the device, for the
    per-node kernels (prcl_idx_lines, prcl_cand_dots)."""

    def __init__(self, handle, rows, cols, Ap, Bp):
        cl = handle.cl
        self.h = handle
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        self.n = int(rows.size)
        self.dv = Ap.shape[1] // 8
        self.bufs = []

        def up(a, dtype):
            a = np.ascontiguousarray(a, dtype=dtype)
            buf = cl.Buffer(handle.context, ro, hostbuf=a if a.size else np.zeros(1, dtype))
            self.bufs.append(buf)
            return buf

        try:
            self.rows, self.cols = up(rows, np.int32), up(cols, np.int32)
            self.A, self.B = up(Ap, np.float32), up(Bp, np.float32)
        except BaseException:
            self.release()
            raise

    def dots(self, by_col: bool, V: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        """x_own . V[seg] per node (by_col: own = the node's database row, seg its column;
        else the reverse), V float32 padded like the descriptors; float64 out. seg given (nnz
        ints): V's row for each node (V holds only the rows that own nodes), else the node's
        column (by_col) or row."""
        h, cl = self.h, self.h.cl
        if self.n == 0:
            return np.zeros(0)
        X, xi, yi = (self.A, self.rows, self.cols) if by_col else (self.B, self.cols, self.rows)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        bufs = []
        try:
            if seg is not None:
                yi = cl.Buffer(h.context, ro, hostbuf=np.ascontiguousarray(seg, dtype=np.int32))
                bufs.append(yi)
            bv = cl.Buffer(h.context, ro, hostbuf=np.ascontiguousarray(V, dtype=np.float32))
            bufs.append(bv)
            out = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * self.n)
            bufs.append(out)
            k = h.launcher(CAND_KERNELS, "prcl_cand_dots", {"PRCL_SETUP_DV": self.dv}, "ibbbbb")
            k((self.n,), self.n, xi, yi, X, bv, out)
            host = np.empty(self.n, dtype=np.float32)
            cl.enqueue_copy(h.queue, host, out)
        finally:
            for b in bufs:
                b.release()
        return host.astype(np.float64)

    def release(self):
        for b in self.bufs:
            b.release()
        self.bufs = []


def _lines(handle, dev: _DeviceRows, M, N, params: Params, lo, sc, prob: Problem):
    """S_hat at the nodes (prob.shat, float64) and the line sums of S_hat (prob.lsum, nnz x
    slopes float32): prcl_idx_lines in chunks of nodes."""
    cl = handle.cl
    nnz = prob.nnz
    seq = bool(params.seq)
    defines = {"PRCL_IDX_DV": dev.dv, "PRCL_IDX_SEQ": int(seq)}
    if seq:
        pr, pc, pos, _ = line_positions(params.L, params.causal)
        defines.update({k: v for k, v in line_defines(params.L, params.causal).items()
                        if k in ("PRCL_CAND_U", "PRCL_CAND_S", "PRCL_CAND_L", "PRCL_CAND_PR",
                                 "PRCL_CAND_PC", "PRCL_CAND_POS")})
        defines["PRCL_IDX_U0"] = int(np.flatnonzero((pr == 0) & (pc == 0))[0])
        S_ = pos.shape[0]
    else:
        defines["PRCL_IDX_U0"] = 0
        S_ = 1
    prob.shat = np.empty(nnz)
    prob.lsum = np.empty((nnz, S_), dtype=np.float32) if seq else None
    if nnz == 0:
        return
    k = handle.launcher(KERNEL_FILE, "prcl_idx_lines", defines, "iiiibbbbbbb")
    step = min(nnz, NODE_CHUNK)
    outs = [cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4 * step * s) for s in (1, S_, S_)]
    tv = np.empty(step, dtype=np.float32)
    ls = np.empty((step, S_), dtype=np.float32)
    lc = np.empty((step, S_), dtype=np.float32)
    try:
        for n0 in range(0, nnz, step):
            c = min(nnz, n0 + step) - n0
            k((c,), c, n0, M, N, dev.rows, dev.cols, dev.A, dev.B, *outs)
            cl.enqueue_copy(handle.queue, tv[:c], outs[0])
            prob.shat[n0:n0 + c] = (tv[:c].astype(np.float64) - lo) * sc
            if seq:
                cl.enqueue_copy(handle.queue, ls[:c], outs[1])
                cl.enqueue_copy(handle.queue, lc[:c], outs[2])
                prob.lsum[n0:n0 + c] = (ls[:c].astype(np.float64) - lo * lc[:c]) * sc
    finally:
        for b in outs:
            b.release()
