"""The field's pipeline on the command line (issue 20): prcl eval / compare --recall-at,
--recall-over and positions as ground truth; prcl optimize --pairs / --matches; HDF5
descriptors in hloc's layout (--db-prefix / --q-prefix / --db-names / --q-names)."""
import csv
import json
import shutil

import h5py
import numpy as np
import pytest

from prcl import io, metrics
from prcl.pairs import top_k

from conftest import cli_fails, run_cli

DATA = io.packaged_data_dir()
GP = DATA / "gardenspoint_day_right__night_right.npz"


@pytest.fixture(scope="module", autouse=True)
def _device(cl_handle):
    """prcl optimize / compare run on the default OpenCL device (a missing one fails on CI)."""


def positions_csv(path, xy):
    np.savetxt(path, xy, delimiter=",", fmt="%.3f", header="easting,northing", comments="")
    return path


@pytest.fixture
def small(tmp_path):
    """A random 40 x 30 S whose queries 0..4 have no database image within 25 m."""
    rng = np.random.default_rng(7)
    D = np.c_[np.arange(40) * 30.0, np.zeros(40)] + [500000, 4000000]
    Q = D[5:35] + [0.0, 4.0]
    Q[:5] += [0.0, 1000.0]                                  # far away: no match
    S = rng.random((40, 30))
    S[np.arange(5, 30) + 5, np.arange(5, 30)] += 0.6 * (rng.random(25) > 0.3)
    H = np.sqrt(((D[:, None] - Q[None]) ** 2).sum(-1)) <= 25
    np.save(tmp_path / "S.npy", S)
    np.savez(tmp_path / "gt.npz", GThard=H)
    return {"S": S, "H": H, "dir": tmp_path, "db": positions_csv(tmp_path / "db.csv", D),
            "q": positions_csv(tmp_path / "q.csv", Q)}


# ------------------------------------------------------------------------------ eval


