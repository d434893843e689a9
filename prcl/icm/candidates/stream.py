"""The streaming pass (phase 1): column blocks of T (S, or its enhancement) over the device pick
every column's candidates (the K best rows of T and of SeqConv(T), or the caller's lists), take
T at them, their raw line sums and T's min / max, and hand each block's centred T to the
descriptor path's accumulator; then the affine map of T to S_hat at the nodes.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ...baselines.contrast import new_matrix, seq_affine, zscore
from ...errors import InputError
from ...memory import SLACK_FLOATS, _alloc
from ...params import SEQSLAM_R, Params
from ...seqlines import line_offsets
from .defines import PASS_KERNEL_FILE, line_defines, line_positions
from .problem import Problem, _tick

#: Floats per block buffer of the streaming pass (M x block columns; 128 MB: 320 columns at
#: M = 100,000; 640 measured no faster there, the top-K scan slower on wider rows).
BLOCK_FLOATS = 1 << 25
#: Block columns are laid out on multiples of this many floats (one float8 vector).
ALIGN = 8
#: At most this many columns per block.
MAX_BLOCK = 1024
#: Columns per work-item of the pass's kernels on CPU devices (one float vector; 1 on GPUs,
#: where neighbouring work-items read neighbouring columns).
CPU_VEC = 8
#: prcl_cand_topk on PoCL CPU devices: prefetch the row this many rows ahead (27,600 x 1,034
#: block: 0.29 -> 0.18 s; 16, 32 no better; float16 columns per work-item no better).
TOPK_PREFETCH = 8



class _Pass:
    """Column blocks of T over the device: the candidates, T at them, their raw line sums, the
    min / max of T; from descriptors the accumulated sums (callbacks on each block)."""

    def __init__(self, handle, M, N, params: Params, kind, value, fill, block=None, vec=None):
        self.h, self.M, self.N, self.p = handle, M, N, params
        #: columns per work-item of the pass kernels (CPU_VEC on CPUs, 1 on GPUs; tests set it)
        self.vec = (CPU_VEC if handle.is_cpu else 1) if vec is None else vec
        self.kind, self.value, self.fill = kind, value, fill
        self.L, self.causal = params.L, params.causal
        self.pr, self.pc, self.pos, self.member = line_positions(params.L, params.causal)
        dcol, drow = line_offsets(params.L, params.causal)
        self.left, self.right = int(-dcol.min()), int(dcol.max())       # SeqConv's column halo
        self.rmax = int(np.abs(drow).max())
        self.enhance = params.enhance
        # seqslam: T = SeqConv(Z) needs the halo twice
        self.extra = (self.left, self.right) if self.enhance == "seqslam" else (0, 0)
        # block columns start on a whole vector (ALIGN floats) where the block does not start
        # at column 0: aligned vector loads in the scans (measured 2x faster at 100k rows)
        self.lpad = -(-(self.left + self.extra[0]) // ALIGN) * ALIGN
        self.rpad = -(-(self.right + self.extra[1]) // ALIGN) * ALIGN + ALIGN
        halo = self.lpad + self.rpad
        if block is None:
            block = int(max(ALIGN, min(MAX_BLOCK, BLOCK_FLOATS // max(M, 1) - halo)))
            block -= block % ALIGN
        self.block = max(1, min(int(block), N))
        self.width = min(N, self.block + halo)
        self.tmin, self.tmax = math.inf, -math.inf
        self.timings = {}
        self.all_rows = kind == "k" and value >= M
        self.K = value if kind == "k" else None

    def run(self, acc=None):
        """Every column block once. acc (the descriptor path's _Accumulator, or None): its
        centre c0 is set from the first block, and each block's centred T - c0 and (T - c0)^2
        of its own columns (made on the device, prcl_cand_square) go to acc.add(X1, X2, j0, j1).
        Returns (indptr, rows, T at the nodes, raw line sums (nodes, 2, slopes) or None)."""
        h, M, N = self.h, self.M, self.N
        cl = h.cl
        bufs = []
        W = self.width
        vec = self.vec
        lines = dict(line_defines(self.L, self.causal), PRCL_TOPK=1, PRCL_VEC=vec)
        if h.is_cpu and h.is_pocl:     # the top-K scan's rows are a page apart (wide blocks)
            lines["PRCL_PREFETCH"] = TOPK_PREFETCH
        S_ = self.pos.shape[0]
        try:
            sbuf = _alloc(h, M * W + SLACK_FLOATS)
            bufs.append(sbuf)
            cl.enqueue_fill_buffer(h.queue, sbuf, np.float32(0), 0, 4 * (M * W + SLACK_FLOATS))
            select = self.kind == "k" and not self.all_rows
            if select:
                K = self.K
                scbuf = new_matrix(h, M, self.block)
                scratch = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * self.block * K)
                           for _ in range(2)]
                mm = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * (self.block + SLACK_FLOATS))
                      for _ in range(2)]
                bufs += [scbuf] + scratch + mm
                k_topk = h.launcher(PASS_KERNEL_FILE, "prcl_cand_topk", lines, "iiiiibbbbb",
                                    want=1 if h.is_cpu else 64)
                k_seq = h.launcher(PASS_KERNEL_FILE, "prcl_cand_seqconv", lines, "iiiibb")
                host_idx = np.empty(self.block * K, dtype=np.int32)
                host_mm = np.empty(self.block, dtype=np.float32)
            k_lines = h.launcher(PASS_KERNEL_FILE, "prcl_cand_lines", lines, "iiibbbbbb")
            if acc is not None:
                sq_def = dict(lines, PRCL_CAND_LIN=int(acc.lin))
                k_square = h.launcher(PASS_KERNEL_FILE, "prcl_cand_square", sq_def, "iiiifbbb")
                x2 = _alloc(h, M * self.block + SLACK_FLOATS)
                x1 = _alloc(h, M * self.block + SLACK_FLOATS) if acc.lin else x2
                xbufs = [x1, x2]
                bufs += [x2] + ([x1] if acc.lin else [])
            rows_parts, counts = [], np.zeros(N, dtype=np.int64)
            t_parts, l_parts = [], []
            for j0 in range(0, N, self.block):
                t = time.perf_counter()
                j1 = min(N, j0 + self.block)
                a2 = max(0, j0 - self.lpad)
                b2 = min(N, a2 + -(-(j1 - a2 + self.right + self.extra[1]) // ALIGN) * ALIGN)
                w = b2 - a2
                view, _ = cl.enqueue_map_buffer(h.queue, sbuf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                                0, (M * w,), np.float32)
                self.fill(a2, b2, view.reshape(M, w))
                view.base.release(h.queue)
                t = _tick(self.timings, "pass: S blocks", t)
                tbuf, owned = self._transform(sbuf, w)
                try:
                    if self.enhance:
                        h.queue.finish()
                        t = _tick(self.timings, "pass: enhance", t)
                    nb, c_off = j1 - j0, j0 - a2
                    if select:
                        # SeqConv of the block's own columns (prcl_cand_seqconv: the lines'
                        # shared positions summed once), then one scan of each for the K best
                        # rows (the T scan last: its min / max)
                        k_seq((-(-nb // vec), M), M, w, c_off, nb, tbuf, scbuf)
                        picks = []
                        for src, ld_, off in ((scbuf, nb, 0), (tbuf, w, c_off)):
                            k_topk((-(-nb // vec),), M, ld_, off, nb, K, src, *scratch, *mm)
                            cl.enqueue_copy(h.queue, host_idx[:nb * K], scratch[1])
                            picks.append(host_idx[:nb * K].reshape(nb, K).astype(np.int64))
                        cl.enqueue_copy(h.queue, host_mm[:nb], mm[0])
                        self.tmin = min(self.tmin, float(host_mm[:nb].min()))
                        cl.enqueue_copy(h.queue, host_mm[:nb], mm[1])
                        self.tmax = max(self.tmax, float(host_mm[:nb].max()))
                        t = _tick(self.timings, "pass: SeqConv + top-K (device)", t)
                        rows_blk, cnt = _union(picks[0], picks[1])
                    else:
                        mapped, _ = cl.enqueue_map_buffer(h.queue, tbuf, cl.map_flags.READ, 0,
                                                          (M * w,), np.float32)
                        TJ = mapped.reshape(M, w)[:, c_off:c_off + nb]
                        self.tmin = min(self.tmin, float(TJ.min()))
                        self.tmax = max(self.tmax, float(TJ.max()))
                        del TJ
                        mapped.base.release(h.queue)
                        if self.all_rows:
                            rows_blk = np.tile(np.arange(M, dtype=np.int64), nb)
                            cnt = np.full(nb, M, dtype=np.int64)
                        else:
                            rows_blk, cnt = _lists_rows(self.value[j0:j1])
                        t = _tick(self.timings, "pass: min / max", t)
                    counts[j0:j1] = cnt
                    rows_parts.append(rows_blk)
                    t_parts.append(self._gather(k_lines, tbuf, w, rows_blk, cnt, c_off, l_parts))
                    t = _tick(self.timings, "pass: gathers", t)
                    if acc is not None:
                        if not acc.centred:
                            acc.set_centre(self.tmin)
                        k_square((-(-nb // vec), M), M, w, c_off, nb, np.float32(acc.c0), tbuf,
                                 *xbufs)
                        maps = [cl.enqueue_map_buffer(h.queue, xb, cl.map_flags.READ, 0, (M * nb,),
                                                      np.float32)[0]
                                for xb in ([x1, x2] if acc.lin else [x2])]
                        if not acc.lin:
                            maps = [maps[0], maps[0]]
                        try:
                            acc.add(maps[0].reshape(M, nb) if acc.lin else None,
                                    maps[1].reshape(M, nb) if acc.sq else None, j0, j1)
                        finally:
                            for m_ in (maps if acc.lin else maps[:1]):
                                m_.base.release(h.queue)
                        t = _tick(self.timings, "pass: accumulations", t)
                finally:
                    if owned:
                        tbuf.release()
            indptr = np.zeros(N + 1, dtype=np.int64)
            np.cumsum(counts, out=indptr[1:])
            rows = np.concatenate(rows_parts) if rows_parts else np.zeros(0, dtype=np.int64)
            traw = np.concatenate(t_parts) if t_parts else np.zeros(0)
            lraw = (np.concatenate(l_parts) if l_parts else np.zeros((0, 2, S_))) \
                if self.p.seq else None
            return indptr, rows, traw, lraw
        finally:
            for buf in bufs:
                buf.release()

    def _gather(self, k_lines, tbuf, w, rows_blk, cnt, c_off, l_parts):
        """T at a block's candidates and (seq) their raw line sums, on the device."""
        h = self.h
        cl = h.cl
        n = int(rows_blk.size)
        if n == 0:
            if self.p.seq:
                l_parts.append(np.zeros((0, 2, self.pos.shape[0])))
            return np.zeros(0)
        S_ = self.pos.shape[0]
        lcols = np.repeat(np.arange(cnt.size, dtype=np.int32) + np.int32(c_off), cnt)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        b_rows = cl.Buffer(h.context, ro, hostbuf=rows_blk.astype(np.int32))
        b_cols = cl.Buffer(h.context, ro, hostbuf=lcols)
        outs = [cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * n * k) for k in (1, S_, S_)]
        try:
            k_lines((n,), n, self.M, w, b_rows, b_cols, tbuf, *outs)
            tval = np.empty(n, dtype=np.float32)
            cl.enqueue_copy(h.queue, tval, outs[0])
            if self.p.seq:
                ls = np.empty((n, 2, S_), dtype=np.float32)
                host = np.empty((n, S_), dtype=np.float32)
                cl.enqueue_copy(h.queue, host, outs[1])
                ls[:, 0] = host
                cl.enqueue_copy(h.queue, host, outs[2])
                ls[:, 1] = host
                l_parts.append(ls.astype(np.float64))
        finally:
            for buf in (b_rows, b_cols, *outs):
                buf.release()
        return tval.astype(np.float64)

    def _transform(self, sbuf, w):
        """T of the block in a device buffer: S itself, or enhance='contrast' / 'seqslam'."""
        if self.enhance is None:
            return sbuf, False
        Z = zscore(self.h, sbuf, self.M, w, SEQSLAM_R)
        if self.enhance == "contrast":
            return Z, True
        try:
            T = new_matrix(self.h, self.M, w)
            seq_affine(self.h, Z, T, self.M, w, self.L, self.causal)
        finally:
            Z.release()
        return T, True


def _union(a: np.ndarray, b: np.ndarray):
    """Per column (row of a, b: c x K rows), the sorted union: (rows flattened, counts)."""
    both = np.sort(np.concatenate([a, b], axis=1), axis=1)
    keep = np.ones(both.shape, dtype=bool)
    keep[:, 1:] = both[:, 1:] != both[:, :-1]
    return both[keep], keep.sum(axis=1)


def _lists_rows(lists: np.ndarray):
    """The caller's lists of some columns: sorted rows (no -1), flattened, and their counts."""
    srt = np.sort(lists, axis=1)
    keep = srt >= 0
    return srt[keep], keep.sum(axis=1)


def _affine(prob: Problem, traw, lraw, lo, sc):
    """S_hat at the nodes and the line sums of S_hat: norm = (T - lo) * sc."""
    prob.shat = (traw - lo) * sc
    if lraw is not None:
        prob.lsum = (lraw[:, 0] - lo * lraw[:, 1]) * sc


def _range_of(tmin, tmax, normalize, what):
    if not normalize:
        return 0.0, 1.0
    if not tmax > tmin:
        raise InputError(f"{what} is constant (every value is {tmin:g}): it cannot be min-max "
                         "normalised")
    return tmin, 1.0 / (tmax - tmin)
