"""The pass-free candidate ICM (prcl/icm/indexed.py, kernels/indexed.cl; SPEC.md section 9 from
a prcl.ann.CandidateLists) against the streaming pass path (prcl.optimize_descriptors with
the same lists as an array) and the float64 reference, on awkward sizes.

Tolerance as tests/test_candidates.py: 2e-4; `min` may flip near-ties of its strict comparison
(at most MIN_FLIP_FRACTION of the candidates)."""
import itertools

import numpy as np
import pytest

import prcl
from prcl.ann import CandidateLists
from prcl.validate import l2_normalize_rows
from prcl.errors import InputError
from prcl.icm import indexed, moments
from prcl.params import Params
from prcl.reference.candidates import CandidateReferenceStepper, lists_mask
from prcl.icm.loop import run_icm

TOL = 2e-4
MIN_FLIP_FRACTION = 2e-3
SIZES = [(53, 41, 19), (41, 53, 7)]
MODES = {"seq": dict(seq=True), "noseq": dict(seq=False), "causal": dict(causal=True)}


def descriptors(M, N, d, seed=0):
    """Route-like: neighbouring rows alike (so SeqConv's lines matter), queries a noisy copy."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.standard_normal((max(M, N) + 8, d)), axis=0).astype(np.float32)
    X_db = walk[:M] + 0.7 * rng.standard_normal((M, d)).astype(np.float32)
    X_q = walk[3:N + 3] + 0.9 * rng.standard_normal((N, d)).astype(np.float32) + 0.5
    return X_db, X_q


def exact_ranges(X_db, X_q):
    A, B = (l2_normalize_rows(X, "X").astype(np.float64) for X in (X_db, X_q))
    return [(float(G.min()), float(G.max())) for G in (A @ B.T, A @ A.T, B @ B.T)]


def some_lists(M, N, K, seed=1):
    """N x K lists: random rows, -1 padding, the border rows 0 and M - 1 at the border queries."""
    rng = np.random.default_rng(seed)
    L = np.array([rng.choice(M, K, replace=False) for _ in range(N)], dtype=np.int64)
    for j, ends in ((0, [0, M - 1]), (N - 1, [M - 1, 0])):
        L[j] = np.concatenate([ends, rng.choice(np.arange(1, M - 1), K - 2, replace=False)])
    L[N // 2, 1:] = -1
    L[1, :] = -1                           # a query without candidates
    return L


def compare(a, b, method, tol=TOL):
    assert (a.iterations, a.backoffs, a.w_seq) == (b.iterations, b.backoffs, b.w_seq)
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.rows, b.rows)
    err = np.abs(a.values.astype(np.float64) - b.values)
    assert np.all(np.isfinite(a.values))
    if method == "mul":
        assert err.max() < tol, f"max abs error {err.max():.3g}"
    else:
        frac = np.mean(err > tol)
        assert frac <= MIN_FLIP_FRACTION, f"{frac:.4f} of the candidates differ (max {err.max():.3g})"


def _cases():
    for (M, N, d), method, mode in itertools.product(SIZES, ("mul", "min"), MODES):
        yield pytest.param(M, N, d, method, mode, id=f"{M}x{N}xd{d}-{method}-{mode}")


@pytest.mark.parametrize("M,N,d,method,mode", list(_cases()))
def test_equals_pass_path_and_reference(cl_handle, M, N, d, method, mode):
    X_db, X_q = descriptors(M, N, d)
    lists = some_lists(M, N, 6)
    kw = dict(method=method, max_iter=25, **MODES[mode])
    cand = CandidateLists(lists, *exact_ranges(X_db, X_q))
    got = prcl.optimize_descriptors(X_db, X_q, candidates=cand, **kw)
    assert "indexed" in " ".join(got.timings)
    passed = prcl.optimize_descriptors(X_db, X_q, candidates=lists, **kw)
    compare(got, passed, method)
    ref = prcl.optimize_descriptors(X_db, X_q, candidates=lists, backend="numpy", **kw)
    compare(got, ref, method)
    # the numpy backend of the indexed path (normalised by the same, exact, ranges)
    ref2 = prcl.optimize_descriptors(X_db, X_q, candidates=cand, backend="numpy", **kw)
    compare(ref2, ref, method, tol=2e-6)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_pass_paths_own_candidates(cl_handle, method):
    """Lists equal to the ones the pass path picks (candidates=K) give its result."""
    M, N, d = 47, 39, 11
    X_db, X_q = descriptors(M, N, d, seed=3)
    kw = dict(method=method, max_iter=20)
    passed = prcl.optimize_descriptors(X_db, X_q, candidates=4, **kw)
    counts = np.diff(passed.indptr)
    lists = np.full((N, counts.max()), -1, dtype=np.int64)
    for j in range(N):
        lists[j, :counts[j]] = passed.rows[passed.indptr[j]:passed.indptr[j + 1]]
    got = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(
        lists, *exact_ranges(X_db, X_q)), **kw)
    compare(got, passed, method)


def own_reference(X_db, X_q, lists, ranges, params):
    """The float64 reference normalised by the given ranges, built here."""
    A, B = (l2_normalize_rows(X, "X").astype(np.float64) for X in (X_db, X_q))
    mats = [(G - lo) / (hi - lo) for G, (lo, hi) in zip((A @ B.T, A @ A.T, B @ B.T), ranges)]
    st = CandidateReferenceStepper(*mats, lists_mask(lists, A.shape[0]), params)
    run = run_icm(st, params, None)
    indptr, rows, values = st.result()
    return run, indptr, rows, values


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("seq", [True, False])
def test_caller_ranges_normalise(cl_handle, method, seq):
    """A caller range that is not the exact one: S, S_db, S_q normalised by it (values beyond
    [0, 1] for a narrower range), against a reference normalised by hand."""
    M, N, d = 53, 41, 19
    X_db, X_q = descriptors(M, N, d, seed=5)
    lists = some_lists(M, N, 5, seed=2)
    (s0, s1), (d0, d1), (q0, q1) = exact_ranges(X_db, X_q)
    ranges = [(s0 - 0.1, s1 + 0.05), (d0 + 0.02, d1 + 0.1), (q0 - 0.2, q1)]
    params = Params(method=method, seq=seq, max_iter=25)
    got = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists, *ranges),
                                    params=params)
    (iters, conv, w, backoffs, delta), indptr, rows, values = own_reference(
        X_db, X_q, lists, ranges, params)
    assert (got.iterations, got.backoffs) == (iters, backoffs)
    np.testing.assert_array_equal(got.rows, rows)
    err = np.abs(got.values - values)
    assert (err.max() < TOL) if method == "mul" else (np.mean(err > TOL) <= MIN_FLIP_FRACTION)
    # the exact-range result differs: the range is used (this test can fail)
    exact = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(
        lists, *exact_ranges(X_db, X_q)), params=params)
    assert np.abs(exact.values - values).max() > 10 * TOL


def test_missing_ranges_are_exact(cl_handle):
    """s_range / db_range / q_range left out: found exactly (blocked passes)."""
    M, N, d = 41, 53, 7
    X_db, X_q = descriptors(M, N, d, seed=7)
    lists = some_lists(M, N, 4)
    kw = dict(method="mul", max_iter=15)
    a = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists), **kw)
    b = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(
        lists, *exact_ranges(X_db, X_q)), **kw)
    compare(a, b, "mul", tol=1e-5)
    assert any("exact pass" in k for k in a.timings)
    assert not any("exact pass" in k for k in b.timings)


def test_unnormalised(cl_handle):
    M, N, d = 30, 25, 9
    X_db, X_q = descriptors(M, N, d, seed=9)
    lists = some_lists(M, N, 5)
    kw = dict(method="mul", normalize=False, max_iter=15)
    got = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists), **kw)
    ref = prcl.optimize_descriptors(X_db, X_q, candidates=lists, backend="numpy", **kw)
    compare(got, ref, "mul")


# ----------------------------------------------------------------------- the tensor algebra


@pytest.mark.parametrize("n,d,col", [(37, 7, 1.0), (200, 19, 1.0), (61, 5, None), (1, 3, 0.5)])
def test_third_moment_and_contraction(n, d, col):
    rng = np.random.default_rng(n)
    X = rng.standard_normal((n, d)).astype(np.float32)
    Y = rng.standard_normal((23, d)).astype(np.float32)
    lo = -0.37
    T3w = moments.third_moment(X, col, chunk=16)
    x1 = X.astype(np.float64) if col is None else np.hstack([X, np.full((n, 1), col)]).astype(np.float64)
    y1 = Y.astype(np.float64) if col is None else np.hstack([Y, np.full((23, 1), -lo)])
    direct = ((x1 @ y1.T) ** 2).T @ x1                    # sum_k x'_k (x'_k . y'_j)^2
    for dtype, tol in ((np.float64, 1e-6), (np.float32, 1e-5)):
        got = moments.contract(T3w, Y, None if col is None else -lo, chunk=5, dtype=dtype)
        scale = (np.abs(x1).T @ ((np.abs(x1) @ np.abs(y1).T) ** 2)).T   # sum of |terms|
        assert np.all(np.abs(got - direct) <= tol * scale + 1e-12)
    np.testing.assert_allclose(T3w, moments.third_moment_dense(X, col), rtol=1e-5, atol=1e-5)
    # last=: the final column apart
    last = np.empty(23)
    out = np.zeros((23, 40), dtype=np.float32)
    e = x1.shape[1]
    moments.contract(T3w, Y, None if col is None else -lo, out=out, last=last)
    np.testing.assert_allclose(last, direct[:, -1], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out[:, :e - 1], direct[:, :-1], rtol=1e-4, atol=1e-4)


def test_khatri_rao_rows():
    Y = np.arange(12, dtype=np.float64).reshape(3, 4) - 5
    K = moments.khatri_rao(Y)
    iu = np.triu_indices(4)
    np.testing.assert_array_equal(K, Y[:, iu[0]] * Y[:, iu[1]])


# ---------------------------------------------------------------------------------- errors


def test_errors(cl_handle):
    X_db, X_q = descriptors(20, 15, 5)
    lists = some_lists(20, 15, 3)
    rng_ = exact_ranges(X_db, X_q)
    with pytest.raises(InputError, match="enhance"):
        prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists, *rng_),
                                  enhance="contrast")
    bad = lists.copy()
    bad[2, 0] = 20
    with pytest.raises(InputError, match="out of range"):
        prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(bad, *rng_))
    with pytest.raises(InputError, match="15 x K'"):
        prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists[:-1], *rng_))
    with pytest.raises(InputError, match="twice"):
        dup = lists.copy()
        dup[3, 1] = dup[3, 0]
        CandidateLists(dup)
    with pytest.raises(InputError, match="out of range"):
        CandidateLists(np.array([[0, -2]]))
    with pytest.raises(InputError, match="out of range"):
        CandidateLists(np.array([[0, 5]]), M=5)
    with pytest.raises(InputError, match="integer"):
        CandidateLists(np.zeros((3, 2)))
    with pytest.raises(InputError, match="N x K'"):
        CandidateLists(np.zeros(3, dtype=int))
    with pytest.raises(InputError, match="max must exceed min"):
        CandidateLists(lists, s_range=(0.5, 0.5))
    with pytest.raises(InputError, match="pair"):
        CandidateLists(lists, db_range=0.5)
    with pytest.raises(InputError, match="finite"):
        CandidateLists(lists, q_range=(0, float("nan")))
    with pytest.raises(InputError, match="descriptor length"):
        prcl.optimize_descriptors(X_db, X_q[:, :4], candidates=CandidateLists(lists, *rng_))
    with pytest.raises(InputError, match="storage"):
        prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists, *rng_),
                                  storage="half")


def test_memory_at_a_million():
    """K = 25 per query at 10^6 x 10^6 (d = 256): the stepper's device buffers (~184 bytes per
    node) and the build's largest host arrays stay well inside 20 GiB."""
    from prcl.icm.candidates import line_positions
    nnz, M, d = 25 * 10 ** 6, 10 ** 6, 256
    pr, _, pos, _ = line_positions(11, False)
    words = 11 + 1 + pos.shape[0] + pr.size           # mul, seq (stepper_bytes' count)
    stepper = 4 * nnz * words + 2 * 4 * 3 * nnz + 2 * 4 * M * d
    host = nnz * (8 + 8 + 8 + 8 + 8 + 4 * pos.shape[0]) + 4 * 4 * M * d
    assert stepper + host < 20 * 2 ** 30
    w = indexed.work(M, M, d, nnz, "mul")
    assert w["mul: third moments"][0] < 1e14            # O(d^3 (M + N)), not O(M N d) = 5e14


