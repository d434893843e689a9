"""Evaluation with the authors' own metric (SPEC.md section 6; VPR_Tutorial's createPR).

S and the ground truth are M x N, rows = database, columns = queries, higher S = more similar.
GThard marks true matches; GTsoft (optional) marks matches that are tolerated: entries that
are soft but not hard are neither rewarded nor punished (they are set to min(S) first).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..validate import as_ground_truth, as_matrix, min_max_finite
from . import sparse


N_THRESHOLDS = 100


def _check(S, GThard, GTsoft):
    S = as_matrix(S, "S")
    min_max_finite(S, "S")
    GThard = as_ground_truth(GThard, "GThard", S.shape)
    GTsoft = None if GTsoft is None else as_ground_truth(GTsoft, "GTsoft", S.shape)
    if not GThard.any():
        raise InputError("GThard has no true match: precision and recall are undefined")
    return np.asarray(S, dtype=np.float64), GThard, GTsoft


def _masked(S, GThard, GTsoft):
    S = S.copy()
    if GTsoft is not None:
        S[GTsoft & ~GThard] = S.min()
    return S


def pr_curve(S, GThard, GTsoft=None, n_thresh: int = N_THRESHOLDS):
    """Multi-match precision-recall curve over the whole matrix, as createPR.

    Returns (precision, recall), numpy arrays of length n_thresh + 1 starting at (R=0, P=1),
    for the thresholds linspace(max S, min S, n_thresh), each counting S >= t.
    A sparse S (prcl.SparseResult, scipy.sparse): SPEC 9's rule (prcl.eval.sparse.pr_curve).
    """
    if sparse.is_sparse(S):
        return sparse.pr_curve(S, GThard, GTsoft, n_thresh)
    S, GT, GTsoft = _check(S, GThard, GTsoft)
    S = _masked(S, GT, GTsoft)
    precision, recall = [1.0], [0.0]
    n_true = np.count_nonzero(GT)
    for t in np.linspace(S.max(), S.min(), n_thresh):
        B = S >= t
        tp = np.count_nonzero(GT & B)
        fp = np.count_nonzero(~GT & B)
        precision.append(tp / (tp + fp))          # t <= max S: at least one entry is >= t
        recall.append(tp / n_true)
    return np.array(precision), np.array(recall)


def _trapezoid(y, x) -> float:
    y, x = np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64)
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def average_precision(S, GThard, GTsoft=None) -> float:
    """Trapezoidal area under P(R) of :func:`pr_curve`, in the curve's order (createPR + trapz)."""
    P, R = pr_curve(S, GThard, GTsoft)
    return _trapezoid(P, R)


def recall_at_100_precision(S, GThard, GTsoft=None) -> float:
    """The largest recall on the curve whose precision is exactly 1 (0.0 if none)."""
    P, R = pr_curve(S, GThard, GTsoft)
    ok = P == 1.0
    return float(R[ok].max()) if ok.any() else 0.0


#: What recall@K divides by: "matched" = the queries with a true match (SPEC 6, the authors'
#: convention), "all" = every query (gmberton/VPR-methods-evaluation: unmatched ones are misses).
RECALL_OVER = ("matched", "all")


def recall_at_k(S, GThard, k: int = 1, GTsoft=None, over: str = "matched") -> float:
    """Single-best-match recall@K: the fraction of queries (columns) with a true match among
    their K most similar database images; queries without any true match are left out
    (over="matched", SPEC 6) or count as misses (over="all": divided by all N queries, as
    gmberton/VPR-methods-evaluation).
    GTsoft entries that are not hard are set to min(S) first, as in the PR curve.
    Ties between equal similarities are broken towards the lower database index."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    if over not in RECALL_OVER:
        raise InputError(f"over must be one of {', '.join(RECALL_OVER)}, got {over!r}")
    if sparse.is_sparse(S):     # SPEC 9: only stored entries are retrieved
        return sparse.recall_at_k(S, GThard, k, GTsoft, over)
    S, GT, GTsoft = _check(S, GThard, GTsoft)
    S = _masked(S, GT, GTsoft)
    cols = GT.any(axis=0)
    S, GT = S[:, cols], GT[:, cols]
    k = min(int(k), S.shape[0])
    order = np.argsort(-S, axis=0, kind="stable")[:k]          # K best rows of every column
    hits = np.take_along_axis(GT, order, axis=0).any(axis=0)
    if over == "all":
        return float(np.count_nonzero(hits) / cols.size)
    return float(hits.mean())
