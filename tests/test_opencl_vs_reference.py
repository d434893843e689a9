"""The OpenCL path against the float64 numpy reference, for every factor combination.

Tolerance (float32 device vs float64 reference): max abs error < 2e-4 after 3 iterations.

`min` is discontinuous: float32 and float64 iterates can decide a strict comparison of nearly
equal values differently. Two tests cover it:
- test_min_step_exact: each step is checked with the reference deciding on the *same* float32
  iterate the device used, so every node must agree within 2e-4 (no exceptions allowed);
- the end-to-end runs allow at most MIN_FLIP_FRACTION of the nodes to differ by more than 2e-4.
"""
import itertools

import numpy as np
import pytest

import prcl
from prcl import reference
from prcl.icm.dense import opencl_stepper
from prcl.icm.loop import run_stepper
from prcl.params import make_params
from prcl.validate import check_inputs

from conftest import random_problem

TOL = 2e-4
MIN_FLIP_FRACTION = 2e-3

# primes, 1 off the register-block multiples (8), smaller than a block, single rows/columns
SIZES = [(37, 53), (64, 17), (129, 130), (63, 65), (7, 9), (1, 23), (23, 1)]
SIDES = {"both": (True, True), "db": (True, False), "q": (False, True), "none": (False, False)}
SEQ_MODES = {"seq": dict(seq=True), "causal": dict(seq=True, causal=True), "noseq": dict(seq=False)}


def _cases():
    for (M, N), side, method, mode in itertools.product(SIZES, SIDES, ("mul", "min"), SEQ_MODES):
        db, q = SIDES[side]
        if (db and M < 2) or (q and N < 2):
            continue
        yield pytest.param(M, N, side, method, mode, id=f"{M}x{N}-{side}-{method}-{mode}")


def _compare(a, b, method):
    err = np.abs(a.astype(np.float64) - b)
    assert np.all(np.isfinite(a))
    if method == "mul":
        assert err.max() < TOL, f"max abs error {err.max():.3g}"
    else:
        frac = np.mean(err > TOL)
        assert frac <= MIN_FLIP_FRACTION, f"{frac:.4f} of nodes differ (max {err.max():.3g})"


@pytest.mark.parametrize("M,N,side,method,mode", list(_cases()))
def test_three_iterations_match_reference(cl_handle, M, N, side, method, mode):
    db, q = SIDES[side]
    S, S_db, S_q = random_problem(M, N, seed=M * 1000 + N, db=db, q=q)
    kw = dict(method=method, max_iter=3, tol=0, **SEQ_MODES[mode])
    dev = prcl.optimize(S, S_db, S_q, **kw, preset="paper")
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw, preset="paper")
    assert dev.S.dtype == np.float32 and dev.S.shape == (M, N)
    assert (dev.iterations, dev.backoffs, dev.w_seq) == (ref.iterations, ref.backoffs, ref.w_seq)
    _compare(dev.S, ref.S.astype(np.float64), method)


@pytest.mark.parametrize("target", ["sum", "mean"])
@pytest.mark.parametrize("M,N", [(37, 53), (129, 130)])
def test_seq_target_matches_reference(cl_handle, M, N, target):
    S, S_db, S_q = random_problem(M, N, seed=7)
    kw = dict(method="mul", max_iter=3, tol=0, seq_target=target)
    dev = prcl.optimize(S, S_db, S_q, **kw, preset="paper")
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw, preset="paper")
    _compare(dev.S, ref.S, "mul")


@pytest.mark.parametrize("side", list(SIDES))
@pytest.mark.parametrize("M,N", [(37, 53), (129, 130), (64, 17)])
def test_min_step_exact(cl_handle, M, N, side):
    """Every `min` step, with the reference deciding on the device's own float32 iterate."""
    db, q = SIDES[side]
    S, S_db, S_q = random_problem(M, N, seed=11, db=db, q=q)
    params = make_params(method="min", causal=False)
    S, S_db, S_q, _, _ = check_inputs(S, S_db, S_q)
    st = opencl_stepper(S, S_db, S_q, params)
    D = reference.normalize(S_db) if db else None
    Q = reference.normalize(S_q) if q else None
    S_hat = reference.normalize(S)
    try:
        st.reset()
        for _ in range(4):
            P = st.read("P").astype(np.float64)
            st.step(params.w_seq)
            got = st.read("S")
            want = reference.icm_step(P, S_hat, D, Q, method="min", w_seq=params.w_seq)
            err = np.abs(got - want).max()
            assert err < TOL, f"max abs error {err:.3g}"
            st.commit()
    finally:
        st.close()


def test_stepper_delta_is_max_abs_change(cl_handle):
    S, S_db, S_q = random_problem(45, 38, seed=3)
    params = make_params(method="mul")
    st = opencl_stepper(*check_inputs(S, S_db, S_q)[:3], params)
    try:
        st.reset()
        P = st.read("P")
        delta = st.step(params.w_seq)
        S1 = st.read("S")
        assert delta == pytest.approx(float(np.abs(S1 - P).max()), rel=0, abs=0)
    finally:
        st.close()


@pytest.mark.parametrize("path", ["opencl", "blas"])
@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("M,N", [(37, 53), (129, 130), (17, 2)])
def test_every_reduce_path_matches_reference(cl_handle, path, method, M, N):
    S, S_db, S_q = random_problem(M, N, seed=21)
    kw = dict(method=method, max_iter=3, tol=0)
    dev = prcl.optimize(S, S_db, S_q, path=path, **kw, preset="paper")
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw, preset="paper")
    assert path in dev.device
    _compare(dev.S, ref.S, method)


@pytest.mark.parametrize("vec", [1, 4, 16])
@pytest.mark.parametrize("causal", [False, True])
def test_update_kernel_widths_match_reference(cl_handle, vec, causal):
    """The update's node-per-work-item form (GPUs) and other vector widths, tested on PoCL."""
    for M, N in ((64, 65), (23, 40), (5, 3)):
        S, S_db, S_q = random_problem(M, N, seed=M + N)
        kw = dict(method="mul", max_iter=3, tol=0, causal=causal)
        st = opencl_stepper(S, S_db, S_q, make_params(**kw), cols=vec)
        assert st.cols == vec
        dev = run_stepper(st, st.params, None, "opencl", "", 0.0)
        ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw, preset="paper")
        _compare(dev.S, ref.S, "mul")
