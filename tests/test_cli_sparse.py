"""Sparse files on the command line: prcl eval on a candidate run's scipy sparse .npz (SPEC 9's
metric, never densified), prcl optimize --candidates with --pairs / --matches (each query's
stored entries only), and prcl gt's sparse ground truth read by every command that takes a
ground-truth file (eval, online --gt, optimize --gt); bad files are one-line errors that
leave every output untouched."""
import csv
import json
import os

import numpy as np
import pytest
import scipy.io
import scipy.sparse

import prcl
from prcl import io, metrics, pairs
from prcl.cli import eval as eval_module
from prcl.cli.optimize import save_sparse
from prcl.eval.ground_truth import frames_ground_truth, load_ground_truth, save_ground_truth

from conftest import cli_fails, random_problem, run_cli

M, N = 23, 17                       # awkward sizes, M != N


# ------------------------------------------------------------------ independent SPEC 9 metric
# Written from SPEC.md sections 6 and 9 without prcl.eval: a stored-entry mask and values.


def spec9_curve(mask, V, H, soft=None):
    """(precision, recall) lists: thresholds linspace(max, min, 100) over the stored values
    (GTsoft-only stored values set to the lowest stored value first), each retrieving the
    stored entries >= t; recall over every GThard positive, stored or not."""
    V = np.where(mask, V, np.nan).astype(np.float64)
    lo = np.nanmin(V)
    if soft is not None:
        V[mask & soft & ~H] = lo
    vals = V[mask]
    P, R = [1.0], [0.0]
    for t in np.linspace(vals.max(), vals.min(), 100):
        got = mask & (V >= t)
        tp = int((got & H).sum())
        fp = int((got & ~H).sum())
        P.append(tp / (tp + fp))
        R.append(tp / int(H.sum()))
    return P, R


def spec9_ap(mask, V, H, soft=None):
    P, R = spec9_curve(mask, V, H, soft)
    return sum((R[i + 1] - R[i]) * (P[i + 1] + P[i]) / 2 for i in range(len(P) - 1))


def spec9_r100p(mask, V, H, soft=None):
    P, R = spec9_curve(mask, V, H, soft)
    return max([r for p, r in zip(P, R) if p == 1.0], default=0.0)


def ranked(mask, V, j):
    """Query j's stored rows, best first, equal values to the lower row (a plain sort)."""
    return sorted(np.flatnonzero(mask[:, j]), key=lambda i: (-float(V[i, j]), i))


def spec9_recall(mask, V, H, k, soft=None, over="matched"):
    V = V.astype(np.float64).copy()
    if soft is not None and mask.any():
        V[mask & soft & ~H] = V[mask].min()
    hits, count = 0, 0
    for j in range(H.shape[1]):
        if not H[:, j].any() and over == "matched":
            continue
        count += 1
        hits += any(H[i, j] for i in ranked(mask, V, j)[:k])
    return hits / count


def mask_values(C):
    """(stored mask, values) of a scipy sparse matrix, duplicates summed."""
    C = scipy.sparse.csc_matrix(C, copy=True)
    C.sum_duplicates()
    mask = np.zeros(C.shape, dtype=bool)
    V = np.zeros(C.shape, dtype=np.float64)
    cols = np.repeat(np.arange(C.shape[1]), np.diff(C.indptr))
    mask[C.indices, cols] = True
    V[C.indices, cols] = C.data
    return mask, V


# ------------------------------------------------------------------ fixtures


def ground_truth_pair(M, N, seed):
    """GThard with queries 0..2 unmatched and a second match here and there; GTsoft around."""
    rng = np.random.default_rng(seed)
    H = np.zeros((M, N), dtype=bool)
    H[(np.arange(N) * 5 + 3) % M, np.arange(N)] = True
    H[:, :3] = False
    H[rng.integers(0, M, 6), rng.integers(3, N, 6)] = True
    soft = H | np.roll(H, 1, axis=0) | np.roll(H, -1, axis=0)
    return H, soft


