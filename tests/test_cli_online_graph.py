"""prcl online --method opr|vpr (issue 19): the online matrix is prcl.baselines.OPR / VPR's
arrival answers (add() column by column, online_matrix()), with online ICM's latency facts;
--eval prints it beside its batch run and online ICM; usage and data errors are one line and
write nothing."""
import os

import numpy as np
import pytest

import prcl
from prcl import io
from prcl.baselines import OPR, VPR
from prcl.validate import l2_normalize_rows
from prcl.cli.online_graph import GraphLine

from conftest import cli_fails, run_cli

M, N, D = 23, 31, 8
LATENCY = ("latency_median", "latency_p95", "latency_p99", "latency_max")


def route_problem(seed=0):
    """A route revisited with a drifting offset (so OPR has matches) and descriptors for it."""
    rng = np.random.default_rng(seed)
    rows = (np.arange(N) * M // N + 2) % M
    X_db = rng.standard_normal((M, D))
    X_q = X_db[rows] + 0.4 * rng.standard_normal((N, D))
    S = l2_normalize_rows(X_db, "X_db") @ l2_normalize_rows(X_q, "X_q").T
    S = S.astype(np.float64)
    G = np.zeros((M, N), dtype=bool)
    G[rows, np.arange(N)] = True
    return S, X_db, X_q, G


@pytest.fixture
def bundle(tmp_path):
    S, X_db, X_q, G = route_problem()
    p = tmp_path / "run.npz"
    np.savez(p, S=S, S_db=np.eye(M), D_db=X_db, D_q=X_q, GThard=G)
    return p, S, X_db, X_q, G


def arrivals(search, columns, extra=None):
    rows = [search.add(c) if extra is None else search.add(c, x)
            for c, x in zip(columns, extra if extra is not None else [None] * len(columns))]
    return np.array(rows), search.online_matrix()


def check_output(out, want_rows, want_matrix, method):
    with np.load(out) as z:
        got = z["S"]
    assert got.dtype == np.float32 and np.array_equal(got, want_matrix)
    # each column: 0 except the answer's ŝ in its row (-1: all 0)
    for j, r in enumerate(want_rows):
        nz = np.flatnonzero(got[:, j])
        assert list(nz) == ([] if r < 0 or got[r, j] == 0 else [r])
    facts = io.read_facts(out)
    for k in LATENCY:
        assert facts[k] > 0
    assert facts["latency_median"] <= facts["latency_p95"] <= facts["latency_p99"] <= facts["latency_max"]
    assert np.isnan(facts["latency_warmup_max"])
    assert facts["param_method"] == method and facts["param_lag"] == 0
    assert facts["queries"] == N and facts["matches"] == int((want_rows >= 0).sum())
    return facts


def test_opr_is_the_searchs_arrival_answers(bundle, tmp_path):
    p, S, *_ = bundle
    out = tmp_path / "opr.npz"
    r = run_cli("online", p, "--method", "opr", "-o", out)
    rows, want = arrivals(OPR(M), list(S.T))
    assert (rows >= 0).sum() > N // 2                       # the test problem has matches
    facts = check_output(out, rows, want, "opr")
    assert (facts["param_F"], facts["param_e"], facts["param_h"]) == (5, 0.7, 3.7)
    assert facts["param_s_range"] == "running" and facts["source_input"].endswith("run.npz[S]")
    assert "online matrix of OPR (answers at arrival)" in r.stderr and "latency median" in r.stderr


def test_opr_settings_and_fixed_range(bundle, tmp_path):
    p, S, *_ = bundle
    lo, hi = float(S.min()), float(S.max())
    np.save(tmp_path / "S.npy", S)
    out = tmp_path / "opr.npy"
    run_cli("online", tmp_path / "S.npy", "--method", "opr", "--opr-F", 2, "--opr-e", 0.5,
            "--opr-h", 2.5, "--opr-range", repr(lo), repr(hi), "-o", out)
    _, want = arrivals(OPR(M, F=2, e=0.5, h=2.5, s_range=(lo, hi)), list(S.T))
    assert np.array_equal(np.load(out), want)
    _, default = arrivals(OPR(M), list(S.T))
    assert not np.array_equal(want, default)                 # the settings reached the search


def test_vpr_with_the_inputs_descriptors(bundle, tmp_path):
    p, S, X_db, X_q, _ = bundle
    out = tmp_path / "vpr.npz"
    run_cli("online", p, "--method", "vpr", "-o", out)
    search = VPR(X_db)
    rows, want = arrivals(search, list(S.T), list(X_q))
    facts = check_output(out, rows, want, "vpr")
    assert facts["relocalizations"] == len(search.lost) >= 1          # query 0 is lost


def test_vpr_from_descriptor_files(bundle, tmp_path):
    _, _, X_db, X_q, _ = bundle
    np.save(tmp_path / "db.npy", X_db)
    np.save(tmp_path / "q.npy", X_q)
    out = tmp_path / "vpr.npz"
    run_cli("online", "--db-desc", tmp_path / "db.npy", "--q-desc", tmp_path / "q.npy",
            "--method", "vpr", "-o", out)
    A, B = l2_normalize_rows(X_db, "X_db"), l2_normalize_rows(X_q, "X_q")
    rows, want = arrivals(VPR(X_db), [A @ b for b in B], list(X_q))
    check_output(out, rows, want, "vpr")
    facts = io.read_facts(out)
    assert facts["source_db_desc"].endswith("db.npy")


def _row(output, name):
    line = next(l for l in output.splitlines() if l.startswith(name))
    return [float(v) for v in line[len(name):].split()]


@pytest.mark.parametrize("method", ["opr", "vpr"])
def test_eval_table(bundle, tmp_path, method, cl_handle):
    p, S, X_db, X_q, G = bundle
    out = tmp_path / "on.npz"
    r = run_cli("online", p, "--method", method, "--eval", "-o", out)
    name = method.upper()
    ap = lambda A: prcl.metrics.average_precision(A, G)         # noqa: E731
    batch = (prcl.baselines.opr(S) if method == "opr" else prcl.baselines.vpr(S, X_db, X_q))
    icm = prcl.online_replay(S, np.eye(M), None, method="mul")
    for row, A in (("raw S", S), (f"online {name} (at arrival)", np.load(out)["S"]),
                   (f"batch {name} (path after the last query)", batch),
                   ("online ICM (mul, at lag 5)", icm.S)):
        assert _row(r.output, row)[0] == pytest.approx(ap(A), abs=5e-4), row
    assert r.stdout.splitlines()[0].split()[:3] == ["matrix", "AP", "R@100P"]


def test_eval_from_descriptor_files_needs_and_uses_gt(bundle, tmp_path, cl_handle):
    p, S, X_db, X_q, G = bundle
    np.save(tmp_path / "db.npy", X_db)
    np.save(tmp_path / "q.npy", X_q)
    desc = ["--db-desc", tmp_path / "db.npy", "--q-desc", tmp_path / "q.npy", "--method", "opr"]
    cli_fails(2, "--eval needs ground truth", "online", *desc, "--eval", "-o", tmp_path / "o.npz")
    np.save(tmp_path / "gt.npy", G)
    r = run_cli("online", *desc, "--eval", "--gt", tmp_path / "gt.npy", "-o", tmp_path / "o.npz")
    for row in ("raw S (cosine)", "online OPR (at arrival)", "online ICM (mul, at lag 5)"):
        assert row in r.output


def test_live_line():
    assert GraphLine.line(4, 30, 7, 0.8125, 0.00042) == "query 5/30 -> database 7  score 0.812     0.42 ms"
    assert "-> no match" in GraphLine.line(0, 30, -1, None, 0.001)


@pytest.mark.parametrize("args,code,message", [
    (["{P}", "--method", "opr", "--lag", "3"], 2, r"--lag: online ICM's, not --method opr's"),
    (["{P}", "--method", "vpr", "--w-seq", "1", "--centred"], 2, r"--w-seq, --centred: online ICM's"),
    (["{P}", "--method", "opr", "--no-seq"], 2, r"--no-seq: online ICM's"),
    (["{P}", "--opr-F", "3"], 2, r"--opr-F: for --method opr / vpr only \(not mul\)"),
    (["{P}", "--method", "min", "--opr-range", "0", "1"], 2, r"--opr-range: for --method opr"),
    (["{P}", "--method", "opr", "--opr-range", "1", "0"], 2, r"--opr-range.*LO < HI"),
    (["{P}", "--method", "opr", "--opr-F", "0"], 2, r"--opr-F"),
    (["{P}", "--method", "dijkstra"], 2, r"'dijkstra' is not one of 'mul', 'min', 'opr', 'vpr'"),
    (["{S}", "--method", "vpr"], 2, r"--method vpr needs descriptors: --db-desc / --q-desc, or an "
                                    r"\.npz / \.mat INPUT with D_db and D_q \(.*S\.npy has none\)"),
    (["{NODESC}", "--method", "vpr"], 2, r"--method vpr needs descriptors.*nodesc\.npz has none"),
    (["{NAN}", "--method", "opr"], 1, r"nan\.npy: S has 1 non-finite value"),
    (["{BADD}", "--method", "vpr"], 1, r"badd\.npz\[D_q\]: X_q must have one row per query image"),
    (["{S}", "--method", "opr", "--eval"], 2, r"--eval needs ground truth"),
])
def test_errors_are_one_line_and_write_nothing(bundle, tmp_path, args, code, message):
    p, S, X_db, X_q, _ = bundle
    np.save(tmp_path / "S.npy", S)
    np.savez(tmp_path / "nodesc.npz", S=S, D_db=X_db)
    bad = S.copy()
    bad[3, 4] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    np.savez(tmp_path / "badd.npz", S=S, D_db=X_db, D_q=X_q[:-1])
    out = tmp_path / "on.npz"
    out.write_bytes(b"keep me")
    subst = {"{P}": p, "{S}": tmp_path / "S.npy", "{NODESC}": tmp_path / "nodesc.npz",
             "{NAN}": tmp_path / "nan.npy", "{BADD}": tmp_path / "badd.npz"}
    r = cli_fails(code, message, "online", *[subst.get(a, a) for a in args], "-o", out)
    assert len(r.stderr.strip().splitlines()[-1]) > 0
    assert out.read_bytes() == b"keep me"
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".part")]


def test_icm_methods_are_unchanged(bundle, tmp_path, cl_handle):
    p, S, *_ = bundle
    out = tmp_path / "on.npz"
    run_cli("online", p, "--method", "mul", "--lag", 2, "-o", out)
    assert np.array_equal(np.load(out)["S"], prcl.online_replay(S, np.eye(M), None, lag=2).S)
