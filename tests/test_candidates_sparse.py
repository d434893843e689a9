"""prcl.SparseResult and SPEC 9's metric on a sparse result (prcl/eval/sparse.py, through
prcl.metrics): thresholds over the stored values, unstored entries never retrieved but still
counted among GThard's positives, GTsoft-only entries as in SPEC 6."""
import numpy as np
import pytest
import scipy.sparse

import prcl
from prcl import metrics
from prcl.errors import InputError
from prcl.eval.sparse import SparseResult, candidate_recall

from conftest import random_problem


def small():
    """3 x 2: column 0 stores rows 0, 2; column 1 stores row 1."""
    return SparseResult(shape=(3, 2), indptr=[0, 2, 3], rows=[0, 2, 1], values=[0.875, 0.25, 0.625])


def test_accessors():
    r = small()
    assert r.nnz == 3
    rows, vals = r.column(0)
    assert rows.tolist() == [0, 2] and vals.tolist() == [0.875, 0.25]
    D = r.to_dense()
    np.testing.assert_array_equal(D, [[0.875, 0.25], [0.25, 0.625], [0.25, 0.25]])
    assert r.to_dense(fill=-1.0)[1, 0] == -1.0
    C = r.to_scipy()
    assert scipy.sparse.issparse(C) and C.shape == (3, 2)
    np.testing.assert_array_equal(C.toarray(), [[0.875, 0], [0, 0.625], [0.25, 0]])
    rows, vals = r.topk(2)
    assert rows.tolist() == [[0, 2], [1, -1]]
    assert vals[0].tolist() == [0.875, 0.25] and np.isnan(vals[1, 1])


def test_topk_ties_go_to_the_lower_row():
    r = SparseResult(shape=(4, 1), indptr=[0, 3], rows=[1, 2, 3], values=[0.5, 0.5, 0.6])
    rows, _ = r.topk(3)
    assert rows.tolist() == [[3, 1, 2]]


@pytest.mark.parametrize("kw,match", [
    (dict(indptr=[0, 2], rows=[0, 1], values=[1, 2]), "indptr"),
    (dict(indptr=[0, 2, 3], rows=[0, 1], values=[1, 2]), "entries"),
    (dict(indptr=[0, 2, 3], rows=[0, 5, 1], values=[1, 2, 3]), "rows must lie"),
])
def test_bad_sparse_results(kw, match):
    with pytest.raises(InputError, match=match):
        SparseResult(shape=(3, 2), **kw)


def test_metric_by_hand():
    """Stored: (0,0) 0.875 hard, (1,1) 0.625 not, (2,0) 0.25 not; an unstored hard positive
    (2,1). Thresholds 0.875 .. 0.25: recall reaches 1/2 only (the unstored positive is never
    retrieved)."""
    r = small()
    GT = np.array([[True, False], [False, False], [False, True]])
    P, R = metrics.pr_curve(r, GT)
    assert P.size == R.size == 101
    assert P[0] == 1.0 and R[0] == 0.0
    assert P[1] == 1.0 and R[1] == 0.5                    # t = 0.875: (0,0)
    assert P[-1] == pytest.approx(1 / 3) and R[-1] == 0.5  # t = 0.25: all three stored
    assert R.max() == 0.5
    t = np.linspace(0.875, 0.25, 100)
    c = int(np.count_nonzero(t > 0.625))                  # thresholds above 0.625: one retrieved
    assert P[c] == 1.0 and P[c + 1] == pytest.approx(0.5)
    assert metrics.recall_at_100_precision(r, GT) == 0.5
    assert metrics.average_precision(r, GT) == pytest.approx(
        float(np.sum((R[1:] - R[:-1]) * (P[1:] + P[:-1]) / 2)))


def test_soft_only_entries_are_lowest_stored():
    r = small()
    GT = np.array([[True, False], [False, False], [False, True]])
    soft = GT.copy()
    soft[1, 1] = True                                     # the stored 0.625 is soft only
    P, R = metrics.pr_curve(r, GT, soft)
    # now 0.625 counts as 0.25: above 0.25 only the hard (0,0) is retrieved
    assert np.all(P[:-1] == 1.0) and P[-1] == pytest.approx(1 / 3)


@pytest.mark.parametrize("soft", [False, True])
def test_everything_stored_equals_the_dense_metric(soft):
    """K >= M: every entry stored, so SPEC 9's metric is SPEC 6's on the dense matrix."""
    M, N = 12, 10
    S, S_db, S_q = random_problem(M, N, seed=4)
    r = prcl.optimize(S, S_db, S_q, backend="numpy", candidates=M, max_iter=5)
    rng = np.random.default_rng(1)
    GT = rng.random((M, N)) < 0.15
    GTs = (GT | (rng.random((M, N)) < 0.1)) if soft else None
    D = r.to_dense()
    assert metrics.average_precision(r, GT, GTs) == metrics.average_precision(D, GT, GTs)
    assert metrics.recall_at_100_precision(r, GT, GTs) == metrics.recall_at_100_precision(D, GT, GTs)
    for k in (1, 3):
        for over in ("matched", "all"):
            assert metrics.recall_at_k(r, GT, k, GTs, over=over) == \
                metrics.recall_at_k(D, GT, k, GTs, over=over)


def test_scipy_sparse_input_and_recall_at_k():
    r = small()
    GT = np.array([[True, False], [False, False], [False, True]])
    for S in (r, r.to_scipy()):
        assert metrics.average_precision(S, GT) == metrics.average_precision(r, GT)
        assert metrics.recall_at_k(S, GT, 1) == 0.5      # query 1's match (2,1) not stored
        assert metrics.recall_at_k(S, GT, 1, over="all") == 0.5
    assert candidate_recall(r, GT) == 0.5


def test_sparse_metric_errors():
    r = small()
    with pytest.raises(InputError, match="no true match"):
        metrics.average_precision(r, np.zeros((3, 2), dtype=bool))
    with pytest.raises(InputError, match="shape"):
        metrics.average_precision(r, np.zeros((2, 3), dtype=bool))
    empty = SparseResult(shape=(3, 2), indptr=[0, 0, 0], rows=[], values=[])
    with pytest.raises(InputError, match="stores no entry"):
        metrics.average_precision(empty, np.eye(3, 2, dtype=bool))
    with pytest.raises(InputError, match="stores no entry"):
        empty.to_dense()
    with pytest.raises(InputError, match="k must be"):
        metrics.recall_at_k(r, np.eye(3, 2, dtype=bool), 0)