@pytest.fixture
def problem(tmp_path):
    S, S_db, S_q = random_problem(M, N, seed=11)
    H, soft = ground_truth_pair(M, N, 5)
    S[H] += 0.3                                        # something to find
    data = tmp_path / "data.npz"
    np.savez(data, S=S, S_db=S_db, S_q=S_q)
    gt = tmp_path / "gt.npz"
    np.savez(gt, GThard=H, GTsoft=soft)
    return data, gt, (S, S_db, S_q), (H, soft)


def handmade_sparse(seed=3):
    """An awkward scipy sparse M x N result: 0..7 entries per column (column 4 none, column 9
    a single one), values on a coarse grid (ties within columns), stored out of row order."""
    rng = np.random.default_rng(seed)
    rows, cols, vals = [], [], []
    for j in range(N):
        n = {4: 0, 9: 1}.get(j, int(rng.integers(2, 8)))
        r = rng.choice(M, n, replace=False)
        rows += list(r)
        cols += [j] * n
        vals += list(np.round(rng.random(n) * 4) / 4 - 0.3)      # -0.3 .. 0.7, many ties
    return scipy.sparse.csc_matrix((np.array(vals, dtype=np.float32), (rows, cols)), shape=(M, N))


def eval_json(*args):
    return json.loads(run_cli("eval", *args, "--json").stdout)


def no_part_files(folder):
    return not [f for f in os.listdir(folder) if f.endswith(".part")]


# ------------------------------------------------------------------ 1. prcl eval on sparse results


@pytest.mark.parametrize("over", ["matched", "all"])
def test_eval_reads_a_candidate_run_as_stored(cl_handle, problem, tmp_path, over):
    data, gt, (S, S_db, S_q), (H, soft) = problem
    out = tmp_path / "cand.npz"
    run_cli("optimize", data, "--candidates", 3, "--method", "min", "-o", out)
    r = prcl.optimize(S, S_db, S_q, method="min", candidates=3)       # the same run in Python
    ks = (1, 3, 7, 20)
    res = eval_json(out, "--gt", gt, "--recall-at", "1,3,7,20", "--recall-over", over)
    row = res["results"][0]
    assert row["name"] == f"{out}[sparse]" and row["stored"] == r.nnz
    # the metric on the SparseResult in Python (SPEC 9 through prcl.metrics) ...
    assert row["AP"] == pytest.approx(metrics.average_precision(r, H, soft), abs=1e-12)
    assert row["R@100P"] == pytest.approx(metrics.recall_at_100_precision(r, H, soft), abs=1e-12)
    for k in ks:
        assert row[f"R@{k}"] == pytest.approx(metrics.recall_at_k(r, H, k, soft, over=over), abs=1e-12)
    # ... and by the independent implementation above
    mask, V = mask_values(r.to_scipy())
    assert row["AP"] == pytest.approx(spec9_ap(mask, V, H, soft), abs=1e-9)
    assert row["R@100P"] == pytest.approx(spec9_r100p(mask, V, H, soft), abs=1e-9)
    for k in ks:
        assert row[f"R@{k}"] == pytest.approx(spec9_recall(mask, V, H, k, soft, over), abs=1e-12)
    # not densified: the dense metric of r.to_dense() (unstored = lowest stored) differs
    dense = r.to_dense()
    assert abs(row["AP"] - metrics.average_precision(dense, H, soft)) > 1e-4
    assert row["R@20"] != metrics.recall_at_k(dense, H, 20, soft, over=over)


