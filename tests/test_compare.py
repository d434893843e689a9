"""prcl compare (click.testing.CliRunner) and prcl optimize --enhance.

Small synthetic datasets (a route-like S with a true-match diagonal); the packaged data only
with the cheap methods. Every number in a table is checked against the library.
"""
import io as _io
import json
import re

import numpy as np
import pytest

import prcl
from prcl import baselines, io, metrics
from prcl.cli.compare import METHODS, StatusLine
from prcl.cli.options import Context

from test_cli import FakeTTY, need_matplotlib, png_size

from conftest import cli_fails, descriptor_route as route, run_cli


@pytest.fixture(scope="module", autouse=True)
def _device(cl_handle):
    """These tests run prcl on the default OpenCL device (a missing one fails on CI)."""


run, fails = run_cli, cli_fails


@pytest.fixture
def data(tmp_path):
    """a.npz: everything; b.npz: no S_db / S_q (delta must skip); c.npz: descriptors only."""
    a, b, c = route(24, 30, 1), route(20, 26, 2), route(22, 22, 3)
    paths = {k: tmp_path / f"{k}.npz" for k in "abc"}
    np.savez(paths["a"], **{k: a[k] for k in ("S", "S_db", "S_q", "GThard", "GTsoft")})
    np.savez(paths["b"], S=b["S"], GThard=b["GThard"])
    b = {"S": b["S"], "GThard": b["GThard"]}               # what b.npz holds
    np.savez(paths["c"], S=c["S"], GThard=c["GThard"], GTsoft=c["GTsoft"], D_db=c["D_db"], D_q=c["D_q"])
    return paths, {"a": a, "b": b, "c": c}


def ap(A, d):
    return metrics.average_precision(A, d["GThard"], d.get("GTsoft"))


def table_rows(text, metric):
    """{row label: [cells]} of the table whose header starts with metric."""
    lines = text.splitlines()
    start = next(i for i, l in enumerate(lines) if l.split() and l.split()[0] == metric)
    header = lines[start].split()[1:]
    rows = {}
    for line in lines[start + 2:]:
        if not line.strip():
            break
        cells = line.split()
        rows[cells[0]] = dict(zip(header, cells[1:]))
    return header, rows


def test_table_layout_values_best_mark_and_average(data):
    paths, d = data
    methods = ["raw", "seqslam", "delta", "diagonal", "icm-mul"]
    r = run("compare", paths["a"], paths["b"], "--methods", ",".join(methods))
    for metric in ("AP", "R@100P", "R@1"):
        header, rows = table_rows(r.stdout, metric)
        assert header == methods
        assert list(rows) == ["a", "b", "average"]
    header, rows = table_rows(r.stdout, "AP")
    want = {"a": {"raw": ap(d["a"]["S"], d["a"]),
                  "seqslam": ap(baselines.seqslam(d["a"]["S"]), d["a"]),
                  "delta": ap(baselines.delta(d["a"]["S"], d["a"]["S_db"], d["a"]["S_q"]), d["a"]),
                  "diagonal": ap(baselines.diagonal(d["a"]["S"]), d["a"]),
                  "icm-mul": ap(prcl.optimize(d["a"]["S"], d["a"]["S_db"], d["a"]["S_q"], preset="paper").S, d["a"])},
            "b": {"raw": ap(d["b"]["S"], d["b"]),
                  "seqslam": ap(baselines.seqslam(d["b"]["S"]), d["b"]),
                  "diagonal": ap(baselines.diagonal(d["b"]["S"]), d["b"]),
                  "icm-mul": ap(prcl.optimize(d["b"]["S"], preset="paper").S, d["b"])}}
    for name, vals in want.items():
        best = max(f"{v:.3f}" for v in vals.values())
        for m in methods:
            cell = rows[name][m]
            if m not in vals:
                assert cell == "-"
                continue
            assert cell.rstrip("*") == f"{vals[m]:.3f}"
            assert cell.endswith("*") == (f"{vals[m]:.3f}" == best)
        assert sum(c.endswith("*") for c in rows[name].values()) >= 1
    for m in methods:          # average over the datasets a method ran on (delta: a only)
        vals = [want[n][m] for n in want if m in want[n]]
        assert rows["average"][m].rstrip("*") == f"{np.mean(vals):.3f}"
    assert re.search(r"^note: delta skipped on b: needs S_db and S_q \(dot products\), or "
                     r"descriptors D_db and D_q$", r.stdout, re.M)
    assert "note: the average of delta is over the datasets it ran on" in r.stdout
    assert "device: " in r.stdout


