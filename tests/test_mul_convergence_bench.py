"""benchmarks/mul_convergence.py: its table is prcl.optimize_descriptors' own result (iterations,
convergence, the values' statistics, R@1 of the own place), and --nodes' trace is SPEC 4's plain
loop (its deltas are those of the run)."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import mul_convergence as mc  # noqa: E402

import prcl  # noqa: E402


def test_the_table_is_the_runs_result(cl_handle, tmp_path, capsys):
    mc.main(["--sizes", "400", "--max-iter", "30", "--cache", str(tmp_path)])
    out = capsys.readouterr().out
    X_db, X_q, db, q, cl = mc.lists(400, 25, tmp_path)       # the cached lists
    r = prcl.optimize_descriptors(X_db, X_q, candidates=cl, method="mul", max_iter=30)
    row = next(ln for ln in out.splitlines() if ln.startswith("| 400 | mul |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert int(cells[2]) == r.iterations and cells[3] == str(r.converged)
    assert float(cells[7]) == round(float(r.values.max()), 1)
    assert float(cells[10]) == round(mc.recall_at_1(r, db, q), 3)


def test_recall_at_1_picks_each_querys_largest_value():
    r = prcl.SparseResult(shape=(4, 3), indptr=[0, 2, 3, 5], rows=[0, 2, 1, 0, 3],
                          values=[0.1, 0.9, 0.5, 0.7, 0.2])
    db = np.array([10, 11, 12, 13])                 # the place of each database row
    assert mc.recall_at_1(r, db, np.array([12, 11, 13])) == 2 / 3   # query 2 picks row 0
    assert mc.first_below([0.5, 0.02, 0.009, 0.001], 1e-2) == 3
    assert mc.first_below([0.5], 1e-2) is None


def test_node_trace_follows_the_plain_loop(cl_handle, tmp_path, capsys):
    mc.main(["--sizes", "400", "--nodes", "12", "--every", "4", "--cache", str(tmp_path)])
    out = capsys.readouterr().out
    rows = [ln for ln in out.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [int(ln.split("|")[1]) for ln in rows] == [1, 4, 8, 12]
    X_db, X_q, _, _, cl = mc.lists(400, 25, tmp_path)
    deltas = []
    prcl.optimize_descriptors(X_db, X_q, candidates=cl, method="mul", max_iter=12,
                              progress=lambda i, d, w: deltas.append(d))
    got = [float(ln.split("|")[2]) for ln in rows]
    np.testing.assert_allclose(got, [deltas[i - 1] for i in (1, 4, 8, 12)], rtol=2e-3)
