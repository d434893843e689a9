"""prcl online (CliRunner): the online matrix written atomically with its facts, --eval,
descriptor input, the live line, and every error as one line (exit 2 usage, 1 data)."""
import os

import numpy as np
import pytest

import prcl
from prcl import io
from prcl.cli.online import LiveLine

from conftest import random_problem, run_cli

M, N = 19, 27


@pytest.fixture(scope="module", autouse=True)
def _device(cl_handle):
    """These tests run prcl on the default OpenCL device (a missing one fails on CI)."""


def run(*args, ok=True):
    result = run_cli(*args, ok=ok)
    if not ok:
        assert result.exit_code != 0
        assert "Traceback" not in result.output
    return result


@pytest.fixture
def bundle(tmp_path):
    S, S_db, S_q = random_problem(M, N, seed=1)
    G = np.zeros((M, N), dtype=bool)
    G[np.arange(N) % M, np.arange(N)] = True
    p = tmp_path / "run.npz"
    np.savez(p, S=S, S_db=S_db, S_q=S_q, GThard=G, GTsoft=G)
    return p, S, S_db, S_q


def test_output_is_the_online_matrix_with_facts(bundle, tmp_path):
    p, S, S_db, S_q = bundle
    out = tmp_path / "on.npz"
    run("online", p, "--lag", 3, "--method", "min", "-o", out)
    want = prcl.online_replay(S, S_db, S_q, lag=3, method="min")
    with np.load(out) as z:
        got = z["S"]
    assert np.array_equal(got, want.S)
    facts = io.read_facts(out)
    for k in ("latency_median", "latency_p95", "latency_p99", "latency_max"):
        assert facts[k] > 0
    assert facts["latency_median"] <= facts["latency_p95"] <= facts["latency_p99"] <= facts["latency_max"]
    # min warms up over its first window queries: their maximum is reported on its own
    assert facts["param_warmup"] == facts["param_window"]
    assert 0 < facts["latency_warmup_max"] <= facts["latency_max"]
    assert facts["param_lag"] == 3 and facts["param_method"] == "min"
    assert facts["param_window"] >= 4 + 10 and facts["queries"] == N
    assert facts["backoffs"] == want.backoffs and facts["w_seq"] == want.w_seq


def test_npy_inputs_and_switches(bundle, tmp_path):
    p, S, S_db, S_q = bundle
    for name, A in (("S", S), ("S_db", S_db), ("S_q", S_q)):
        np.save(tmp_path / f"{name}.npy", A)
    out = tmp_path / "on.npy"
    run("online", tmp_path / "S.npy", "--db", tmp_path / "S_db.npy", "--q", tmp_path / "S_q.npy",
        "--lag", 0, "--sweeps", 2, "--centred", "-o", out)
    want = prcl.online_replay(S, S_db, S_q, lag=0, sweeps=2, causal=False)
    assert np.array_equal(np.load(out), want.S)
    run("online", p, "--no-q", "--lag", 2, "-o", out)
    assert np.array_equal(np.load(out), prcl.online_replay(S, S_db, None, lag=2).S)


def test_eval_prints_online_beside_batch(bundle, tmp_path):
    p, S, S_db, S_q = bundle
    r = run("online", p, "--eval", "-o", tmp_path / "on.npz")
    for row in ("raw S", "batch ICM (centred)", "batch ICM (causal)", "online ICM (lag 5)"):
        assert row in r.output
    online_ap = prcl.metrics.average_precision(np.load(tmp_path / "on.npz")["S"],
                                               np.load(p)["GThard"], np.load(p)["GTsoft"])
    line = next(l for l in r.output.splitlines() if l.startswith("online ICM"))
    assert line.split()[4] == f"{online_ap:.3f}"
    G = np.load(p)
    batch = prcl.metrics.average_precision(prcl.optimize(S, S_db, S_q, method="mul", calibrate="max").S, G["GThard"], G["GTsoft"])
    line = next(l for l in r.output.splitlines() if l.startswith("batch ICM (centred)"))
    assert line.split()[3] == f"{batch:.3f}"
    causal = prcl.metrics.average_precision(prcl.optimize(S, S_db, S_q, method="mul", causal=True, calibrate="max").S,
                                            G["GThard"], G["GTsoft"])
    gap = r.output.strip().splitlines()[-1]        # the gaps to both batch rows
    assert gap == (f"online ICM (lag 5): AP {online_ap:.3f}; batch centred {batch:.3f} (gap "
                   f"{online_ap - batch:+.3f}), batch causal {causal:.3f} (gap {online_ap - causal:+.3f})")


def test_eval_batch_rows_use_the_same_enhancement(bundle, tmp_path):
    """--eval --enhance contrast: the batch rows are ICM on the contrast-enhanced S as well."""
    p, S, S_db, S_q = bundle
    r = run("online", p, "--eval", "--enhance", "contrast", "--method", "min", "-o", tmp_path / "on.npz")
    G = np.load(p)
    for causal, name in ((False, "centred"), (True, "causal")):
        want = prcl.metrics.average_precision(
            prcl.optimize(S, S_db, S_q, method="min", enhance="contrast", causal=causal,
                          calibrate="max").S,
            G["GThard"], G["GTsoft"])
        line = next(l for l in r.output.splitlines() if l.startswith(f"batch ICM ({name})"))
        assert line.split()[3] == f"{want:.3f}"
    plain = prcl.metrics.average_precision(prcl.optimize(S, S_db, S_q, method="min", preset="paper").S,
                                           G["GThard"], G["GTsoft"])
    enhanced = prcl.metrics.average_precision(
        prcl.optimize(S, S_db, S_q, method="min", enhance="contrast", preset="paper").S, G["GThard"], G["GTsoft"])
    assert f"{plain:.3f}" != f"{enhanced:.3f}"       # the test can tell the two apart