def test_eval_table_prints_a_sparse_row_beside_a_dense_one(problem, tmp_path):
    data, gt, (S, *_), (H, soft) = problem
    C = handmade_sparse()
    p = tmp_path / "hand.npz"
    scipy.sparse.save_npz(p, C)                              # scipy's own writer (format as bytes)
    np.save(tmp_path / "S.npy", S)
    r = run_cli("eval", tmp_path / "S.npy", p, "--gt", gt)
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["matrix", "AP", "R@100P", "R@1", "R@5", "R@10"]
    mask, V = mask_values(C)
    want = [spec9_ap(mask, V, H, soft), spec9_r100p(mask, V, H, soft)] + [
        spec9_recall(mask, V, H, k, soft) for k in (1, 5, 10)]
    assert lines[3].split() == [f"{p}[sparse]"] + [f"{x:.3f}" for x in want]
    dense = [metrics.average_precision(S, H, soft), metrics.recall_at_100_precision(S, H, soft)]
    assert lines[2].split()[:3] == [str(tmp_path / "S.npy")] + [f"{x:.3f}" for x in dense]
    assert f"{C.nnz} of {M} x {N} entries stored" in r.stderr


def test_eval_pr_curve_and_picture_of_a_sparse_result(problem, tmp_path, monkeypatch):
    _, gt, _, (H, soft) = problem
    C = handmade_sparse(seed=8)
    res = prcl.SparseResult((M, N), C.indptr, C.indices, C.data)
    p = tmp_path / "res.npz"
    save_sparse(p, res, {"candidates": 4})                   # what prcl optimize --candidates writes
    got = {}
    monkeypatch.setattr(eval_module, "plot_pr_curves", lambda curves, path: got.update(curves=curves))
    monkeypatch.setattr(eval_module, "plot_matrices",
                        lambda mats, path, gt=None: got.update(mats=mats, gt=gt))
    run_cli("eval", p, "--gt", gt, "--plot", tmp_path / "pr.png", "--matrix-png", tmp_path / "m.png")
    (label, (P, R)), = got["curves"].items()
    mask, V = mask_values(C)
    Pw, Rw = spec9_curve(mask, V, H, soft)
    np.testing.assert_allclose(P, Pw, atol=1e-12)
    np.testing.assert_allclose(R, Rw, atol=1e-12)
    assert label == f"{p}[sparse] (AP {spec9_ap(mask, V, H, soft):.3f})"
    # the picture only: unstored entries hold the lowest stored value (SPEC 9)
    np.testing.assert_array_equal(got["mats"][f"{p}[sparse]"], res.to_dense())


def test_eval_sparse_shape_and_content_errors(problem, tmp_path):
    _, gt, _, _ = problem
    p = tmp_path / "t.npz"
    scipy.sparse.save_npz(p, handmade_sparse().T.tocsc())            # N x M
    cli_fails(1, rf"t\.npz\[sparse\]: is {N} x {M} but the ground truth .*gt\.npz is {M} x {N} "
                 r"\(transposed\?", "eval", p, "--gt", gt)
    b = tmp_path / "bad.npz"                                          # an index beyond M
    C = handmade_sparse()
    np.savez(b, data=C.data, indices=np.where(C.indices == C.indices.max(), M + 5, C.indices),
             indptr=C.indptr, format="csc", shape=np.array([M, N]))
    cli_fails(1, rf"bad\.npz: not a readable sparse matrix \(indices must lie in 0\.\.{M - 1}\)",
              "eval", b, "--gt", gt)
    g = tmp_path / "gts.npz"                                          # ground truth given as SIMS
    save_ground_truth(g, *frames_ground_truth(M, N, 1, sparse=True))
    cli_fails(1, r"gts\.npz: a sparse similarity matrix must hold real numbers, got booleans",
              "eval", g, "--gt", gt)


# ------------------------------------------------------------------ 2. --pairs / --matches


def read_pairs(path):
    return [tuple(line.split()) for line in path.read_text().splitlines()]


