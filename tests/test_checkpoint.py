"""Checkpoints of batch runs (prcl/icm/checkpoint.py): a run stopped at an iteration and resumed
from its checkpoint gives the uninterrupted result bit for bit (dense and descriptor mode, both
methods, accelerate on and off, a backoff, the float64 reference; candidate runs too, without
running their streaming pass again); checkpoints of other runs
are refused naming what differs; bad files are one-line errors; a child process SIGKILLed at
random instants twenty times always leaves a checkpoint the next run resumes from."""
import os
import random
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import prcl
from prcl import persist
from prcl.errors import InputError

from conftest import random_problem

M, N, D = 41, 37, 13


class Stop(Exception):
    pass


def _problem(seed=3):
    S, S_db, S_q = random_problem(M, N, seed=seed)
    rng = np.random.default_rng(seed)
    X_db = rng.standard_normal((M, D))
    X_q = X_db[rng.integers(0, M, N)] + 0.3 * rng.standard_normal((N, D))
    return S, S_db, S_q, X_db, X_q


def _runner(kind, p):
    S, S_db, S_q, X_db, X_q = p
    if kind == "descriptors":
        return lambda **k: prcl.optimize_descriptors(X_db, X_q, **k)
    return lambda **k: prcl.optimize(S, S_db, S_q, **k)


def _stopped_at(run, cut, path, **kw):
    """Run until iteration ``cut`` has been done (a checkpoint before every iteration), then
    stop as a crash would."""
    def progress(i, delta, w):
        if i == cut:
            raise Stop
    with pytest.raises(Stop):
        run(progress=progress, checkpoint=path, checkpoint_every=0, **kw)


CASES = [("dense", "mul", False, "opencl"), ("dense", "mul", True, "opencl"),
         ("dense", "min", False, "opencl"), ("descriptors", "mul", False, "opencl"),
         ("descriptors", "mul", True, "opencl"), ("descriptors", "min", False, "opencl"),
         ("dense", "mul", True, "numpy"), ("dense", "min", False, "numpy")]


