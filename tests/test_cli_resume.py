"""The command line's interrupts and resumes (cli/checkpoint.py), in subprocesses: SIGINT /
SIGTERM during prcl optimize, compare and online end with one line on stderr saying where
to resume from, exit 130 / 143, no traceback and no output file; the same command with
--resume (optimize) or again (online --state) writes the uninterrupted run's result."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import prcl

from conftest import random_problem, run_cli

M, N = 101, 89


def _data(tmp_path, seed=11):
    S, S_db, S_q = random_problem(M, N, seed=seed)
    path = tmp_path / "data.npz"
    np.savez(path, S=S, S_db=S_db, S_q=S_q)
    return path, (S, S_db, S_q)


def _prcl(*args):
    return subprocess.Popen([sys.executable, "-m", "prcl.cli.main", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _interrupt(child, sig, wait_for, timeout=120):
    """Send ``sig`` once ``wait_for`` exists (the run is in its loop); (rc, stdout, stderr)."""
    t0 = time.monotonic()
    while not os.path.exists(wait_for):
        assert child.poll() is None, child.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)
    time.sleep(0.2)
    child.send_signal(sig)
    out, err = child.communicate(timeout=timeout)
    return child.returncode, out, err


def _one_line(err):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_optimize_interrupted_then_resumed(cl_handle, tmp_path, sig, code):
    data, (S, S_db, S_q) = _data(tmp_path)
    out, ck = tmp_path / "out.npy", tmp_path / "run.ckpt"
    args = [data, "-o", out, "--tol", 0, "--max-iter", 3000, "--checkpoint", ck]
    rc, _, err = _interrupt(_prcl("optimize", *args, "--checkpoint-every", 0), sig, ck)
    line = _one_line(err)
    assert rc == code and signal.Signals(sig).name in line and str(ck) in line
    assert "--resume" in line and not out.exists()
    run_cli("optimize", *args, "--resume", "-q")
    ref = prcl.optimize(S, S_db, S_q, tol=0.0, max_iter=3000)
    assert np.array_equal(np.load(out), ref.S)


def test_optimize_interrupted_without_checkpoint(cl_handle, tmp_path):
    data, _ = _data(tmp_path)
    out = tmp_path / "out.npy"
    child = _prcl("optimize", data, "-o", out, "--tol", 0, "--max-iter", 10 ** 7)
    time.sleep(6.0)                 # the device, the run (10^7 iterations): somewhere in there
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130 and "Traceback" not in err, err
    assert "nothing to resume from" in err.splitlines()[-1] and not out.exists()


def test_online_interrupted_then_continued(cl_handle, tmp_path):
    data, _ = _data(tmp_path)
    out, st = tmp_path / "online.npz", tmp_path / "stream.state"
    args = ["online", data, "-o", out, "--lag", 3, "--state", st, "--save-every", 1]
    rc, _, err = _interrupt(_prcl(*args, "--method", "min"), signal.SIGTERM, st)
    line = _one_line(err)
    assert rc == 143 and "SIGTERM" in line and str(st) in line and not out.exists()
    run_cli(*args, "--method", "min", "-q")
    ref = tmp_path / "ref.npz"
    run_cli("online", data, "-o", ref, "--lag", 3, "--method", "min", "-q")
    assert np.array_equal(np.load(out)["S"], np.load(ref)["S"])
    # another plan against the saved state: one line naming the difference
    r = run_cli(*args, "--method", "min", "--lag", 4, ok=False)
    assert r.exit_code == 1 and "lag 3 (saved) vs 4" in r.output


def test_compare_interrupted(cl_handle, tmp_path):
    S, S_db, S_q = random_problem(701, 613, seed=3)
    data = tmp_path / "big.npz"
    np.savez(data, S=S, S_db=S_db, S_q=S_q, GThard=S > 0.99)
    csv = tmp_path / "table.csv"
    child = _prcl("compare", data, data, data, "--csv", csv, "--methods", "all")
    time.sleep(6.0)                 # every method on three 701 x 613 runs: far from done
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    if child.returncode == 0:       # finished first on a fast machine: nothing to check
        pytest.fail("compare finished before the signal; make the run longer")
    assert child.returncode == 143 and "Traceback" not in err, err
    assert "Interrupted by SIGTERM" in err.splitlines()[-1] and not csv.exists()


def test_resume_refuses_changed_input_files(cl_handle, tmp_path):
    data, _ = _data(tmp_path)
    out, ck = tmp_path / "out.npy", tmp_path / "run.ckpt"
    args = ["optimize", data, "-o", out, "--max-iter", 5, "--checkpoint", ck, "-q"]
    run_cli(*args, "--checkpoint-every", 0)
    st = os.stat(data)
    os.utime(data, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))     # the file "changed"
    r = run_cli(*args, "--resume", ok=False)
    assert r.exit_code == 1 and f"files.{data}.modified" in r.output and "(saved) vs" in r.output
    r = run_cli(*args, "--resume", "--max-iter", 6, ok=False)
    assert "params.max_iter 5 (saved) vs 6 (now)" in r.output
    r = run_cli("optimize", data, "-o", out, "--resume", ok=False)
    assert r.exit_code == 2 and "--resume continues from a checkpoint" in r.output


def test_candidate_run_interrupted_then_resumed(cl_handle, tmp_path):
    data, (S, S_db, S_q) = _data(tmp_path, seed=12)
    out, ck = tmp_path / "out.npz", tmp_path / "run.ckpt"
    args = [data, "-o", out, "--candidates", 5, "--tol", 0, "--max-iter", 4000, "--checkpoint", ck]
    rc, _, err = _interrupt(_prcl("optimize", *args, "--checkpoint-every", 0), signal.SIGINT, ck)
    assert rc == 130 and str(ck) in _one_line(err) and not out.exists()
    run_cli("optimize", *args, "--resume", "-q")
    ref = prcl.optimize(S, S_db, S_q, candidates=5, tol=0.0, max_iter=4000)
    z = np.load(out)
    assert np.array_equal(z["indptr"], ref.indptr) and np.array_equal(z["indices"], ref.rows)
    assert np.array_equal(z["data"], ref.values)