@pytest.mark.parametrize("causal", [False, True])
def test_seqconv_candidates_from_exact_lists(cl_handle, causal):
    """The exact index's top-K united with the pooled SeqConv top-K is SPEC 9's candidate set
    (the pass path's union) on route-like data; the top-K alone is not."""
    from prcl.ann import candidate_lists, candidate_recall
    M, N, d, K = 120, 90, 16, 4
    X_db, X_q = descriptors(M, N, d, seed=11)
    cl = candidate_lists(X_db, X_q, K, index="exact")
    indexed.POOL_QUERIES, old = 13, indexed.POOL_QUERIES        # several chunks
    try:
        both = indexed.add_seqconv_candidates(X_db, X_q, cl, K, causal=causal)
    finally:
        indexed.POOL_QUERIES = old
    assert both.s_range == cl.s_range
    passed = prcl.optimize_descriptors(X_db, X_q, candidates=K, causal=causal, max_iter=1)
    assert candidate_recall(cl, passed) < 0.99
    assert candidate_recall(both, passed) == 1.0
    assert int((both.rows >= 0).sum()) == passed.nnz


@pytest.mark.parametrize("n,m,d", [(37, 29, 5), (70, 13, 24)])
def test_direct_moment_equals_the_sums_and_the_tensor(n, m, d):
    rng = np.random.default_rng(n)
    X = rng.standard_normal((n, d)).astype(np.float32)
    Y = rng.standard_normal((m, d)).astype(np.float32)
    lo = -0.37
    T = X.astype(np.float64) @ Y.astype(np.float64).T - lo          # n x m
    want = (T * T).T @ np.hstack([X.astype(np.float64), np.ones((n, 1))])
    out, last = np.zeros((m, d + 3), dtype=np.float32), np.empty(m)
    old = moments.DIRECT_ROW_CHUNK
    try:
        moments.DIRECT_ROW_CHUNK = 8                                  # several row chunks
        moments.direct_moment(X, Y, lo, out, last)
    finally:
        moments.DIRECT_ROW_CHUNK = old
    np.testing.assert_allclose(out[:, :d], want[:, :d], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(last, want[:, d], rtol=1e-5)
    assert not out[:, d:].any()
    out2, last2 = np.zeros_like(out), np.empty(m)
    moments.contract(moments.third_moment(X, 1.0), Y, -lo, out=out2, last=last2)
    np.testing.assert_allclose(out2[:, :d], out[:, :d], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("direct", [True, False])
@pytest.mark.parametrize("seq", [True, False])
def test_mul_both_moment_routes_equal_the_pass_path(cl_handle, monkeypatch, direct, seq):
    M, N, d = 53, 41, 19
    X_db, X_q = descriptors(M, N, d, seed=5)
    lists = some_lists(M, N, 6, seed=2)
    kw = dict(method="mul", max_iter=25, seq=seq)
    calls = []
    monkeypatch.setattr(indexed, "use_direct", lambda *a: calls.append(a) or direct)
    got = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(lists, *exact_ranges(X_db, X_q)), **kw)
    assert calls and any(("direct sums" in k) == direct for k in got.timings if "mul:" in k)
    compare(got, prcl.optimize_descriptors(X_db, X_q, candidates=lists, **kw), "mul")


def test_use_direct_picks_the_cheaper_and_fitting_route():
    assert moments.use_direct(500, 400, 256)                 # M N d << d^3 (M + N)
    assert not moments.use_direct(10 ** 6, 10 ** 6, 256)     # 10^6: the tensor
    assert moments.use_direct(10 ** 6, 10 ** 6, 2048)        # the tensor would be 34 GB
    with pytest.raises(InputError, match="moment must be one of"):
        indexed.build_indexed(None, np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32),
                              np.zeros((3, 1), np.int64), (None, None, None), Params(), moment="x")


