"""storage="half": S_db / S_q held as IEEE half on the device (kernels/reduce.cl, PRCL_HALF).

The kernels must compute exactly what the float64 reference computes on the half-rounded
matrices (the database side of `min` holds W = 1 - D0 rounded to half, so its effective D0 is
1 - half(1 - D0)); every plan and layout; the path it forces; the AP on real data; the CLI.
"""
import itertools

import numpy as np
import pytest

import prcl
from prcl import metrics, reference
from prcl.errors import InputError
from prcl.params import make_params
from prcl.icm.reduce import DenseReducer, HALF_MAX, Plan
from prcl.validate import normalized_float32

from conftest import call_reducer, load_dataset, random_problem

TOL_STEP = 2e-5

PLANS = [None, Plan(vec=4, rows=4, local0=64, panel=False), Plan(vec=2, rows=3, local0=1, panel=True),
         Plan(vec=8, rows=5, local0=2, panel=True), Plan(vec=16, rows=16, local0=2, panel=True)]
PLAN_IDS = ["default", "gpu-rowmajor", "v2r3p", "v8r5p", "v16r16p"]
SIZES = [(37, 53), (17, 33), (7, 5), (65, 63), (2, 2)]


def effective(S_db, S_q, method, asym_q):
    """The float64 D0 / Q0 the device sees with half storage (diagonals zero)."""
    D = None
    if S_db is not None:
        D0 = normalized_float32(S_db, "S_db", True)
        np.fill_diagonal(D0, 0.0)
        if method == "min":       # W = 1 - D0 in float32, stored as half
            D = 1.0 - (np.float32(1.0) - D0).astype(np.float16).astype(np.float64)
        else:
            D = D0.astype(np.float16).astype(np.float64)
    Q = None
    if S_q is not None:
        Q0 = normalized_float32(S_q, "S_q", True)
        QT = Q0.T.copy() if asym_q else Q0.copy()        # asymmetric S_q is held transposed
        np.fill_diagonal(QT, 0.0)
        Q = QT.astype(np.float16).astype(np.float64).T
    return D, Q


def _cases():
    for (M, N), sides, method, (k, plan) in itertools.product(
            SIZES, ("both", "db", "q", "both-asym"), ("mul", "min"), enumerate(PLANS)):
        yield pytest.param(M, N, sides, method, plan, id=f"{M}x{N}-{sides}-{method}-{PLAN_IDS[k]}")


