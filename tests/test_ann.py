"""prcl.ann: candidate lists and normalisation ranges from a nearest-neighbour index (exact
blocked GEMM search against brute force, ties to the lower row; faiss ivf / hnsw recall on an
easy case; bad inputs), and the lists through prcl.optimize_descriptors."""
import numpy as np
import pytest

import prcl
from prcl import ann
from prcl.errors import InputError
from prcl.validate import l2_normalize_rows


def brute_topk(X, Y, K):
    S = Y.astype(np.float64) @ X.astype(np.float64).T
    out = np.full((Y.shape[0], K), -1, dtype=np.int64)
    for j in range(Y.shape[0]):
        o = sorted(range(X.shape[0]), key=lambda i: (-S[j, i], i))[:K]
        out[j, :len(o)] = o
    return out


@pytest.mark.parametrize("K,block", [(1, None), (4, 3), (9, 1000), (12, 5)])
def test_exact_topk_is_brute_force_with_ties(K, block):
    """Small integers: every product exact, many exact ties (duplicated rows), which go to the
    lower row."""
    rng = np.random.default_rng(K)
    X = rng.integers(-2, 3, size=(9, 5)).astype(np.float32)
    X[5] = X[1]
    X[7] = X[1]
    Y = rng.integers(-2, 3, size=(13, 5)).astype(np.float32)
    scores, rows = ann.exact_topk(X, Y, K, block=block)
    np.testing.assert_array_equal(rows, brute_topk(X, Y, K))
    ok = rows >= 0
    S = Y @ X.T
    np.testing.assert_array_equal(scores[ok], S[np.nonzero(ok)[0], rows[ok]])
    assert np.all(np.isneginf(scores[~ok]))


