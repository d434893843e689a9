"""The prcl command line (click.testing.CliRunner): every command and every error class.

Error cases use small random inputs (23 x 31); the end-to-end tests use the packaged data.
Each error test checks the exit code (2: usage, click's; 1: data) AND the message, and
that no traceback escapes.
"""
import io as _io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

import prcl
from prcl import io, metrics
from prcl.cli.options import Context, Progress, attribute

from conftest import cli_fails, run_cli


def png_size(path):
    """(width, height) of a PNG, after checking its signature and IHDR chunk."""
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def need_matplotlib():
    if os.environ.get("CI", "").lower() == "true":
        import matplotlib  # noqa: F401  (the test extra installs it: a failure on CI)
        return
    pytest.importorskip("matplotlib")


DATA = io.packaged_data_dir()
GP = DATA / "gardenspoint_day_right__night_right.npz"
M, N = 23, 31


@pytest.fixture(scope="module", autouse=True)
def _device(cl_handle):
    """These tests run prcl on the default OpenCL device (a missing one fails on CI)."""


run, fails = run_cli, cli_fails


@pytest.fixture
def files(tmp_path):
    """Small random S (float64 .npy), symmetric S_db, S_q and a bundle .npz with all three."""
    rng = np.random.default_rng(3)
    S = rng.random((M, N))
    D = rng.random((M, M)); D = (D + D.T) / 2; np.fill_diagonal(D, 1)
    Q = rng.random((N, N)); Q = (Q + Q.T) / 2; np.fill_diagonal(Q, 1)
    paths = {"S": tmp_path / "s.npy", "db": tmp_path / "db.npy", "q": tmp_path / "q.npy",
             "bundle": tmp_path / "all.npz", "dir": tmp_path}
    np.save(paths["S"], S); np.save(paths["db"], D); np.save(paths["q"], Q)
    np.savez(paths["bundle"], S=S, S_db=D, S_q=Q)
    paths.update(arrays=(S, D, Q))
    return paths


# ------------------------------------------------------------------ group


def test_version_and_help():
    r = run("--version")
    assert r.stdout.strip() == f"prcl {prcl.__version__}"
    r = run("--help")
    for cmd in ("optimize", "seqconv", "eval", "demo", "devices"):
        assert cmd in r.stdout


def test_devices_lists_ids_and_marks_default():
    devs = prcl.devices()
    r = run("devices")
    for d in devs:
        assert re.search(rf"^ [* ] {re.escape(d.id)}\s+{d.type}\s+{re.escape(d.name)}", r.stdout, re.M)
    default = [d for d in devs if d.default]
    assert len(default) == 1
    assert re.search(rf"^ \* {re.escape(default[0].id)} ", r.stdout, re.M)
    r = run("-v", "devices")
    assert re.search(r"compute units, [\d.]+ GiB, max buffer", r.stdout)
    listed = json.loads(run("devices", "--json").stdout)
    assert [d["id"] for d in listed] == [d.id for d in devs]
    assert sum(d["default"] for d in listed) == 1


def test_no_opencl_driver_is_one_line(monkeypatch):
    from prcl.errors import DeviceError

    def none():
        raise DeviceError("no OpenCL platform found; install an OpenCL driver: `pip install 'pyopencl[pocl]'`")

    monkeypatch.setattr(prcl, "devices", none)
    fails(1, r"^Error: no OpenCL platform found; install an OpenCL driver", "devices")


def test_unknown_device_is_a_data_error(files, tmp_path):
    fails(1, r"Error: unknown OpenCL device id '99:0'; available: .*prcl devices",
          "optimize", files["S"], "--device", "99:0", "-o", tmp_path / "o.npy")
    fails(1, r"Error: no OpenCL device matches 'nosuchvendor'", "demo", "--device", "nosuchvendor")
    fails(1, r"Error: unknown OpenCL device id '99:0'", "seqconv", files["S"], "--device", "99:0",
          "-o", tmp_path / "o.npy")


# ------------------------------------------------------------------ optimize


def test_optimize_npy_matches_the_library(files, tmp_path):
    S, D, Q = files["arrays"]
    out = tmp_path / "o.npy"
    r = run("optimize", files["S"], "--db", files["db"], "--q", files["q"], "--method", "min", "-o", out)
    got = np.load(out)
    want = prcl.optimize(S, D, Q, method="min")
    assert got.dtype == np.float32 and got.shape == (M, N)
    np.testing.assert_allclose(got, want.S, atol=1e-6)
    assert re.search(rf"o\.npy: 23 x 31, {want.iterations} iterations, .*w_seq {want.w_seq:g}", r.stderr)


