"""OPR (Vysotska & Stachniss 2016, "Lazy data association for image sequences matching under
substantial appearance changes", code PRBonn/online_place_recognition): SPEC.md section 10.

A lazy shortest-path search in the data-association graph of ŝ = norm(S): node (i, j) (row i,
query j) costs c = 1 / ŝ_ij (+inf where ŝ_ij < 1e-9); the source's children are every (i, 0),
the children of (i, j) are (i', j + 1) with |i' - i| <= F. Queries arrive one at a time; for
each, the frontier is popped in order of least acc (ties: lower query, then lower row) and a
node is expanded only when it is worth it (SPEC 10); best follows the most promising child.
After the last query, best's path read back to query 0 is the result: its nodes with c <= h
hold ŝ, every other cell min(ŝ) (a query the path never reached is a non-match).

Host algorithm (heapq + one dict of nodes). Per query the work is O(F) per expanded node plus
a heap push per new node: the frontier is a heap of (acc, j, i) tuples, which orders exactly as
SPEC's tie rule; the path mean is acc(best) / (best.j + 1) (no path walk per pop); a node's
acc, parent and c live in one dict keyed j * M + i. ``backend="numpy"`` runs the plain
reference (prcl.reference.graph: a list frontier, explicit path walks), against which this is
tested path for path.

Online use (:class:`OPR`): ``add(s)`` takes one query's M similarities and returns best's row
for that query at its arrival (-1 where that answer is a non-match) -- the answer a robot has
then; the batch result is best's path after the *last* query, which may differ. The batch
normalisation needs the min / max of the whole S, unknown online: ``s_range=(lo, hi)`` fixes
it (ŝ = (s - lo) / (hi - lo), unclipped: values below lo cost +inf, above hi less than 1; with
S's own min / max the online run is exactly the batch run); without it (default) each column
is normalised at its arrival by the running min / max of every value seen so far (a column's
costs never change afterwards; while every value seen is equal, ŝ = 1: cost 1 everywhere).
"""
from __future__ import annotations

import heapq
import math

import numpy as np

from ..errors import InputError
from ..params import _count, _number
from ..reference import graph as reference
from ..validate import as_matrix, check_backend, min_max_finite, normalization

#: SPEC 10's defaults.
OPR_F, OPR_E, OPR_H = reference.OPR_F, reference.OPR_E, reference.OPR_H
COST_FLOOR = reference.COST_FLOOR
INF = math.inf


