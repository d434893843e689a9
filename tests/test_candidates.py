"""Candidate ICM on the device (prcl/icm/candidates/, kernels/candidates.cl) against the
float64 reference (prcl/reference/candidates.py), SPEC.md section 9.

Tolerance as tests/test_opencl_vs_reference.py: 2e-4 after 3 iterations; `min` end to end may
flip near-ties of its strict comparison (at most MIN_FLIP_FRACTION of the candidates), and
test_min_step_exact checks every `min` step with the reference deciding on the device's own
float32 iterate (no flip allowed).
"""
import itertools

import numpy as np
import pytest

import prcl
from prcl import reference
from prcl.errors import InputError
from prcl.icm import candidates as cand
from prcl.params import Params
from prcl.reference.candidates import candidate_mask, masked_step, resolve_candidates

from conftest import random_problem

TOL = 2e-4
MIN_FLIP_FRACTION = 2e-3

SIZES = [(37, 53), (7, 9), (2, 5), (61, 43)]
MODES = {"seq": dict(seq=True), "noseq": dict(seq=False), "causal": dict(causal=True)}


def ks(M):
    return sorted({1, 3, max(1, M - 1), M, M + 3})


def same_nodes(a, b):
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.rows, b.rows)


def compare(dev, ref, method):
    assert isinstance(dev, prcl.SparseResult) and dev.values.dtype == np.float32
    assert (dev.iterations, dev.backoffs, dev.w_seq) == (ref.iterations, ref.backoffs, ref.w_seq)
    same_nodes(dev, ref)
    err = np.abs(dev.values.astype(np.float64) - ref.values)
    assert np.all(np.isfinite(dev.values))
    if err.size == 0:
        return
    if method == "mul":
        assert err.max() < TOL, f"max abs error {err.max():.3g}"
    else:
        frac = np.mean(err > TOL)
        assert frac <= MIN_FLIP_FRACTION, f"{frac:.4f} of the candidates differ (max {err.max():.3g})"


def _cases():
    for (M, N), method, mode in itertools.product(SIZES, ("mul", "min"), MODES):
        for K in ks(M):
            yield pytest.param(M, N, K, method, mode, id=f"{M}x{N}-K{K}-{method}-{mode}")


@pytest.mark.parametrize("M,N,K,method,mode", list(_cases()))
def test_dense_inputs_match_reference(cl_handle, M, N, K, method, mode):
    S, S_db, S_q = random_problem(M, N, seed=M * 100 + N + K)
    kw = dict(method=method, max_iter=3, tol=0, candidates=K, **MODES[mode])
    dev = prcl.optimize(S, S_db, S_q, **kw)
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
    compare(dev, ref, method)
    assert dev.K == K and dev.shape == (M, N)


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("enhance", ["contrast", "seqslam"])
@pytest.mark.parametrize("M,N,K", [(37, 53, 3), (29, 16, 5)])
def test_enhance_matches_reference(cl_handle, M, N, K, method, enhance):
    S, S_db, S_q = random_problem(M, N, seed=31)
    kw = dict(method=method, max_iter=3, tol=0, candidates=K, enhance=enhance)
    compare(prcl.optimize(S, S_db, S_q, **kw), prcl.optimize(S, S_db, S_q, backend="numpy", **kw),
            method)


@pytest.mark.parametrize("sides", [(True, False), (False, True), (False, False)])
@pytest.mark.parametrize("method", ["mul", "min"])
def test_one_side_or_none(cl_handle, sides, method):
    db, q = sides
    S, S_db, S_q = random_problem(23, 31, seed=2, db=db, q=q)
    kw = dict(method=method, max_iter=3, tol=0, candidates=4)
    compare(prcl.optimize(S, S_db, S_q, **kw), prcl.optimize(S, S_db, S_q, backend="numpy", **kw),
            method)


