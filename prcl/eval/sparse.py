"""Sparse similarity matrices (SPEC.md section 9): what candidate ICM returns, and section 6's
metric on it.

A :class:`SparseResult` stores, for every query (column) j, the database rows of its candidates
and their optimised values (CSC layout: ``indptr`` (N + 1), ``rows`` and ``values`` (nnz), rows
ascending within a column). The metric follows SPEC 9: the 100 thresholds run from the largest
to the smallest stored value, an entry that is not stored is never retrieved, and it still
counts in GThard's positives; GTsoft-only entries are treated as in section 6 (set to the lowest
value first, here the lowest stored value). :func:`as_sparse` also takes scipy sparse matrices.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..validate import as_ground_truth


@dataclass
class SparseResult:
    """What ``prcl.optimize(..., candidates=K)`` and ``prcl.optimize_descriptors(...,
    candidates=K)`` return: the candidates' optimised values, one column per query.

    ``rows[indptr[j]:indptr[j + 1]]`` are the database rows of query j's candidates (ascending),
    ``values[...]`` their values (float32). The run's facts are those of :class:`prcl.Result`.
    """
    shape: tuple
    indptr: np.ndarray          # int64, N + 1
    rows: np.ndarray            # int64, nnz
    values: np.ndarray          # float32, nnz
    iterations: int = 0
    converged: bool = False
    w_seq: float = 0.0
    backoffs: int = 0
    delta: float = math.nan
    backend: str = ""
    device: str = ""
    seconds: float = 0.0
    params: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    #: K of the candidate rule (None: the caller's own lists)
    K: int | None = None
    #: what the defaults chose and why (prcl.auto.Choice), as in prcl.Result
    choice: object = None

    def __post_init__(self):
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        self.indptr = np.asarray(self.indptr, dtype=np.int64)
        self.rows = np.asarray(self.rows, dtype=np.int64)
        self.values = np.asarray(self.values, dtype=np.float32)
        M, N = self.shape
        if self.indptr.shape != (N + 1,) or self.indptr[0] != 0 or np.any(np.diff(self.indptr) < 0):
            raise InputError(f"indptr must be N + 1 = {N + 1} non-decreasing offsets from 0")
        nnz = int(self.indptr[-1])
        if self.rows.shape != (nnz,) or self.values.shape != (nnz,):
            raise InputError(f"rows and values must hold indptr[-1] = {nnz} entries, got "
                             f"{self.rows.shape} and {self.values.shape}")
        if nnz and (self.rows.min() < 0 or self.rows.max() >= M):
            raise InputError(f"rows must lie in 0..{M - 1}")

    @property
    def nnz(self) -> int:
        return int(self.indptr[-1])

    def __repr__(self):
        return (f"SparseResult({self.shape[0]}x{self.shape[1]}, nnz={self.nnz}, K={self.K}, "
                f"iterations={self.iterations}, converged={self.converged}, w_seq={self.w_seq}, "
                f"backoffs={self.backoffs}, delta={self.delta:.3g}, device={self.device!r})")

    def column(self, j: int):
        """(rows, values) of query j's stored entries."""
        a, b = self.indptr[j], self.indptr[j + 1]
        return self.rows[a:b], self.values[a:b]

    def cols(self) -> np.ndarray:
        """The query (column) index of every stored entry, in storage order."""
        return np.repeat(np.arange(self.shape[1], dtype=np.int64), np.diff(self.indptr))

    def to_scipy(self):
        """A scipy.sparse.csc_matrix (M x N, float32) of the stored entries."""
        import scipy.sparse
        return scipy.sparse.csc_matrix((self.values, self.rows, self.indptr), shape=self.shape)

    def to_dense(self, fill=None) -> np.ndarray:
        """The M x N float32 matrix; entries not stored hold ``fill`` (default: the lowest stored
        value, SPEC 9)."""
        if fill is None:
            if self.nnz == 0:
                raise InputError("the result stores no entry: there is no lowest stored value")
            fill = float(self.values.min())
        out = np.full(self.shape, fill, dtype=np.float32)
        out[self.rows, self.cols()] = self.values
        return out

    def topk(self, k: int):
        """(rows, values), each N x k: every query's k best stored entries, best first (ties:
        the lower row); -1 rows and NaN values where a query stores fewer than k."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise InputError(f"k must be a positive integer, got {k!r}")
        N = self.shape[1]
        rows = np.full((N, k), -1, dtype=np.int64)
        vals = np.full((N, k), np.nan, dtype=np.float32)
        for j in range(N):
            r, v = self.column(j)
            order = np.lexsort((r, -v.astype(np.float64)))[:k]
            rows[j, :order.size] = r[order]
            vals[j, :order.size] = v[order]
        return rows, vals


def is_sparse(S) -> bool:
    """A SparseResult or a scipy sparse matrix."""
    if isinstance(S, SparseResult):
        return True
    try:
        import scipy.sparse
    except ImportError:      # pragma: no cover - scipy is a dependency
        return False
    return scipy.sparse.issparse(S)


def as_sparse(S):
    """(shape, indptr, rows, values float64) of a SparseResult or a scipy sparse matrix (CSC
    order, duplicates summed as scipy does)."""
    if isinstance(S, SparseResult):
        return S.shape, S.indptr, S.rows, S.values.astype(np.float64)
    import scipy.sparse
    if not scipy.sparse.issparse(S):
        raise InputError(f"expected a SparseResult or a scipy sparse matrix, got {type(S).__name__}")
    C = scipy.sparse.csc_matrix(S)
    C.sum_duplicates()
    if C.dtype.kind not in "fiu":
        raise InputError(f"S must hold real numbers, got dtype {C.dtype}")
    values = np.asarray(C.data, dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise InputError("S has non-finite stored values (NaN/inf)")
    return C.shape, C.indptr.astype(np.int64), C.indices.astype(np.int64), values


def _stored(S, GThard, GTsoft):
    """Stored values (GTsoft-only ones set to the lowest stored value), their hard labels, and
    the number of GThard positives over the whole matrix."""
    shape, indptr, rows, values = as_sparse(S)
    GT = as_ground_truth(GThard, "GThard", shape)
    soft = None if GTsoft is None else as_ground_truth(GTsoft, "GTsoft", shape)
    if not GT.any():
        raise InputError("GThard has no true match: precision and recall are undefined")
    if values.size == 0:
        raise InputError("S stores no entry: precision and recall are undefined")
    cols = np.repeat(np.arange(shape[1], dtype=np.int64), np.diff(indptr))
    hard = GT[rows, cols]
    values = values.copy()
    if soft is not None:
        values[soft[rows, cols] & ~hard] = values.min()
    return values, hard, int(np.count_nonzero(GT)), rows, cols, GT


def pr_curve(S, GThard, GTsoft=None, n_thresh: int = 100):
    """SPEC 9's precision-recall curve of a sparse S: (precision, recall), n_thresh + 1 points
    from (R=0, P=1), thresholds linspace(max stored, min stored, n_thresh), each retrieving the
    stored entries >= t; recall over every GThard positive, stored or not."""
    values, hard, n_true, *_ = _stored(S, GThard, GTsoft)
    precision, recall = [1.0], [0.0]
    for t in np.linspace(values.max(), values.min(), n_thresh):
        B = values >= t
        tp = np.count_nonzero(hard & B)
        fp = np.count_nonzero(~hard & B)
        precision.append(tp / (tp + fp))
        recall.append(tp / n_true)
    return np.array(precision), np.array(recall)


def recall_at_k(S, GThard, k: int = 1, GTsoft=None, over: str = "matched") -> float:
    """Single-best-match recall@K on a sparse S: the fraction of queries with a true match
    whose K best stored entries (GTsoft-only ones lowest, ties: the lower row) hold one;
    queries without any true match are left out (over="matched") or count as misses
    (over="all"), as prcl.metrics.recall_at_k."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    if over not in ("matched", "all"):
        raise InputError(f"over must be one of matched, all, got {over!r}")
    values, hard, _, rows, cols, GT = _stored(S, GThard, GTsoft)
    with_match = GT.any(axis=0)
    order = np.lexsort((rows, -values, cols))          # by column, best first, lower row
    c = cols[order]
    rank = np.arange(c.size) - np.searchsorted(c, c)   # position within its column
    top = order[rank < k]
    hit = np.zeros(GT.shape[1], dtype=bool)
    hit[cols[top][hard[top]]] = True
    if over == "all":
        return float(np.count_nonzero(hit) / GT.shape[1])
    return float(hit[with_match].mean())


def candidate_recall(S, GThard) -> float:
    """The fraction of queries with a true match that store at least one of them (the
    candidates' recall: an upper bound of recall@K for any K)."""
    shape, indptr, rows, _ = as_sparse(S)
    GT = as_ground_truth(GThard, "GThard", shape)
    cols = np.repeat(np.arange(shape[1], dtype=np.int64), np.diff(indptr))
    hit = np.zeros(shape[1], dtype=bool)
    hit[cols[GT[rows, cols]]] = True
    with_match = GT.any(axis=0)
    if not with_match.any():
        raise InputError("GThard has no true match: recall is undefined")
    return float(hit[with_match].mean())
