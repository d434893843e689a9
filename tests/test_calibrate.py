"""SPEC 11: calibrated answers in batch mode, rule by rule, on every backend and both modes."""
import numpy as np
import pytest

import prcl
from prcl.calibrate import (calibrate_dense, calibrate_result, calibrate_sparse_values,
                            sparse_column_maxima)
from prcl.errors import InputError

from conftest import random_problem


def problem(M, N, seed=0):
    """float32 S, S_db, S_q (conftest.random_problem's)."""
    return tuple(A.astype(np.float32) for A in random_problem(M, N, seed))


def test_dense_rule_column_by_column():
    rng = np.random.default_rng(1)
    P = rng.random((13, 7)) * rng.random(7)[None, :] * 5
    P[:, 3] = 0.0                             # not positive: stays as it is
    P[:, 5] = -rng.random(13)                 # negative: stays
    out = calibrate_dense(P.astype(np.float32), "max")
    for j in range(7):
        col = P[:, j]
        if col.max() > 0:
            np.testing.assert_allclose(out[:, j], col / col.max(), rtol=1e-6)
            assert out[:, j].max() == pytest.approx(1.0)
        else:
            np.testing.assert_array_equal(out[:, j], col.astype(np.float32))
        # no column's order changes
        assert np.array_equal(np.argsort(-out[:, j], kind="stable"),
                              np.argsort(-col.astype(np.float32), kind="stable"))
    assert out.dtype == np.float32
    same = calibrate_dense(P, "none")
    assert same is P


def test_sparse_rule_stored_values_only():
    indptr = np.array([0, 3, 3, 5, 6])        # column 1 is empty
    values = np.array([0.2, 0.8, 0.4, 2.0, 1.0, -0.5], dtype=np.float32)
    np.testing.assert_allclose(sparse_column_maxima(indptr, values), [0.8, -np.inf, 2.0, -0.5], rtol=1e-6)
    out = calibrate_sparse_values(indptr, values, "max")
    np.testing.assert_allclose(out, [0.25, 1.0, 0.5, 1.0, 0.5, -0.5], rtol=1e-6)
    assert out.dtype == np.float32


def test_bad_calibrate_is_a_clear_error():
    with pytest.raises(InputError, match="calibrate must be one of max, none"):
        prcl.Params(calibrate="z-score")
    with pytest.raises(InputError, match="calibrate"):
        calibrate_dense(np.ones((2, 2)), "mean")


@pytest.mark.parametrize("method", ["mul", "min"])
def test_optimize_calibrates_each_backend(method, backend):
    S, A, B = problem(23, 17, seed=3)
    raw = prcl.optimize(S, A, B, method=method, calibrate="none", backend=backend)
    cal = prcl.optimize(S, A, B, method=method, calibrate="max", backend=backend)
    np.testing.assert_allclose(cal.S, raw.S / raw.S.max(axis=0), rtol=1e-6, atol=1e-7)
    assert cal.params["calibrate"] == "max" and raw.params["calibrate"] == "none"
    assert cal.iterations == raw.iterations


def test_opencl_calibrated_equals_the_float64_reference(cl_handle):
    S, A, B = problem(31, 29, seed=4)
    dev = prcl.optimize(S, A, B, method="min", calibrate="max")
    ref = prcl.optimize(S, A, B, method="min", calibrate="max", backend="numpy")
    assert np.mean(np.abs(dev.S - ref.S) <= 2e-4) >= 0.99


@pytest.mark.parametrize("method", ["mul", "min"])
def test_candidates_calibrate_their_stored_values(method, backend):
    S, A, B = problem(37, 19, seed=5)
    raw = prcl.optimize(S, A, B, method=method, candidates=6, calibrate="none", backend=backend)
    cal = prcl.optimize(S, A, B, method=method, candidates=6, calibrate="max", backend=backend)
    np.testing.assert_array_equal(cal.indptr, raw.indptr)
    np.testing.assert_array_equal(cal.rows, raw.rows)
    for j in range(S.shape[1]):
        r, v = raw.column(j)
        np.testing.assert_allclose(cal.column(j)[1], v / v.max(), rtol=1e-6)


@pytest.mark.parametrize("mode", ["lowrank", "dense"])
def test_descriptors_calibrate(mode, cl_handle):
    rng = np.random.default_rng(6)
    X, Y = rng.standard_normal((29, 8)), rng.standard_normal((23, 8))
    raw = prcl.optimize_descriptors(X, Y, method="mul", mode=mode, calibrate="none")
    cal = prcl.optimize_descriptors(X, Y, method="mul", mode=mode, calibrate="max")
    np.testing.assert_allclose(cal.S, raw.S / raw.S.max(axis=0), rtol=1e-6, atol=1e-7)


def test_calibrate_result_records_it():
    S, A, B = problem(11, 13)
    r = prcl.optimize(S, A, B, method="mul", calibrate="none", backend="numpy")
    before = r.S.copy()
    calibrate_result(r, "max")
    assert r.params["calibrate"] == "max"
    np.testing.assert_allclose(r.S.max(axis=0), 1.0, rtol=1e-6)
    assert not np.array_equal(r.S, before)