@pytest.mark.parametrize("kw", [dict(seq_target="mean"), dict(w_loop_db=0.0, w_excl_q=0.0),
                                dict(w_excl_db=0.0, w_loop_q=0.0), dict(normalize=False),
                                dict(L=5), dict(L=7, causal=True)])
def test_options_match_reference(cl_handle, kw):
    S, S_db, S_q = random_problem(30, 27, seed=12)
    for method in ("mul", "min"):
        args = dict(method=method, max_iter=3, tol=0, candidates=4, **kw)
        compare(prcl.optimize(S, S_db, S_q, **args),
                prcl.optimize(S, S_db, S_q, backend="numpy", **args), method)


def test_accelerate_matches_reference(cl_handle):
    S, S_db, S_q = random_problem(40, 35, seed=13)
    kw = dict(method="mul", accelerate=True, max_iter=40, candidates=5)
    dev = prcl.optimize(S, S_db, S_q, **kw)
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
    compare(dev, ref, "mul")
    assert dev.converged


def test_runs_to_convergence_like_the_reference(cl_handle):
    S, S_db, S_q = random_problem(45, 50, seed=14)
    for method in ("mul", "min"):
        dev = prcl.optimize(S, S_db, S_q, method=method, candidates=5)
        ref = prcl.optimize(S, S_db, S_q, method=method, candidates=5, backend="numpy")
        assert dev.converged and ref.converged
        compare(dev, ref, method)


def test_divergence_backoff_like_the_reference(cl_handle):
    """A large w_seq with SeqSum makes the update diverge; both back off alike."""
    S, S_db, S_q = random_problem(30, 30, seed=15)
    kw = dict(method="mul", w_seq=6.0, w_excl_db=0.0, w_excl_q=0.0, max_iter=30, candidates=30)
    dev = prcl.optimize(S, S_db, S_q, **kw)
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
    assert ref.backoffs > 0
    compare(dev, ref, "mul")


# --- the candidates ----------------------------------------------------------------------------

@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("block", [None, 1, 4, 13])
def test_candidates_are_the_rule(cl_handle, block, causal):
    """The streaming pass (blocks of 1, 4, 13 columns with their halos) picks SPEC 9's
    candidates, ties (duplicated rows, a constant block) to the lower row."""
    rng = np.random.default_rng(3)
    # rows r, r + 9, r + 18 tie (equal windows), and many more ties between line means; values
    # k / 64 in [0, 1] (min 0, max 1: norm(S) = S) so that every line sum is exact in float32
    # and float64 alike and both rank the same ties
    base = rng.integers(0, 65, size=(9, 40)) / 64.0
    S = np.vstack([base, base, base[:4]])
    S[:, 20:25] = 0.5                                           # a constant block
    S[0, 0], S[1, 1] = 0.0, 1.0
    M, N = S.shape
    params = Params(causal=causal)
    for K in (1, 2, 5):
        prob = cand.build_dense(cl_handle, S.astype(np.float32), None, None, "k", K, params,
                                block=block)
        mask = candidate_mask(reference.normalize(S.astype(np.float32)), K, 11, causal)
        want_cols, want_rows = np.nonzero(mask.T)
        np.testing.assert_array_equal(prob.rows, want_rows)
        np.testing.assert_array_equal(prob.cols, want_cols)


def test_caller_lists_with_missing_entries(cl_handle):
    M, N = 25, 18
    S, S_db, S_q = random_problem(M, N, seed=16)
    rng = np.random.default_rng(0)
    lists = np.full((N, 6), -1)
    for j in range(N):
        k = rng.integers(0, 7)
        lists[j, :k] = rng.choice(M, size=k, replace=False)
    for method in ("mul", "min"):
        kw = dict(method=method, max_iter=3, tol=0, candidates=lists)
        dev = prcl.optimize(S, S_db, S_q, **kw)
        ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
        compare(dev, ref, method)
        assert dev.K is None
        for j in range(N):
            assert set(dev.column(j)[0]) == set(lists[j][lists[j] >= 0])


