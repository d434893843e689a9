"""prcl gt: ground truth files from positions or frame indices."""
import numpy as np
import pytest
import scipy.sparse

import prcl
from prcl.eval.ground_truth import load_ground_truth

from conftest import cli_fails, run_cli


def brute(D, Q, r):
    return np.sqrt(((D[:, None] - Q[None]) ** 2).sum(-1)) <= r


def csv_file(path, header, rows):
    path.write_text(header + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n")
    return path


@pytest.fixture
def positions(tmp_path):
    rng = np.random.default_rng(0)
    D = rng.uniform(0, 200, (60, 2)) + [500000.0, 4000000.0]
    Q = rng.uniform(0, 200, (45, 2)) + [500000.0, 4000000.0]
    return (csv_file(tmp_path / "DB.csv", "easting,northing", D),
            csv_file(tmp_path / "Q.csv", "easting,northing", Q), D, Q)


def test_gt_from_positions_issue_command(positions, tmp_path):
    db, q, D, Q = positions
    out = tmp_path / "gt.npz"
    r = run_cli("gt", "--db-pos", db, "--q-pos", q, "--radius", 25, "--soft-radius", 40, "-o", out)
    z = np.load(out)
    np.testing.assert_array_equal(z["GThard"], brute(D, Q, 25))
    np.testing.assert_array_equal(z["GTsoft"], brute(D, Q, 40))
    assert float(z["radius"]) == 25 and float(z["soft_radius"]) == 40
    assert "GThard 60 x 45 (dense)" in r.stderr and "queries with a match" in r.stderr
    H, S = prcl.io.load_ground_truth(out)                   # what prcl eval --gt reads
    assert H.shape == (60, 45) and S is not None


def test_gt_default_radius_25_and_quiet(positions, tmp_path):
    db, q, D, Q = positions
    out = tmp_path / "gt.npz"
    r = run_cli("-q", "gt", "--db-pos", db, "--q-pos", q, "-o", out)
    z = np.load(out)
    assert "GTsoft" not in z.files
    np.testing.assert_array_equal(z["GThard"], brute(D, Q, 25))
    assert r.stderr == ""


def test_gt_sparse_file(positions, tmp_path):
    db, q, D, Q = positions
    out = tmp_path / "gt.npz"
    r = run_cli("gt", "--db-pos", db, "--q-pos", q, "--soft-radius", 30, "--sparse", "-o", out)
    assert "(sparse)" in r.stderr
    np.testing.assert_array_equal(scipy.sparse.load_npz(out).toarray(), brute(D, Q, 25))
    H, S = load_ground_truth(out)
    np.testing.assert_array_equal(S.toarray(), brute(D, Q, 30))


def test_gt_latlon_and_at_names(tmp_path):
    db = tmp_path / "db.csv"
    db.write_text("lat,lon\n51.2,7.5\n51.2002,7.5\n51.3,7.5\n")
    q = tmp_path / "q.txt"                                   # @UTM names of the same zone
    q.write_text("query/@395201.31@5673135.24@a@.jpg\n")
    out = tmp_path / "gt.npz"
    run_cli("gt", "--db-pos", db, "--q-pos", q, "--radius", 25, "--utm-zone", "32N", "-o", out)
    z = np.load(out)
    np.testing.assert_array_equal(z["GThard"][:, 0], [True, True, False])   # 0.0002 deg = 22 m
    assert str(z["utm_zone"]) == "32N"


def test_gt_frames(tmp_path):
    out = tmp_path / "gt.npz"
    run_cli("gt", "--frames", 1, "--offset", 2, "--soft-frames", 3, "--shape", "9x6", "-o", out)
    z = np.load(out)
    i, j = np.mgrid[0:9, 0:6]
    np.testing.assert_array_equal(z["GThard"], np.abs(i - j - 2) <= 1)
    np.testing.assert_array_equal(z["GTsoft"], np.abs(i - j - 2) <= 3)


def test_gt_frames_like_packaged_data(tmp_path):
    data = prcl.io.packaged_path(prcl.io.packaged_datasets()[0])
    out = tmp_path / "gt.npz"
    run_cli("gt", "--frames", 0, "--like", data, "-o", out)
    G = np.load(data)["GThard"]
    np.testing.assert_array_equal(np.load(out)["GThard"], G)       # the packaged GT is i == j


@pytest.mark.parametrize("args, msg", [
    ((), "missing --db-pos and --q-pos"),
    (("--db-pos", "{db}"), "--db-pos and --q-pos go together"),
    (("--db-pos", "{db}", "--q-pos", "{q}", "--frames", "1"), "either --db-pos/--q-pos .* or --frames"),
    (("--db-pos", "{db}", "--q-pos", "{q}", "--radius", "30", "--soft-radius", "20"),
     "--soft-radius 20 is below --radius 30"),
    (("--db-pos", "{db}", "--q-pos", "{q}", "--shape", "3x3"), "--shape goes with --frames"),
    (("--frames", "1"), "--frames needs the matrix size"),
    (("--frames", "1", "--shape", "3x3", "--radius", "5"), "--radius goes with positions"),
    (("--frames", "3", "--soft-frames", "1", "--shape", "3x3"), "--soft-frames 1 is below --frames 3"),
    (("--frames", "1", "--shape", "3by3"), "is not M x N"),
    (("--frames", "-1", "--shape", "3x3"), "-1 is not in the range x>=0"),
])
def test_gt_usage_errors(positions, tmp_path, args, msg):
    db, q, _, _ = positions
    args = [a.format(db=db, q=q) for a in args]
    cli_fails(2, msg, "gt", *args, "-o", tmp_path / "gt.npz")
    assert not (tmp_path / "gt.npz").exists()


def test_gt_output_checked_first(positions, tmp_path):
    db, q, _, _ = positions
    cli_fails(2, "unsupported output type '.npy'", "gt", "--db-pos", db, "--q-pos", q,
              "-o", tmp_path / "gt.npy")
    cli_fails(2, "does not exist", "gt", "--db-pos", db, "--q-pos", q, "-o", tmp_path / "x" / "gt.npz")


@pytest.mark.parametrize("text, msg", [
    ("easting,northing\n1,2\n3,abc\n", r"bad.csv: line 3, column 'northing': 'abc' is not a number"),
    ("easting,northing\n1,2\nnan,1\n", r"bad.csv: line 3, column 'easting': nan is not finite"),
    ("foo,bar\n1,2\n", r"bad.csv: no position columns"),
    ("lat,lon\n200,1\n", r"bad.csv: latitude 0 is 200"),
])
def test_gt_bad_position_files_one_line(positions, tmp_path, text, msg):
    _, q, _, _ = positions
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    r = cli_fails(1, msg, "gt", "--db-pos", bad, "--q-pos", q, "-o", tmp_path / "gt.npz")
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "gt.npz").exists()


def test_gt_mixed_latlon_and_metres_needs_zone(positions, tmp_path):
    _, q, _, _ = positions
    ll = tmp_path / "ll.csv"
    ll.write_text("lat,lon\n36.1,-117.0\n")
    cli_fails(1, r"give the UTM zone of the metres \(e.g. --utm-zone 11N\)",
              "gt", "--db-pos", ll, "--q-pos", q, "-o", tmp_path / "gt.npz")


def test_gt_no_match_warns(tmp_path):
    db = csv_file(tmp_path / "db.csv", "easting,northing", [[0, 0]])
    q = csv_file(tmp_path / "q.csv", "easting,northing", [[1000, 0]])
    r = run_cli("gt", "--db-pos", db, "--q-pos", q, "-o", tmp_path / "gt.npz")
    assert "warning: no query has a match" in r.stderr


def test_gt_soft_below_default_radius(positions, tmp_path):
    db, q, _, _ = positions
    cli_fails(2, "--soft-radius 20 is below --radius 25", "gt", "--db-pos", db, "--q-pos", q,
              "--soft-radius", 20, "-o", tmp_path / "gt.npz")