def test_eval_recall_at_and_over(small):
    d = small["dir"]
    for over in ("matched", "all"):
        r = run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--recall-at", "20,1,5,10",
                    "--recall-over", over, "--json")
        res = json.loads(r.stdout)
        row = res["results"][0]
        assert [k for k in row if k.startswith("R@") and k != "R@100P"] == ["R@1", "R@5", "R@10", "R@20"]
        for k in (1, 5, 10, 20):
            assert row[f"R@{k}"] == pytest.approx(metrics.recall_at_k(small["S"], small["H"], k, over=over))
        assert res["recall_over"] == over and res["queries"] == 30 and res["queries_matched"] == 25
        assert res["recall_meaning"].startswith("R@K:")
    all_ = json.loads(run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--recall-over", "all",
                              "--json").stdout)["results"][0]
    matched = json.loads(run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--json").stdout)["results"][0]
    assert all_["R@1"] == pytest.approx(matched["R@1"] * 25 / 30)       # 5 unmatched queries


def test_eval_prints_what_recall_means(small):
    d = small["dir"]
    r = run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--recall-over", "all")
    assert "over all 30 queries" in r.stderr and "VPR-methods-evaluation" in r.stderr
    r = run_cli("eval", d / "S.npy", "--gt", d / "gt.npz")
    assert "over the 25 queries that have a true match" in r.stderr
    assert r.stdout.splitlines()[0].split() == ["matrix", "AP", "R@100P", "R@1", "R@5", "R@10"]


def test_eval_ground_truth_from_positions(small):
    d = small["dir"]
    from_file = json.loads(run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--json").stdout)
    from_pos = json.loads(run_cli("eval", d / "S.npy", "--db-pos", small["db"], "--q-pos", small["q"],
                                  "--radius", 25, "--json").stdout)
    assert from_pos["results"][0] == {**from_file["results"][0], "name": from_pos["results"][0]["name"]}
    assert "25 m" in from_pos["ground_truth"]
    cli_fails(1, r"q\.csv \(3 m\): GThard has no true match", "eval", d / "S.npy", "--db-pos",
              small["db"], "--q-pos", small["q"], "--radius", 3)          # 4 m: nothing within 3 m


def test_eval_sparse_gt_file(small):
    d = small["dir"]
    run_cli("gt", "--db-pos", small["db"], "--q-pos", small["q"], "--sparse", "-o", d / "sp.npz")
    a = json.loads(run_cli("eval", d / "S.npy", "--gt", d / "sp.npz", "--json").stdout)["results"][0]
    b = json.loads(run_cli("eval", d / "S.npy", "--gt", d / "gt.npz", "--json").stdout)["results"][0]
    assert {k: v for k, v in a.items() if k != "name"} == {k: v for k, v in b.items() if k != "name"}


@pytest.mark.parametrize("args, msg", [
    ((), r"Missing option '--gt' \(or --db-pos and --q-pos\)"),
    (("--gt", "{gt}", "--db-pos", "{db}", "--q-pos", "{q}"), "either as --gt FILE or as --db-pos"),
    (("--db-pos", "{db}"), "--db-pos and --q-pos go together"),
    (("--gt", "{gt}", "--radius", "10"), "--radius needs --db-pos and --q-pos"),
    (("--db-pos", "{db}", "--q-pos", "{q}", "--radius", "30", "--soft-radius", "5"),
     "--soft-radius 5 is below --radius 30"),
    (("--gt", "{gt}", "--recall-at", "0,5"), "is not a list of positive integers"),
    (("--gt", "{gt}", "--recall-at", "a"), "is not a list of positive integers"),
    (("--gt", "{gt}", "--recall-over", "every"), "'every' is not one of 'matched', 'all'"),
])
def test_eval_usage_errors(small, args, msg):
    args = [a.format(gt=small["dir"] / "gt.npz", db=small["db"], q=small["q"]) for a in args]
    cli_fails(2, msg, "eval", small["dir"] / "S.npy", *args)


def test_eval_positions_of_the_wrong_size(small, tmp_path):
    short = positions_csv(tmp_path / "short.csv", np.zeros((3, 2)))
    cli_fails(1, r"S\.npy: is 40 x 30 but the ground truth .*short\.csv .* is 3 x 30",
              "eval", small["dir"] / "S.npy", "--db-pos", short, "--q-pos", small["q"])


# ------------------------------------------------------------------------------ compare


def test_compare_recall_tables_and_positions(small, tmp_path):
    np.savez(tmp_path / "only_s.npz", S=small["S"])                  # no GThard in the file
    r = run_cli("compare", tmp_path / "only_s.npz", "--methods", "raw", "--db-pos", small["db"],
                "--q-pos", small["q"], "--recall-at", "1,5", "--recall-over", "all", "--json")
    res = json.loads(r.stdout)
    row = res["datasets"][0]["results"]["raw"]
    for k in (1, 5):
        assert row[f"R@{k}"] == pytest.approx(metrics.recall_at_k(small["S"], small["H"], k, over="all"))
    assert res["recall_over"] == "all" and set(res["average"]["raw"]) >= {"R@1", "R@5"}
    text = run_cli("compare", tmp_path / "only_s.npz", "--methods", "raw", "--db-pos", small["db"],
                   "--q-pos", small["q"], "--recall-at", "1,5", "--recall-over", "all").stdout
    assert text.count("R@5 ") >= 1 and "over all 30 queries" in text
    cli_fails(1, r"only_s\.npz: no array named 'GThard'", "compare", tmp_path / "only_s.npz",
              "--methods", "raw")
    cli_fails(2, "exactly one DATA file", "compare", tmp_path / "only_s.npz", tmp_path / "only_s.npz",
              "--db-pos", small["db"], "--q-pos", small["q"])


def test_compare_csv_has_the_recall_columns(small, tmp_path):
    np.savez(tmp_path / "ds.npz", S=small["S"], GThard=small["H"])
    run_cli("compare", tmp_path / "ds.npz", "--methods", "raw", "--recall-at", "1,10",
            "--csv", tmp_path / "t.csv")
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == \
        "dataset,method,AP,R@100P,R@1,R@10,seconds"


# ------------------------------------------------------------------------------ optimize --pairs


def test_optimize_pairs_and_matches(tmp_path):
    shutil.copy(GP, tmp_path / "gp.npz")
    out = tmp_path / "S_opt.npz"
    r = run_cli("optimize", tmp_path / "gp.npz", "-o", out, "--pairs", tmp_path / "pairs.txt",
                "--matches", tmp_path / "m.csv", "--top", 5)
    S = np.load(out)["S"]
    idx = top_k(S, 5)
    lines = (tmp_path / "pairs.txt").read_text().splitlines()
    assert lines == [f"{j} {i}" for j in range(200) for i in idx[j]]
    rows = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert len(rows) == 1000 and list(rows[0]) == ["query", "rank", "database", "score", "correct"]
    G = np.load(GP)["GThard"]                                         # from the INPUT bundle
    for row in rows[:50]:
        j, i = int(row["query"]), int(row["database"])
        assert int(row["correct"]) == int(G[i, j]) and np.float32(row["score"]) == S[i, j]
    assert [int(r["rank"]) for r in rows[:5]] == [1, 2, 3, 4, 5]
    assert "pairs.txt: the 5 best database images of each of the 200 queries" in r.stderr


def test_optimize_names_lists_and_gt(small, tmp_path):
    d = small["dir"]
    (tmp_path / "db.txt").write_text("".join(f"db/{i:03d}.jpg\n" for i in range(40)))
    (tmp_path / "q.txt").write_text("".join(f"q/{j:03d}.jpg\n" for j in range(30)))
    run_cli("optimize", d / "S.npy", "-o", tmp_path / "o.npy", "--db-names", tmp_path / "db.txt",
            "--q-names", tmp_path / "q.txt", "--pairs", tmp_path / "p.txt", "--top", 2,
            "--matches", tmp_path / "m.csv", "--gt", d / "gt.npz", "--max-iter", 5)
    S = np.load(tmp_path / "o.npy")
    idx = top_k(S, 2)
    assert (tmp_path / "p.txt").read_text().splitlines()[:2] == [f"q/000.jpg db/{idx[0, 0]:03d}.jpg",
                                                                 f"q/000.jpg db/{idx[0, 1]:03d}.jpg"]
    rows = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert [int(r["correct"]) for r in rows] == [int(small["H"][i, j]) for j in range(30) for i in idx[j]]
    run_cli("optimize", d / "S.npy", "-o", tmp_path / "o2.npy", "--matches", tmp_path / "m2.csv",
            "--max-iter", 5)
    assert (tmp_path / "m2.csv").read_text().splitlines()[0] == "query,rank,database,score"


def test_optimize_retrieval_errors(small, tmp_path):
    d = small["dir"]
    S = d / "S.npy"
    cli_fails(2, "--top goes with --pairs or --matches", "optimize", S, "-o", tmp_path / "o.npy", "--top", 3)
    cli_fails(2, "--gt goes with --matches", "optimize", S, "-o", tmp_path / "o.npy", "--gt", d / "gt.npz")
    cli_fails(2, r"Invalid value for '--pairs'.*unsupported output type '.csv'", "optimize", S,
              "-o", tmp_path / "o.npy", "--pairs", tmp_path / "p.csv")
    cli_fails(2, r"Invalid value for '--matches'.*does not exist", "optimize", S,
              "-o", tmp_path / "o.npy", "--matches", tmp_path / "no" / "m.csv")
    (tmp_path / "few.txt").write_text("a\nb\n")
    cli_fails(1, r"few\.txt: 2 names for 40 database images", "optimize", S, "-o", tmp_path / "o.npy",
              "--db-names", tmp_path / "few.txt", "--pairs", tmp_path / "p.txt")
    (tmp_path / "sp.txt").write_text("".join(f"q {j}\n" for j in range(30)))      # first fields: all "q"
    cli_fails(1, r"sp\.txt: the name 'q' occurs twice", "optimize", S, "-o", tmp_path / "o.npy",
              "--q-names", tmp_path / "sp.txt", "--pairs", tmp_path / "p.txt")
    np.savez(tmp_path / "g.npz", GThard=np.ones((30, 40), bool))
    cli_fails(1, r"g\.npz: the ground truth is 30 x 40 but S is 40 x 30", "optimize", S,
              "-o", tmp_path / "o.npy", "--matches", tmp_path / "m.csv", "--gt", tmp_path / "g.npz")
    cli_fails(2, r"--db-prefix picks images of an HDF5 --db-desc", "optimize", S,
              "-o", tmp_path / "o.npy", "--db-prefix", "db/")
    assert not any((tmp_path / n).exists() for n in ("o.npy", "p.txt", "p.csv", "m.csv"))  # no output


# ------------------------------------------------------------------------------ HDF5 descriptors


@pytest.fixture
def h5(tmp_path):
    """hloc's global-descriptors file: db/ and query/ images in one file, unit descriptors."""
    rng = np.random.default_rng(11)
    X_db = rng.standard_normal((24, 16)).astype(np.float32)
    X_q = (X_db[2:22] + 0.3 * rng.standard_normal((20, 16))).astype(np.float32)
    X_db /= np.linalg.norm(X_db, axis=1, keepdims=True)
    X_q /= np.linalg.norm(X_q, axis=1, keepdims=True)
    path = tmp_path / "global-feats.h5"
    with h5py.File(path, "w") as f:
        for i in rng.permutation(24):                      # stored out of order
            f.create_group(f"db/{i:04d}.jpg").create_dataset("global_descriptor", data=X_db[i])
        for j in range(20):
            f.create_group(f"query/{j:04d}.jpg").create_dataset("global_descriptor", data=X_q[j])
    np.save(tmp_path / "X_db.npy", X_db)
    np.save(tmp_path / "X_q.npy", X_q)
    return path, X_db, X_q


def test_optimize_hdf5_descriptors_with_prefixes(h5, tmp_path):
    path, X_db, X_q = h5
    run_cli("optimize", "--db-desc", path, "--db-prefix", "db/", "--q-desc", path, "--q-prefix",
            "query/", "-o", tmp_path / "h.npy", "--pairs", tmp_path / "pairs.txt", "--top", 3,
            "--max-iter", 10)
    run_cli("optimize", "--db-desc", tmp_path / "X_db.npy", "--q-desc", tmp_path / "X_q.npy",
            "-o", tmp_path / "n.npy", "--max-iter", 10)
    S = np.load(tmp_path / "h.npy")
    np.testing.assert_array_equal(S, np.load(tmp_path / "n.npy"))          # same rows, same order
    idx = top_k(S, 3)
    assert (tmp_path / "pairs.txt").read_text().splitlines() == [
        f"query/{j:04d}.jpg db/{i:04d}.jpg" for j in range(20) for i in idx[j]]


def test_optimize_hdf5_names_list_orders(h5, tmp_path):
    path, X_db, X_q = h5
    order = [5, 1, 7, 3, 0, 2, 4, 6]
    (tmp_path / "db.txt").write_text("".join(f"db/{i:04d}.jpg\n" for i in order))
    (tmp_path / "q.txt").write_text("".join(f"query/{j:04d}.jpg\n" for j in range(6)))
    run_cli("optimize", "--db-desc", path, "--db-names", tmp_path / "db.txt", "--q-desc", path,
            "--q-names", tmp_path / "q.txt", "-o", tmp_path / "h.npy", "--no-seq", "--max-iter", 10)
    np.save(tmp_path / "a.npy", X_db[order])
    np.save(tmp_path / "b.npy", X_q[:6])
    run_cli("optimize", "--db-desc", tmp_path / "a.npy", "--q-desc", tmp_path / "b.npy",
            "-o", tmp_path / "n.npy", "--no-seq", "--max-iter", 10)
    np.testing.assert_array_equal(np.load(tmp_path / "h.npy"), np.load(tmp_path / "n.npy"))


def test_optimize_hdf5_errors(h5, tmp_path):
    path, _, _ = h5
    (tmp_path / "bad.txt").write_text("db/0000.jpg\ndb/0099.jpg\n")
    r = cli_fails(1, r"global-feats\.h5: no group 'db/0099\.jpg'", "optimize", "--db-desc", path,
                  "--db-names", tmp_path / "bad.txt", "--q-desc", path, "--q-prefix", "query/",
                  "-o", tmp_path / "o.npy")
    assert len(r.stderr.strip().splitlines()) == 1
    cli_fails(1, r"global-feats\.h5: no group starting with 'queries/' holds a 'global_descriptor'",
              "optimize", "--db-desc", path, "--db-prefix", "db/", "--q-desc", path, "--q-prefix",
              "queries/", "-o", tmp_path / "o.npy")
    cli_fails(2, "either --q-prefix or --q-names", "optimize", "--db-desc", path, "--q-desc", path,
              "--q-prefix", "query/", "--q-names", tmp_path / "bad.txt", "-o", tmp_path / "o.npy")
    assert not (tmp_path / "o.npy").exists()


# ------------------------------------------------------------------------------ the whole pipeline


def test_readme_pipeline_on_packaged_data(tmp_path):
    """positions -> prcl gt -> prcl optimize --pairs -> prcl eval --recall-over all, on the
    packaged Gardens Point pair (GThard there is i == j, GTsoft |i - j| <= 8): one place every
    30 m, each query 4 m beside its place; 25 m and 245 m give back the packaged ground truth."""
    shutil.copy(GP, tmp_path / "gp.npz")
    east = 500000.0 + 30.0 * np.arange(200)
    positions_csv(tmp_path / "db.csv", np.c_[east, np.full(200, 4180000.0)])
    positions_csv(tmp_path / "q.csv", np.c_[east, np.full(200, 4180004.0)])
    run_cli("gt", "--db-pos", tmp_path / "db.csv", "--q-pos", tmp_path / "q.csv", "--radius", 25,
            "--soft-radius", 245, "-o", tmp_path / "gt.npz")
    mine, packaged = np.load(tmp_path / "gt.npz"), np.load(GP)
    np.testing.assert_array_equal(mine["GThard"], packaged["GThard"])
    np.testing.assert_array_equal(mine["GTsoft"], packaged["GTsoft"])
    run_cli("optimize", tmp_path / "gp.npz", "-o", tmp_path / "S_opt.npz", "--pairs",
            tmp_path / "pairs.txt", "--top", 20)
    assert len((tmp_path / "pairs.txt").read_text().splitlines()) == 200 * 20
    res = json.loads(run_cli("eval", tmp_path / "gp.npz", tmp_path / "S_opt.npz", "--gt",
                             tmp_path / "gt.npz", "--recall-at", "1,5,10,20", "--recall-over", "all",
                             "--json").stdout)
    same = json.loads(run_cli("eval", tmp_path / "gp.npz", tmp_path / "S_opt.npz", "--gt", GP,
                              "--recall-at", "1,5,10,20", "--recall-over", "all", "--json").stdout)
    assert [{k: v for k, v in r.items() if k != "name"} for r in res["results"]] == \
        [{k: v for k, v in r.items() if k != "name"} for r in same["results"]]
    raw, opt = res["results"]
    assert raw["AP"] == pytest.approx(0.450, abs=0.005) and raw["R@1"] == pytest.approx(0.660)
    assert opt["R@1"] > raw["R@1"] and opt["AP"] > raw["AP"]
