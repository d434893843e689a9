"""prcl.io (reading, atomic writing, packaged data) and prcl.plots (PNG pictures)."""
import json
import os
import struct
import sys

import numpy as np
import pytest

from prcl import io
from prcl.errors import InputError, PrclError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path):
    """(width, height) of a PNG, after checking its signature and IHDR chunk."""
    data = open(path, "rb").read()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


def need_matplotlib():
    if os.environ.get("CI", "").lower() == "true":
        import matplotlib  # noqa: F401  (the test extra installs it: a failure on CI)
        return
    pytest.importorskip("matplotlib")


@pytest.fixture
def A():
    return np.random.default_rng(1).random((23, 31))


# ------------------------------------------------------------------ reading


def test_npy_is_memory_mapped_and_not_converted(tmp_path, A):
    p = tmp_path / "s.npy"
    np.save(p, A)                                   # float64 on disk
    X, lab = io.load_array(p)
    assert isinstance(X, np.memmap)
    assert X.dtype == np.float64 and not X.flags.writeable
    assert lab == str(p)
    np.testing.assert_array_equal(X, A)


def test_npz_default_key_explicit_key_and_single_array(tmp_path, A):
    p = tmp_path / "d.npz"
    np.savez(p, S=A, other=A[:3])
    X, lab = io.load_array(p)
    assert lab == f"{p}[S]"
    np.testing.assert_array_equal(X, A)
    X, lab = io.load_array(p, key="other")
    assert X.shape == (3, 31) and lab.endswith("[other]")
    q = tmp_path / "one.npz"
    np.savez(q, A)                                  # arr_0 only: taken without a key
    X, lab = io.load_array(q)
    assert lab.endswith("[arr_0]")


def test_npz_wrong_key_lists_keys(tmp_path, A):
    p = tmp_path / "ab.npz"
    np.savez(p, alpha=A, beta=A)
    with pytest.raises(InputError, match=r"ab\.npz: no array named 'S' \(keys present: alpha, beta\); choose one with --key"):
        io.load_array(p)
    with pytest.raises(InputError, match=r"no array named 'gamma' \(keys present: alpha, beta\)"):
        io.load_array(p, key="gamma")


def test_key_on_single_matrix_file_is_an_error(tmp_path, A):
    p = tmp_path / "s.npy"
    np.save(p, A)
    with pytest.raises(InputError, match=r"s\.npy: a \.npy file holds one matrix; --key applies"):
        io.load_array(p, key="S")


def test_mat_file(tmp_path, A):
    scipy_io = pytest.importorskip("scipy.io")
    p = tmp_path / "d.mat"
    scipy_io.savemat(p, {"S": A, "S_db": A[:, :23]})
    X, lab = io.load_array(p)
    np.testing.assert_allclose(X, A)
    assert lab.endswith("[S]")
    assert set(io.open_bundle(p)) == {"S", "S_db"}
    with pytest.raises(InputError, match=r"keys present: S, S_db"):
        io.load_array(p, key="nope")


def test_mat_without_scipy_says_how_to_install(tmp_path, monkeypatch, A):
    p = tmp_path / "d.mat"
    p.write_bytes(b"MATLAB 5.0")
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    with pytest.raises(InputError, match=r"d\.mat: reading \.mat files needs scipy \(a prcl dependency\): pip install scipy"):
        io.load_array(p)


@pytest.mark.parametrize("sep", [",", ";", "\t", " "])
def test_text_tables(tmp_path, A, sep):
    p = tmp_path / ("s.csv" if sep != " " else "s.txt")
    np.savetxt(p, A, delimiter=sep)
    X, _ = io.load_array(p)
    np.testing.assert_allclose(X, A)


def test_one_row_text_is_still_2d(tmp_path):
    p = tmp_path / "row.csv"
    p.write_text("1,2,3\n")
    X, _ = io.load_array(p)
    assert X.shape == (1, 3)