def clustered(M, N, d, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((40, d)).astype(np.float32)
    db = rng.integers(0, 40, M)
    q = rng.integers(0, 40, N)
    X_db = centres[db] + 0.3 * rng.standard_normal((M, d)).astype(np.float32)
    X_q = centres[q] + 0.3 * rng.standard_normal((N, d)).astype(np.float32)
    return X_db, X_q


def exact_ranges(X_db, X_q):
    A, B = l2_normalize_rows(X_db, "a"), l2_normalize_rows(X_q, "b")
    return [(float(G.min()), float(G.max())) for G in (A @ B.T, A @ A.T, B @ B.T)]


def test_exact_lists_and_ranges():
    X_db, X_q = clustered(300, 170, 16)
    cl = ann.candidate_lists(X_db, X_q, 7, index="exact")
    assert isinstance(cl, prcl.CandidateLists) and cl.rows.shape == (170, 7) and cl.M == 300
    A, B = l2_normalize_rows(X_db, "a"), l2_normalize_rows(X_q, "b")
    np.testing.assert_array_equal(cl.rows, brute_topk(A, B, 7))
    for got, want in zip((cl.s_range, cl.db_range, cl.q_range), exact_ranges(X_db, X_q)):
        np.testing.assert_allclose(got, want, atol=2e-6)
    # "auto" is exact at this size
    assert np.array_equal(ann.candidate_lists(X_db, X_q, 7).rows, cl.rows)
    # more than M: padded with -1
    big = ann.candidate_lists(X_db[:5], X_q, 8, index="exact")
    assert np.all(big.rows[:, 5:] == -1) and np.all(np.sort(big.rows[:, :5], axis=1) == np.arange(5))


@pytest.mark.parametrize("index", ["ivf", "hnsw"])
def test_faiss_recall_and_ranges(index):
    X_db, X_q = clustered(4000, 600, 24, seed=1)
    tm = {}
    cl = ann.candidate_lists(X_db, X_q, 10, index=index, timings=tm, nprobe=8)
    exact = ann.candidate_lists(X_db, X_q, 10, index="exact", gram=False)
    rec = ann.candidate_recall(cl, exact.rows)
    assert rec > 0.9, rec
    assert "ann: search" in tm and "ann: Gram ranges" in tm
    (s0, s1), (d0, d1), (q0, q1) = exact_ranges(X_db, X_q)
    # an index can only miss extremes: its max <= the exact max, its min >= the exact min
    assert cl.s_range[1] <= s1 + 1e-5 and cl.s_range[1] > s1 - 0.02
    assert cl.s_range[0] >= s0 - 1e-5 and cl.s_range[0] < s0 + 0.1
    assert abs(cl.db_range[1] - d1) < 1e-5 and abs(cl.q_range[1] - q1) < 1e-5
    assert cl.db_range[0] >= d0 - 1e-5 and cl.q_range[0] >= q0 - 1e-5
    ann.check_lists(cl.rows, 4000, 600)              # no repeats, in range


def test_candidate_recall():
    lists = np.array([[0, 1, -1], [2, 3, 4]])
    assert ann.candidate_recall(lists, np.array([[1, -1], [4, 5]])) == pytest.approx(2 / 3)
    assert ann.candidate_recall(lists, lists) == 1.0

    class Sparse:                                   # a SparseResult's (indptr, rows)
        indptr = np.array([0, 1, 3])
        rows = np.array([0, 2, 0])
    assert ann.candidate_recall(lists, Sparse) == pytest.approx(2 / 3)


def test_bad_input():
    X_db, X_q = clustered(50, 20, 6)
    with pytest.raises(InputError, match="K must be"):
        ann.candidate_lists(X_db, X_q, 0)
    with pytest.raises(InputError, match="K must be"):
        ann.candidate_lists(X_db, X_q, True)
    with pytest.raises(InputError, match="index must be"):
        ann.candidate_lists(X_db, X_q, 3, index="lsh")
    with pytest.raises(InputError, match="descriptor length"):
        ann.candidate_lists(X_db, X_q[:, :5], 3)
    Z = X_db.copy()
    Z[4] = 0
    with pytest.raises(InputError, match="all-zero"):
        ann.candidate_lists(Z, X_q, 3)
    Z[4, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        ann.candidate_lists(Z, X_q, 3)
    with pytest.raises(InputError, match="2-D"):
        ann.candidate_lists(X_db[0], X_q, 3)


def test_lists_through_optimize(cl_handle):
    """The index's lists and ranges run the pass-free path and give the pass path's result on
    the same lists (exact ranges: the exact index)."""
    X_db, X_q = clustered(60, 45, 9, seed=4)
    cl = ann.candidate_lists(X_db, X_q, 5, index="exact")
    a = prcl.optimize_descriptors(X_db, X_q, candidates=cl, method="mul", max_iter=20)
    b = prcl.optimize_descriptors(X_db, X_q, candidates=cl.rows, method="mul", max_iter=20)
    assert a.iterations == b.iterations
    np.testing.assert_array_equal(a.rows, b.rows)
    assert np.abs(a.values - b.values).max() < 2e-4


def test_search_threads_keep_the_lists_and_recall():
    """faiss's searches on every core (threads=None) find the lists one thread finds (each
    query's search is its own), so recall against the exact lists is unchanged; the caller's
    OpenMP setting is restored."""
    import faiss
    X_db, X_q = clustered(3001, 701, 24, seed=3)
    before = faiss.omp_get_max_threads()
    one = ann.candidate_lists(X_db, X_q, 9, index="ivf", nprobe=8, threads=1)
    assert faiss.omp_get_max_threads() == before
    every = ann.candidate_lists(X_db, X_q, 9, index="ivf", nprobe=8)
    assert ann.search_threads() >= 1 and faiss.omp_get_max_threads() == before
    np.testing.assert_array_equal(one.rows, every.rows)
    assert (one.s_range, one.db_range, one.q_range) == (every.s_range, every.db_range, every.q_range)
    exact = ann.candidate_lists(X_db, X_q, 9, index="exact", gram=False)
    sample = np.random.default_rng(0).choice(701, 200, replace=False)
    rec = ann.candidate_recall(every.rows[sample], exact.rows[sample])
    assert rec == ann.candidate_recall(one.rows[sample], exact.rows[sample]) and rec > 0.9
    for bad in (0, True, 1.5):
        with pytest.raises(InputError, match="threads must be"):
            ann.candidate_lists(X_db, X_q, 3, index="ivf", threads=bad)
