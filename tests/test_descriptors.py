"""Descriptor-space mode (prcl.optimize_descriptors): exact against the dense sums and the dense path.

One-step tests feed the same float32 iterate P to the low-rank reducer and to a float64 oracle
built from the dense normalised Gram matrices, so the `min` branch decisions are identical and
the comparison can be tight. Whole runs are compared with mode="dense" (prcl.optimize on the
cosine similarities); there the `min` method may flip near-ties, within a stated fraction.
"""
import itertools

import numpy as np
import pytest

import prcl
from prcl.device import get_handle
from prcl.icm import descriptors as desc
from prcl.icm.loop import run_stepper
from prcl.icm.lowrank import LowRankReducer, scan_defines
from prcl.icm.update import LowRankStepper
from prcl.errors import InputError
from prcl.validate import descriptor_pair
from prcl.params import make_params

from conftest import call_reducer, load_dataset


def unit(X):
    X = np.asarray(X, dtype=np.float32)
    return (X / np.linalg.norm(X.astype(np.float64), axis=1)[:, None]).astype(np.float32)


def descriptors(M, N, d, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((M, d)).astype(np.float32), rng.standard_normal((N, d)).astype(np.float32)


def oracle_sums(P, S_hat, A, B, params):
    """num = -b/2 and den = a of the prior and intra-set factors (SPEC 2) in float64, from the
    dense normalised Gram matrices of the unit descriptors A, B (the dense path's D and Q)."""
    P = P.astype(np.float64)
    M, N = P.shape
    num = S_hat.astype(np.float64).copy()
    den = np.ones((M, N))
    for X, w_loop, w_excl, along_rows in ((A, params.w_loop_db, params.w_excl_db, False),
                                          (B, params.w_loop_q, params.w_excl_q, True)):
        G = X.astype(np.float64) @ X.astype(np.float64).T
        D = (G - G.min()) / (G.max() - G.min()) if params.normalize else G
        n = D.shape[0]
        D0 = D.copy()
        np.fill_diagonal(D0, 0.0)
        W = (1.0 - D) * (1.0 - np.eye(n))
        Pv = P.T if along_rows else P              # columns of Pv are the segments
        loop = D0 @ Pv
        if params.method == "mul":
            excl = W @ Pv ** 2
        else:
            excl = np.empty_like(Pv)
            for j in range(Pv.shape[1]):
                greater = Pv[:, j][:, None] < Pv[:, j][None, :]
                excl[:, j] = (W * greater).sum(axis=1)
        rowsum = D0.sum(axis=1)
        c_loop, c_excl = w_loop / (n - 1), w_excl / (n - 1)
        if along_rows:
            loop, excl = loop.T, excl.T
            a_loop = c_loop * rowsum[None, :]
        else:
            a_loop = c_loop * rowsum[:, None]
        num += c_loop * loop
        den += a_loop + c_excl * excl
    return num, den


def reducer_sums(handle, P, S_hat, A, B, params, **kw):
    """num, den of one LowRankReducer call on the device."""
    M, N = P.shape
    db = desc.Side(A, "X_db", params.w_loop_db, params.w_excl_db, params.normalize)
    q = desc.Side(B, "X_q", params.w_loop_q, params.w_excl_q, params.normalize)
    red = LowRankReducer(handle, db, q, params, **kw)
    return [x.astype(np.float64) for x in call_reducer(handle, red, P, S_hat)]


def check_step(handle, P, A, B, params, rtol=2e-5, **kw):
    S_hat = np.asarray(A @ B.T, dtype=np.float64)
    if params.normalize:
        S_hat = (S_hat - S_hat.min()) / (S_hat.max() - S_hat.min())
    num, den = reducer_sums(handle, P, S_hat, A, B, params, **kw)
    num_ref, den_ref = oracle_sums(P, S_hat, A, B, params)
    scale_n = np.abs(num_ref).max()
    scale_d = np.abs(den_ref).max()
    assert np.abs(num - num_ref).max() <= rtol * scale_n, np.abs(num - num_ref).max()
    assert np.abs(den - den_ref).max() <= rtol * scale_d, np.abs(den - den_ref).max()


# ----------------------------------------------------------------------------------------------
# one step: the algebra, exactly (float32 against float64)

@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("M,N,d", [(37, 29, 5), (23, 31, 64), (70, 66, 16)])
@pytest.mark.parametrize("normalize", [True, False])
def test_one_step_matches_dense_sums(cl_handle, method, M, N, d, normalize):
    """d below and above M and N; normalize=False means D = X X^T unscaled, as in optimize."""
    Xd, Xq = descriptors(M, N, d, seed=M + d)
    A, B = unit(Xd), unit(Xq)
    rng = np.random.default_rng(1)
    P = rng.random((M, N)).astype(np.float32)
    params = make_params(method=method, normalize=normalize, w_loop_db=0.7, w_excl_db=13.0,
                         w_loop_q=1.3, w_excl_q=27.0)
    check_step(cl_handle, P, A, B, params)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_one_step_small_blocks_and_chunks(cl_handle, method):
    """Several row blocks, several key chunks per side: the blocking is invisible."""
    Xd, Xq = descriptors(53, 41, 12, seed=3)
    A, B = unit(Xd), unit(Xq)
    P = np.random.default_rng(2).random((53, 41)).astype(np.float32)
    check_step(cl_handle, P, A, B, make_params(method=method), block_floats=41 * 7, key_chunk=53 * 3)


def test_ties_in_p_are_strict(cl_handle):
    """Massively repeated P values (multiples of 1/8, signed zeros): ties add nothing."""
    Xd, Xq = descriptors(40, 36, 9, seed=5)
    A, B = unit(Xd), unit(Xq)
    rng = np.random.default_rng(4)
    P = (rng.integers(0, 9, size=(40, 36)) / 8.0).astype(np.float32)
    P[P == 0] = -0.0                          # -0.0 and +0.0 are equal: one tie group
    P[::3, ::2] = 0.0
    check_step(cl_handle, P, A, B, make_params(method="min"), key_chunk=40 * 5)
    check_step(cl_handle, P, A, B, make_params(method="mul"))


@pytest.mark.parametrize("prefetch", [0, 1, 8])
def test_min_scan_with_and_without_prefetch(cl_handle, monkeypatch, prefetch):
    """The scan's row prefetch (PoCL CPU devices) changes no arithmetic: with it off (as on
    other devices), at 1 (every row) and at the default, the step matches the dense sums, ties
    included (also a segment shorter than the prefetch distance: 7 x 5)."""
    if prefetch:
        assert scan_defines(cl_handle, 4, prefetch).get("PRCL_PREFETCH") == (
            prefetch if cl_handle.is_pocl and cl_handle.is_cpu else None)
    assert "PRCL_PREFETCH" not in scan_defines(cl_handle, 4, 0)
    for M, N, d in ((53, 41, 12), (7, 5, 3)):
        Xd, Xq = descriptors(M, N, d, seed=M)
        A, B = unit(Xd), unit(Xq)
        rng = np.random.default_rng(5)
        P = (rng.integers(0, 9, size=(M, N)) / 8.0).astype(np.float32)
        check_step(cl_handle, P, A, B, make_params(method="min"), key_chunk=M * 3,
                   prefetch=prefetch)


def test_duplicated_descriptors(cl_handle):
    """Duplicated database and query descriptors: ties in S_hat (whole equal rows / columns)."""
    Xd, Xq = descriptors(30, 26, 7, seed=6)
    Xd[10:20] = Xd[0:10]
    Xq[5:13] = Xq[13:21]
    A, B = unit(Xd), unit(Xq)
    S = (A @ B.T).astype(np.float64)
    P = ((S - S.min()) / (S.max() - S.min())).astype(np.float32)
    assert len(np.unique(P[:, 0])) < P.shape[0]        # the test does contain ties
    for method in ("min", "mul"):
        check_step(cl_handle, P, A, B, make_params(method=method))


# ----------------------------------------------------------------------------------------------
# lo / hi pass

def test_gram_range_blocked():
    Xd, _ = descriptors(50, 2, 6, seed=7)
    A = unit(Xd)
    G = A @ A.T
    for block in (1, 7, 50, 1024):
        lo, hi = desc.gram_range(A, block=block)
        assert lo == pytest.approx(float(G.min()), abs=1e-6)
        assert hi == pytest.approx(float(G.max()), abs=1e-6)
    # the diagonal counts: with all-positive descriptors the maximum is on it
    B = unit(np.abs(Xd))
    lo, hi = desc.gram_range(B, block=7)
    assert hi == pytest.approx(1.0, abs=1e-6) and lo < hi


def test_reduce_rank_keeps_the_gram_matrix():
    Xd, _ = descriptors(12, 2, 40, seed=16)
    A = unit(Xd)
    R = desc.reduce_rank(A)
    assert R.shape == (12, 12)
    np.testing.assert_allclose(R @ R.T, A @ A.T, atol=1e-6)
    s = desc.Side(A, "X_db", 1.0, 20.0, True)
    assert s.d == 12


def test_side_constants():
    Xd, _ = descriptors(19, 2, 4, seed=8)
    A = unit(Xd)
    s = desc.Side(A, "X_db", 1.0, 20.0, True)
    G = A.astype(np.float64) @ A.astype(np.float64).T
    D = (G - G.min()) / (G.max() - G.min())
    np.testing.assert_allclose(s.g, np.diag(D), atol=1e-6)
    np.testing.assert_allclose(s.rowsum, D.sum(axis=1) - np.diag(D), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# whole runs against the dense path

FACTORS = list(itertools.product((0.0, 1.0), (0.0, 20.0), (0.0, 1.0), (0.0, 20.0)))


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("seq", [True, False])
def test_every_factor_combination_equals_dense(method, seq):
    Xd, Xq = descriptors(34, 30, 6, seed=9)
    worst, flips = 0.0, 0.0
    for w_loop_db, w_excl_db, w_loop_q, w_excl_q in FACTORS:
        kw = dict(method=method, seq=seq, w_loop_db=w_loop_db, w_excl_db=w_excl_db,
                  w_loop_q=w_loop_q, w_excl_q=w_excl_q, max_iter=3, tol=0.0)
        a = prcl.optimize_descriptors(Xd, Xq, **kw, preset="paper")
        b = prcl.optimize_descriptors(Xd, Xq, mode="dense", **kw, preset="paper")
        assert a.iterations == b.iterations and a.backoffs == b.backoffs
        diff = np.abs(a.S - b.S)
        worst = max(worst, float(diff.max()))
        flips = max(flips, float((diff > 2e-4).mean()))
    if method == "mul":
        assert worst < 2e-4
    else:
        assert flips <= 0.01          # near-tie flips of the strict comparison only


@pytest.mark.parametrize("method", ["mul", "min"])
def test_first_iteration_equals_dense(method):
    """One iteration from S_hat: no accumulated drift, so min agrees as tightly as mul."""
    Xd, Xq = descriptors(60, 52, 100, seed=10)
    a = prcl.optimize_descriptors(Xd, Xq, method=method, max_iter=1, preset="paper")
    b = prcl.optimize_descriptors(Xd, Xq, method=method, max_iter=1, mode="dense", preset="paper")
    assert np.abs(a.S - b.S).max() < 1e-5


def test_normalize_false_equals_dense():
    Xd, Xq = descriptors(30, 28, 8, seed=11)
    Xd = np.abs(Xd)                     # cosines in [0, 1]: used as given without min-max
    Xq = np.abs(Xq)
    for method in ("mul", "min"):
        kw = dict(method=method, normalize=False, max_iter=3, tol=0.0)
        a = prcl.optimize_descriptors(Xd, Xq, **kw, preset="paper")
        b = prcl.optimize_descriptors(Xd, Xq, mode="dense", **kw, preset="paper")
        assert np.abs(a.S - b.S).max() < 2e-4


def test_result_fields_and_numpy_backend():
    Xd, Xq = descriptors(20, 18, 5, seed=12)
    r = prcl.optimize_descriptors(Xd, Xq, max_iter=4, tol=0.0, preset="paper")
    assert isinstance(r, prcl.Result) and r.S.dtype == np.float32 and r.S.shape == (20, 18)
    assert r.backend == "opencl" and r.iterations == 4 and r.params["method"] == "mul"
    ref = prcl.optimize_descriptors(Xd, Xq, max_iter=4, tol=0.0, backend="numpy", preset="paper")
    assert np.abs(r.S - ref.S).max() < 2e-4


def test_similarities_unchanged_api():
    Xd, Xq = descriptors(9, 7, 3, seed=13)
    S, S_db, S_q = desc.similarities(Xd, Xq)
    A, B = unit(Xd), unit(Xq)
    np.testing.assert_allclose(S, A @ B.T, atol=1e-6)
    np.testing.assert_allclose(S_db, A @ A.T, atol=1e-6)
    np.testing.assert_allclose(S_q, B @ B.T, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# errors

@pytest.mark.parametrize("make, match", [
    (lambda a, b: (np.vstack([a, np.zeros((1, a.shape[1]))]), b), "X_db has 1 all-zero"),
    (lambda a, b: (a, b[:, :-1]), "same descriptor length"),
    (lambda a, b: (a, np.where(np.arange(b.size).reshape(b.shape) == 5, np.nan, b)), "X_q has 1 non-finite"),
    (lambda a, b: (a[:1], b), "X_db needs M >= 2"),
    (lambda a, b: (a, b[:1]), "X_q needs N >= 2"),
    (lambda a, b: (np.ones_like(a), b), "X_db X_db\\^T is constant"),
    (lambda a, b: (a[:, 0], b), "X_db must be a 2-D matrix"),
    (lambda a, b: (a.astype(complex), b), "X_db must hold real numbers"),
])
def test_bad_input_names_the_problem(make, match):
    Xd, Xq = descriptors(8, 6, 4, seed=14)
    X_db, X_q = make(Xd, Xq)
    with pytest.raises(InputError, match=match):
        prcl.optimize_descriptors(X_db, X_q, preset="paper")


def test_bad_mode_and_params():
    Xd, Xq = descriptors(8, 6, 4, seed=15)
    with pytest.raises(InputError, match="mode must be one of"):
        prcl.optimize_descriptors(Xd, Xq, mode="sparse", preset="paper")
    with pytest.raises(InputError, match="method must be one of"):
        prcl.optimize_descriptors(Xd, Xq, method="max", preset="paper")


def test_memory_estimate_never_quadratic():
    """Memory grows with M N and (M + N) d only: a 10^6 x 4 problem stays small."""
    M, N, d = 10 ** 6, 4, 64
    for method in ("mul", "min"):
        est = desc.estimate_bytes(M, N, d, method)
        assert est["device"] + est["host"] < 4 * (30 * M * N + 12 * (M + N) * (d + 8)) + 2 ** 26
        assert est["device"] + est["host"] < 4 * M * M / 1000


def test_no_quadratic_host_allocation():
    """A 6000 x 16 run: M^2 floats would be 144 MB; the run's host peak stays far below."""
    import tracemalloc
    Xd, Xq = descriptors(6000, 16, 8, seed=17)
    tracemalloc.start()
    try:
        prcl.optimize_descriptors(Xd, Xq, max_iter=2, tol=0.0, preset="paper")
        prcl.optimize_descriptors(Xd, Xq, method="min", max_iter=2, tol=0.0, preset="paper")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 40e6, peak


def test_too_big_for_the_device_is_a_clear_error(cl_handle):
    from prcl.errors import DeviceMemoryError
    with pytest.raises(DeviceMemoryError, match="GiB"):
        desc._check_memory(cl_handle, 10 ** 6, 10 ** 5, 128, "mul")


# ----------------------------------------------------------------------------------------------
# real data

@pytest.fixture(scope="module")
def nordland():
    return load_dataset("nordland357_spring__winter")


def test_nordland_matrices_are_descriptor_cosines(nordland):
    S, S_db, S_q = desc.similarities(nordland["D_db"], nordland["D_q"])
    assert np.abs(S - nordland["S"]).max() < 1e-4
    assert np.abs(S_db - nordland["S_db"]).max() < 1e-4
    assert np.abs(S_q - nordland["S_q"]).max() < 1e-4


@pytest.mark.parametrize("method, max_iter", [("mul", 200), ("min", 40)])
def test_nordland_ap_equals_dense(nordland, method, max_iter):
    """mul to convergence; min (which needs ~200 iterations) for the first 40 of both runs.
    d = 2048 > M: each side runs on its exact rank-357 factor (reduce_rank)."""
    kw = dict(method=method, max_iter=max_iter)
    a = prcl.optimize_descriptors(nordland["D_db"], nordland["D_q"], **kw, preset="paper")
    b = prcl.optimize(nordland["S"], nordland["S_db"], nordland["S_q"], **kw, preset="paper")
    ap_a = prcl.metrics.average_precision(a.S, nordland["GThard"], nordland["GTsoft"])
    ap_b = prcl.metrics.average_precision(b.S, nordland["GThard"], nordland["GTsoft"])
    raw = prcl.metrics.average_precision(nordland["S"], nordland["GThard"], nordland["GTsoft"])
    assert a.iterations == b.iterations and a.converged == b.converged
    if method == "mul":
        assert a.converged and np.abs(a.S - b.S).max() < 1e-4
    assert abs(ap_a - ap_b) < 1e-3
    assert ap_a > raw + 0.05                 # and the optimisation does help on real data


# ----------------------------------------------------------------------------------------------
# the panel layout (LowRankStepper): whole-matrix GEMMs, S_hat in the num GEMM, the elementwise
# terms in the update kernel (kernels/update.cl, PRCL_LOWRANK)

def run_layout(Xd, Xq, layout="panel", square="opencl", progress=None, **kw):
    """A whole descriptor-mode run (as optimize_descriptors) with the stepper's layout / square
    options, which only benchmarks and tests choose."""
    params = make_params(**kw)
    h = get_handle(None)
    A, B = descriptor_pair(Xd, Xq)
    st = desc.descriptor_stepper(h, A, B, params, layout=layout, square=square)
    return run_stepper(st, params, progress, "opencl", h.description, 0.0)


def panel_stepper(handle, A, B, params, stored=False, **kw):
    """A LowRankStepper as optimize_descriptors builds it (stored=True: S_hat in a buffer)."""
    from prcl.memory import device_matrix
    db = desc.Side(A, "X_db", params.w_loop_db, params.w_excl_db, params.normalize)
    q = desc.Side(B, "X_q", params.w_loop_q, params.w_excl_q, params.normalize)
    shat = device_matrix(handle, desc.similarity_matrix(A, B, params.normalize)) if stored else None
    factor = None if stored else desc.shat_factor(A, B, params.normalize)
    red = LowRankReducer(handle, db, q, params, fused=True, shat_factor=factor, **kw)
    return LowRankStepper(handle, red, params, shat=shat)


def dense_oracle_step(P, A, B, params, w_seq):
    """SPEC 2 in float64 (prcl.reference.icm_step) on the dense normalised matrices."""
    from prcl import reference
    A64, B64 = A.astype(np.float64), B.astype(np.float64)
    S, G_db, G_q = A64 @ B64.T, A64 @ A64.T, B64 @ B64.T
    if params.normalize:
        S, G_db, G_q = (reference.normalize(X) for X in (S, G_db, G_q))
    return reference.icm_step(P, S, G_db, G_q, method=params.method, w_loop_db=params.w_loop_db,
                              w_excl_db=params.w_excl_db, w_loop_q=params.w_loop_q,
                              w_excl_q=params.w_excl_q, w_seq=w_seq, seq=w_seq > 0), S


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("M,N,d,stored", [(37, 29, 5, False), (23, 41, 64, True), (70, 66, 16, False),
                                          (53, 17, 9, True)])
@pytest.mark.parametrize("normalize", [True, False])
def test_panel_step_matches_the_dense_update(cl_handle, method, M, N, d, stored, normalize):
    """One update s = F(P) of the fused stepper against the float64 oracle, from the same
    float32 iterate (same `min` branches); seq on and off; S_hat folded or stored; d > M runs on
    the rank-reduced database side (then S_hat must be stored)."""
    Xd, Xq = descriptors(M, N, d, seed=M + N + d)
    A, B = unit(Xd), unit(Xq)
    if not normalize:
        A, B = unit(np.abs(Xd)), unit(np.abs(Xq))
    params = make_params(method=method, normalize=normalize, w_loop_db=0.7, w_excl_db=13.0,
                         w_loop_q=1.3, w_excl_q=27.0)
    st = panel_stepper(cl_handle, A, B, params, stored=stored or d > M)
    try:
        st.reset()
        P0 = st.read("P")
        P = np.random.default_rng(3).random((M, N)).astype(np.float32)
        for w in (0.0, 0.4):
            st.load(P)
            delta = st.step(w)
            got = st.read("S").astype(np.float64)
            want, S_hat = dense_oracle_step(P, A, B, params, w)
            assert np.abs(got - want).max() <= 2e-5 * max(1.0, np.abs(want).max())
            assert delta == pytest.approx(np.abs(want - P).max(), abs=2e-5)
        np.testing.assert_allclose(P0, S_hat, atol=2e-6)        # reset: P = S_hat
    finally:
        st.close()


@pytest.mark.parametrize("square", ["opencl", "numpy", "threads"])
def test_panel_square_paths_agree(cl_handle, square):
    Xd, Xq = descriptors(45, 38, 7, seed=21)
    A, B = unit(Xd), unit(Xq)
    params = make_params(method="mul")
    P = np.random.default_rng(4).random((45, 38)).astype(np.float32)
    st = panel_stepper(cl_handle, A, B, params, square=square, threads=2)
    try:
        st.load(P)
        st.step(0.5)
        got = st.read("S").astype(np.float64)
    finally:
        st.close()
    want, _ = dense_oracle_step(P, A, B, params, 0.5)
    assert np.abs(got - want).max() <= 2e-5


@pytest.mark.parametrize("method", ["mul", "min"])
def test_layouts_agree_on_whole_runs(method):
    Xd, Xq = descriptors(61, 43, 11, seed=22)
    kw = dict(method=method, max_iter=4, tol=0.0)
    runs = {layout: run_layout(Xd, Xq, layout=layout, **kw) for layout in desc.LAYOUTS}
    np.testing.assert_array_equal(runs["panel"].S, prcl.optimize_descriptors(Xd, Xq, **kw, preset="paper").S)
    diff = np.abs(runs["panel"].S - runs["blocks"].S)
    if method == "mul":
        assert diff.max() < 2e-5
    else:
        assert (diff > 2e-4).mean() <= 0.01          # near-tie flips only


def test_panel_buffers_and_estimate(cl_handle):
    """Three M x N buffers (S_hat is a term of the num GEMM), four with accelerate=True, one
    more where S_hat is stored; estimate_bytes counts the same."""
    Xd, Xq = descriptors(30, 26, 6, seed=23)
    A, B = unit(Xd), unit(Xq)
    for acc, stored, n in ((False, False, 3), (True, False, 4), (False, True, 4), (True, True, 5)):
        params = make_params(accelerate=acc)
        st = panel_stepper(cl_handle, A, B, params, stored=stored)
        try:
            bufs = [b for b in (st.P, st.S, st.den, st.H, st.shat) if b is not None]
            assert len(bufs) == n and all(b.size == 4 * (30 * 26 + 16) for b in bufs)
        finally:
            st.close()
        est = desc.estimate_bytes(30, 26, 6, "mul", accelerate=acc, stored_shat=stored)
        assert est["device"] == n * 4 * (30 * 26 + 16) + 16 * (30 + 16)
    big = desc.estimate_bytes(27600, 27600, 256, "mul", accelerate=True)
    assert 11.0 < big["device"] / 2 ** 30 < 11.5 and big["host"] < 2 ** 30     # 4 x 3.05 GB


def test_enhance_and_rank_reduced_inputs_keep_s_hat_stored():
    """enhance= and d > M make S_hat a buffer of its own; the result still equals the dense mode."""
    Xd, Xq = descriptors(24, 28, 40, seed=24)        # d = 40 > M = 24: rank-reduced database side
    a = prcl.optimize_descriptors(Xd, Xq, max_iter=3, tol=0.0, preset="paper")
    b = prcl.optimize_descriptors(Xd, Xq, max_iter=3, tol=0.0, mode="dense", preset="paper")
    assert np.abs(a.S - b.S).max() < 2e-4
    Xd, Xq = descriptors(30, 34, 8, seed=25)
    a = prcl.optimize_descriptors(Xd, Xq, max_iter=3, tol=0.0, enhance="contrast", preset="paper")
    b = prcl.optimize_descriptors(Xd, Xq, max_iter=3, tol=0.0, enhance="contrast", mode="dense", preset="paper")
    assert np.abs(a.S - b.S).max() < 2e-4


def test_fused_extrapolation_equals_the_separate_passes():
    """accelerate=True, mul: omega S + (1 - omega) H and its square in one kernel at the next
    step (square="opencl") give the iterates of the separate extrapolate and square passes."""
    Xd, Xq = descriptors(57, 49, 10, seed=26)
    out = {}
    for square in ("opencl", "numpy"):
        trace = []
        r = run_layout(Xd, Xq, square=square, accelerate=True, max_iter=12, tol=0.0,
                       progress=lambda it, d, w, t=trace: t.append(d))
        out[square] = (r, trace)
    (a, ta), (b, tb) = out["opencl"], out["numpy"]
    np.testing.assert_allclose(ta, tb, rtol=1e-5, atol=1e-7)
    assert np.abs(a.S - b.S).max() < 1e-6 and len(ta) == 12


def test_reduce_rank_rank_deficient_falls_back_to_qr():
    """Duplicated descriptors: the Gram matrix is singular (no Cholesky factor); the QR factor
    still reproduces it."""
    Xd, _ = descriptors(10, 2, 30, seed=27)
    A = unit(np.vstack([Xd, Xd[:3]]))
    R = desc.reduce_rank(A)
    assert R.shape == (13, 13)
    np.testing.assert_allclose(R @ R.T, A @ A.T, atol=1e-6)