def test_text_non_numeric(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("1,2,3\n4,x,6\n")
    with pytest.raises(InputError, match=r"t\.csv: non-numeric value \(could not convert string 'x'"):
        io.load_array(p)


def test_text_empty(tmp_path):
    p = tmp_path / "e.txt"
    p.write_text("\n# nothing\n")
    with pytest.raises(InputError, match=r"e\.txt: is empty"):
        io.load_array(p)


@pytest.mark.parametrize("content, message", [
    (b"garbage", r"bad\.npy: not a \.npy file \(no NumPy header\)"),
    (b"", r"bad\.npy: not a \.npy file \(no NumPy header; the file is empty\)"),
])
def test_corrupt_npy(tmp_path, content, message):
    p = tmp_path / "bad.npy"
    p.write_bytes(content)
    with pytest.raises(InputError, match=message):
        io.load_array(p)


def test_truncated_npy(tmp_path, A):
    p = tmp_path / "t.npy"
    np.save(p, A)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"t\.npy: truncated \.npy file \(\d+ bytes, the header promises \d+\)"):
        io.load_array(p)


def test_object_npy_is_not_unpickled(tmp_path):
    p = tmp_path / "o.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match=r"o\.npy: holds Python objects, not numbers"):
        io.load_array(p)


@pytest.mark.parametrize("content", [b"PK not a zip", b"nonsense", b""])
def test_corrupt_npz(tmp_path, content):
    p = tmp_path / "bad.npz"
    p.write_bytes(content)
    with pytest.raises(InputError, match=r"bad\.npz: not (a readable )?\.?(an )?\.?npz"):
        io.load_array(p)


def test_npy_named_npz(tmp_path, A):
    p = tmp_path / "x.npz"
    with open(p, "wb") as f:
        np.save(f, A)
    with pytest.raises(InputError, match=r"x\.npz: not an \.npz archive \(it holds a single array; rename it to \.npy\)"):
        io.load_array(p)


def test_unsupported_extension(tmp_path):
    p = tmp_path / "s.xls"
    p.write_text("1")
    with pytest.raises(InputError, match=r"s\.xls: unsupported file type '\.xls'; use one of \.npy, \.npz"):
        io.load_array(p)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"nope\.npy: no such file"):
        io.load_array(tmp_path / "nope.npy")


# ------------------------------------------------------------------ ground truth


def test_ground_truth_npz_and_npy(tmp_path):
    hard = np.eye(5, 6, dtype=bool)
    soft = hard | np.eye(5, 6, k=1, dtype=bool)
    p = tmp_path / "gt.npz"
    np.savez(p, GThard=hard, GTsoft=soft, S=np.zeros((5, 6)))
    h, s = io.load_ground_truth(p)
    assert h.dtype == bool and (h == hard).all() and (s == soft).all()
    q = tmp_path / "gt.npy"
    np.save(q, hard.astype(np.uint8))                 # 0/1 integers are accepted
    h, s = io.load_ground_truth(q)
    assert h.dtype == bool and (h == hard).all() and s is None


def test_ground_truth_problems(tmp_path):
    p = tmp_path / "gt.npy"
    np.save(p, np.full((3, 3), 2.0))
    with pytest.raises(InputError, match=r"gt\.npy: ground truth must be boolean or 0/1, found 2\.0 at \[0, 0\]"):
        io.load_ground_truth(p)
    q = tmp_path / "gt.npz"
    np.savez(q, GThard=np.eye(3, dtype=bool), GTsoft=np.eye(4, dtype=bool))
    with pytest.raises(InputError, match=r"gt\.npz: GTsoft is 4 x 4 but GThard is 3 x 3"):
        io.load_ground_truth(q)
    r = tmp_path / "nogt.npz"
    np.savez(r, a=np.eye(3), b=np.eye(3))
    with pytest.raises(InputError, match=r"nogt\.npz: no array named 'GThard' or 'GT' \(keys present: a, b\)"):
        io.load_ground_truth(r)


# ------------------------------------------------------------------ writing


def test_check_output(tmp_path):
    assert io.check_output(tmp_path / "o.npy") == tmp_path / "o.npy"
    with pytest.raises(InputError, match=r"o\.csv: unsupported output type '\.csv'; use \.npy or \.npz"):
        io.check_output(tmp_path / "o.csv")
    with pytest.raises(InputError, match=r"the output folder '.*missing' does not exist"):
        io.check_output(tmp_path / "missing" / "o.npy")
    (tmp_path / "d.npy").mkdir()
    with pytest.raises(InputError, match=r"d\.npy: is a folder"):
        io.check_output(tmp_path / "d.npy")


