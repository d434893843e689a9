"""Bad input at the API boundary: a PrclError subclass whose message names the argument."""
import warnings

import numpy as np
import pytest

import prcl
from prcl.errors import InputError, PrclError
from prcl.validate import AsymmetryWarning

from conftest import random_problem

def ok():
    return random_problem(6, 7, seed=0)


def call(backend, S=None, S_db=None, S_q=None, **kw):
    S0, D0, Q0 = ok()
    return prcl.optimize(S0 if S is None else S, D0 if S_db is None else S_db,
                         Q0 if S_q is None else S_q, backend=backend, **kw)


@pytest.mark.parametrize("arg,value,match", [
    ("S", np.zeros((6, 7, 1)), r"S must be a 2-D matrix, got 3-D"),
    ("S", np.zeros(7), r"S must be a 2-D matrix, got 1-D"),
    ("S", np.zeros((0, 7)), r"S is empty"),
    ("S", np.ones((6, 7), dtype=complex), r"S must hold real numbers, got a complex"),
    ("S", np.array([["a"] * 7] * 6), r"S must hold real numbers, got a string"),
    ("S", np.ones((6, 7), dtype=bool), r"S must hold real numbers, got a boolean"),
    ("S_db", np.ones((5, 5)), r"S_db must be M x M = 6 x 6 .* got 5 x 5"),
    ("S_db", np.ones((6, 7)), r"S_db must be M x M = 6 x 6 .* got 6 x 7"),
    ("S_q", np.ones((6, 6)), r"S_q must be N x N = 7 x 7 .* got 6 x 6"),
])
def test_bad_arrays(backend, arg, value, match):
    with pytest.raises(InputError, match=match):
        call(backend, **{arg: value})


def test_nan_is_reported_with_count_and_first_index(backend):
    S, D, Q = ok()
    S[2, 3] = np.nan
    S[4, 1] = np.inf
    with pytest.raises(InputError, match=r"S has 2 non-finite values \(NaN/inf\); the first is nan at \[2, 3\]"):
        call(backend, S=S)
    D[1, 0] = -np.inf
    with pytest.raises(InputError, match=r"S_db has 1 non-finite value .* at \[1, 0\]"):
        call(backend, S_db=D)


def test_single_row_or_column_with_its_intra_set(backend):
    with pytest.raises(InputError, match=r"S_db needs M >= 2"):
        prcl.optimize(np.random.rand(1, 5), np.ones((1, 1)), backend=backend)
    with pytest.raises(InputError, match=r"S_q needs N >= 2"):
        prcl.optimize(np.random.rand(5, 1), None, np.ones((1, 1)), backend=backend)


@pytest.mark.parametrize("kw,match", [
    (dict(method="max"), r"method must be one of mul, min, got 'max'"),
    (dict(backend="cuda"), r"backend must be one of opencl, numpy, got 'cuda'"),
    (dict(seq_target="median"), r"seq_target must be one of sum, mean"),
    (dict(enhance="sharpen"), r"enhance must be one of None, contrast, seqslam, got 'sharpen'"),
    (dict(on_stall="retry"), r"on_stall must be one of stop, backoff, got 'retry'"),
    (dict(storage="double"), r"storage must be one of float, half, got 'double'"),
    (dict(w_excl_db=-1), r"w_excl_db must be >= 0.0, got -1"),
    (dict(w_seq=-0.1), r"w_seq must be >= 0.0"),
    (dict(w_loop_q=float("nan")), r"w_loop_q must be finite"),
    (dict(w_loop_db="a"), r"w_loop_db must be a number"),
    (dict(L=10), r"L must be odd"),
    (dict(L=0), r"L must be >= 1"),
    (dict(L=3.5), r"L must be an integer"),
    (dict(max_iter=0), r"max_iter must be >= 1"),
    (dict(tol=-1e-3), r"tol must be >= 0.0"),
    (dict(progress=3), r"progress must be a callable"),
    (dict(path="gpu"), r"path must be one of opencl, blas or None, got 'gpu'"),
])
def test_bad_parameters(kw, match):
    kw.setdefault("backend", "numpy")
    with pytest.raises(InputError, match=match):
        call(**kw)


def test_unknown_device_is_a_device_error(cl_handle):
    with pytest.raises(prcl.DeviceError, match=r"unknown OpenCL device id '7:3'"):
        call("opencl", device="7:3")
    with pytest.raises(prcl.DeviceError, match=r"no OpenCL device matches 'no-such-thing'"):
        call("opencl", device="no-such-thing")


def test_errors_are_value_errors_too():
    with pytest.raises(ValueError):
        call("numpy", method="x")
    assert issubclass(InputError, PrclError)


def test_asymmetric_intra_set_is_accepted_with_a_warning(backend):
    S, D, Q = ok()
    D[0, 1] += 0.5
    with pytest.warns(AsymmetryWarning, match=r"S_db is not symmetric"):
        r = call(backend, S_db=D, max_iter=2)
    assert np.all(np.isfinite(r.S))


def test_symmetric_input_does_not_warn(backend):
    with warnings.catch_warnings():
        warnings.simplefilter("error", AsymmetryWarning)
        call(backend, max_iter=2)


def test_inputs_are_not_modified(backend):
    S, D, Q = ok()
    copies = [S.copy(), D.copy(), Q.copy()]
    call(backend, S=S, S_db=D, S_q=Q, max_iter=2)
    for a, b in zip((S, D, Q), copies):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, np.int32, np.uint8])
def test_any_real_dtype_in_float32_out(backend, dtype):
    rng = np.random.default_rng(0)
    S = (rng.random((9, 8)) * 100).astype(dtype)
    r = prcl.optimize(S, max_iter=2, backend=backend)
    assert r.S.dtype == np.float32


def test_lists_are_accepted(backend):
    r = prcl.optimize([[0.1, 0.9], [0.8, 0.2]], [[1, 0.2], [0.2, 1]], max_iter=2, backend=backend)
    assert r.S.shape == (2, 2)


def test_half_storage_is_a_device_option():
    S, S_db, S_q = random_problem(6, 7, seed=1)
    with pytest.raises(InputError, match=r"storage='half' is how the OpenCL device holds S_db / S_q; "
                                         r"the numpy backend"):
        prcl.optimize(S, S_db, S_q, storage="half", backend="numpy")
