"""What the streaming pass and the precomputation hand to the iterations, on the host: Problem
(the candidate nodes in column order, S_hat and the per-node constants at them) and SideData
(one side's segments, as pair weights or as the side's descriptors).
"""
from __future__ import annotations

import time

import numpy as np

#: Floats per chunk when pair weights are built (stacked segment blocks of one size).
PAIR_CHUNK = 1 << 22



class SideData:
    """One side's segments on the host: the database side's segments are the columns (members
    in node order), the query side's the rows. kind "pairs": W (float32, n x n per segment,
    zero diagonal) at wptr; kind "lowrank": the side's descriptors X, gself, lo, s."""

    def __init__(self, name, segptr, members, uidx, c_loop, c_excl):
        self.name = name
        self.segptr = segptr.astype(np.int64)
        self.members = members               # None: the identity (node order)
        self.uidx = uidx.astype(np.int64)    # which image of the side each member is
        self.c_loop, self.c_excl = float(c_loop), float(c_excl)
        self.kind = None
        self.W = self.wptr = self.X = self.gself = None
        self.lo, self.s = 0.0, 1.0

    @property
    def sizes(self):
        return np.diff(self.segptr)

    @property
    def pairs(self) -> int:
        n = self.sizes
        return int(np.sum(n * n))

    def set_pairs(self, weight, width: int = 0):
        """Pair weights from weight(idx) -> (c, n, n) (c segments of n members, idx c x n;
        width: floats per member that weight() reads, which bounds the chunks too)."""
        n = self.sizes
        self.wptr = np.zeros(n.size + 1, dtype=np.int64)
        np.cumsum(n * n, out=self.wptr[1:])
        W = np.empty(int(self.wptr[-1]), dtype=np.float32)
        for size in np.unique(n[n > 0]):
            segs = np.flatnonzero(n == size)
            step = max(1, PAIR_CHUNK // (size * max(size, width)))
            ar = np.arange(size)
            for c0 in range(0, segs.size, step):
                g = segs[c0:c0 + step]
                idx = self.uidx[self.segptr[g][:, None] + ar[None, :]]
                w = np.asarray(weight(idx), dtype=np.float32)
                w[:, ar, ar] = 0.0
                at = self.wptr[g][:, None] + np.arange(size * size)[None, :]
                W[at] = w.reshape(g.size, -1)
        self.kind, self.W = "pairs", W

    def set_lowrank(self, X, lo, s):
        d = X.shape[1]
        dv = max(1, -(-d // 8))
        Xp = np.zeros((X.shape[0], 8 * dv), dtype=np.float32)
        Xp[:, :d] = X
        X64 = X.astype(np.float64)
        self.kind, self.X, self.dv = "lowrank", Xp, dv
        self.lo, self.s = float(lo), float(s)
        self.gself = ((np.einsum("ij,ij->i", X64, X64) - lo) / s).astype(np.float32)


class Problem:
    """What the pass and the precomputation leave for the iterations (host arrays)."""

    def __init__(self, M, N, indptr, rows, K):
        self.M, self.N, self.K = M, N, K
        self.indptr = indptr.astype(np.int64)
        self.rows = rows.astype(np.int64)
        self.cols = np.repeat(np.arange(N, dtype=np.int64), np.diff(self.indptr))
        self.nnz = int(self.indptr[-1])
        self.shat = self.lsum = self.nbase = self.dbase = None
        self.db = self.q = None
        #: the query side in parts (the descriptor path's hybrid: pair weights for rows with
        #: few candidates, the descriptors for the rest); None: the query side is self.q
        self.q_parts = None
        self.timings = {}

    def describe(self) -> str:
        sides = ", ".join(f"{s.name} {s.kind}" for s in self.sides)
        return f"nnz {self.nnz}" + (f"; {sides}" if sides else "")

    @property
    def sides(self) -> list:
        """Every side (or part of one) whose sums run each iteration, the database side first."""
        q = self.q_parts if self.q_parts is not None else ([self.q] if self.q is not None else [])
        return ([self.db] if self.db is not None else []) + q

    def row_side_order(self):
        """(segptr, members, cols) of the nodes ordered by row (then column)."""
        order = np.lexsort((self.cols, self.rows))
        segptr = np.zeros(self.M + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.rows, minlength=self.M), out=segptr[1:])
        return segptr, order, self.cols[order]


def _tick(timings, name, t):
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t
    return time.perf_counter()


def _side_used(side) -> bool:
    return side.c_loop > 0 or side.c_excl > 0