def test_write_atomic_failure_keeps_existing_file_and_leaves_no_temp(tmp_path):
    p = tmp_path / "out.npy"
    p.write_bytes(b"precious")

    def failing(f):
        f.write(b"partial data")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        io.write_atomic(p, failing)
    assert p.read_bytes() == b"precious"
    assert sorted(os.listdir(tmp_path)) == ["out.npy"]

    def interrupted(f):
        f.write(b"partial data")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.write_atomic(p, interrupted)
    assert p.read_bytes() == b"precious"
    assert sorted(os.listdir(tmp_path)) == ["out.npy"]


def test_write_atomic_new_file_gets_umask_mode(tmp_path):
    old = os.umask(0o022)
    try:
        p = io.write_atomic(tmp_path / "n.npy", lambda f: f.write(b"x"))
    finally:
        os.umask(old)
    assert p.read_bytes() == b"x"
    assert (p.stat().st_mode & 0o777) == 0o644


def test_save_matrix_npy_and_npz_facts(tmp_path, A):
    p = io.save_matrix(tmp_path / "o.npy", A)
    X = np.load(p)
    assert X.dtype == np.float32 and X.shape == A.shape
    facts = {"iterations": 12, "converged": True, "w_seq": 0.1, "device": "dev", "param_method": "min"}
    q = io.save_matrix(tmp_path / "o.npz", A, facts)
    z = np.load(q)                                   # allow_pickle=False: every fact is plain
    assert z["S"].dtype == np.float32
    assert int(z["iterations"]) == 12 and bool(z["converged"]) is True
    assert float(z["w_seq"]) == 0.1 and str(z["device"]) == "dev"
    assert io.read_facts(q) == facts
    assert json.loads(str(z["facts_json"]))["param_method"] == "min"


def test_packaged_data():
    names = io.packaged_datasets()
    assert "gardenspoint_day_right__night_right" in names
    assert "nordland357_spring__winter" in names and len(names) >= 4
    assert io.packaged_path("gardenspoint_day_right__night_right.npz").is_file()
    with pytest.raises(InputError, match=r"no packaged dataset 'mars'; available: gardenspoint"):
        io.packaged_path("mars")


# ------------------------------------------------------------------ pictures


def test_pr_curve_png(tmp_path):
    need_matplotlib()
    from prcl import metrics
    from prcl.eval import plots
    rng = np.random.default_rng(0)
    S = rng.random((20, 20)) + 2 * np.eye(20)
    gt = np.eye(20, dtype=bool)
    p = plots.plot_pr_curves({"a": metrics.pr_curve(S, gt), "b": metrics.pr_curve(rng.random((20, 20)), gt)},
                             tmp_path / "pr.png")
    w, h = png_size(p)
    assert w > 300 and h > 300
    assert p.stat().st_size > 5000                  # drawn, not an empty canvas
    assert sorted(os.listdir(tmp_path)) == ["pr.png"]


def test_matrices_png(tmp_path):
    need_matplotlib()
    from prcl.eval import plots
    rng = np.random.default_rng(0)
    p = plots.plot_matrices({"raw": rng.random((20, 30)), "opt": rng.random((20, 30))},
                            tmp_path / "m.png", gt=np.eye(20, 30, dtype=bool))
    w, h = png_size(p)
    assert w > 3 * h / 2                            # three panels side by side


def test_missing_matplotlib_message(monkeypatch, tmp_path):
    from prcl.eval import plots
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(plots.MissingDependency, match=r"drawing pictures needs matplotlib.*pip install 'prcl\[plot\]'") as e:
        plots.plot_pr_curves({}, tmp_path / "x.png")
    assert isinstance(e.value, PrclError)
    assert not (tmp_path / "x.png").exists()


def test_bundles_close_and_loaders_leave_no_npz_open(tmp_path, monkeypatch):
    p = tmp_path / "b.npz"
    np.savez(p, S=np.eye(3), GThard=np.eye(3, dtype=bool), GTsoft=np.eye(3, dtype=bool))
    opened = []
    real = io.NpzArrays.__init__

    def tracking(self, path):
        real(self, path)
        opened.append(self)

    monkeypatch.setattr(io.NpzArrays, "__init__", tracking)
    A, _ = io.load_array(p)
    hard, soft = io.load_ground_truth(p)
    assert A.shape == (3, 3) and hard.dtype == bool and soft is not None
    assert len(opened) == 2 and all(b._z.fid is None for b in opened)    # closed
    with io.open_bundle(p) as b:
        assert b["S"].shape == (3, 3)
    assert b._z.fid is None