# ------------------------------------------- the per-row sums only for the rows owning nodes


def test_owned_rows_maps_every_node_to_its_row():
    rng = np.random.default_rng(4)
    seg = rng.choice(np.arange(0, 3001, 7), 500)
    used, seg_u = indexed.owned_rows(seg, 3001)
    np.testing.assert_array_equal(used, np.unique(seg))
    np.testing.assert_array_equal(used[seg_u], seg)
    full = np.concatenate([np.arange(37), rng.integers(0, 37, 50)])
    used, seg_u = indexed.owned_rows(full, 37)
    assert used is None and seg_u is full                 # every row owns one: no copy


ASYM = (3001, 37, 19)                                     # most database rows own no node


def _asym_problem(cl_handle, monkeypatch, method, moment, restrict):
    M, N, d = ASYM
    X_db, X_q = descriptors(M, N, d, seed=13)
    lists = some_lists(M, N, 6, seed=3)
    A, B = (l2_normalize_rows(X, "X") for X in (X_db, X_q))
    sizes = []
    real = indexed.owned_rows

    def spy(seg, n):
        used, seg_u = real(seg, n) if restrict else (None, seg)
        sizes.append((n, n if used is None else used.size))
        return used, seg_u

    monkeypatch.setattr(indexed, "owned_rows", spy)
    prob = indexed.build_indexed(cl_handle, A, B, CandidateLists(lists).checked(M, N),
                                 exact_ranges(X_db, X_q), Params(method=method), moment=moment)
    return prob, sizes


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("moment", ["tensor", "direct"])
def test_owned_rows_build_equals_the_build_over_every_row(cl_handle, monkeypatch, method, moment):
    """M = 3001 x N = 37: the query side's sums for the <= 222 rows that own nodes (the
    database side's for 36 of the 37 queries: query 1 has none) give the build over every row,
    up to float32 rounding."""
    got, sizes = _asym_problem(cl_handle, monkeypatch, method, moment, True)
    want, _ = _asym_problem(cl_handle, monkeypatch, method, moment, False)
    M, N, _ = ASYM
    assert sizes[0] == (N, N - 1) and sizes[1][0] == M and sizes[1][1] <= 6 * N
    assert any(("direct sums" in k) == (moment == "direct") for k in got.timings if "mul:" in k) \
        or method == "min"
    np.testing.assert_array_equal(got.rows, want.rows)
    for a, b in ((got.nbase, want.nbase), (got.dbase, want.dbase)):
        np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-6)
    assert np.abs(got.dbase - 1.0).max() > 1e-2           # the sums are there (can fail)


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("direct", [True, False])
def test_asymmetric_owned_rows_equal_the_reference(cl_handle, monkeypatch, method, direct):
    """End to end at M = 3001 x N = 37 on both routes against the float64 reference; the cost
    model weighs the routes for the rows that own nodes, not all M."""
    M, N, d = ASYM
    X_db, X_q = descriptors(M, N, d, seed=13)
    lists = some_lists(M, N, 6, seed=3)
    calls = []
    monkeypatch.setattr(indexed, "use_direct", lambda *a: calls.append(a) or direct)
    kw = dict(method=method, max_iter=25)
    got = prcl.optimize_descriptors(X_db, X_q, candidates=CandidateLists(
        lists, *exact_ranges(X_db, X_q)), **kw)
    ref = prcl.optimize_descriptors(X_db, X_q, candidates=lists, backend="numpy", **kw)
    compare(got, ref, method)
    owned = np.unique(lists[lists >= 0]).size
    if method == "mul":
        assert calls == [(M, N - 1, d), (N, owned, d)]
    else:
        assert not calls                                  # `min` has no exclusion sums


@pytest.mark.parametrize("route", ["tensor", "direct"])
def test_moment_sums_for_a_row_subset(route):
    rng = np.random.default_rng(8)
    X = rng.standard_normal((61, 11)).astype(np.float32)
    Y = rng.standard_normal((97, 11)).astype(np.float32)
    rows = np.sort(rng.choice(97, 23, replace=False))
    lo = 0.21
    out, last = np.zeros((rows.size, 16), np.float32), np.empty(rows.size)
    full, flast = np.zeros((97, 16), np.float32), np.empty(97)
    if route == "direct":
        moments.direct_moment(X, Y, lo, out, last, rows=rows)
        moments.direct_moment(X, Y, lo, full, flast)
    else:
        T3w = moments.third_moment(X, 1.0)
        moments.contract(T3w, Y, -lo, out=out, last=last, rows=rows, chunk=5)
        moments.contract(T3w, Y, -lo, out=full, last=flast)
    np.testing.assert_allclose(out, full[rows], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(last, flast[rows], rtol=1e-5)
    assert np.abs(out).max() > 1