@pytest.mark.parametrize("M,N,sides,method,plan", list(_cases()))
def test_half_one_call_matches_reference_on_half_inputs(cl_handle, M, N, sides, method, plan):
    S, S_db, S_q = random_problem(M, N, seed=3 * M + N, db=sides != "q", q=sides != "db")
    asym = sides == "both-asym"
    if asym:
        S_q = S_q + 0.4 * np.random.default_rng(N).random((N, N))
    rng = np.random.default_rng(M * N)
    P = rng.random((M, N)).astype(np.float32)
    if method == "min":                              # exact ties in a row and in a column
        P[:, 0] = P[0, 0]
        P[M // 2, :] = np.round(P[M // 2, :] * 4) / 4
    params = make_params(method=method, storage="half")
    red = DenseReducer(cl_handle, M, N, S_db, S_q, params, plan=plan)
    assert red.path == "opencl" and red.half
    num, den = call_reducer(cl_handle, red, P, normalized_float32(S, "S", True))
    D, Q = effective(S_db, S_q, method, asym)
    want = reference.icm_step(P.astype(np.float64), reference.normalize(S), D, Q,
                              method=method, seq=False)
    err = np.abs(num.astype(np.float64) / den - want).max()
    assert err < TOL_STEP, f"max abs error {err:.3g}"


def test_half_rounding_is_what_changes(cl_handle):
    """The float reference differs from the half result by more than the kernels' own error:
    the test above would catch a kernel that silently read float32 (or dropped the rounding)."""
    M, N = 41, 47
    S, S_db, S_q = random_problem(M, N, seed=5)
    P = np.random.default_rng(2).random((M, N)).astype(np.float32)
    for method in ("mul", "min"):
        red = DenseReducer(cl_handle, M, N, S_db, S_q, make_params(method=method, storage="half"))
        num, den = call_reducer(cl_handle, red, P, normalized_float32(S, "S", True))
        got = num.astype(np.float64) / den
        D, Q = effective(S_db, S_q, method, False)
        full = reference.icm_step(P.astype(np.float64), reference.normalize(S),
                                  reference.normalize(S_db), reference.normalize(S_q),
                                  method=method, seq=False)
        half = reference.icm_step(P.astype(np.float64), reference.normalize(S), D, Q,
                                  method=method, seq=False)
        assert np.abs(got - half).max() < TOL_STEP
        assert np.abs(full - half).max() > 5 * np.abs(got - half).max()


def test_half_halves_the_side_buffers(cl_handle):
    M, N = 64, 80
    S, S_db, S_q = random_problem(M, N, seed=1)
    sizes = {}
    for storage in ("float", "half"):
        red = DenseReducer(cl_handle, M, N, S_db, S_q, make_params(method="min", storage=storage),
                           path="opencl")
        try:
            sizes[storage] = {k: side.buf.size for k, side, *_ in red.sides}
        finally:
            red.release()
    for k in ("db", "q"):
        assert sizes["half"][k] <= sizes["float"][k] // 2 + 256
    assert DenseReducer.nbytes(M, N, True, True, "half") < DenseReducer.nbytes(M, N, True, True)


def test_half_forces_the_opencl_path(cl_handle, monkeypatch):
    S, S_db, S_q = random_problem(9, 11, seed=2)
    params = make_params(method="mul", storage="half")
    red = DenseReducer(cl_handle, 9, 11, S_db, S_q, params)
    assert red.path == "opencl" and "half" in red.description
    red.release()
    with pytest.raises(InputError, match="storage='half' needs path='opencl'"):
        DenseReducer(cl_handle, 9, 11, S_db, S_q, params, path="blas")
    monkeypatch.setenv("PRCL_REDUCE_PATH", "blas")      # a default for float storage only
    red = DenseReducer(cl_handle, 9, 11, S_db, S_q, params)
    assert red.path == "opencl"
    red.release()
    with pytest.raises(InputError, match="storage='half' needs path='opencl'"):
        prcl.optimize(S, S_db, S_q, storage="half", path="blas", max_iter=2)


def test_half_refuses_values_it_cannot_hold(cl_handle):
    S, S_db, S_q = random_problem(9, 11, seed=2)
    with pytest.raises(InputError, match=r"S_db has values up to 70000: storage=.half. holds at most 65504"):
        prcl.optimize(S, 7e4 * S_db, S_q, storage="half", normalize=False, max_iter=2)
    assert HALF_MAX == float(np.finfo(np.float16).max)


def test_half_whole_run_matches_reference_on_half_inputs(cl_handle):
    """Three iterations of the host loop with half storage vs the numpy backend on the
    half-rounded (effective) D0 / Q0 given with normalize=False."""
    M, N = 43, 61
    S, S_db, S_q = random_problem(M, N, seed=21)
    for method in ("mul", "min"):
        res = prcl.optimize(S, S_db, S_q, method=method, max_iter=3, tol=0.0, storage="half")
        D, Q = effective(S_db, S_q, method, False)
        np.fill_diagonal(D, 1.0)                  # (the diagonal is never used)
        np.fill_diagonal(Q, 1.0)
        ref = prcl.optimize(reference.normalize(S), D, Q, method=method, max_iter=3, tol=0.0,
                            normalize=False, backend="numpy")
        err = np.abs(res.S.astype(np.float64) - ref.S)
        if method == "mul":
            assert err.max() < 2e-4
        else:
            assert np.mean(err > 2e-4) <= 2e-3


@pytest.mark.parametrize("method", ["mul", "min"])
def test_half_keeps_the_ap_on_real_data(cl_handle, method):
    d = load_dataset("gardenspoint_day_right__night_right")
    ap = {}
    for storage in ("float", "half"):
        r = prcl.optimize(d["S"], d["S_db"], d["S_q"], method=method, storage=storage)
        ap[storage] = metrics.average_precision(r.S, d["GThard"], d["GTsoft"])
    assert abs(ap["half"] - ap["float"]) <= 0.005, ap


def test_cli_storage_half(cl_handle, tmp_path):
    from click.testing import CliRunner
    from cli.main import cli
    d = load_dataset("gardenspoint_day_left__day_right")
    src = tmp_path / "in.npz"
    np.savez(src, S=d["S"], S_db=d["S_db"], S_q=d["S_q"])
    runner = CliRunner()
    outs = {}
    for storage in ("float", "half"):
        out = tmp_path / f"{storage}.npz"
        r = runner.invoke(cli, ["optimize", str(src), "--method", "min", "--storage", storage,
                                "-o", str(out)])
        assert r.exit_code == 0, r.output
        z = np.load(out)
        assert str(z["param_storage"]) == storage
        outs[storage] = z["S"]
    ap = {k: metrics.average_precision(v, d["GThard"], d["GTsoft"]) for k, v in outs.items()}
    assert abs(ap["half"] - ap["float"]) <= 0.005, ap
    r = runner.invoke(cli, ["optimize", str(src), "--storage", "double", "-o", str(tmp_path / "x.npz")])
    assert r.exit_code == 2 and "double" in r.output and not (tmp_path / "x.npz").exists()


def test_half_needs_an_intra_set_matrix(cl_handle, tmp_path):
    """storage='half' stores S_db / S_q: a dense run with neither is refused (not recorded as
    half while nothing was stored in half); with one of them it is used and recorded."""
    S, S_db, S_q = random_problem(11, 13, seed=4)
    with pytest.raises(InputError, match="storage='half' holds S_db / S_q .* this run has neither"):
        prcl.optimize(S, storage="half", max_iter=2)
    with pytest.raises(InputError, match="this run has neither"):
        prcl.optimize(S.astype(np.float32), storage="half", max_iter=2)   # the borrowed-S route
    for a, b in ((S_db, None), (None, S_q)):
        half = prcl.optimize(S, a, b, storage="half", max_iter=3, tol=0.0)
        full = prcl.optimize(S, a, b, max_iter=3, tol=0.0)
        assert half.params["storage"] == "half" and full.params["storage"] == "float"
        assert not np.array_equal(half.S, full.S)           # the half rounding was applied
    from click.testing import CliRunner
    from cli.main import cli
    np.save(tmp_path / "S.npy", S)
    out = tmp_path / "o.npz"
    r = CliRunner().invoke(cli, ["optimize", str(tmp_path / "S.npy"), "--storage", "half",
                                 "-o", str(out)])
    assert r.exit_code == 1 and "this run has neither" in r.output and "Traceback" not in r.output
    assert not out.exists()


def test_half_is_refused_in_descriptor_mode(cl_handle, tmp_path):
    """Descriptor mode (low-rank) holds no S_db / S_q: storage='half' is an InputError, not a
    setting recorded and ignored; mode='dense' builds them and does store them in half."""
    rng = np.random.default_rng(7)
    X, Y = rng.random((23, 9)), rng.random((29, 9))
    with pytest.raises(InputError, match="storage='half' holds S_db / S_q .* descriptor mode"):
        prcl.optimize_descriptors(X, Y, storage="half", max_iter=2)
    dense = prcl.optimize_descriptors(X, Y, storage="half", mode="dense", max_iter=3, tol=0.0)
    low = prcl.optimize_descriptors(X, Y, max_iter=3, tol=0.0)
    assert dense.params["storage"] == "half" and low.params["storage"] == "float"
    assert not np.array_equal(dense.S, low.S)
    from click.testing import CliRunner
    from cli.main import cli
    np.save(tmp_path / "X.npy", X)
    np.save(tmp_path / "Y.npy", Y)
    out = tmp_path / "o.npz"
    r = CliRunner().invoke(cli, ["optimize", "--db-desc", str(tmp_path / "X.npy"), "--q-desc",
                                 str(tmp_path / "Y.npy"), "--storage", "half", "-o", str(out)])
    assert r.exit_code == 1 and "descriptor mode" in r.output and "Traceback" not in r.output
    assert not out.exists()