def test_delta_from_descriptors_when_there_is_no_S_db(data):
    paths, d = data
    r = run("compare", paths["c"], "--methods", "delta,raw", "--json")
    res = json.loads(r.stdout)["datasets"][0]["results"]
    c = d["c"]
    from_descriptors = baselines.delta_descriptors(c["D_db"], c["D_q"])
    assert res["delta"]["AP"] == pytest.approx(ap(from_descriptors, c), abs=1e-12)
    assert res["delta"]["from"] == "D_db, D_q"
    # and it is the same Delta as from the dot products, entry by entry
    from_dots = baselines.delta(c["D_db"] @ c["D_q"].T, c["D_db"] @ c["D_db"].T, c["D_q"] @ c["D_q"].T)
    np.testing.assert_allclose(from_descriptors, from_dots, rtol=0, atol=2e-6)


def test_delta_prefers_the_descriptors(data, tmp_path):
    """A file with both D_db / D_q and S_db / S_q: Delta runs on the descriptors (its own
    input); the dot products S_db, S_q are then not used by it (here: deliberately wrong)."""
    _, d = data
    c = d["c"]
    np.savez(tmp_path / "both.npz", S=c["S"], GThard=c["GThard"], GTsoft=c["GTsoft"], D_db=c["D_db"],
             D_q=c["D_q"], S_db=np.eye(22), S_q=np.eye(22))
    res = json.loads(run("compare", tmp_path / "both.npz", "--methods", "delta", "--json").stdout)
    res = res["datasets"][0]["results"]["delta"]
    assert res["from"] == "D_db, D_q"
    assert res["AP"] == pytest.approx(ap(baselines.delta_descriptors(c["D_db"], c["D_q"]), c), abs=1e-12)
    assert res["AP"] != pytest.approx(ap(baselines.delta(c["S"], np.eye(22), np.eye(22)), c), abs=1e-3)


@pytest.mark.parametrize("error", [prcl.DeviceMemoryError("S needs 9.0 GiB of device memory;\n"
                                                          "the device has 8.0 GiB"),
                                   prcl.DivergenceError("ICM diverged at w_seq = 0"),
                                   MemoryError()])
def test_a_method_that_fails_on_one_dataset_is_a_note(data, tmp_path, monkeypatch, error):
    """One method failing on one dataset (device memory, a divergence) does not abort the
    run: every other number, the tables, the CSV and a one-line note still come out."""
    paths, d = data
    func, text = METHODS["seqslam"]

    def failing(ds, dev, progress):
        if ds.name == "a":
            raise error
        return func(ds, dev, progress)

    monkeypatch.setitem(METHODS, "seqslam", (failing, text))
    out = tmp_path / "t.csv"
    r = run("compare", paths["a"], paths["b"], "--methods", "raw,seqslam", "--csv", out)
    _, rows = table_rows(r.stdout, "AP")
    assert rows["a"]["seqslam"] == "-"
    assert rows["b"]["seqslam"].rstrip("*") == f"{ap(baselines.seqslam(d['b']['S']), d['b']):.3f}"
    assert rows["a"]["raw"].rstrip("*") == f"{ap(d['a']['S'], d['a']):.3f}"
    want = {prcl.DeviceMemoryError: "S needs 9.0 GiB of device memory; the device has 8.0 GiB",
            prcl.DivergenceError: "ICM diverged at w_seq = 0", MemoryError: "out of memory"}[type(error)]
    notes = [l for l in r.stdout.splitlines() if l.startswith("note: seqslam")]
    assert notes == [f"note: seqslam failed on a: {want}"]
    assert "note: the average of seqslam is over the datasets it ran on" in r.stdout
    assert [l.split(",")[:2] for l in out.read_text().splitlines()[1:]] == \
        [["a", "raw"], ["b", "raw"], ["b", "seqslam"]]
    r = run("compare", paths["a"], "--methods", "seqslam,raw", "--json")
    assert json.loads(r.stdout)["notes"] == [f"seqslam failed on a: {want}"]