def read_matches(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_candidate_pairs_with_k_at_least_m_equal_the_dense_path(cl_handle, problem, tmp_path):
    data, *_ = problem
    kw = ("--max-iter", 3, "--tol", 0)
    run_cli("optimize", data, *kw, "--candidates", M + 2, "-o", tmp_path / "c.npz",
            "--pairs", tmp_path / "pc.txt", "--matches", tmp_path / "mc.csv", "--top", 6)
    run_cli("optimize", data, *kw, "-o", tmp_path / "d.npz",
            "--pairs", tmp_path / "pd.txt", "--matches", tmp_path / "md.csv", "--top", 6)
    C = scipy.sparse.load_npz(tmp_path / "c.npz")
    assert C.nnz == M * N                                            # every entry is a candidate
    # the dense code path on the same values: the very same files
    pairs.write_pairs(tmp_path / "pc_dense.txt", C.toarray(), 6)
    assert (tmp_path / "pc.txt").read_text() == (tmp_path / "pc_dense.txt").read_text()
    # and the dense run's pairs (its top 7 apart by more than the two runs differ)
    D = np.load(tmp_path / "d.npz")["S"]
    err = np.abs(C.toarray() - D).max()
    assert err < 1e-4
    top = -np.sort(-D, axis=0)[:7]
    assert np.diff(top, axis=0).max() < -2 * err
    assert read_pairs(tmp_path / "pc.txt") == read_pairs(tmp_path / "pd.txt")
    assert len(read_pairs(tmp_path / "pc.txt")) == 6 * N
    mc, md = read_matches(tmp_path / "mc.csv"), read_matches(tmp_path / "md.csv")
    assert [(m["query"], m["rank"], m["database"]) for m in mc] == \
        [(m["query"], m["rank"], m["database"]) for m in md]


def test_candidate_pairs_list_what_a_query_has(cl_handle, problem, tmp_path):
    data, _, (S, S_db, S_q), (H, soft) = problem
    gts = tmp_path / "gts.npz"
    save_ground_truth(gts, scipy.sparse.csr_matrix(H), scipy.sparse.csr_matrix(soft))
    r = run_cli("optimize", data, "--candidates", 2, "-o", tmp_path / "c.npz", "--pairs",
                tmp_path / "p.txt", "--matches", tmp_path / "m.csv", "--top", 4, "--gt", gts)
    res = prcl.optimize(S, S_db, S_q, candidates=2)
    mask, V = mask_values(res.to_scipy())
    counts = mask.sum(axis=0)
    assert counts.min() < 4 <= counts.max()                           # both kinds of query
    want = [(str(j), str(i)) for j in range(N) for i in ranked(mask, V, j)[:4]]
    assert read_pairs(tmp_path / "p.txt") == want
    short = int((counts < 4).sum())
    assert f"{short} quer" in r.stderr and "fewer than 4 candidates list what they have" in r.stderr
    rows = read_matches(tmp_path / "m.csv")
    assert [(m["query"], m["database"]) for m in rows] == want
    for m in rows:
        q, i = int(m["query"]), int(m["database"])
        assert np.float32(m["score"]) == np.float32(V[i, q])
        assert int(m["correct"]) == int(H[i, q])                        # from the sparse GT file
    ranks = [int(m["rank"]) for m in rows if m["query"] == str(int(np.argmin(counts)))]
    assert ranks == list(range(1, min(4, counts.min()) + 1))


def test_sparse_pairs_ties_and_empty_queries(tmp_path):
    """pairs.write_pairs / write_matches on a scipy sparse S: ties to the lower row, a query
    with no stored entry lists nothing, one with fewer than k what it has; with every entry
    stored (the 'K >= M' case) the same lines as the dense path, ties included."""
    C = handmade_sparse()
    mask, V = mask_values(C)
    names = [f"db{i}" for i in range(M)]
    pairs.write_pairs(tmp_path / "p.txt", C, 4, db_names=names)
    want = [(str(j), f"db{i}") for j in range(N) for i in ranked(mask, V, j)[:4]]
    assert read_pairs(tmp_path / "p.txt") == want
    assert not any(q == "4" for q, _ in want) and sum(q == "9" for q, _ in want) == 1
    pairs.write_matches(tmp_path / "m.csv", C, 4, GThard=mask)
    assert [(m["query"], m["database"]) for m in read_matches(tmp_path / "m.csv")] == \
        [(q, d[2:]) for q, d in want]
    assert {m["correct"] for m in read_matches(tmp_path / "m.csv")} == {"1"}
    full = np.round(np.random.default_rng(1).random((M, N)) * 3).astype(np.float32)   # ties
    pairs.write_pairs(tmp_path / "s.txt", scipy.sparse.csc_matrix(full), 5)
    pairs.write_pairs(tmp_path / "d.txt", full, 5)
    assert (tmp_path / "s.txt").read_text() == (tmp_path / "d.txt").read_text()
    with pytest.raises(prcl.InputError, match="non-finite stored value"):
        pairs.sparse_top_k(scipy.sparse.csc_matrix(np.where(full > 2, np.nan, full)), 2)


# ------------------------------------------------------------------ 3. sparse ground truth


@pytest.fixture
def gt_files(tmp_path):
    """The same GThard / GTsoft written by prcl gt dense and sparse (frames, awkward offset)."""
    dense, sparse = tmp_path / "gt_dense.npz", tmp_path / "gt_sparse.npz"
    base = ("gt", "--frames", 1, "--soft-frames", 3, "--offset", 2, "--shape", f"{M}x{N}")
    run_cli(*base, "--dense", "-o", dense)
    r = run_cli(*base, "--sparse", "-o", sparse)
    assert "(sparse)" in r.stderr
    H, soft = frames_ground_truth(M, N, 1, offset=2, soft=3)
    return dense, sparse, H, soft


def test_one_reader_gives_the_same_ground_truth(gt_files):
    dense, sparse, H, soft = gt_files
    Hs, Ss = io.load_ground_truth(sparse)
    assert scipy.sparse.issparse(Hs) and Hs.dtype == bool
    Hd, Sd = io.load_ground_truth(sparse, dense=True)
    np.testing.assert_array_equal(Hd, H)
    np.testing.assert_array_equal(Sd, soft)
    np.testing.assert_array_equal(Hs.toarray(), H)
    Hd2, Sd2 = load_ground_truth(dense)
    np.testing.assert_array_equal(Hd2, H)
    np.testing.assert_array_equal(Sd2, soft)
    # a MATLAB sparse GThard (scipy.io.loadmat gives scipy.sparse), 0/1 doubles
    mat = dense.with_suffix(".mat")
    scipy.io.savemat(mat, {"GThard": scipy.sparse.csc_matrix(H.astype(float)),
                           "GTsoft": scipy.sparse.csc_matrix(soft.astype(float))})
    Hm, Sm = io.load_ground_truth(mat, dense=True)
    np.testing.assert_array_equal(Hm, H)
    np.testing.assert_array_equal(Sm, soft)
    assert Hm.dtype == bool


def test_eval_and_optimize_read_sparse_ground_truth(cl_handle, gt_files, tmp_path):
    dense, sparse, H, soft = gt_files
    S = random_problem(M, N, seed=4)[0]
    S[H] += 0.2
    np.save(tmp_path / "S.npy", S)
    a = eval_json(tmp_path / "S.npy", "--gt", sparse)["results"][0]
    b = eval_json(tmp_path / "S.npy", "--gt", dense)["results"][0]
    assert a == b
    assert a["AP"] == pytest.approx(metrics.average_precision(S, H, soft), abs=1e-12)
    for g, name in ((sparse, "ms.csv"), (dense, "md.csv")):
        run_cli("optimize", tmp_path / "S.npy", "--no-seq", "-o", tmp_path / "o.npy",
                "--matches", tmp_path / name, "--top", 4, "--gt", g)
    ms, md = read_matches(tmp_path / "ms.csv"), read_matches(tmp_path / "md.csv")
    assert ms == md
    assert [int(m["correct"]) for m in ms] == [int(H[int(m["database"]), int(m["query"])]) for m in ms]


def test_online_reads_sparse_ground_truth(cl_handle, gt_files, tmp_path):
    dense, sparse, H, soft = gt_files
    S, S_db, S_q = random_problem(M, N, seed=2)
    p = tmp_path / "run.npz"
    np.savez(p, S=S, S_db=S_db, S_q=S_q)
    a = run_cli("online", p, "--eval", "--gt", sparse, "--max-iter", 3, "-o", tmp_path / "a.npz")
    b = run_cli("online", p, "--eval", "--gt", dense, "--max-iter", 3, "-o", tmp_path / "b.npz")
    assert a.stdout == b.stdout and "online ICM" in a.stdout
    raw = [ln for ln in a.stdout.splitlines() if ln.startswith("raw S")][0]
    assert raw.split()[2] == f"{metrics.average_precision(S, H, soft):.3f}"


def bad_gt_files(tmp_path):
    """Files that are not a ground truth of M x N: (name, path, message regex)."""
    out = []
    wrong = tmp_path / "wrong_shape.npz"
    save_ground_truth(wrong, *frames_ground_truth(M + 1, N, 1, sparse=True))
    out.append((wrong, rf"{M + 1} x {N}"))
    idx = tmp_path / "bad_index.npz"
    H = scipy.sparse.csr_matrix(frames_ground_truth(M, N, 1)[0])
    np.savez(idx, data=H.data, indices=H.indices + N, indptr=H.indptr, format="csr",
             shape=np.array([M, N]))
    out.append((idx, rf"bad_index\.npz: not a readable sparse matrix \(indices must lie in 0\.\.{N - 1}\)"))
    ptr = tmp_path / "bad_indptr.npz"
    np.savez(ptr, data=H.data, indices=H.indices, indptr=H.indptr[:-3], format="csr",
             shape=np.array([M, N]))
    out.append((ptr, rf"bad_indptr\.npz: not a readable sparse matrix \(indptr must hold {M + 1} offsets"))
    vals = tmp_path / "cand_as_gt.npz"                    # a candidate result given as --gt
    scipy.sparse.save_npz(vals, scipy.sparse.csc_matrix(handmade_sparse()))
    out.append((vals, r"cand_as_gt\.npz: ground truth must be boolean or 0/1, found -?0\.\d+ at \[\d+, \d+\]"))
    soft = tmp_path / "half_soft.npz"
    np.savez(soft, data=H.data, indices=H.indices, indptr=H.indptr, format="csr",
             shape=np.array([M, N]), GTsoft_data=H.data, GTsoft_indptr=H.indptr)
    out.append((soft, r"half_soft\.npz: sparse GTsoft is incomplete \(no GTsoft_indices\)"))
    cut = tmp_path / "truncated.npz"
    save_ground_truth(tmp_path / "ok.npz", H)
    cut.write_bytes((tmp_path / "ok.npz").read_bytes()[:200])
    out.append((cut, r"truncated\.npz: not a readable \.npz file"))
    return out


def test_bad_ground_truth_is_one_line_and_touches_no_output(cl_handle, tmp_path):
    S, S_db, S_q = random_problem(M, N, seed=6)
    p = tmp_path / "run.npz"
    np.savez(p, S=S, S_db=S_db, S_q=S_q)
    outs = {k: tmp_path / f"out_{k}" for k in ("on.npz", "opt.npy", "m.csv", "pr.png")}
    for o in outs.values():
        o.write_bytes(b"keep me")
    for gt, message in bad_gt_files(tmp_path):
        for args in (("eval", p, "--gt", gt),
                     ("eval", p, "--gt", gt, "--plot", outs["pr.png"]),
                     ("online", p, "--eval", "--gt", gt, "-o", outs["on.npz"]),
                     ("optimize", p, "-o", outs["opt.npy"], "--matches", outs["m.csv"],
                      "--gt", gt)):
            r = cli_fails(1, message, *args)
            err = [ln for ln in r.stderr.splitlines() if ln.strip()]
            assert len(err) == 1 and err[0].startswith("Error: "), r.stderr
    for o in outs.values():
        assert o.read_bytes() == b"keep me"
    assert no_part_files(tmp_path)
