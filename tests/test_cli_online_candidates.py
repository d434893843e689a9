"""prcl online --candidates K (SPEC 9 per arriving query, prcl.Online(candidates=K)): the
answers as the library gives them, the mode's default lines for mul, --eval scoring the
candidates only beside batch candidate ICM, and the usage errors."""
import json

import numpy as np
import pytest

import prcl
from prcl import metrics
from prcl.online.online import CANDIDATE_DEFAULTS

from conftest import cli_fails, random_problem, run_cli


@pytest.fixture
def bundle(tmp_path):
    S, S_db, S_q = random_problem(23, 29, seed=11)
    GT = np.zeros((23, 29), dtype=bool)
    GT[np.arange(29) % 23, np.arange(29)] = True
    path = tmp_path / "run.npz"
    np.savez(path, S=S, S_db=S_db, S_q=S_q, GThard=GT)
    return path, (S, S_db, S_q, GT)


@pytest.mark.parametrize("method,flag,causal", [
    ("mul", [], CANDIDATE_DEFAULTS["mul"]["causal"]),      # the candidate mode's default
    ("mul", ["--causal"], True),
    ("min", [], True),
    ("min", ["--centred"], False)])
def test_answers_equal_the_library(cl_handle, bundle, tmp_path, method, flag, causal):
    path, (S, S_db, S_q, _) = bundle
    out = tmp_path / "on.npz"
    r = run_cli("online", path, "--candidates", 4, "--lag", 2, "--method", method, *flag, "-o", out)
    want = prcl.online_replay(S, S_db, S_q, lag=2, method=method, causal=causal, candidates=4)
    z = np.load(out)
    assert np.array_equal(z["S"], want.S)
    facts = json.loads(str(z["facts_json"]))
    assert facts["candidates"] == 4 and facts["nnz"] == want.to_sparse().nnz
    assert f"({want.to_sparse().nnz} candidates, K = 4)" in r.stderr


def test_eval_scores_the_candidates_only(cl_handle, bundle, tmp_path):
    path, (S, S_db, S_q, GT) = bundle
    r = run_cli("online", path, "--candidates", 3, "--method", "min", "--eval", "-o", tmp_path / "o.npz")
    want = prcl.online_replay(S, S_db, S_q, method="min", causal=True, candidates=3)
    ap = metrics.average_precision(want.to_sparse(), GT)
    line = [ln for ln in r.output.splitlines() if ln.startswith("online candidate ICM (lag 5) ")][0]
    assert float(line.split()[5]) == pytest.approx(ap, abs=5e-4)
    batch = prcl.optimize(S, S_db, S_q, method="min", causal=False, max_iter=200, candidates=3)
    row = [ln for ln in r.output.splitlines() if ln.startswith("batch candidate ICM (centred, K = 3)")][0]
    assert float(row.split()[7]) == pytest.approx(metrics.average_precision(batch, GT), abs=5e-4)


def test_usage_errors(bundle, tmp_path):
    path, _ = bundle
    cli_fails(2, "--candidates is online ICM's", "online", path, "--method", "opr",
              "--candidates", 3, "-o", tmp_path / "x.npz")
    cli_fails(2, "--candidates", "online", path, "--candidates", 0, "-o", tmp_path / "y.npz")
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "y.npz").exists()