def test_optimize_npz_carries_the_facts(files, tmp_path):
    out = tmp_path / "o.npz"
    run("optimize", files["bundle"], "--method", "mul", "--w-seq", "0.3", "--w-excl-q", "5",
        "--max-iter", "50", "--tol", "1e-3", "--causal", "-o", out)
    z = np.load(out)                                      # no pickles
    S, D, Q = files["arrays"]
    want = prcl.optimize(S, D, Q, method="mul", w_seq=0.3, w_excl_q=5, max_iter=50, tol=1e-3, causal=True)
    np.testing.assert_allclose(z["S"], want.S, atol=1e-6)
    assert int(z["iterations"]) == want.iterations
    assert bool(z["converged"]) == want.converged
    assert float(z["w_seq"]) == want.w_seq and int(z["backoffs"]) == want.backoffs
    assert str(z["prcl_version"]) == prcl.__version__
    assert str(z["device"]) == want.device
    assert str(z["param_method"]) == "mul" and float(z["param_w_seq"]) == 0.3
    assert float(z["param_w_excl_q"]) == 5.0 and int(z["param_max_iter"]) == 50
    assert bool(z["param_causal"]) is True and bool(z["param_normalize"]) is True
    facts = io.read_facts(out)
    assert facts["source_db"].endswith("all.npz[S_db]") and facts["source_q"].endswith("all.npz[S_q]")


def test_optimize_on_stall_backoff(files, tmp_path):
    out = tmp_path / "o.npz"
    run("optimize", files["bundle"], "--method", "min", "--w-seq", "0.3", "--max-iter", "4",
        "--tol", "0", "--on-stall", "backoff", "-o", out)
    S, D, Q = files["arrays"]
    want = prcl.optimize(S, D, Q, method="min", w_seq=0.3, max_iter=4, tol=0, on_stall="backoff")
    z = np.load(out)
    assert want.backoffs == 2 and int(z["backoffs"]) == 2 and float(z["w_seq"]) == 0.1
    assert str(z["param_on_stall"]) == "backoff"
    np.testing.assert_allclose(z["S"], want.S, atol=1e-6)
    fails(2, r"Invalid value for '--on-stall'", "optimize", files["bundle"], "--on-stall", "retry",
          "-o", tmp_path / "p.npy")


def test_optimize_accelerate(files, tmp_path):
    out = tmp_path / "o.npz"
    run("optimize", files["bundle"], "--accelerate", "-o", out)
    S, D, Q = files["arrays"]
    want = prcl.optimize(S, D, Q, accelerate=True)
    plain = prcl.optimize(S, D, Q, method="mul")       # accelerate is for mul: the defaults keep it
    z = np.load(out)
    assert bool(z["param_accelerate"]) is True and int(z["iterations"]) == want.iterations
    np.testing.assert_allclose(z["S"], want.S, atol=1e-6)
    assert np.abs(z["S"] - plain.S).max() <= 1e-3              # the same fixed point (10 tol)
    fails(1, r"accelerate=True is for method .mul. only", "optimize", files["bundle"],
          "--accelerate", "--method", "min", "-o", tmp_path / "p.npy")


def test_bundle_equals_separate_files_and_no_db_no_q(files, tmp_path):
    run("optimize", files["bundle"], "-o", tmp_path / "a.npy")
    run("optimize", files["S"], "--db", files["db"], "--q", files["q"], "-o", tmp_path / "b.npy")
    run("optimize", files["bundle"], "--no-db", "--no-q", "-o", tmp_path / "c.npy")
    a, b, c = (np.load(tmp_path / f"{k}.npy") for k in "abc")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(c, prcl.optimize(files["arrays"][0]).S, atol=1e-6)
    assert np.abs(a - c).max() > 1e-3                     # the intra-set factors did something


def test_optimize_switches(files, tmp_path):
    S, D, Q = files["arrays"]
    run("optimize", files["S"], "--no-seq", "--no-normalize", "--L", "5", "-o", tmp_path / "o.npy")
    want = prcl.optimize(S, seq=False, normalize=False, L=5)
    np.testing.assert_allclose(np.load(tmp_path / "o.npy"), want.S, atol=1e-6)


