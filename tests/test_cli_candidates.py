"""prcl optimize --candidates K (a scipy sparse .npz) and prcl compare's icm-mul/cand,
icm-min/cand columns (SPEC 9)."""
import json

import numpy as np
import pytest
import scipy.sparse

import prcl
from prcl import metrics

from conftest import DATA, cli_fails, random_problem, run_cli


@pytest.fixture
def files(tmp_path):
    S, S_db, S_q = random_problem(30, 26, seed=3)
    path = tmp_path / "data.npz"
    np.savez(path, S=S, S_db=S_db, S_q=S_q)
    return path, (S, S_db, S_q)


def test_optimize_writes_the_candidates_as_scipy_sparse(cl_handle, files, tmp_path):
    path, (S, S_db, S_q) = files
    out = tmp_path / "cand.npz"
    r = run_cli("optimize", path, "--candidates", 4, "--method", "min", "-o", out)
    assert "candidates stored, K = 4" in r.stderr
    C = scipy.sparse.load_npz(out)
    want = prcl.optimize(S, S_db, S_q, method="min", candidates=4)
    assert C.shape == (30, 26) and C.nnz == want.nnz
    np.testing.assert_allclose(C.toarray(), want.to_scipy().toarray(), atol=1e-6)
    facts = json.loads(str(np.load(out)["facts_json"]))
    assert facts["candidates"] == 4 and facts["nnz"] == want.nnz
    assert facts["iterations"] == want.iterations and facts["param_method"] == "min"


def test_optimize_candidates_from_descriptors(cl_handle, tmp_path):
    rng = np.random.default_rng(0)
    Xd, Xq = rng.standard_normal((25, 8)), rng.standard_normal((21, 8))
    np.save(tmp_path / "db.npy", Xd)
    np.save(tmp_path / "q.npy", Xq)
    out = tmp_path / "c.npz"
    run_cli("optimize", "--db-desc", tmp_path / "db.npy", "--q-desc", tmp_path / "q.npy",
            "--candidates", 3, "-o", out)
    C = scipy.sparse.load_npz(out)
    want = prcl.optimize_descriptors(Xd, Xq, candidates=3)
    np.testing.assert_allclose(C.toarray(), want.to_scipy().toarray(), atol=1e-6)


def test_optimize_candidates_usage_errors(files, tmp_path):
    path, _ = files
    cli_fails(2, r"OUT must be \.npz", "optimize", path, "--candidates", 3, "-o", tmp_path / "c.npy")
    cli_fails(2, r"--candidates", "optimize", path, "--candidates", 0, "-o", tmp_path / "c.npz")
    # --pairs / --matches with --candidates work now (tests/test_cli_sparse.py)


def test_compare_adds_the_candidate_columns(cl_handle):
    path = DATA / "gardenspoint_day_left__night_right.npz"
    r = run_cli("compare", path, "--methods", "raw,icm-mul", "--candidates", 10, "--json")
    out = json.loads(r.stdout)
    assert out["methods"] == ["raw", "icm-mul", "icm-mul/cand", "icm-min/cand",
                              "icm-mul/cand/cal", "icm-min/cand/cal"]
    res = out["datasets"][0]["results"]
    z = np.load(path)
    for name, calibrate in (("icm-min/cand", "none"), ("icm-min/cand/cal", "max")):
        want = prcl.optimize(z["S"], z["S_db"], z["S_q"], method="min", candidates=10,
                             calibrate=calibrate)
        assert res[name]["AP"] == pytest.approx(
            metrics.average_precision(want, z["GThard"], z["GTsoft"]), abs=1e-6)
    assert res["icm-mul/cand"]["K"] == 10 and res["icm-min/cand/cal"]["K"] == 10


def test_compare_names_a_candidate_method_without_the_option(cl_handle):
    path = DATA / "gardenspoint_day_left__night_right.npz"
    r = run_cli("compare", path, "--methods", "icm-min/cand", "--json")
    out = json.loads(r.stdout)
    assert out["methods"] == ["icm-min/cand"]
    assert out["datasets"][0]["results"]["icm-min/cand"]["K"] == prcl.reference.candidates.DEFAULT_K


def test_compare_all_leaves_the_candidate_columns_out():
    from prcl.cli.compare import CANDIDATE_METHODS, METHODS, parse_methods
    assert parse_methods(None, None, "all") == list(METHODS)
    assert not set(METHODS) & set(CANDIDATE_METHODS)
    assert parse_methods(None, None, "raw, ICM-min/cand") == ["raw", "icm-min/cand"]


def test_an_unconverged_candidate_mul_run_says_what_to_do(cl_handle, files, tmp_path):
    """Candidate `mul` converges slowly on large maps (docs/candidates.md): its unconverged line
    names `min` too; a dense run and a candidate `min` run only say raise --max-iter."""
    path, _ = files
    r = run_cli("optimize", path, "--candidates", 4, "--method", "mul", "--max-iter", 2,
                "-o", tmp_path / "m.npz")
    assert "NOT converged" in r.stderr and "--method min converges in tens" in r.stderr
    assert "add --accelerate" in r.stderr
    r = run_cli("optimize", path, "--candidates", 4, "--method", "mul", "--accelerate",
                "--max-iter", 2, "-o", tmp_path / "a.npz")
    assert "--method min converges in tens" in r.stderr and "add --accelerate" not in r.stderr
    for extra in (["--candidates", 4, "--method", "min"], ["--method", "mul"]):
        out = tmp_path / ("c.npz" if "--candidates" in extra else "d.npy")
        r = run_cli("optimize", path, *extra, "--max-iter", 2, "-o", out)
        assert "NOT converged" in r.stderr and "raise --max-iter)" in r.stderr
        assert "--method min" not in r.stderr