def test_json_carries_numbers_seconds_and_notes(data):
    paths, d = data
    r = run("compare", paths["a"], paths["b"], "--methods", "raw,delta,icm-min/seqslam", "--json")
    out = json.loads(r.stdout)
    assert out["methods"] == ["raw", "delta", "icm-min/seqslam"]
    assert [x["name"] for x in out["datasets"]] == ["a", "b"]
    a = out["datasets"][0]
    assert (a["M"], a["N"]) == (24, 30)
    assert set(a["results"]) == {"raw", "delta", "icm-min/seqslam"}
    ref = prcl.optimize(d["a"]["S"], d["a"]["S_db"], d["a"]["S_q"], method="min", seq=False,
                        enhance="seqslam", preset="paper")
    res = a["results"]["icm-min/seqslam"]
    assert res["AP"] == pytest.approx(ap(ref.S, d["a"]), abs=1e-12)
    assert res["iterations"] == ref.iterations and res["w_seq"] == 0.0
    for x in out["datasets"]:
        for m, v in x["results"].items():
            assert set(v) >= {"AP", "R@100P", "R@1", "seconds"} and v["seconds"] >= 0
    assert "delta" not in out["datasets"][1]["results"]
    assert out["notes"] == ["delta skipped on b: needs S_db and S_q (dot products), or descriptors "
                            "D_db and D_q"]
    assert out["average"]["delta"]["datasets"] == 1 and out["average"]["raw"]["datasets"] == 2
    assert out["average"]["raw"]["AP"] == pytest.approx(
        np.mean([ap(d["a"]["S"], d["a"]), ap(d["b"]["S"], d["b"])]))
    assert r.stdout.lstrip().startswith("{")                  # JSON only on stdout


def test_csv_is_written_atomically_with_every_number(data, tmp_path):
    paths, d = data
    out = tmp_path / "t.csv"
    r = run("compare", paths["a"], paths["b"], "--methods", "raw,delta", "--csv", out)
    lines = out.read_text().splitlines()
    assert lines[0] == "dataset,method,AP,R@100P,R@1,seconds"
    rows = [l.split(",") for l in lines[1:]]
    assert [(x[0], x[1]) for x in rows] == [("a", "raw"), ("a", "delta"), ("b", "raw")]
    assert float(rows[0][2]) == pytest.approx(ap(d["a"]["S"], d["a"]), abs=1e-6)
    assert float(rows[2][4]) == pytest.approx(metrics.recall_at_k(d["b"]["S"], d["b"]["GThard"], 1), abs=1e-6)
    assert not list(tmp_path.glob(".t.csv.*"))                # no temporary left behind
    assert "wrote" in r.stderr
    # a failing run leaves an existing file alone
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    before = out.read_text()
    fails(1, r"bad\.npz: not an \.npz file", "compare", paths["a"], bad, "--csv", out)
    assert out.read_text() == before
    fails(2, r"Invalid value for '--csv'.*unsupported output type '\.txt'", "compare", paths["a"],
          "--csv", tmp_path / "t.txt")
    fails(2, r"Invalid value for '--csv'.*folder .* does not exist", "compare", paths["a"],
          "--csv", tmp_path / "no" / "t.csv")


def test_bad_files_are_one_line_errors_naming_them(data, tmp_path):
    paths, d = data
    a = d["a"]
    npy = tmp_path / "s.npy"
    np.save(npy, a["S"])
    fails(1, r"^Error: .*s\.npy: a dataset is an \.npz or \.mat file holding S and GThard", "compare", npy)
    np.savez(tmp_path / "nogt.npz", S=a["S"])
    fails(1, r"nogt\.npz: no array named 'GThard' \(keys present: S\); a dataset needs S and GThard",
          "compare", tmp_path / "nogt.npz")
    np.savez(tmp_path / "shape.npz", S=a["S"], GThard=a["GThard"].T)
    fails(1, r"shape\.npz\[S\]: is 24 x 30 but the ground truth \S*shape\.npz\[GThard\] is 30 x 24 "
          r"\(transposed\? rows must be database images\)", "compare", tmp_path / "shape.npz")
    np.savez(tmp_path / "shape2.npz", S=a["S"], GThard=a["GThard"][:20])
    r = fails(1, r"shape2\.npz\[S\]: is 24 x 30 but the ground truth \S*shape2\.npz\[GThard\] is 20 x 30$",
              "compare", tmp_path / "shape2.npz")
    S = a["S"].copy()
    S[3, 4] = np.nan
    np.savez(tmp_path / "nan.npz", S=S, GThard=a["GThard"])
    fails(1, r"nan\.npz\[S\] has 1 non-finite value \(NaN/inf\); the first is nan at \[3, 4\]",
          "compare", tmp_path / "nan.npz")
    np.savez(tmp_path / "db.npz", S=a["S"], GThard=a["GThard"], S_db=np.eye(5))
    fails(1, r"db\.npz\[S_db\]: must be 24 x 24 \(S is 24 x 30\), got 5 x 5", "compare", tmp_path / "db.npz")
    np.savez(tmp_path / "nogtm.npz", S=a["S"], GThard=np.zeros_like(a["GThard"]))
    fails(1, r"nogtm\.npz\[GThard\]: has no true match", "compare", tmp_path / "nogtm.npz")
    np.savez(tmp_path / "desc.npz", S=a["S"], GThard=a["GThard"], D_db=np.ones((24, 3)), D_q=np.ones((30, 4)))
    fails(1, r"desc\.npz: descriptors D_db 24 x 3 and D_q 30 x 4 do not fit S", "compare", tmp_path / "desc.npz")
    # checked before any work: nothing printed for the good file before the bad one
    r = fails(1, r"nogt\.npz", "compare", paths["a"], tmp_path / "nogt.npz", "--methods", "raw")
    assert r.stdout == ""


