"""prcl.Online(..., candidates=K) (SPEC 8 + SPEC 9): the host path (prcl/online/candidates.py)
against the float64 reference of the same rule (prcl/reference/online_candidates.py), K >= M
against the dense online mode, causality, answers that never change, bounded state, and the
input checks."""
import numpy as np
import pytest

from prcl.errors import InputError
from prcl.online import Online, online_replay
from prcl.reference.online_candidates import online_seqconv, top_k
from prcl.online.candidates import seqconv_fast, top_k_fast
from prcl.reference.online import online_line_offsets

from conftest import random_problem

TOL = 2e-4


def _descriptors(M, N, d, seed):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((M, d)).astype(np.float32)
    rows = np.clip(np.arange(N) * M // N + rng.integers(-2, 3, N), 0, M - 1)
    Xq = (X[rows] + 0.7 * rng.standard_normal((N, d))).astype(np.float32)
    return X, Xq


def _same(fast, ref, tol=TOL):
    assert fast.S.dtype == np.float32 and fast.S.shape == ref.S.shape
    err = np.abs(fast.S.astype(np.float64) - ref.S.astype(np.float64)).max()
    assert err < tol, f"max abs error {err:.3g}"
    assert len(fast.candidate_rows) == len(ref.candidate_rows)
    for a, b in zip(fast.candidate_rows, ref.candidate_rows):
        np.testing.assert_array_equal(a, b)
    assert fast.backoffs == ref.backoffs and fast.w_seq == ref.w_seq


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("lag,causal,seq", [(0, True, True), (2, False, True), (5, True, True),
                                            (5, False, False), (2, True, False)])
def test_host_path_matches_reference(method, lag, causal, seq):
    M, N = 31 + 3 * lag, 26 + lag
    S, S_db, S_q = random_problem(M, N, seed=lag + 7 * causal)[:3]
    kw = dict(method=method, lag=lag, causal=causal, seq=seq, candidates=3)
    ref = online_replay(S, S_db, S_q, backend="numpy", **kw)
    fast = online_replay(S, S_db, S_q, **kw)
    _same(fast, ref)
    # SPEC 9's shape of an answer: K..2K candidates, the rest at the column's lowest value
    for j, rows in enumerate(fast.candidate_rows):
        assert 3 <= rows.size <= 6
        others = np.setdiff1d(np.arange(M), rows)
        assert np.all(fast.S[others, j] == fast.S[rows, j].min())


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("extra", [{}, {"s_adapt": "running"}, {"s_range": (0.0, 0.2)},
                                   {"enhance": "contrast"}])
def test_descriptor_mode_matches_reference(method, extra):
    """X_db: the low-rank sums (G = X^T X, the clipped rows' corrections with a narrow fixed
    s_range, the dense products with contrast) against the reference's dense D."""
    X, Xq = _descriptors(43, 27, 9, seed=3)
    kw = dict(method=method, lag=5, candidates=4, **extra)
    ref = online_replay(X_db=X, X_q=Xq, backend="numpy", **kw)
    fast = online_replay(X_db=X, X_q=Xq, **kw)
    _same(fast, ref)


def test_descriptor_mode_wider_than_tall():
    """d > M (the descriptor side reduces the rank): still the reference's result."""
    X, Xq = _descriptors(12, 20, 30, seed=5)
    ref = online_replay(X_db=X, X_q=Xq, backend="numpy", method="mul", lag=2, candidates=2)
    fast = online_replay(X_db=X, X_q=Xq, method="mul", lag=2, candidates=2)
    _same(fast, ref)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_all_candidates_is_the_dense_online_mode(method):
    M, N = 29, 30
    S, S_db, S_q = random_problem(M, N, seed=11)[:3]
    kw = dict(method=method, lag=5, causal=True, q_far=method == "mul",
              q_count=1 if method == "mul" else 200,          # the dense mode's defaults,
              start_lines="truncate", active=6)               # with the candidates' lines, active
    dense = online_replay(S, S_db, S_q, backend="numpy", **kw)
    ref = online_replay(S, S_db, S_q, backend="numpy", candidates=M, **kw)
    np.testing.assert_allclose(ref.S, dense.S, rtol=0, atol=1e-6)
    fast = online_replay(S, S_db, S_q, candidates=10 * M, **kw)
    np.testing.assert_allclose(fast.S, dense.S, rtol=0, atol=TOL)
    cl = online_replay(S, S_db, S_q, **kw)                    # the OpenCL window
    err = np.abs(fast.S - cl.S)
    if method == "mul":
        assert err.max() < TOL
    else:                                   # float32 may decide a near-tie differently
        assert np.mean(err > TOL) < 2e-3


def test_candidate_defaults():
    """`mul` with candidates: centred lines and the window's query factors, unless the caller
    sets them; `min` and the dense mode keep their defaults."""
    X, _ = _descriptors(20, 2, 4, seed=0)
    on = Online(X_db=X, candidates=3)
    assert (on.params.causal, on.plan.q_far, on.plan.q_count) == (False, False, 1000)
    on = Online(X_db=X, candidates=3, causal=True, q_count=7)
    assert (on.params.causal, on.plan.q_far, on.plan.q_count) == (True, False, 7)
    dense, cmin = Online(X_db=X), Online(X_db=X, candidates=3, method="min")
    assert dense.params.causal and dense.plan.q_far and dense.plan.q_count == 1
    assert cmin.params.causal and not cmin.plan.q_far and cmin.plan.q_count == 200
    for o in (on, dense, cmin):
        o.close()


def test_candidates_change_the_result():
    """K < M is not the dense mode (the tests above could not pass by ignoring K)."""
    S, S_db, S_q = random_problem(40, 25, seed=2)[:3]
    kw = dict(method="mul", lag=2, causal=False, q_far=False, q_count=1000)
    dense = online_replay(S, S_db, S_q, **kw)
    few = online_replay(S, S_db, S_q, candidates=3, **kw)
    assert np.abs(few.S - dense.S).max() > 1e-2


@pytest.mark.parametrize("method,causal", [("mul", True), ("min", False)])
def test_causality(method, causal):
    """Changing queries > t changes nothing answered at or before the arrival of t."""
    X, Xq = _descriptors(60, 30, 8, seed=9)
    lag, t = 5, 17
    Xq2 = Xq.copy()
    Xq2[t + 1:] = np.random.default_rng(1).standard_normal((30 - t - 1, 8))
    outs = []
    for Q in (Xq, Xq2):
        with Online(X_db=X, method=method, lag=lag, causal=causal, candidates=4) as on:
            got = []
            for k in range(30):
                a = on.add(x=Q[k])
                if a is not None:
                    got.append((a, on.answer_rows[0]))
            outs.append(got)
    for j in range(t - lag + 1):
        np.testing.assert_array_equal(outs[0][j][0], outs[1][j][0])
        np.testing.assert_array_equal(outs[0][j][1], outs[1][j][1])
    assert any(not np.array_equal(outs[0][j][0], outs[1][j][0]) for j in range(t - lag + 1, 25))


def test_answers_never_change_and_state_is_bounded():
    S, S_db, S_q = random_problem(35, 80, seed=4)[:3]
    with Online(S_db, method="mul", lag=3, candidates=4) as on:
        W = on.plan.window
        kept = []
        for t in range(80):
            a = on.add(S[:, t], S_q[t, max(0, t - W + 1):t])
            if a is not None:
                kept.append((a, a.copy()))
        st = on._cand
        for lst in (st.P, st.raw, st.masks, st.shat, st.cols, st.rowsets, st.cache, st._xq):
            assert len(lst) <= W
        rest = on.flush()
        assert len(rest) == 3 and len(on.answer_rows) == 3
    for a, copy in kept:
        np.testing.assert_array_equal(a, copy)


def test_selection_helpers_match_the_reference():
    rng = np.random.default_rng(0)
    for M in (5, 25, 26, 200):
        for causal, lag in ((True, 0), (False, 5)):
            dcol, drow = online_line_offsets(11, causal, lag)
            cols = [rng.random(M) for _ in range(12)]
            for j in (0, 5, 11):
                np.testing.assert_array_equal(seqconv_fast(cols, j, dcol, drow),
                                              online_seqconv(cols, j, dcol, drow))
        v = np.round(rng.random(M) * 4) / 4           # many ties: to the lower row
        for K in (1, 3, M, M + 2):
            np.testing.assert_array_equal(top_k_fast(v, K), top_k(v, K))


@pytest.mark.parametrize("bad,msg", [(0, "K >= 1"), (-2, "K >= 1"), (2.5, "count"),
                                     ("10", "count"), (False, "count"),
                                     (np.zeros((3, 2), dtype=int), "batch")])
@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_bad_candidates(bad, msg, backend):
    X, _ = _descriptors(10, 2, 4, seed=0)
    with pytest.raises(InputError, match=msg):
        Online(X_db=X, candidates=bad, backend=backend)


def test_without_database_factors():
    """Neither S_db nor X_db: the query factors and the lines alone."""
    S, _, S_q = random_problem(30, 24, seed=6)[:3]
    kw = dict(method="mul", lag=2, candidates=3)
    _same(online_replay(S, None, S_q, **kw), online_replay(S, None, S_q, backend="numpy", **kw))
    r = online_replay(S, None, None, **kw)
    assert r.to_sparse().nnz == sum(x.size for x in r.candidate_rows)
