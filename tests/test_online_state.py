"""prcl.Online.save / load and Online.prepare (prcl/online/state.py, prepare.py): a stream cut
at a query and continued from its saved state gives the uncut stream's answers bit for bit
(both methods, S_db and X_db maps, dense and candidate modes, cuts before, inside and after
the first window); the map's preparation is read back instead of recomputed; states of other
maps or plans, and truncated, corrupted or foreign files, are one-line InputErrors naming the
file; replays with state= continue where they stopped."""
import os
import zipfile

import numpy as np
import pytest

import prcl
from prcl import persist
from prcl.errors import InputError
from prcl.online import Online, online_replay

from conftest import random_problem

M, N, D = 53, 37, 13        # primes; the window (22 at lag 3) ends inside the stream
LAG = 3


def _problem(seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((M, D))
    Xq = X[rng.integers(0, M, N)] + 0.4 * rng.standard_normal((N, D))
    S, S_db, S_q = random_problem(M, N, seed=seed)
    return {"X": X, "Xq": Xq, "S": S, "S_db": S_db, "S_q": S_q}


def _feed(p, kind, t, W):
    if kind == "X_db":
        return {"x": p["Xq"][t]}
    return {"s": p["S"][:, t], "s_q": p["S_q"][t, max(0, t - W + 1):t]}


def _stream(on, p, kind, t0, t1):
    return [on.add(**_feed(p, kind, t, on.plan.window)) for t in range(t0, t1)]


def _same(a, b):
    assert len(a) == len(b)
    for u, v in zip(a, b):
        assert (u is None) == (v is None)
        if u is not None:
            assert u.dtype == v.dtype and np.array_equal(u, v)


def _map(p, kind):
    return {"X_db": p["X"]} if kind == "X_db" else {"S_db": p["S_db"]}


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("kind", ["S_db", "X_db"])
@pytest.mark.parametrize("candidates", [None, 7])
def test_cut_and_resume_is_bit_identical(cl_handle, tmp_path, method, kind, candidates):
    p = _problem(1)
    kw = dict(method=method, lag=LAG, candidates=candidates)
    with Online(**_map(p, kind), **kw) as on:
        W = on.plan.window
        full = _stream(on, p, kind, 0, N) + on.flush()
        rows_full = on.answer_rows
    assert W + 5 < N
    path = tmp_path / "state.prcl"
    for cut in (1, LAG + 2, W // 2, W + 4):          # before the lag, inside, after the window
        with Online(**_map(p, kind), **kw) as on:
            head = _stream(on, p, kind, 0, cut)
            on.save(path)
            on.add(**_feed(p, kind, cut, W))         # the saved object goes on: no shared state
        with Online.load(path, **_map(p, kind)) as on2:
            assert on2.t == cut - 1 and on2.plan.window == W
            tail = _stream(on2, p, kind, cut, N) + on2.flush()
            assert on2.answer_rows == [] if candidates is None else len(on2.answer_rows) == LAG
            if candidates is not None:
                for a, b in zip(on2.answer_rows, rows_full):
                    assert np.array_equal(a, b)
        _same(full, head + tail)


def test_state_of_the_reference_and_of_a_stream_without_map(tmp_path):
    p = _problem(2)
    path = tmp_path / "s.prcl"
    for kw in ({"backend": "numpy", "S_db": p["S_db"]}, {"backend": "opencl"}):
        with Online(lag=LAG, **kw) as on:
            full = _stream(on, p, "S_db", 0, N) + on.flush()
        with Online(lag=LAG, **kw) as on:
            head = _stream(on, p, "S_db", 0, 9)
            on.save(path)
        with Online.load(path, S_db=kw.get("S_db")) as on2:
            assert on2.backend == kw["backend"]
            _same(full, head + _stream(on2, p, "S_db", 9, N) + on2.flush())


def test_prepare_is_saved_once_and_read_back(cl_handle, tmp_path, monkeypatch):
    p = _problem(3)
    path = tmp_path / "map.prcl"
    prep = Online.prepare(p["X"], path=path, candidates=True)
    assert path.exists()
    lo, hi = prep.gram()
    G = (p["X"] / np.linalg.norm(p["X"], axis=1, keepdims=True)).T
    assert lo <= float((G.T @ G).min()) + 1e-5 and hi >= float((G.T @ G).max()) - 1e-5
    # read back: neither the range nor G is computed again, and the answers are the same
    import prcl.icm.factors as desc
    import prcl.online.candidates as cand

    def never(*a, **k):
        raise AssertionError("recomputed")
    monkeypatch.setattr(desc, "gram_range", never)
    monkeypatch.setattr(cand, "gram_matrix", never)
    monkeypatch.setattr("prcl.online.prepare.gram_range", never)
    again = Online.prepare(p["X"], path=path, candidates=True)
    assert again.gram() == (lo, hi)
    for c in (None, 5):
        monkeypatch.undo()
        with Online(X_db=p["X"], lag=LAG, candidates=c) as on:
            ref = _stream(on, p, "X_db", 0, N)
        monkeypatch.setattr(desc, "gram_range", never)
        monkeypatch.setattr(cand, "gram_matrix", never)
        with Online(X_db=again, lag=LAG, candidates=c) as on:
            _same(ref, _stream(on, p, "X_db", 0, N))
            on.save(tmp_path / "s.prcl")
        with Online.load(tmp_path / "s.prcl", X_db=p["X"]) as on:     # from the state's copy
            assert on.t == N - 1
    other = p["X"].copy()
    other[0, 0] += 1.0
    with pytest.raises(InputError, match="another X_db"):
        Online.prepare(other, path=path)


def test_another_map_or_plan_is_refused(cl_handle, tmp_path):
    p = _problem(4)
    path = tmp_path / "s.prcl"
    with Online(S_db=p["S_db"], lag=LAG) as on:
        _stream(on, p, "S_db", 0, 5)
        on.save(path)
    other = p["S_db"].copy()
    other[0, 1] = other[1, 0] = 0.123
    with pytest.raises(InputError, match=r"another S_db.*sample"):
        Online.load(path, S_db=other)
    with pytest.raises(InputError, match="was saved with S_db"):
        Online.load(path, X_db=p["X"])
    with pytest.raises(InputError, match=r"other parameters: .*lag 3 \(saved\) vs 4"):
        Online.load(path, S_db=p["S_db"], lag=4)
    with pytest.raises(InputError, match=r"method 'mul' \(saved\) vs 'min'"):
        Online.load(path, S_db=p["S_db"], method="min")
    with Online.load(path, S_db=p["S_db"], lag=LAG) as on:        # the same plan: accepted
        assert on.t == 4


def _saved(tmp_path):
    p = _problem(5)
    path = tmp_path / "s.prcl"
    with Online(S_db=p["S_db"], lag=LAG) as on:
        _stream(on, p, "S_db", 0, 6)
        on.save(path)
    return p, path


def test_bad_files_are_one_line_errors(cl_handle, tmp_path):
    p, path = _saved(tmp_path)
    data = path.read_bytes()
    cases = {}
    (tmp_path / "trunc.prcl").write_bytes(data[:len(data) // 2])
    cases["trunc.prcl"] = "truncated"
    # flipped bytes inside the largest array's data (past its .npy header)
    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)
    flipped = bytearray(data)
    at = info.header_offset + 30 + len(info.filename) + 200
    flipped[at:at + 4] = bytes(b ^ 0xFF for b in flipped[at:at + 4])
    (tmp_path / "flip.prcl").write_bytes(bytes(flipped))
    cases["flip.prcl"] = "corrupted"
    np.savez(tmp_path / "foreign.npz", S=np.zeros(3))
    cases["foreign.npz"] = "not a prcl online state file"
    (tmp_path / "text.prcl").write_text("hello\n")
    cases["text.prcl"] = "not a prcl online state file"
    persist.save(tmp_path / "ckpt.prcl", "checkpoint", {}, {})
    cases["ckpt.prcl"] = "a prcl checkpoint file, not a online state file"
    cases["missing.prcl"] = "no such file"
    persist.save(tmp_path / "empty.prcl", "online state", {}, {})
    cases["empty.prcl"] = "is incomplete: no params"
    for name, problem in cases.items():
        with pytest.raises(InputError) as e:
            Online.load(tmp_path / name, S_db=p["S_db"])
        msg = str(e.value)
        assert "\n" not in msg and str(tmp_path / name) in msg and problem in msg, msg


def test_writes_are_atomic(cl_handle, tmp_path, monkeypatch):
    p, path = _saved(tmp_path)
    before = path.read_bytes()
    with Online(S_db=p["S_db"], lag=LAG) as on:
        _stream(on, p, "S_db", 0, 9)

        def boom(*a, **k):
            raise KeyboardInterrupt
        monkeypatch.setattr(np.lib.format, "write_array_header_1_0", boom)   # mid-write
        with pytest.raises(KeyboardInterrupt):
            on.save(path)
    assert path.read_bytes() == before                  # the old state, whole
    assert sorted(os.listdir(tmp_path)) == ["s.prcl"]   # no temporary file left
    with Online.load(path, S_db=p["S_db"]) as on:
        assert on.t == 5


def test_state_holds_no_pickles(cl_handle, tmp_path):
    _, path = _saved(tmp_path)
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        assert "meta.json" in names
        for n in names:
            if n.endswith(".npy"):
                with z.open(n) as f:
                    a = np.lib.format.read_array(f, allow_pickle=False)
                assert a.dtype != object


@pytest.mark.parametrize("candidates", [None, 5])
def test_replay_with_state_continues(cl_handle, tmp_path, candidates):
    p = _problem(6)
    kw = dict(lag=LAG, candidates=candidates, method="min")
    full = online_replay(p["S"], p["S_db"], p["S_q"], **kw)
    path = tmp_path / "r.prcl"
    stop = {"at": 15}

    def progress(t, j, a, s):
        if t == stop["at"]:
            raise KeyboardInterrupt                 # the process dies after query 15
    with pytest.raises(KeyboardInterrupt):
        online_replay(p["S"], p["S_db"], p["S_q"], state=path, save_every=4, progress=progress,
                      **kw)
    with Online.load(path, S_db=p["S_db"]) as on:
        assert on.t == 11                           # the last save: after query 11
    again = online_replay(p["S"], p["S_db"], p["S_q"], state=path, save_every=4, **kw)
    assert np.array_equal(again.S, full.S)
    if candidates is not None:
        assert all(np.array_equal(a, b) for a, b in zip(again.candidate_rows, full.candidate_rows))
    # a finished state gives the same matrix again; another query stream is refused
    assert np.array_equal(online_replay(p["S"], p["S_db"], p["S_q"], state=path, **kw).S, full.S)
    with pytest.raises(InputError, match="another query stream"):
        online_replay(p["S"] * 0.5, p["S_db"], p["S_q"], state=path, **kw)
    with pytest.raises(InputError, match="save_every needs state"):
        online_replay(p["S"], p["S_db"], p["S_q"], save_every=3, **kw)


@pytest.mark.parametrize("mmap", [False, True])
def test_every_flipped_bit_is_an_error_or_harmless(tmp_path, monkeypatch, mmap):
    """One bit flipped at every byte of a small file: a one-line InputError naming the file, or
    (a flip in a field nothing reads, e.g. a zip time stamp) exactly the saved contents; read
    through zipfile, or memory-mapped (every array, as Online.prepare reads a map's)."""
    monkeypatch.setattr(persist, "MAP_MIN", 0)
    arrays = {"a": np.arange(300, dtype=np.float32), "b": np.ones((7, 3)), "c": np.array(3.0)}
    meta = {"x": [1, 2.5, "s"]}
    path, bad = tmp_path / "f.prcl", tmp_path / "bad.prcl"
    persist.save(path, "online state", meta, arrays)
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    same = 0
    for i in range(len(data)):
        b = bytearray(data)
        b[i] ^= 1 << int(rng.integers(8))
        bad.write_bytes(bytes(b))
        try:
            m, a = persist.load(bad, "online state", mmap=mmap)
        except InputError as e:
            assert str(bad) in str(e) and "\n" not in str(e)
            continue
        assert m == meta and set(a) == set(arrays)
        assert all(np.array_equal(a[k], arrays[k]) and a[k].dtype == arrays[k].dtype for k in a)
        same += 1
    assert same < len(data) // 4            # the payload and the headers that matter: caught


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("candidates", [None, 7])
def test_restart_from_the_map_file_makes_no_pass_over_X_db(cl_handle, tmp_path, monkeypatch,
                                                           method, candidates):
    """A restart with Online.prepare's file: the normalised X_db and its row sums are read
    back (neither l2_normalize_rows nor row_moments runs) and the answers are the uncut
    stream's, bit for bit, whether the stream was built from the file's MapPrep or X_db."""
    p = _problem(7)
    kw = dict(method=method, lag=LAG, candidates=candidates)
    with Online(X_db=p["X"], **kw) as on:
        full = _stream(on, p, "X_db", 0, N) + on.flush()
    mpath, spath = tmp_path / "map.prep", tmp_path / "s.prcl"
    for first in ("file", "X_db"):
        if mpath.exists():
            mpath.unlink()
        src = Online.prepare(p["X"], path=mpath, candidates=candidates is not None)
        with Online(X_db=src if first == "file" else p["X"], **kw) as on:
            head = _stream(on, p, "X_db", 0, LAG + 4)
            on.save(spath)

        def never(*a, **k):
            raise AssertionError("a pass over X_db at the restart")
        import prcl.icm.factors as factors
        import prcl.online.prepare as prepare
        monkeypatch.setattr(prepare, "l2_normalize_rows", never)
        monkeypatch.setattr(prepare, "row_moments", never)
        monkeypatch.setattr(factors, "row_moments", never)
        monkeypatch.setattr(persist, "MAP_MIN", 0)     # every array memory-mapped
        prep = Online.prepare(p["X"], path=mpath, candidates=candidates is not None)
        assert not prep.X.flags.writeable              # a view of the file, not a copy
        with Online.load(spath, X_db=prep) as on2:
            tail = _stream(on2, p, "X_db", LAG + 4, N) + on2.flush()
        monkeypatch.undo()
        _same(full, head + tail)


@pytest.mark.parametrize("d", [13, 32, 37])
@pytest.mark.parametrize("V", [1, 4, 16])
def test_descriptor_panels_are_those_of_the_host_layout(cl_handle, V, d):
    """The panels written in place into the mapped buffers hold what the padded host copies
    of Side.Xa and Side.Lb held (M prime, d below, at and above a multiple of V)."""
    from prcl.online.descriptor_side import DescriptorSide
    from prcl.params import Params
    rng = np.random.default_rng(d + V)
    M = 53
    X = prcl.validate.l2_normalize_rows(rng.standard_normal((M, d)), "X")
    params = Params(method="min")
    ds = DescriptorSide(cl_handle, X, params, {"PRCL_V": V, "PRCL_PADL": 16}, 4, 4, 6)
    try:
        ms = 16 + -(-(M + 2 * V) // 32) * 32
        ds.allocate(X, ms, np.zeros(ms, dtype=np.float32), np.zeros(ms, dtype=np.float32))
        side, K, kp, mp = ds.side, d + 1, ds.kp, ds.mp
        cl, q = cl_handle.cl, cl_handle.queue

        def read(buf, shape):
            out = np.empty(shape, dtype=np.float32)
            cl.enqueue_copy(q, out, buf)
            return out
        Xa = np.zeros((mp, kp), dtype=np.float32)
        Xa[:M, :K] = side.Xa
        want = Xa.reshape(mp, kp // V, V).transpose(1, 0, 2)
        assert np.array_equal(read(ds.XaP, want.shape), want)
        nb = -(-M // V)
        Lb = np.zeros((nb * V, K), dtype=np.float32)
        Lb[:M] = side.Lb
        want = Lb.reshape(nb, V, K).transpose(0, 2, 1)
        assert np.array_equal(read(ds.Lb, want.shape), want)
        dp = ds.dp
        Xn = np.zeros((M, dp), dtype=np.float32)
        Xn[:, :d] = X
        assert np.array_equal(read(ds.Xn, Xn.shape), Xn)
        w = 8 * ds.scan_dv
        Xs = np.zeros((M, w), dtype=np.float32)
        Xs[:, :d] = X
        assert np.array_equal(read(ds.scan_X, Xs.shape), Xs)
    finally:
        ds.release()


def test_a_damaged_map_file_is_a_one_line_error(cl_handle, tmp_path, monkeypatch):
    monkeypatch.setattr(persist, "MAP_MIN", 0)         # the memory-mapped reads
    p = _problem(8)
    path = tmp_path / "map.prep"
    Online.prepare(p["X"], path=path)
    data = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("X.npy")
    flipped = bytearray(data)
    flipped[info.header_offset + 30 + len(info.filename) + 150] ^= 0x10   # in X's values
    bad = tmp_path / "flip.prep"
    bad.write_bytes(bytes(flipped))
    trunc = tmp_path / "trunc.prep"
    trunc.write_bytes(data[:len(data) * 2 // 3])
    _, spath = _saved(tmp_path)
    for f, problem in ((bad, "corrupted: the checksum of array X"), (trunc, "truncated"),
                       (spath, "a prcl online state file, not a map preparation file")):
        with pytest.raises(InputError) as e:
            Online.prepare(p["X"], path=f)
        msg = str(e.value)
        assert "\n" not in msg and str(f) in msg and problem in msg, msg
    # the X of another map, under this map's fingerprint: refused by its shape
    meta, arrays = persist.load(path, "map preparation")
    persist.save(tmp_path / "other.prep", "map preparation", meta, dict(arrays, X=arrays["X"][:5]))
    with pytest.raises(InputError, match="damaged: its X is"):
        Online.prepare(p["X"], path=tmp_path / "other.prep")