def test_a_method_that_cannot_run_is_a_note_not_a_crash(tmp_path):
    """One database image: every contrast window has one row, the enhanced S is constant."""
    d = route(1, 12, 4)
    np.savez(tmp_path / "one.npz", S=d["S"], GThard=np.ones((1, 12), dtype=bool))
    r = run("compare", tmp_path / "one.npz", "--methods", "raw,icm-mul+contrast")
    assert re.search(r"^note: icm-mul\+contrast skipped on one: S after contrast enhancement "
                     r"\(-DD\) is constant", r.stdout, re.M)
    _, rows = table_rows(r.stdout, "AP")
    assert rows["one"]["icm-mul+contrast"] == "-"


@pytest.mark.parametrize("value,match", [
    ("foo", r"Invalid value for '--methods': unknown method 'foo'; choose from raw, seqconv, "),
    ("raw,seqslm", r"unknown method 'seqslm'"),
    ("", r"Invalid value for '--methods': no method given"),
    (" , ", r"no method given"),
])
def test_methods_parsing_errors(data, value, match):
    paths, _ = data
    fails(2, match, "compare", paths["a"], "--methods", value)


def test_methods_parsing_accepts_case_spaces_duplicates(data):
    paths, _ = data
    r = run("compare", paths["a"], "--methods", "RAW, diagonal raw", "--json")
    assert json.loads(r.stdout)["methods"] == ["raw", "diagonal"]
    r = run("compare", paths["a"], "--methods", "all", "--json")
    assert json.loads(r.stdout)["methods"] == list(METHODS)


def test_no_dataset_is_a_usage_error():
    fails(2, r"give dataset files \(DATA\.\.\.\) or --packaged", "compare")
    fails(2, r"does not exist", "compare", "no-such-file.npz")


def test_packaged_runs_every_packaged_dataset():
    r = run("compare", "--packaged", "--methods", "raw,diagonal", "--json")
    out = json.loads(r.stdout)
    assert [x["name"] for x in out["datasets"]] == io.packaged_datasets()
    raw = {x["name"]: x["results"]["raw"]["AP"] for x in out["datasets"]}
    # the raw AP documented in prcl/data/README.md and issue 10
    assert raw["gardenspoint_day_right__night_right"] == pytest.approx(0.450, abs=0.002)
    assert raw["nordland357_spring__winter"] == pytest.approx(0.130, abs=0.002)
    r = run("compare", "--packaged", "--methods", "raw,diagonal")
    _, rows = table_rows(r.stdout, "AP")
    assert list(rows) == io.packaged_datasets() + ["average"]
    assert all(row["diagonal"].endswith("*") for row in rows.values())   # Diagonal beats raw


def test_mat_datasets(data, tmp_path):
    scipy_io = pytest.importorskip("scipy.io")
    _, d = data
    a = d["a"]
    scipy_io.savemat(tmp_path / "m.mat", {k: a[k] for k in ("S", "S_db", "S_q", "GThard")})
    r = run("compare", tmp_path / "m.mat", "--methods", "delta", "--json")
    res = json.loads(r.stdout)["datasets"][0]["results"]["delta"]
    assert res["AP"] == pytest.approx(metrics.average_precision(
        baselines.delta(a["S"], a["S_db"], a["S_q"]), a["GThard"]), abs=1e-12)