@pytest.mark.parametrize("kind,method,accelerate,backend", CASES)
def test_resume_is_bit_identical(tmp_path, kind, method, accelerate, backend):
    if backend == "opencl":
        pytest.importorskip("pyopencl")
    run = _runner(kind, _problem())
    kw = dict(method=method, accelerate=accelerate, backend=backend, tol=1e-6, max_iter=60)
    ref = run(**kw)
    assert ref.iterations > 8
    for cut in (1, 4, ref.iterations // 2, ref.iterations - 1):
        path = tmp_path / f"ck{cut}.prcl"
        _stopped_at(run, cut, path, **kw)
        out = run(checkpoint=path, resume=True, **kw)
        assert np.array_equal(out.S, ref.S), cut
        assert (out.iterations, out.converged, out.w_seq, out.backoffs) == \
            (ref.iterations, ref.converged, ref.w_seq, ref.backoffs)
        assert out.delta == ref.delta or (np.isnan(out.delta) and np.isnan(ref.delta))


def test_resume_after_a_backoff(cl_handle, tmp_path):
    run = _runner("dense", _problem(4))
    kw = dict(method="min", w_seq=5.0, tol=1e-6, max_iter=40, on_stall="backoff")
    ref = run(**kw)
    assert ref.backoffs >= 1
    for cut in (2, ref.iterations - 3):
        path = tmp_path / f"ck{cut}.prcl"
        _stopped_at(run, cut, path, **kw)
        out = run(checkpoint=path, resume=True, **kw)
        assert np.array_equal(out.S, ref.S)
        assert (out.iterations, out.w_seq, out.backoffs) == (ref.iterations, ref.w_seq, ref.backoffs)


def test_mismatched_checkpoint_is_refused(cl_handle, tmp_path):
    p = _problem()
    S, S_db, S_q, X_db, X_q = p
    path = tmp_path / "ck.prcl"
    _stopped_at(_runner("dense", p), 3, path)
    with pytest.raises(InputError, match=r"another run: params\.max_iter 200 \(saved\) vs 50"):
        prcl.optimize(S, S_db, S_q, checkpoint=path, resume=True, max_iter=50)
    S2 = S.copy()
    S2[0, 0] += 0.5
    with pytest.raises(InputError, match=r"inputs\.S\.sample"):
        prcl.optimize(S2, S_db, S_q, checkpoint=path, resume=True)
    with pytest.raises(InputError, match=r"inputs\.S_q None \(saved\)|inputs\.S_q .* vs None"):
        prcl.optimize(S, S_db, None, checkpoint=path, resume=True)
    with pytest.raises(InputError, match=r"mode 'dense' \(saved\) vs 'descriptors'"):
        prcl.optimize_descriptors(X_db, X_q, checkpoint=path, resume=True)
    with pytest.raises(InputError, match="resume=True continues from a checkpoint"):
        prcl.optimize(S, S_db, S_q, resume=True)
    with pytest.raises(InputError, match=r"mode 'dense' \(saved\) vs 'candidates'"):
        prcl.optimize(S, S_db, S_q, candidates=5, checkpoint=path, resume=True)
    # without resume the checkpoint is overwritten by the new run's; a missing file: a fresh run
    ref = prcl.optimize(S, S_db, S_q, max_iter=50)
    out = prcl.optimize(S, S_db, S_q, max_iter=50, checkpoint=tmp_path / "new.prcl", resume=True)
    assert np.array_equal(out.S, ref.S)


def test_bad_checkpoint_files(cl_handle, tmp_path):
    p = _problem()
    S, S_db, S_q = p[:3]
    path = tmp_path / "ck.prcl"
    _stopped_at(_runner("dense", p), 3, path)
    data = path.read_bytes()
    (tmp_path / "t.prcl").write_bytes(data[:-100])
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF
    (tmp_path / "f.prcl").write_bytes(bytes(flipped))
    (tmp_path / "x.prcl").write_bytes(b"\x00" * 1000)
    for name in ("t.prcl", "f.prcl", "x.prcl"):
        with pytest.raises(InputError) as e:
            prcl.optimize(S, S_db, S_q, checkpoint=tmp_path / name, resume=True)
        msg = str(e.value)
        assert "\n" not in msg and str(tmp_path / name) in msg
        assert any(w in msg for w in ("corrupted", "truncated", "not a prcl")), msg


CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    import prcl
    sys.path.insert(0, {tests!r})
    from conftest import random_problem
    S, S_db, S_q = random_problem({M}, {N}, seed=7)
    first = []
    def progress(i, d, w):
        if not first:
            first.append(i)
            print("looping", flush=True)
    prcl.optimize(S, S_db, S_q, tol=0.0, max_iter={iters}, checkpoint={path!r},
                  checkpoint_every=0, resume=True, progress=progress)
    print("done", flush=True)
""")


def test_sigkill_at_random_instants_always_resumes(cl_handle, tmp_path):
    iters = 1500
    S, S_db, S_q = random_problem(M, N, seed=7)
    ref = prcl.optimize(S, S_db, S_q, tol=0.0, max_iter=iters)
    path = tmp_path / "ck.prcl"
    code = CHILD.format(tests=os.path.dirname(__file__), M=M, N=N, iters=iters, path=str(path))
    rnd = random.Random(29)
    done_before = -1
    kills = 0
    while kills < 20:
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "looping", child.stderr.read()
        time.sleep(rnd.uniform(0.0, 0.15))
        child.kill()
        child.wait()
        if child.returncode != -9:              # finished before the kill: start over
            path.unlink()
            continue
        kills += 1
        meta, arrays = persist.load(path, "checkpoint")      # whole: the old or the new one
        it = persist.decode(meta["loop"], arrays)["iterations"]
        assert it >= done_before                # never an older state than the last kill's
        done_before = it
        for name in os.listdir(tmp_path):       # at most a killed write's temporary file
            if name != "ck.prcl":
                assert name.startswith(".ck.prcl.") and name.endswith(".part"), name
                os.unlink(tmp_path / name)
    out = prcl.optimize(S, S_db, S_q, tol=0.0, max_iter=iters, checkpoint=path, resume=True)
    assert done_before > 0
    assert np.array_equal(out.S, ref.S) and out.iterations == ref.iterations == iters


CAND_CASES = [("dense", "mul", False), ("dense", "mul", True), ("dense", "min", False),
              ("descriptors", "mul", False), ("descriptors", "mul", True),
              ("descriptors", "min", False)]


@pytest.mark.parametrize("kind,method,accelerate", CAND_CASES)
def test_candidate_resume_is_bit_identical_without_the_pass(cl_handle, tmp_path, monkeypatch,
                                                            kind, method, accelerate):
    import prcl.icm.candidates.api as api
    run = _runner(kind, _problem(5))
    kw = dict(method=method, accelerate=accelerate, tol=1e-6, max_iter=60, candidates=5)
    ref = run(**kw)
    assert ref.iterations > 6
    for cut in (1, ref.iterations // 2, ref.iterations - 1):
        path = tmp_path / f"ck{cut}.prcl"
        _stopped_at(run, cut, path, **kw)

        def no_pass(*a, **k):
            raise AssertionError("the streaming pass ran again")
        with monkeypatch.context() as m:
            m.setattr(api, "build_dense", no_pass)
            m.setattr(api, "build_descriptors", no_pass)
            out = run(checkpoint=path, resume=True, **kw)
        assert np.array_equal(out.indptr, ref.indptr) and np.array_equal(out.rows, ref.rows)
        assert np.array_equal(out.values, ref.values)
        assert (out.iterations, out.w_seq, out.backoffs) == (ref.iterations, ref.w_seq, ref.backoffs)


def test_candidate_checkpoint_mismatches(cl_handle, tmp_path):
    S, S_db, S_q = _problem(5)[:3]
    path = tmp_path / "ck.prcl"
    _stopped_at(_runner("dense", _problem(5)), 2, path, candidates=5)
    with pytest.raises(InputError, match=r"candidates\.K 5 \(saved\) vs 6"):
        prcl.optimize(S, S_db, S_q, candidates=6, checkpoint=path, resume=True)
    with pytest.raises(InputError, match=r"mode 'candidates' \(saved\) vs 'dense'"):
        prcl.optimize(S, S_db, S_q, candidates=None, checkpoint=path, resume=True)
    with pytest.raises(InputError, match="not supported for the float64 reference"):
        prcl.optimize(S, S_db, S_q, candidates=5, backend="numpy", checkpoint=path)


def test_slow_saves_stretch_the_interval(tmp_path):
    from prcl.icm.checkpoint import SAVE_SHARE, Checkpoint
    now = [0.0]
    c = Checkpoint(tmp_path / "c.prcl", every=10.0, clock=lambda: now[0])
    now[0] = 9.9
    assert not c.due()
    now[0] = 10.0
    assert c.due()
    c.last, c.last_save = 10.0, 1.0            # a save took 1 s: the next one 50 s later
    now[0] = 10.0 + SAVE_SHARE * 1.0 - 0.1
    assert not c.due()
    now[0] = 10.0 + SAVE_SHARE * 1.0
    assert c.due()
    c0 = Checkpoint(tmp_path / "c.prcl", every=0, clock=lambda: now[0])
    c0.last_save = 5.0
    assert c0.due()                            # 0: every iteration, however slow the save


@pytest.mark.parametrize("method", ["min", "mul"])
def test_index_lists_resume_is_bit_identical_without_the_build(cl_handle, tmp_path, monkeypatch,
                                                               method):
    """The pass-free path (prcl.ann.CandidateLists: the index's lists and ranges): a resume
    takes the built problem from the checkpoint and gives the uninterrupted result bit for bit;
    other lists or ranges are refused, naming them."""
    import prcl.icm.indexed as indexed
    X_db, X_q = _problem(7)[3:]
    cl = prcl.ann.candidate_lists(X_db, X_q, 4, index="exact")

    def run(**k):
        return prcl.optimize_descriptors(X_db, X_q, candidates=cl, method=method, tol=1e-6,
                                         max_iter=60, **k)
    ref = run()
    assert ref.iterations > 6
    for cut in (1, ref.iterations // 2, ref.iterations - 1):
        path = tmp_path / f"ck{cut}.prcl"
        _stopped_at(run, cut, path)

        def no_build(*a, **k):
            raise AssertionError("the problem was built again")
        with monkeypatch.context() as m:
            m.setattr(indexed, "build_indexed", no_build)
            out = run(checkpoint=path, resume=True)
        assert np.array_equal(out.indptr, ref.indptr) and np.array_equal(out.rows, ref.rows)
        assert np.array_equal(out.values, ref.values)
        assert (out.iterations, out.w_seq, out.backoffs) == (ref.iterations, ref.w_seq, ref.backoffs)
    path = tmp_path / f"ck1.prcl"
    other = prcl.CandidateLists(np.roll(cl.rows, 1, axis=0), cl.s_range, cl.db_range, cl.q_range)
    with pytest.raises(InputError, match=r"candidates\.lists"):
        prcl.optimize_descriptors(X_db, X_q, candidates=other, method=method, tol=1e-6,
                                  max_iter=60, checkpoint=path, resume=True)
    wider = prcl.CandidateLists(cl.rows, (cl.s_range[0] - 0.1, cl.s_range[1]), cl.db_range,
                                cl.q_range)
    with pytest.raises(InputError, match=r"candidates\.ranges"):
        prcl.optimize_descriptors(X_db, X_q, candidates=wider, method=method, tol=1e-6,
                                  max_iter=60, checkpoint=path, resume=True)
    with pytest.raises(InputError, match="not supported for the float64 reference"):
        prcl.optimize_descriptors(X_db, X_q, candidates=cl, backend="numpy", checkpoint=path)
