"""VPR (Vysotska & Stachniss 2017, "Relocalization under substantial appearance changes using
hashing", code PRBonn/vpr_relocalization): SPEC.md section 10, OPR plus relocalization.

The search is OPR's (prcl.baselines.opr). The robot is *lost* at query 0 and whenever the last
5 nodes of best's path are all non-matches (c > h; a path of fewer than 5 nodes is not lost,
as in the authors' isLost). A lost query is not searched: the frontier is cleared and, of
the candidates of a hash vote on the query's descriptor, only the one of least c (ties: the
lower row) becomes a child of the old best (acc = acc(old best) + c; at query 0 of the
source), is pushed, and is best -- as the authors' code does ("just one most promising child is
added to the graph"); the other candidates stay unvisited.

Hash vote: bit b of a descriptor x is floor((x_b - min x) / (max x - min x) * 255) >= 127 (a
constant descriptor has no bits); database image r scores the sum over the query's set bits b
that r has set of idf_b = ln(M / n_b) (n_b: database images with bit b); the candidates are the
images sharing at least one set bit with the query with a score >= min + 0.7 (max - min) over
those images (none sharing: the old best's row, row 0 at query 0). Here the vote is two
products of the database's bit matrix with the query's (weighted) bits, in float64 with idf_b
rounded to a multiple of 2^-k so that every score is exact (prcl.reference.graph.idf_weights):
the same candidates as the reference's loop, whatever order BLAS sums in.

Online use (:class:`VPR`): ``VPR(X_db, ...)``, ``add(s, x)`` with the query's similarities and
its descriptor; the normalisation choices are OPR's (``s_range``).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..reference import graph as reference
from ..validate import as_matrix, check_backend, min_max_finite
from .opr import OPR, OPR_E, OPR_F, OPR_H, _feed, check_search_params, s_range_of

LOST_WINDOW = reference.LOST_WINDOW
VOTE_FRACTION = reference.VOTE_FRACTION


def descriptor_bits(X) -> np.ndarray:
    """SPEC 10's hash bits of each row of X (bool, same shape): floor((x - min x) /
    (max x - min x) * 255) >= 127 per descriptor; a constant descriptor has none."""
    X = np.asarray(X, dtype=np.float64)
    lo = X.min(axis=1, keepdims=True)
    span = X.max(axis=1, keepdims=True) - lo
    const = span[:, 0] == 0
    span[const] = 1.0
    B = np.floor((X - lo) / span * 255) >= 127
    B[const] = False
    return B


def check_descriptors(X, name: str, n: int, side: str, d=None) -> np.ndarray:
    """X as a finite real n x d matrix (InputError naming X and the problem)."""
    X = as_matrix(X, name)
    if X.shape[0] != n:
        raise InputError(f"{name} must have one row per {side} image ({n}, as S has), got "
                         f"{X.shape[0]} rows")
    if d is not None and X.shape[1] != d:
        raise InputError(f"{name} has descriptors of width {X.shape[1]} but X_db's are {d} wide")
    min_max_finite(X, name)
    return X


class VPR(OPR):
    """SPEC 10's VPR, one query at a time: ``VPR(X_db, F=5, e=0.7, h=3.7, s_range=None)``;
    ``add(s, x)`` (s: the query's M similarities, x: its descriptor) returns best's row for the
    query at its arrival, or -1 for a non-match. See :class:`prcl.baselines.opr.OPR`."""

    def __init__(self, X_db, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H, s_range=None):
        X_db = as_matrix(X_db, "X_db")
        min_max_finite(X_db, "X_db")
        super().__init__(X_db.shape[0], F, e, h, s_range)
        self.d = X_db.shape[1]
        B = descriptor_bits(X_db)
        self._B = B.astype(np.float64)                     # M x d, for the two products
        self._idf = reference.idf_weights(B.sum(axis=0), self.M)
        self.lost = []                                     # the relocalized queries

    def is_lost(self, j: int) -> bool:
        """SPEC 10: query 0, or the last 5 nodes of best's path all non-matches."""
        if j == 0:
            return True
        key, n = self.best, 0
        while key != self.source and n < LOST_WINDOW:
            _, parent, c = self._node[key]
            if c <= self.h:
                return False
            key, n = parent, n + 1
        return n == LOST_WINDOW

    def candidates(self, x, fallback_row: int) -> np.ndarray:
        """SPEC 10's hash vote for descriptor x: rows ascending."""
        q = descriptor_bits(np.asarray(x, dtype=np.float64)[None, :])[0]
        if q.any():
            shared = self._B @ q.astype(np.float64)
            voters = shared > 0
            if voters.any():
                score = self._B @ np.where(q, self._idf, 0.0)
                sc = score[voters]
                lo, hi = float(sc.min()), float(sc.max())
                threshold = lo + VOTE_FRACTION * (hi - lo)
                return np.flatnonzero(voters & (score >= threshold))
        return np.array([fallback_row], dtype=np.int64)

    def _relocalize(self, j: int, x) -> None:
        """SPEC 10: the frontier cleared; of the hash vote's candidates only the one of least c
        (ties: the lower row) becomes a child of the old best, is pushed, and is best."""
        M, node = self.M, self._node
        old = self.best
        rows = self.candidates(x, old % M).tolist()
        best_c, best_r = None, None
        for r in rows:                              # rows ascending: strict < keeps the lower
            c = self.costs(j, r, r + 1)[0]
            if best_c is None or c < best_c:
                best_c, best_r = c, r
        a = node[old][0] + best_c
        k = j * M + best_r
        node[k] = (a, old, best_c)
        self._heap = [(a, j, best_r)]
        self.best = k
        self.lost.append(j)

    def add(self, s, x) -> int:
        """Query j = self.n: its similarities s (M) and descriptor x (d). Returns best's row
        for query j (-1: a non-match)."""
        j = self.n
        xv = np.asarray(x)
        if xv.ndim != 1 or xv.shape[0] != self.d:
            raise InputError(f"x of query {j} must be a descriptor of width d = {self.d} (as "
                             f"X_db's), got shape {xv.shape}")
        if xv.dtype.kind not in "fiu" or not np.all(np.isfinite(xv)):
            raise InputError(f"x of query {j} must hold finite real numbers")
        lost = self.is_lost(j)
        self._take_column(s)
        if lost:
            self._relocalize(j, xv)
        else:
            self._search(j)
        return self._answer(j)


def vpr(S, X_db, X_q, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H, device=None,
        backend: str = "opencl") -> np.ndarray:
    """VPR (SPEC 10): OPR on ŝ = norm(S) with the hash-vote relocalization on the descriptors
    X_db (M x d) and X_q (N x d). float32 M x N: best's path matches hold ŝ, the rest
    min(ŝ) = 0. ``device`` is unused (a host algorithm); ``backend="numpy"`` runs the float64
    reference (prcl.reference.graph)."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    M, N = S.shape
    F, e, h = check_search_params(F, e, h)
    X_db = check_descriptors(X_db, "X_db", M, "database")
    X_q = check_descriptors(X_q, "X_q", N, "query", X_db.shape[1])
    lo, hi = s_range_of(S, "VPR")
    if backend == "numpy":
        return reference.vpr(S, X_db, X_q, F, e, h).astype(np.float32)
    search = VPR(X_db, F, e, h, s_range=(lo, hi))
    _feed(search, S, X_q)
    return search.result()
