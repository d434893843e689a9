"""Issue 26 at the command line: `prcl optimize` with no option chooses from the data and says
so on stderr; --paper, --calibrate, --enhance none and --candidates auto|none|K."""
import numpy as np
import pytest

import prcl
from prcl import auto

from conftest import cli_fails, run_cli


@pytest.fixture
def bundle(tmp_path):
    rng = np.random.default_rng(11)
    S = rng.random((31, 23)).astype(np.float32)
    A = rng.random((31, 31)); B = rng.random((23, 23))
    p = tmp_path / "p.npz"
    np.savez(p, S=S, S_db=((A + A.T) / 2).astype(np.float32), S_q=((B + B.T) / 2).astype(np.float32))
    return p, S, ((A + A.T) / 2).astype(np.float32), ((B + B.T) / 2).astype(np.float32)


def test_no_option_is_the_library_default_and_says_why(bundle, tmp_path, cl_handle):
    p, S, A, B = bundle
    out = tmp_path / "o.npz"
    r = run_cli("optimize", p, "-o", out)
    want = prcl.optimize(S, A, B)
    z = np.load(out)
    np.testing.assert_allclose(z["S"], want.S, atol=1e-6)
    assert str(z["param_method"]) == "min" and str(z["param_calibrate"]) == want.choice.calibrate
    assert "prcl: auto configuration: method=min, dense" in r.stderr
    assert "calibrate=" + want.choice.calibrate in r.stderr and "choice" in z.files


def test_paper_is_spec5(bundle, tmp_path, cl_handle):
    p, S, A, B = bundle
    out = tmp_path / "o.npy"
    r = run_cli("optimize", p, "--paper", "-o", out)
    np.testing.assert_allclose(np.load(out), prcl.optimize(S, A, B, preset="paper").S, atol=1e-6)
    assert "auto configuration" not in r.stderr
    r = run_cli("optimize", p, "--paper", "--method", "min", "--calibrate", "max", "-o", out)
    want = prcl.optimize(S, A, B, method="min", calibrate="max", preset="paper")
    np.testing.assert_allclose(np.load(out), want.S, atol=1e-6)


def test_given_options_are_kept(bundle, tmp_path, cl_handle):
    p, S, A, B = bundle
    out = tmp_path / "o.npz"
    r = run_cli("optimize", p, "--method", "mul", "--calibrate", "none", "--enhance", "none", "-o", out)
    want = prcl.optimize(S, A, B, method="mul", calibrate="none", enhance=None)
    np.testing.assert_allclose(np.load(out)["S"], want.S, atol=1e-6)
    assert "method=mul" in r.stderr and "calibrate=none" in r.stderr


def test_candidates_auto_none_and_k(bundle, tmp_path, monkeypatch, cl_handle):
    p, S, A, B = bundle
    M, N = S.shape
    monkeypatch.setattr(auto, "DENSE_WORK", M * N * (M + N) - 1)     # the defaults pick K = 25
    cli_fails(2, r"the defaults run candidate ICM .* OUT must be \.npz .*--candidates none",
              "optimize", p, "-o", tmp_path / "o.npy")
    out = tmp_path / "c.npz"
    r = run_cli("optimize", p, "-o", out)
    assert "candidates K=25" in r.stderr
    z = np.load(out)
    assert str(z["format"]) == "csc" and int(z["fact_candidates"]) == 25
    run_cli("optimize", p, "--candidates", "none", "-o", tmp_path / "d.npy")
    assert np.load(tmp_path / "d.npy").shape == (M, N)
    run_cli("optimize", p, "--candidates", "4", "-o", tmp_path / "k.npz")
    assert int(np.load(tmp_path / "k.npz")["fact_candidates"]) == 4
    cli_fails(2, r"Invalid value for '--candidates': 'lots' is not auto, none or a count",
              "optimize", p, "--candidates", "lots", "-o", tmp_path / "x.npz")
    cli_fails(2, r"Invalid value for '--calibrate'", "optimize", p, "--calibrate", "mean",
              "-o", tmp_path / "x.npz")