@pytest.mark.parametrize("method", ["mul", "min"])
def test_k_at_least_m_equals_dense_icm(cl_handle, method):
    S, S_db, S_q = random_problem(21, 26, seed=17)
    for K in (21, 30):
        kw = dict(method=method, max_iter=3, tol=0)
        dev = prcl.optimize(S, S_db, S_q, candidates=K, **kw)
        dense = prcl.optimize(S, S_db, S_q, **kw)
        assert dev.nnz == 21 * 26
        err = np.abs(dev.to_dense() - dense.S)
        if method == "mul":
            assert err.max() < TOL
        else:
            assert np.mean(err > TOL) <= MIN_FLIP_FRACTION


@pytest.mark.parametrize("M,N", [(37, 53), (61, 43)])
def test_min_step_exact(cl_handle, M, N):
    """Every `min` step, the reference deciding on the device's own float32 iterate."""
    S, S_db, S_q = random_problem(M, N, seed=18)
    params = Params(method="min")
    kind, K = resolve_candidates(3, M, N)
    prob = cand.build_dense(cl_handle, S, S_db, S_q, kind, K, params)
    st = cand.CandidateStepper(cl_handle, prob, params)
    S_hat, D, Q = (reference.normalize(X) for X in (S, S_db, S_q))
    mask = np.zeros((M, N), dtype=bool)
    mask[prob.rows, prob.cols] = True
    try:
        st.reset()
        for _ in range(4):
            P = S_hat.copy()
            P[prob.rows, prob.cols] = st.read("P")
            st.step(params.w_seq)
            want = masked_step(P, S_hat, mask, D, Q, params, w_seq=params.w_seq)
            err = np.abs(st.read("S") - want[prob.rows, prob.cols]).max()
            assert err < TOL, f"max abs error {err:.3g}"
            st.commit()
    finally:
        st.close()


# --- descriptors -------------------------------------------------------------------------------

def unit(X):
    X = np.asarray(X, dtype=np.float64)
    return (X / np.linalg.norm(X, axis=1, keepdims=True)).astype(np.float32)