def test_optimize_text_and_mat_inputs(files, tmp_path):
    S, D, Q = files["arrays"]
    np.savetxt(tmp_path / "s.csv", S, delimiter=",")
    run("optimize", tmp_path / "s.csv", "--db", files["db"], "-o", tmp_path / "o.npy")
    np.testing.assert_allclose(np.load(tmp_path / "o.npy"), prcl.optimize(S, D).S, atol=1e-5)
    scipy_io = pytest.importorskip("scipy.io")
    scipy_io.savemat(tmp_path / "d.mat", {"sims": S, "S_q": Q})
    run("optimize", tmp_path / "d.mat", "--key", "sims", "-o", tmp_path / "m.npy")
    np.testing.assert_allclose(np.load(tmp_path / "m.npy"), prcl.optimize(S, None, Q).S, atol=1e-5)


def test_npy_input_reaches_prcl_as_memmap_unconverted(files, tmp_path, monkeypatch):
    seen = {}
    real = prcl.optimize

    def spy(S, S_db=None, S_q=None, **kw):
        seen.update(S=S, S_db=S_db, S_q=S_q)
        return real(S, S_db, S_q, **kw)

    monkeypatch.setattr(prcl, "optimize", spy)
    run("optimize", files["S"], "--db", files["db"], "--q", files["q"], "-o", tmp_path / "o.npy")
    for k in ("S", "S_db", "S_q"):
        assert isinstance(seen[k], np.memmap), k           # never loaded into memory up front
        assert seen[k].dtype == np.float64                 # the one float32 conversion is prcl's


def test_descriptors(tmp_path):
    rng = np.random.default_rng(5)
    X_db, X_q = rng.random((M, 8)), rng.random((N, 8))
    np.save(tmp_path / "xd.npy", X_db)
    np.savez(tmp_path / "xq.npz", D_q=X_q)
    run("optimize", "--db-desc", tmp_path / "xd.npy", "--q-desc", tmp_path / "xq.npz", "--method", "min",
        "-o", tmp_path / "o.npz")
    want = prcl.optimize_descriptors(X_db, X_q, method="min")
    np.testing.assert_allclose(np.load(tmp_path / "o.npz")["S"], want.S, atol=1e-5)
    assert io.read_facts(tmp_path / "o.npz")["source_q_desc"].endswith("xq.npz[D_q]")


def test_descriptor_errors(tmp_path):
    rng = np.random.default_rng(5)
    np.save(tmp_path / "xd.npy", rng.random((M, 8)))
    np.save(tmp_path / "xq.npy", rng.random((N, 9)))
    out = tmp_path / "o.npy"
    fails(1, r"Error: .*xd\.npy, .*xq\.npy: X_db and X_q must have the same descriptor length, got 8 and 9",
          "optimize", "--db-desc", tmp_path / "xd.npy", "--q-desc", tmp_path / "xq.npy", "-o", out)
    fails(2, r"--db-desc and --q-desc go together", "optimize", "--db-desc", tmp_path / "xd.npy", "-o", out)
    fails(2, r"give either INPUT .* or --db-desc/--q-desc, not both", "optimize", tmp_path / "xd.npy",
          "--db-desc", tmp_path / "xd.npy", "--q-desc", tmp_path / "xq.npy", "-o", out)
    fails(2, r"missing INPUT", "optimize", "-o", out)


def test_contradicting_flags(files, tmp_path):
    fails(2, r"--db and --no-db contradict each other", "optimize", files["S"], "--db", files["db"],
          "--no-db", "-o", tmp_path / "o.npy")
    fails(2, r"--q and --no-q contradict each other", "optimize", files["S"], "--q", files["q"],
          "--no-q", "-o", tmp_path / "o.npy")


def test_asymmetric_intra_set_is_a_warning_naming_the_file(files, tmp_path):
    D = np.random.default_rng(0).random((M, M))
    np.save(tmp_path / "asym.npy", D)
    r = run("optimize", files["S"], "--db", tmp_path / "asym.npy", "-o", tmp_path / "o.npy")
    assert re.search(r"warning: .*asym\.npy: S_db is not symmetric", r.stderr)
    r = run("-q", "optimize", files["S"], "--db", tmp_path / "asym.npy", "-o", tmp_path / "o.npy")
    assert r.stderr == ""


def test_quiet_and_verbose(files, tmp_path):
    r = run("-q", "optimize", files["S"], "-o", tmp_path / "o.npy")
    assert r.stderr == "" and r.stdout == ""
    r = run("optimize", "-q", files["S"], "-o", tmp_path / "o.npy")
    assert r.stderr == ""
    r = run("-v", "optimize", files["S"], "-o", tmp_path / "o.npy")
    assert re.search(r"S: .*s\.npy, no S_db, no S_q", r.stderr)