@pytest.mark.parametrize("shape,hint", [((M, N - 1), False), ((N, M), True)])
def test_eval_ground_truth_shape_is_checked_before_the_replay(bundle, tmp_path, shape, hint):
    p, *_ = bundle
    gt = tmp_path / "gt.npy"
    np.save(gt, np.zeros(shape, dtype=bool))
    out = tmp_path / "on.npz"
    r = run("online", p, "--eval", "--gt", gt, "-o", out, ok=False)
    assert r.exit_code == 1
    assert f"is {shape[0]} x {shape[1]} but the run is {M} x {N} (database x queries)" in r.output
    assert ("transposed?" in r.output) == hint
    assert not out.exists()


def test_descriptor_input(tmp_path):
    rng = np.random.default_rng(2)
    X_db, X_q = rng.standard_normal((M, 6)), rng.standard_normal((N, 6))
    np.save(tmp_path / "db.npy", X_db)
    np.save(tmp_path / "q.npy", X_q)
    out = tmp_path / "on.npz"
    run("online", "--db-desc", tmp_path / "db.npy", "--q-desc", tmp_path / "q.npy", "-o", out)
    assert np.array_equal(np.load(out)["S"], prcl.online_replay(X_db=X_db, X_q=X_q).S)


def test_live_line_only_on_a_terminal(bundle, tmp_path):
    p, *_ = bundle
    r = run("online", p, "-o", tmp_path / "on.npz")
    assert "\r" not in r.output                     # CliRunner's stderr is not a terminal
    line = LiveLine.line(7, 30, 2, np.array([0.1, 0.9, 0.3], dtype=np.float32), 0.0042)
    assert "query 8/30" in line and "query 2 -> database 1" in line and "0.900" in line
    assert "4.20 ms" in line
    assert "answers start" in LiveLine.line(0, 30, None, None, 0.001)


@pytest.mark.parametrize("args,code,message", [
    ([], 2, "missing INPUT"),
    (["--db-desc", "{X}"], 2, "--db-desc and --q-desc go together"),
    (["{P}", "--lag", "-1"], 2, "--lag"),
    (["{P}", "--window", "5"], 1, "window must be >="),
    (["{P}", "--active", "2", "--lag", "4"], 1, "active must be >= lag"),
    (["{S}", "--eval"], 2, "--eval needs ground truth"),
    (["{P}", "--method", "min", "--sweeps", "0"], 2, "--sweeps"),
    (["{P}", "--db", "{S}"], 1, "S_db must be"),
])
def test_errors_are_one_line_and_write_nothing(bundle, tmp_path, args, code, message):
    p, S, S_db, S_q = bundle
    np.save(tmp_path / "S.npy", S)
    np.save(tmp_path / "X.npy", np.ones((M, 3)))
    out = tmp_path / "on.npz"
    out.write_bytes(b"keep me")
    subst = {"{P}": str(p), "{S}": str(tmp_path / "S.npy"), "{X}": str(tmp_path / "X.npy")}
    r = run("online", *[subst.get(a, a) for a in args], "-o", out, ok=False)
    assert r.exit_code == code, r.output
    assert message in r.output
    assert out.read_bytes() == b"keep me"           # an existing output is never touched
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".part")]


def test_unwritable_output_is_refused_before_work(bundle, tmp_path):
    p, *_ = bundle
    r = run("online", p, "-o", tmp_path / "missing" / "on.npz", ok=False)
    assert r.exit_code == 2 and "does not exist" in r.output


def test_start_lines_and_calibrate_options(bundle, tmp_path):
    """--start-lines / --calibrate reach the plan (facts) and give the library's matrix; not
    given, the mode's defaults apply (shift and max; truncate with --candidates)."""
    p, S, S_db, S_q = bundle
    out = tmp_path / "on.npz"
    run("online", p, "--method", "mul", "--start-lines", "truncate", "--calibrate", "none", "-o", out)
    want = prcl.online_replay(S, S_db, S_q, method="mul", start_lines="truncate", calibrate="none")
    with np.load(out) as z:
        assert np.array_equal(z["S"], want.S)
    facts = io.read_facts(out)
    assert facts["param_start_lines"] == "truncate" and facts["param_calibrate"] == "none"
    run("online", p, "--method", "mul", "-o", out)
    facts = io.read_facts(out)
    assert facts["param_start_lines"] == "shift" and facts["param_calibrate"] == "max"
    with np.load(out) as z:
        assert np.array_equal(z["S"], prcl.online_replay(S, S_db, S_q, method="mul").S)
    run("online", p, "--method", "min", "--candidates", 4, "--start-lines", "truncate", "-o", out)
    assert io.read_facts(out)["param_start_lines"] == "truncate"
    with np.load(out) as z:
        assert np.array_equal(z["S"], prcl.online_replay(S, S_db, S_q, method="min", candidates=4,
                                                         start_lines="truncate").S)
    r = run("online", p, "--calibrate", "zscore", "-o", tmp_path / "x.npz", ok=False)
    assert r.exit_code == 2 and not (tmp_path / "x.npz").exists()