def descriptors(M, N, d, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((M, d)), rng.standard_normal((N, d))


@pytest.mark.parametrize("sides", ["pairs", "lowrank"])
@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("M,N,d,K", [(37, 53, 12, 3), (7, 9, 5, 1), (61, 43, 20, 60), (2, 5, 3, 4)])
def test_descriptors_match_reference(cl_handle, M, N, d, K, method, mode, sides):
    Xd, Xq = descriptors(M, N, d, seed=M + d)
    params = Params(method=method, max_iter=3, tol=0, **MODES[mode])
    kind, value = resolve_candidates(K, M, N)
    prob = cand.build_descriptors(cl_handle, unit(Xd), unit(Xq), kind, value, params, block=8,
                                  sides=sides)
    assert all(s.kind == sides for s in (prob.db, prob.q))
    dev = cand.run_problem(cl_handle, prob, params)
    ref = prcl.optimize_descriptors(Xd, Xq, params, backend="numpy", candidates=K)
    compare(dev, ref, method)


@pytest.mark.parametrize("enhance", [None, "contrast", "seqslam"])
@pytest.mark.parametrize("method", ["mul", "min"])
def test_descriptors_entry_point(cl_handle, method, enhance):
    Xd, Xq = descriptors(45, 39, 24, seed=5)
    kw = dict(method=method, max_iter=3, tol=0, candidates=4, enhance=enhance)
    dev = prcl.optimize_descriptors(Xd, Xq, **kw)
    ref = prcl.optimize_descriptors(Xd, Xq, backend="numpy", **kw)
    compare(dev, ref, method)
    assert "candidates" in dev.device


@pytest.mark.parametrize("method", ["mul", "min"])
def test_descriptors_equal_dense_inputs(cl_handle, method):
    """From descriptors (low-rank frozen sums, one GEMM pass) as from their similarity matrices."""
    Xd, Xq = descriptors(50, 44, 16, seed=6)
    A, B = unit(Xd), unit(Xq)
    kw = dict(method=method, max_iter=3, tol=0, candidates=5)
    a = prcl.optimize_descriptors(Xd, Xq, **kw)
    b = prcl.optimize(A @ B.T, A @ A.T, B @ B.T, **kw)
    c = prcl.optimize_descriptors(Xd, Xq, mode="dense", **kw)
    compare(a, b, method)
    np.testing.assert_allclose(b.values, c.values, atol=1e-6)


def test_descriptor_lists_and_k_at_least_m(cl_handle):
    Xd, Xq = descriptors(20, 24, 8, seed=7)
    lists = np.tile(np.array([[3, -1, 0, 19]]), (24, 1))
    for cands in (lists, 20, 25):
        kw = dict(method="mul", max_iter=3, tol=0, candidates=cands)
        compare(prcl.optimize_descriptors(Xd, Xq, **kw),
                prcl.optimize_descriptors(Xd, Xq, backend="numpy", **kw), "mul")


# --- bad input -----------------------------------------------------------------------------------

def test_bad_input(cl_handle):
    S, S_db, S_q = random_problem(8, 6, seed=1)
    Xd, Xq = descriptors(8, 6, 4)
    # False and None are dense ICM (no candidates), "auto" the defaults' choice by size
    assert not hasattr(prcl.optimize(S, S_db, S_q, candidates=False), "indptr")
    for bad in (0, -1, 1.5, "many", [[0, 8]] * 6, [[1, 1]] * 6, [[0]] * 5, np.zeros((6, 2))):
        with pytest.raises(InputError):
            prcl.optimize(S, S_db, S_q, candidates=bad)
        with pytest.raises(InputError):
            prcl.optimize_descriptors(Xd, Xq, candidates=bad)
    with pytest.raises(InputError, match="storage"):
        prcl.optimize(S, S_db, S_q, candidates=3, storage="half")
    with pytest.raises(InputError, match="unknown parameter"):
        prcl.optimize(S, S_db, S_q, candidates=3, methd="min")
    with pytest.raises(InputError, match="sides"):
        cand.build_descriptors(cl_handle, unit(Xd), unit(Xq), "k", 2, Params(), sides="dense")


def test_memory_is_checked_up_front(cl_handle, monkeypatch):
    from prcl.errors import DeviceMemoryError
    S, S_db, S_q = random_problem(20, 18, seed=2)
    params = Params()
    prob = cand.build_dense(cl_handle, S, S_db, S_q, "k", 3, params)
    need = cand.stepper_bytes(prob, params)
    assert need > 4 * prob.nnz * 30
    monkeypatch.setattr(cand.stepper, "available_host_memory", lambda: need // 2)
    if cl_handle.is_cpu:
        with pytest.raises(DeviceMemoryError, match="fewer candidates"):
            cand.CandidateStepper(cl_handle, prob, params)


@pytest.mark.parametrize("causal", [False, True])
def test_scalar_pass_kernels(cl_handle, causal):
    """The pass's one-column-per-work-item form (GPUs: vec=1), tested on PoCL."""
    S, S_db, S_q = random_problem(33, 47, seed=20)
    Xd, Xq = descriptors(33, 47, 10, seed=1)
    A = (Xd / np.linalg.norm(Xd, axis=1)[:, None]).astype(np.float32)
    B = (Xq / np.linalg.norm(Xq, axis=1)[:, None]).astype(np.float32)
    for method in ("mul", "min"):
        params = prcl.Params(method=method, max_iter=3, tol=0, causal=causal)
        prob = cand.build_dense(cl_handle, S, S_db, S_q, "k", 3, params, vec=1)
        compare(cand.run_problem(cl_handle, prob, params),
                prcl.optimize(S, S_db, S_q, params, backend="numpy", candidates=3), method)
        prob = cand.build_descriptors(cl_handle, A, B, "k", 3, params, vec=1)
        compare(cand.run_problem(cl_handle, prob, params),
                prcl.optimize(A @ B.T, A @ A.T, B @ B.T, params, backend="numpy", candidates=3),
                method)


def test_gram_range_is_the_min_max_of_the_gram_matrix(cl_handle, monkeypatch):
    X = unit(np.random.default_rng(4).standard_normal((300, 7)))
    G = X @ X.T
    assert cand.gram_range(cl_handle, X) == (float(G.min()), float(G.max()))
    monkeypatch.setattr(cand.descriptor_inputs, "BLOCK_FLOATS", 300 * 16)  # blocks of 16 rows
    lo, hi = cand.gram_range(cl_handle, X)
    assert lo == pytest.approx(float(G.min()), abs=1e-6) and hi == pytest.approx(float(G.max()), abs=1e-6)


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("db", [True, False])
def test_query_side_in_parts(cl_handle, monkeypatch, method, db):
    """Hub rows (a row among many queries' candidates): pair weights for the short rows, the
    descriptors for the long ones, as the reference."""
    rng = np.random.default_rng(8)
    M, N, d = 30, 60, 6
    Xd, Xq = rng.standard_normal((M, d)), rng.standard_normal((N, d))
    lists = np.stack([rng.choice(np.arange(1, M), size=3, replace=False) for _ in range(N)])
    lists[: N // 2, 0] = 0                       # row 0 is a candidate of half the queries
    monkeypatch.setattr(cand.descriptor_inputs, "PAIR_BYTES", 4 * 900)
    params = Params(method=method, max_iter=3, tol=0, w_loop_db=1.0 if db else 0.0,
                    w_excl_db=20.0 if db else 0.0)
    kind, value = resolve_candidates(lists, M, N)
    prob = cand.build_descriptors(cl_handle, unit(Xd), unit(Xq), kind, value, params)
    assert prob.q_parts is not None and [p.kind for p in prob.q_parts] == ["pairs", "lowrank"]
    assert (prob.db is not None) == db
    dev = cand.run_problem(cl_handle, prob, params)
    ref = prcl.optimize_descriptors(Xd, Xq, params, backend="numpy", candidates=lists)
    compare(dev, ref, method)


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("M,N,d,K", [(37, 53, 12, 3), (61, 43, 20, 60), (2, 5, 3, 4)])
def test_mul_exclusion_from_the_third_moments(cl_handle, M, N, d, K, mode):
    """moment="tensor" (prcl.icm.moments, chosen where cheaper: 100k) gives the reference's
    result, as the pass's accumulations do; only the exclusion constants differ between them."""
    Xd, Xq = descriptors(M, N, d, seed=M + 2 * d)
    params = Params(method="mul", max_iter=3, tol=0, **MODES[mode])
    kind, value = resolve_candidates(K, M, N)
    probs = {m: cand.build_descriptors(cl_handle, unit(Xd), unit(Xq), kind, value, params,
                                       block=8, moment=m) for m in ("tensor", "accumulate")}
    assert "pass: third moments" in probs["tensor"].timings
    assert "pass: third moments" not in probs["accumulate"].timings
    np.testing.assert_allclose(probs["tensor"].dbase, probs["accumulate"].dbase, rtol=2e-5, atol=2e-5)
    np.testing.assert_array_equal(probs["tensor"].nbase, probs["accumulate"].nbase)
    ref = prcl.optimize_descriptors(Xd, Xq, params, backend="numpy", candidates=K)
    compare(cand.run_problem(cl_handle, probs["tensor"], params), ref, "mul")


def test_moment_route_choice():
    assert cand.tensor_cheaper(100_000, 100_000, 256)      # 2 e^3 (M + N) < 4 M N e
    assert not cand.tensor_cheaper(27_600, 27_600, 256)
    assert not cand.tensor_cheaper(10 ** 6, 10 ** 6, 4096)
    with pytest.raises(InputError, match="moment must be one of"):
        cand.build_descriptors(None, unit(np.ones((3, 2))), unit(np.ones((3, 2))), "k", 1,
                               Params(), moment="x")