def _vector(v, name: str, n: int) -> np.ndarray:
    a = np.asarray(v)
    if a.dtype.kind not in "fiu":
        raise InputError(f"{name} must hold real numbers, got dtype {a.dtype}")
    if a.ndim != 1:
        raise InputError(f"{name} must be a 1-D vector, got shape {a.shape}")
    if a.shape[0] != n:
        raise InputError(f"{name} must have {n} values, got {a.shape[0]}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        k = int(np.flatnonzero(~np.isfinite(a))[0])
        raise InputError(f"{name} has non-finite values (NaN/inf); the first is {a[k]} at [{k}]")
    return a if a.dtype.kind == "f" else a.astype(np.float64)


def _range(value):
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"s_range must be a pair (lo, hi) of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not hi > lo:
        raise InputError(f"s_range must be finite with lo < hi, got {value!r}")
    return lo, hi


def check_search_params(F, e, h):
    """F an integer >= 1, e >= 0 and h >= 0 numbers (InputError naming the bad one)."""
    return _count("F", F), float(_number("e", e, minimum=0.0)), float(_number("h", h, minimum=0.0))


class OPR:
    """SPEC 10's OPR, one query at a time (see the module docstring).

    ``OPR(M, F=5, e=0.7, h=3.7, s_range=None)``; ``add(s)`` per query (s: its M similarities
    to the database) returns best's row for that query at its arrival, or -1 where that is a
    non-match (c > h, or best did not reach the query). :meth:`path` / :meth:`result` read
    best's path back as it stands (after the last query: SPEC 10's batch result);
    :meth:`online_matrix` holds the arrival answers. Memory: the raw columns (M values per
    query, in their dtype) and the nodes visited."""

    def __init__(self, M: int, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H,
                 s_range=None):
        self.M = _count("M", M)
        self.F, self.e, self.h = check_search_params(F, e, h)
        self.s_range = _range(s_range)
        self._lo = self._hi = None
        self._cols = []                     # raw columns, as given
        self._norm = []                     # (lo, hi - lo) of each column (den None: ŝ = 1)
        self._node = {}                     # key j * M + i -> (acc, parent key, c)
        self.source = -self.M               # (j, i) = (-1, 0)
        self._node[self.source] = (0.0, None, 0.0)
        self._heap = [(0.0, -1, 0)]
        self.best = self.source
        self.answers = []                   # row at arrival, -1 for a non-match
        self.answer_values = []             # ŝ of that answer
        self.expanded = 0                   # nodes expanded, all queries

    # ------------------------------------------------------------------ columns and costs

    @property
    def n(self) -> int:
        """Queries so far."""
        return len(self._cols)

    def _take_column(self, s) -> None:
        s = _vector(s, f"s of query {self.n}", self.M)
        if self.s_range is not None:
            lo, hi = self.s_range
        else:
            cmin, cmax = float(s.min()), float(s.max())
            lo = cmin if self._lo is None else min(self._lo, cmin)
            hi = cmax if self._hi is None else max(self._hi, cmax)
            self._lo, self._hi = lo, hi
        self._cols.append(s)
        self._norm.append((lo, hi - lo) if hi > lo else (lo, None))

    def s_hat(self, j: int, r0: int, r1: int) -> list:
        """ŝ of rows r0..r1-1 of query j (Python floats, float64 arithmetic as norm(S))."""
        lo, den = self._norm[j]
        vals = self._cols[j][r0:r1].tolist()
        if den is None:
            return [1.0] * len(vals)
        return [(v - lo) / den for v in vals]

    def costs(self, j: int, r0: int, r1: int) -> list:
        """c = 1 / ŝ (+inf where ŝ < 1e-9) of rows r0..r1-1 of query j."""
        return [INF if v < COST_FLOOR else 1.0 / v for v in self.s_hat(j, r0, r1)]

    def cost(self, key: int) -> float:
        return self._node[key][2]

    # ------------------------------------------------------------------ the search

    def _expand(self, key: int, acc_x: float) -> int:
        """Add x's unvisited children to the frontier; return x's child of least c (ties: the
        lower row), visited or not."""
        M, node, heap = self.M, self._node, self._heap
        self.expanded += 1
        if key == self.source:                  # every (i, 0), none visited: in one go
            costs = self.costs(0, 0, M)
            accs = [acc_x + c for c in costs]
            node.update(zip(range(M), zip(accs, [key] * M, costs)))
            heap.extend(zip(accs, [0] * M, range(M)))
            heapq.heapify(heap)                 # keys are unique: the pop order is the keys'
            return min(range(M), key=costs.__getitem__)      # the first least c: lower row
        j, i = divmod(key, M)
        jc, r0, r1 = j + 1, max(0, i - self.F), min(M - 1, i + self.F) + 1
        base = jc * M
        best_c, p = INF, base + r0
        r = r0
        for c in self.costs(jc, r0, r1):
            k = base + r
            if k not in node:
                a = acc_x + c
                node[k] = (a, key, c)
                heapq.heappush(heap, (a, jc, r))
            if c < best_c:
                best_c, p = c, k
            r += 1
        return p

    def _search(self, j: int) -> None:
        """SPEC 10's loop for query j: pop, drop or expand, update best, stop after an
        expanded node of query j - 1 (for j = 0: the source) or on an empty frontier."""
        M, node, heap, e = self.M, self._node, self._heap, self.e
        best = self.best
        acc_best = node[best][0]
        bj = best // M
        mean = None
        while heap:
            a, jx, ix = heapq.heappop(heap)
            key = jx * M + ix
            if key != self.source and key != best:
                d = bj - jx
                if d == 0:
                    term = 0.0
                else:
                    if mean is None:
                        mean = acc_best / (bj + 1)
                    term = d * mean * e
                if not a + term < acc_best:
                    continue
            p = self._expand(key, a)
            acc_p = node[p][0]
            pj = p // M
            if pj > bj or (pj == bj and acc_p <= acc_best):
                if p != best:
                    best, acc_best, bj, mean = p, acc_p, pj, None
            if jx == j - 1:
                break
        self.best = best

    def _answer(self, j: int) -> int:
        best = self.best
        bj, bi = divmod(best, self.M)
        if bj == j and self.cost(best) <= self.h:
            self.answers.append(bi)
            self.answer_values.append(self.s_hat(j, bi, bi + 1)[0])
            return bi
        self.answers.append(-1)
        self.answer_values.append(None)
        return -1

    def add(self, s) -> int:
        """Query j = self.n: its M similarities s. Returns best's row for query j after the
        search (-1: a non-match)."""
        j = self.n
        self._take_column(s)
        self._search(j)
        return self._answer(j)

    # ------------------------------------------------------------------ read back

    def path(self):
        """(rows, match): for each query so far the row of best's path node (-1 where the path
        has none) and whether its c <= h; the path read back from best to query 0."""
        rows = np.full(self.n, -1, dtype=np.int64)
        match = np.zeros(self.n, dtype=bool)
        key = self.best
        while key != self.source:
            _, parent, c = self._node[key]
            j, i = divmod(key, self.M)
            rows[j] = i
            match[j] = c <= self.h
            key = parent
        return rows, match

    def _matrix(self, rows, values) -> np.ndarray:
        out = np.zeros((self.M, self.n), dtype=np.float32)     # min(ŝ) = 0
        for j, (i, v) in enumerate(zip(rows, values)):
            if i >= 0 and v is not None:
                out[i, j] = v
        return out

    def result(self) -> np.ndarray:
        """SPEC 10's M x N score matrix from best's path as it stands: each match's ŝ in its
        cell, min(ŝ) = 0 elsewhere (float32)."""
        rows, match = self.path()
        vals = [self.s_hat(j, int(i), int(i) + 1)[0] if m else None
                for j, (i, m) in enumerate(zip(rows, match))]
        return self._matrix(rows, vals)

    def online_matrix(self) -> np.ndarray:
        """The arrival answers as an M x N matrix (each answer's ŝ in its cell, 0 elsewhere):
        SPEC 8's online matrix of OPR (lag 0)."""
        return self._matrix(self.answers, self.answer_values)


def s_range_of(S, method: str):
    """(min S, max S) for SPEC 1's norm(S); InputError for non-finite values or a constant S."""
    lo, hi = min_max_finite(S, "S")
    if hi == lo:
        normalization(S, "S", True, purpose=f"{method} (c = 1 / norm(S))")   # raises
    return lo, hi


def _feed(search: OPR, S: np.ndarray, extra=None) -> None:
    """Feed S's columns to a search in order (row blocks of S transposed, memmaps too)."""
    N = S.shape[1]
    step = 256
    for j0 in range(0, N, step):
        block = np.ascontiguousarray(np.asarray(S[:, j0:j0 + step]).T)
        for t in range(block.shape[0]):
            if extra is None:
                search.add(block[t])
            else:
                search.add(block[t], extra[j0 + t])


def opr(S, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H, device=None,
        backend: str = "opencl") -> np.ndarray:
    """OPR (SPEC 10) on ŝ = norm(S): best's path after the last query, its matches (c <= h)
    holding ŝ, every other cell min(ŝ) = 0. float32 M x N, higher = better. A host algorithm:
    ``device`` is accepted for the common interface and unused; ``backend="numpy"`` runs the
    float64 reference (prcl.reference.graph)."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    F, e, h = check_search_params(F, e, h)
    lo, hi = s_range_of(S, "OPR")
    if backend == "numpy":
        return reference.opr(S, F, e, h).astype(np.float32)
    search = OPR(S.shape[0], F, e, h, s_range=(lo, hi))
    _feed(search, S)
    return search.result()