def test_plot_writes_one_png_per_dataset(data, tmp_path):
    need_matplotlib()
    paths, _ = data
    out = tmp_path / "plots"
    run("compare", paths["a"], paths["b"], "--methods", "raw,seqslam", "--plot", out)
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png"]
    w, h = png_size(out / "a.png")
    assert w > 100 and h > 100
    fails(2, r"Invalid value for '--plot': .*its parent folder .* does not exist", "compare",
          paths["a"], "--plot", tmp_path / "x" / "y")


def test_plot_needs_matplotlib(data, monkeypatch, tmp_path):
    import sys
    paths, _ = data
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    fails(1, r"Error: drawing pictures needs matplotlib", "compare", paths["a"], "--plot", tmp_path / "p")
    assert not (tmp_path / "p").exists()


def test_status_line_on_a_terminal_only():
    import click
    t = [0.0]
    stream = FakeTTY()
    s = StatusLine(stream=stream, enabled=True, clock=lambda: t[0], width=200)
    s.show("[1/2] a 24 x 30: raw ...")
    assert stream.getvalue() == "\r[1/2] a 24 x 30: raw ...\x1b[K"
    p = s.icm_progress("[2/2] a 24 x 30: icm-mul")
    t[0] = 1.0
    p(3, 0.25, 0.5)
    assert stream.getvalue().endswith("\r[2/2] a 24 x 30: icm-mul  iter 3  delta 0.25  w_seq 0.5\x1b[K")
    n = len(stream.getvalue())
    t[0] = 1.01
    p(4, 0.2, 0.5)                          # at most 10 redraws a second
    assert len(stream.getvalue()) == n
    s.close()
    assert stream.getvalue().endswith("\r\x1b[K")
    narrow = FakeTTY()
    StatusLine(stream=narrow, enabled=True, width=20).show("x" * 50)     # never wraps
    assert narrow.getvalue() == "\r" + "x" * 19 + "\x1b[K"
    plain = _io.StringIO()
    s = StatusLine(stream=plain)            # not a terminal
    s.show("x")
    assert plain.getvalue() == "" and not s.enabled
    with click.Context(click.Command("x"), obj=Context(-1)):
        assert not StatusLine(stream=FakeTTY()).enabled
    with click.Context(click.Command("x"), obj=Context(0)):
        assert StatusLine(stream=FakeTTY()).enabled


def test_no_progress_line_off_terminal(data):
    paths, _ = data
    r = run("compare", paths["a"], "--methods", "raw,icm-mul")
    assert "\r" not in r.stderr and "\x1b[K" not in r.stderr


def test_help_lists_the_methods():
    r = run("compare", "--help")
    text = re.sub(r"-\n\s+", "-", r.stdout)        # click wraps the option help at hyphens
    for m in METHODS:
        assert m in text
    assert "compare" in run("--help").stdout


# --- prcl optimize --enhance ----------------------------------------------------------------------

@pytest.mark.parametrize("enhance", ["contrast", "seqslam"])
def test_optimize_enhance_option(data, tmp_path, enhance):
    paths, d = data
    a = d["a"]
    out = tmp_path / "o.npz"
    run("optimize", paths["a"], "--method", "min", "--enhance", enhance, "-o", out)
    z = np.load(out)
    want = prcl.optimize(a["S"], a["S_db"], a["S_q"], method="min", enhance=enhance)
    np.testing.assert_allclose(z["S"], want.S, atol=1e-6)
    assert str(z["param_enhance"]) == enhance
    plain = prcl.optimize(a["S"], a["S_db"], a["S_q"], method="min")
    assert np.abs(want.S - plain.S).max() > 1e-2


def test_optimize_enhance_bad_value(data, tmp_path):
    paths, _ = data
    fails(2, r"Invalid value for '--enhance': 'sharpen' is not one of 'none', 'contrast', 'seqslam'",
          "optimize", paths["a"], "--enhance", "sharpen", "-o", tmp_path / "o.npy")


def test_unknown_device_is_one_line(data):
    paths, _ = data
    fails(1, r"^Error: unknown OpenCL device id '99:0'; available: ", "compare", paths["a"],
          "--device", "99:0")