# ------------------------------------------------------------------ optimize: bad input


def test_missing_input_file(tmp_path):
    fails(2, r"Invalid value for '\[INPUT\]': File '.*nope\.npy' does not exist",
          "optimize", tmp_path / "nope.npy", "-o", tmp_path / "o.npy")


def test_missing_db_file(files, tmp_path):
    fails(2, r"Invalid value for '--db': File '.*nope\.npy' does not exist",
          "optimize", files["S"], "--db", tmp_path / "nope.npy", "-o", tmp_path / "o.npy")


@pytest.mark.parametrize("name, content, message", [
    ("bad.npy", b"this is not numpy", r"bad\.npy: not a \.npy file \(no NumPy header\)"),
    ("bad.npz", b"PK\x03\x04 broken", r"bad\.npz: not a readable \.npz file \(corrupt or truncated zip archive\)"),
    ("bad.csv", b"1,2,3\n4,oops,6\n", r"bad\.csv: non-numeric value \(could not convert string 'oops'"),
])
def test_corrupt_file(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    fails(1, "Error: .*" + message, "optimize", tmp_path / name, "-o", tmp_path / "o.npy")


def test_wrong_key_lists_the_keys(tmp_path):
    np.savez(tmp_path / "ab.npz", alpha=np.ones((3, 3)), beta=np.ones((3, 3)))
    fails(1, r"ab\.npz: no array named 'S' \(keys present: alpha, beta\); choose one with --key",
          "optimize", tmp_path / "ab.npz", "-o", tmp_path / "o.npy")
    fails(1, r"ab\.npz: no array named 'gamma' \(keys present: alpha, beta\)",
          "optimize", tmp_path / "ab.npz", "--key", "gamma", "-o", tmp_path / "o.npy")


def test_nan_and_inf_count_and_first_position(tmp_path):
    A = np.random.default_rng(0).random((M, N))
    A[4, 7] = np.nan; A[9, 2] = np.inf; A[20, 30] = -np.inf
    np.save(tmp_path / "nan.npy", A)
    fails(1, r"Error: .*nan\.npy: S has 3 non-finite values \(NaN/inf\); the first is nan at \[4, 7\]",
          "optimize", tmp_path / "nan.npy", "-o", tmp_path / "o.npy")


def test_nan_in_db_names_the_db_file(files, tmp_path):
    D = np.load(files["db"]).copy(); D[1, 2] = np.nan
    np.save(tmp_path / "dbnan.npy", D)
    fails(1, r"Error: .*dbnan\.npy: S_db has 1 non-finite value \(NaN/inf\); the first is nan at \[1, 2\]",
          "optimize", files["S"], "--db", tmp_path / "dbnan.npy", "-o", tmp_path / "o.npy")


def test_constant_matrix(tmp_path):
    np.save(tmp_path / "c.npy", np.full((M, N), 0.5))
    fails(1, r"Error: .*c\.npy: S is constant \(every value is 0\.5\): it cannot be min-max normalised",
          "optimize", tmp_path / "c.npy", "-o", tmp_path / "o.npy")


@pytest.mark.parametrize("shape", [(7,), (3, 4, 5)])
def test_not_2d(tmp_path, shape):
    np.save(tmp_path / "v.npy", np.ones(shape))
    fails(1, rf"Error: .*v\.npy: S must be a 2-D matrix, got {len(shape)}-D", "optimize", tmp_path / "v.npy",
          "-o", tmp_path / "o.npy")


def test_non_numeric_array(tmp_path):
    np.save(tmp_path / "txt.npy", np.array([["a", "b"], ["c", "d"]]))
    fails(1, r"Error: .*txt\.npy: S must hold real numbers, got a string array",
          "optimize", tmp_path / "txt.npy", "-o", tmp_path / "o.npy")
    np.save(tmp_path / "obj.npy", np.array([[{}, {}]], dtype=object), allow_pickle=True)
    fails(1, r"Error: .*obj\.npy: holds Python objects, not numbers",
          "optimize", tmp_path / "obj.npy", "-o", tmp_path / "o.npy")


def test_db_wrong_size_and_not_square(files, tmp_path):
    np.save(tmp_path / "d_rect.npy", np.ones((M, M - 1)))
    fails(1, r"Error: .*d_rect\.npy: S_db must be M x M = 23 x 23 \(S is 23 x 31\), got 23 x 22",
          "optimize", files["S"], "--db", tmp_path / "d_rect.npy", "-o", tmp_path / "o.npy")
    fails(1, r"Error: .*q\.npy: S_db must be M x M = 23 x 23 \(S is 23 x 31\), got 31 x 31",
          "optimize", files["S"], "--db", files["q"], "-o", tmp_path / "o.npy")
    fails(1, r"Error: .*db\.npy: S_q must be N x N = 31 x 31 \(S is 23 x 31\), got 23 x 23",
          "optimize", files["S"], "--q", files["db"], "-o", tmp_path / "o.npy")


def test_single_image_with_its_intra_set_matrix(tmp_path):
    np.save(tmp_path / "row.npy", np.random.default_rng(0).random((1, N)))
    np.save(tmp_path / "one.npy", np.ones((1, 1)))
    fails(1, r"Error: .*one\.npy: S_db needs M >= 2 database images .*S has M = 1: leave out S_db",
          "optimize", tmp_path / "row.npy", "--db", tmp_path / "one.npy", "-o", tmp_path / "o.npy")
    np.save(tmp_path / "col.npy", np.random.default_rng(0).random((M, 1)))
    fails(1, r"Error: .*one\.npy: S_q needs N >= 2 query images",
          "optimize", tmp_path / "col.npy", "--q", tmp_path / "one.npy", "-o", tmp_path / "o.npy")


def test_unknown_method(files, tmp_path):
    fails(2, r"Invalid value for '--method': 'max' is not one of 'mul', 'min'",
          "optimize", files["S"], "--method", "max", "-o", tmp_path / "o.npy")


@pytest.mark.parametrize("opt", ["--w-seq", "--w-loop-db", "--w-excl-db", "--w-loop-q", "--w-excl-q", "--tol"])
def test_negative_weights(files, tmp_path, opt):
    fails(2, rf"Invalid value for '{opt}': -1\.0 is not in the range x>=0", "optimize", files["S"],
          opt, "-1", "-o", tmp_path / "o.npy")


def test_bad_iteration_budget_and_even_L(files, tmp_path):
    fails(2, r"Invalid value for '--max-iter': 0 is not in the range x>=1", "optimize", files["S"],
          "--max-iter", "0", "-o", tmp_path / "o.npy")
    fails(2, r"Invalid value for '--L': 4 is even", "optimize", files["S"], "--L", "4", "-o", tmp_path / "o.npy")


def test_output_folder_missing_or_bad_extension_before_any_work(files, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("computed before checking the output")

    monkeypatch.setattr(prcl, "optimize", boom)
    monkeypatch.setattr(io, "load_array", boom)
    fails(2, r"Invalid value for '--output' / '-o': .*o\.npy: the output folder '.*nofolder' does not exist",
          "optimize", files["S"], "-o", tmp_path / "nofolder" / "o.npy")
    fails(2, r"Invalid value for '--output' / '-o': .*o\.mat: unsupported output type '\.mat'; use \.npy or \.npz",
          "optimize", files["S"], "-o", tmp_path / "o.mat")
    fails(2, r"Missing option '--output' / '-o'", "optimize", files["S"])


def test_failed_run_leaves_existing_output_untouched(tmp_path):
    A = np.random.default_rng(0).random((M, N)); A[0, 0] = np.nan
    np.save(tmp_path / "nan.npy", A)
    out = tmp_path / "o.npy"
    out.write_bytes(b"previous result")
    fails(1, r"non-finite", "optimize", tmp_path / "nan.npy", "-o", out)
    assert out.read_bytes() == b"previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.npy", "o.npy"]


def test_interrupted_write_leaves_no_partial_file(files, tmp_path, monkeypatch):
    out = tmp_path / "o.npy"
    out.write_bytes(b"previous result")
    real_save = np.save

    def interrupted_save(f, arr, **kw):
        real_save(f, arr[: len(arr) // 2], **kw)           # half written, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "save", interrupted_save)
    r = run("optimize", files["S"], "-o", out, ok=False)
    # cli/checkpoint.py: Ctrl-C is one line and exit 130 (128 + SIGINT), no traceback
    assert r.exit_code == 130 and "Interrupted by SIGINT: no output written" in r.stderr
    assert "Traceback" not in r.stderr
    assert out.read_bytes() == b"previous result"
    assert not [p.name for p in files["dir"].iterdir() if p.name.startswith(".o.npy")]


# ------------------------------------------------------------------ seqconv


def test_seqconv(files, tmp_path):
    S = files["arrays"][0]
    r = run("seqconv", files["S"], "-o", tmp_path / "sc.npy")
    np.testing.assert_allclose(np.load(tmp_path / "sc.npy"), prcl.seqconv(S), atol=1e-6)
    assert "SeqConv (L = 11)" in r.stderr
    run("seqconv", files["bundle"], "--L", "5", "--causal", "-o", tmp_path / "sc.npz")
    z = np.load(tmp_path / "sc.npz")
    np.testing.assert_allclose(z["S"], prcl.seqconv(S, L=5, causal=True), atol=1e-6)
    assert int(z["param_L"]) == 5 and bool(z["param_causal"]) and str(z["method"]) == "seqconv"


def test_seqconv_errors(files, tmp_path):
    fails(2, r"Invalid value for '--L': 6 is even", "seqconv", files["S"], "--L", "6", "-o", tmp_path / "o.npy")
    A = np.load(files["S"]).copy(); A[2, 3] = np.inf
    np.save(tmp_path / "inf.npy", A)
    fails(1, r"Error: .*inf\.npy: S has 1 non-finite value \(NaN/inf\); the first is inf at \[2, 3\]",
          "seqconv", tmp_path / "inf.npy", "-o", tmp_path / "o.npy")
    fails(2, r"the output folder .* does not exist", "seqconv", files["S"], "-o", tmp_path / "x" / "o.npy")


# ------------------------------------------------------------------ eval


@pytest.fixture
def gt_files(files, tmp_path):
    S = files["arrays"][0]
    hard = np.zeros((M, N), dtype=bool)
    hard[np.arange(M), np.arange(M)] = True
    np.savez(tmp_path / "gt.npz", GThard=hard, GTsoft=hard)
    np.save(tmp_path / "gt.npy", hard)
    good = S + 3 * hard
    np.save(tmp_path / "good.npy", good)
    return {"hard": hard, "good": tmp_path / "good.npy", "npz": tmp_path / "gt.npz", "npy": tmp_path / "gt.npy"}


def test_eval_table_and_json(files, gt_files):
    r = run("eval", files["S"], gt_files["good"], "--gt", gt_files["npz"])
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["matrix", "AP", "R@100P", "R@1", "R@5", "R@10"]
    assert len(lines) == 4 and lines[2].split()[0].endswith("s.npy") and lines[3].split()[0].endswith("good.npy")
    assert lines[3].split()[1:] == ["1.000"] * 5                 # the planted diagonal is found
    S = files["arrays"][0]
    res = json.loads(run("eval", files["S"], gt_files["good"], "--gt", gt_files["npy"], "--json").stdout)
    raw = res["results"][0]
    assert raw["AP"] == pytest.approx(metrics.average_precision(S, gt_files["hard"]))
    assert raw["R@100P"] == pytest.approx(metrics.recall_at_100_precision(S, gt_files["hard"]))
    for k in (1, 5, 10):
        assert raw[f"R@{k}"] == pytest.approx(metrics.recall_at_k(S, gt_files["hard"], k))
    assert res["results"][1]["AP"] == pytest.approx(1.0)


def test_eval_shape_mismatch_and_bad_gt(files, gt_files, tmp_path):
    np.save(tmp_path / "t.npy", np.load(files["S"]).T)
    fails(1, r"Error: .*t\.npy: is 31 x 23 but the ground truth .*gt\.npz is 23 x 31 \(transposed\?",
          "eval", tmp_path / "t.npy", "--gt", gt_files["npz"])
    np.save(tmp_path / "g2.npy", np.full((M, N), 3))
    fails(1, r"Error: .*g2\.npy: ground truth must be boolean or 0/1, found 3 at \[0, 0\]",
          "eval", files["S"], "--gt", tmp_path / "g2.npy")
    fails(2, r"Missing option '--gt'", "eval", files["S"])
    fails(2, r"Missing argument 'SIMS\.\.\.'", "eval", "--gt", gt_files["npz"])
    np.save(tmp_path / "none.npy", np.zeros((M, N), dtype=bool))
    fails(1, r"GThard has no true match", "eval", files["S"], "--gt", tmp_path / "none.npy")


def test_eval_pictures(files, gt_files, tmp_path):
    need_matplotlib()
    run("eval", files["S"], gt_files["good"], "--gt", gt_files["npz"], "--plot", tmp_path / "pr.png",
        "--matrix-png", tmp_path / "m.png")
    w, h = png_size(tmp_path / "pr.png")
    assert w > 300 and h > 300
    w, h = png_size(tmp_path / "m.png")
    assert w > 2 * h                                             # raw, good, ground truth


def test_eval_picture_checks_before_work(files, gt_files, tmp_path, monkeypatch):
    import sys
    fails(2, r"Invalid value for '--plot': .*pr\.jpg: unsupported output type '\.jpg'; use \.png",
          "eval", files["S"], "--gt", gt_files["npz"], "--plot", tmp_path / "pr.jpg")
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)   # as if matplotlib were missing
    fails(1, r"Error: drawing pictures needs matplotlib.*pip install 'prcl\[plot\]'",
          "eval", files["S"], "--gt", gt_files["npz"], "--plot", tmp_path / "pr.png")
    assert not (tmp_path / "pr.png").exists()


# ------------------------------------------------------------------ end to end on real data


def test_optimize_then_eval_on_packaged_data(tmp_path):
    out = tmp_path / "min.npz"
    run("optimize", GP, "--method", "min", "-o", out)
    res = json.loads(run("eval", GP, out, "--gt", GP, "--json").stdout)["results"]
    raw, opt = res[0]["AP"], res[1]["AP"]
    assert raw == pytest.approx(0.450, abs=0.01)
    assert opt >= 0.99 and opt > raw
    assert res[1]["R@1"] >= res[0]["R@1"]


# ------------------------------------------------------------------ demo


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo") / "pics"
    args = ["demo"]
    try:
        import matplotlib  # noqa: F401
        args += ["--plot", str(d)]
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            raise
    return run(*args), d


def test_demo_prints_credit_and_table(demo_run):
    r, _ = demo_run
    out = r.stdout
    assert "Gardens Point Walking" in out and "A. Glover" in out and "10.5281/zenodo.4590133" in out
    assert "Gardens Point Walking, day right (database) vs. night right (queries), 200 x 200" in out
    rows = {l.split()[0]: l.split() for l in out.splitlines() if l.split() and l.split()[0] in
            ("raw", "SeqConv", "ICM_mul+seq", "ICM_min+seq", "defaults")}
    assert list(rows) == ["raw", "SeqConv", "ICM_mul+seq", "ICM_min+seq", "defaults"]
    header = next(l for l in out.splitlines() if l.startswith("method"))
    assert header.split()[:5] == ["method", "AP", "R@100P", "R@1", "time"]
    ap = {k: float(v[1]) for k, v in rows.items()}
    assert ap["raw"] == pytest.approx(0.450, abs=0.01)
    assert ap["ICM_min+seq"] >= 0.99
    assert ap["ICM_mul+seq"] == pytest.approx(0.888, abs=0.01)
    assert ap["SeqConv"] > ap["raw"]
    # the defaults' row beside the paper's: chosen from the data, at least the paper's best
    assert ap["defaults"] >= max(ap["ICM_mul+seq"], ap["ICM_min+seq"]) - 0.02
    assert "prcl defaults: min, dense, enhance none, calibrate max" in out
    assert rows["SeqConv"][4] .replace(".", "").isdigit() and rows["SeqConv"][5] == "s"


def test_demo_pictures(demo_run):
    need_matplotlib()
    _, d = demo_run
    for name in ("pr.png", "matrices.png"):
        w, h = png_size(d / name)
        assert w > 300 and h > 200


def test_demo_lists_datasets_and_rejects_unknown():
    r = run("demo", "--list")
    names = io.packaged_datasets()
    for n in names:
        assert n in r.stdout
    assert "(default)" in r.stdout
    fails(2, r"Invalid value for '--dataset': 'mars' is not one of", "demo", "--dataset", "mars")
    assert "nordland357_spring__winter" in run("demo", "--help").stdout


def test_demo_json_other_dataset():
    res = json.loads(run("demo", "--dataset", "gardenspoint_day_left__day_right", "--json").stdout)
    assert res["dataset"] == "gardenspoint_day_left__day_right" and res["M"] == 200
    methods = [r["method"] for r in res["results"]]
    assert methods == ["raw", "SeqConv", "ICM_mul+seq", "ICM_min+seq", "defaults"]
    assert res["results"][4]["choice"]["method"] == "min"
    ap = {r["method"]: r["AP"] for r in res["results"]}
    assert ap["raw"] == pytest.approx(0.26, abs=0.01)
    assert ap["ICM_min+seq"] > ap["raw"] + 0.3
    assert res["results"][3]["iterations"] >= 1 and "Glover" in res["credit"]


def test_demo_plot_folder_parent_missing(tmp_path):
    fails(2, r"Invalid value for '--plot': .*a/b: its parent folder '.*a' does not exist",
          "demo", "--plot", tmp_path / "a" / "b")


def test_demo_plot_needs_matplotlib(monkeypatch, tmp_path):
    import sys
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    fails(1, r"Error: drawing pictures needs matplotlib", "demo", "--plot", tmp_path / "p")
    assert not (tmp_path / "p").exists()


# ------------------------------------------------------------------ progress bar and helpers


class FakeTTY(_io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_after_one_second_only_on_a_terminal():
    t = [0.0]
    stream = FakeTTY()
    p = Progress(200, 1e-4, stream=stream, enabled=True, clock=lambda: t[0])
    p(1, 0.5, 0.5)
    assert stream.getvalue() == ""                           # under a second: nothing
    t[0] = 1.5
    p(2, 0.25, 0.5)
    text = stream.getvalue()
    assert "iter    2/200" in text and "delta      0.25" in text and "w_seq 0.5" in text
    t[0] = 1.55
    p(3, 0.2, 0.5)
    assert stream.getvalue() == text                         # redrawn at most 10 times a second
    t[0] = 2.0
    p(4, 3.0, 0.4)                                           # a backoff restarted the budget
    assert "iter    1/200" in stream.getvalue() and "backoffs 1" in stream.getvalue()
    p.close()
    assert stream.getvalue().endswith("\r\x1b[K")


def test_progress_bar_silent_off_terminal_and_with_quiet():
    import click
    stream = _io.StringIO()                                  # not a terminal
    p = Progress(10, 1e-4, stream=stream, clock=lambda: 100.0)
    p(1, 0.1, 0.5)
    assert stream.getvalue() == "" and not p.enabled
    with click.Context(click.Command("x"), obj=Context(-1)):
        p = Progress(10, 1e-4, stream=FakeTTY(), clock=lambda: 100.0)
        assert not p.enabled
    with click.Context(click.Command("x"), obj=Context(0)):
        assert Progress(10, 1e-4, stream=FakeTTY()).enabled


def test_attribute_names_the_file():
    files = {"S": "a.npy", "S_db": "b.npy", "X_db": "x.npy", "X_q": "y.npy"}
    assert attribute("S_db must be M x M", files) == "b.npy: S_db must be M x M"
    assert attribute("S has 1 non-finite value", files) == "a.npy: S has 1 non-finite value"
    assert attribute("X_db and X_q must have", files) == "x.npy, y.npy: X_db and X_q must have"
    assert attribute("Something else", files) == "Something else"
    assert attribute("S_q is constant", files) == "S_q is constant"          # no file for S_q
    assert attribute("S_q is constant", {"S_q": None}) == "S_q is constant"


def test_demo_plot_folder_that_cannot_be_created():
    fails(2, r"Invalid value for '--plot': /proc/prcl-no-such-dir: cannot create the folder",
          "demo", "--plot", "/proc/prcl-no-such-dir")


def test_db_key_picks_another_array_of_the_input_bundle(files, tmp_path):
    S, D, Q = files["arrays"]
    bundle = tmp_path / "alt.npz"
    D2 = np.eye(M) * 0.5 + 0.25
    np.savez(bundle, S=S, S_db=D, other=D2)
    out_a, out_b = tmp_path / "a.npy", tmp_path / "b.npy"
    np.save(tmp_path / "d2.npy", D2)
    run("optimize", bundle, "--db-key", "other", "--max-iter", "3", "-o", out_a)
    run("optimize", files["S"], "--db", tmp_path / "d2.npy", "--max-iter", "3", "-o", out_b)
    np.testing.assert_array_equal(np.load(out_a), np.load(out_b))      # the 'other' array was used
    fails(1, r"alt\.npz: no array named 'nope'", "optimize", bundle, "--db-key", "nope", "-o", out_a)


def test_db_key_without_a_bundle_is_a_usage_error(files, tmp_path):
    fails(2, r"--db-key needs --db FILE or an \.npz/\.mat INPUT", "optimize", files["S"],
          "--db-key", "S_db", "-o", tmp_path / "o.npy")


def test_write_error_is_one_line(files, tmp_path, monkeypatch):
    def disk_full(*a, **k):
        raise OSError(28, "No space left on device", str(tmp_path / "o.npy"))
    monkeypatch.setattr(io, "write_atomic", disk_full)
    monkeypatch.setattr(io.write, "write_atomic", disk_full)      # save_matrix's own lookup
    fails(1, r"Error: .*o\.npy: No space left on device", "optimize", files["S"], "--max-iter", "2",
          "-o", tmp_path / "o.npy")
    assert not (tmp_path / "o.npy").exists()
