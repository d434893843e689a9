"""What interrupting and resuming costs (docs/resume.md): the checkpoint of a dense batch run
(seconds per save, bytes, the overhead at a given interval: save / (interval + save), and a
short run with and without checkpoints), and a robot's restart of an online stream (X_db
descriptors: state load to first answer, the state's size).

    python benchmarks/bench_resume.py --size 5000 --online-M 100000

The online map's X X^T range (one O(M^2 d) pass: minutes at 100k) is taken from a sample of
the rows with --fast-gram: the restart never recomputes it (it is in the state), so the
timing is that of a real restart; the answers are those of that range."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import common  # noqa: E402

import prcl  # noqa: E402
from prcl.icm import checkpoint as ck  # noqa: E402
from prcl.icm.dense import opencl_stepper  # noqa: E402
from prcl.icm.descriptors import gram_range  # noqa: E402
from prcl.online import MapPrep, Online  # noqa: E402


def batch(n: int, folder: str, iters: int, every: float, accelerate: bool, runs: bool = True):
    rng = np.random.default_rng(0)
    S = rng.random((n, n), dtype=np.float32)
    S_db = rng.random((n, n), dtype=np.float32)
    S_db = (S_db + S_db.T) / 2
    params = prcl.Params(accelerate=accelerate, max_iter=iters, tol=0.0)
    # one save, timed alone (the stepper as a run has it)
    stepper = opencl_stepper(S, S_db, None, params)
    stepper.reset()
    path = os.path.join(folder, "ck.prcl")
    c = ck.Checkpoint(path, every)
    for _ in range(3):
        c.save({"w": 0.5, "iterations": 0, "backoffs": 0, "budget": 0, "delta": 0.0,
                "acc": None}, stepper)
    per_save = c.seconds / c.saves
    size = os.path.getsize(path)
    stepper.close()
    if not runs:
        return {"n": n, "accelerate": accelerate, "per_save": per_save, "size": size,
                "per_iter": float("nan"), "t_plain": float("nan"), "t_ck": float("nan"),
                "iters": 0, "every": every}
    t0 = time.perf_counter()
    plain = prcl.optimize(S, S_db, params=params)
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    run = prcl.optimize(S, S_db, params=params, checkpoint=path, checkpoint_every=every)
    t_ck = time.perf_counter() - t0
    assert np.array_equal(run.S, plain.S)
    return {"n": n, "accelerate": accelerate, "per_save": per_save, "size": size,
            "per_iter": t_plain / plain.iterations, "t_plain": t_plain, "t_ck": t_ck,
            "iters": plain.iterations, "every": every}


def online(M: int, d: int, folder: str, n_before: int, fast_gram: bool, candidates):
    rng = np.random.default_rng(1)
    X = rng.standard_normal((M, d), dtype=np.float32)
    Xq = X[rng.integers(0, M, n_before + 2)] + 0.3 * rng.standard_normal((n_before + 2, d),
                                                                          dtype=np.float32)
    t0 = time.perf_counter()
    prep = MapPrep(X)
    if fast_gram:
        sample = prep.X[rng.choice(M, min(M, 4000), replace=False)]
        prep._gram = gram_range(sample)
    prep.gram()
    if candidates:
        prep.gram_matrix()
    t_prep = time.perf_counter() - t0
    kw = dict(method="mul", lag=5, candidates=candidates)
    with Online(X_db=prep, **kw) as on:
        for t in range(n_before):
            on.add(x=Xq[t])
        path = os.path.join(folder, "state.prcl")
        t0 = time.perf_counter()
        on.save(path)
        t_save = time.perf_counter() - t0
        ref = on.add(x=Xq[n_before])
    t0 = time.perf_counter()
    on2 = Online.load(path, X_db=X)
    t_load = time.perf_counter() - t0
    a = on2.add(x=Xq[n_before])
    t_first = time.perf_counter() - t0
    b = on2.add(x=Xq[n_before + 1])
    on2.close()
    assert np.array_equal(a, ref) and b is not None
    return {"M": M, "d": d, "candidates": candidates, "prep": t_prep, "save": t_save,
            "load": t_load, "first": t_first, "size": os.path.getsize(path)}


def candidates(n: int, d: int, K: int, folder: str, iters: int = 3):
    """A descriptor-mode candidate run (n x n, d): the checkpoint's size (the Problem with the
    lists and the pass's sums, and the iterate) and the seconds per save (a save before every
    iteration against a run without)."""
    rng = np.random.default_rng(2)
    X_db = rng.standard_normal((n, d), dtype=np.float32)
    X_q = X_db[rng.integers(0, n, n)] + 0.3 * rng.standard_normal((n, d), dtype=np.float32)
    kw = dict(candidates=K, max_iter=iters, tol=0.0, preset="paper")
    t0 = time.perf_counter()
    plain = prcl.optimize_descriptors(X_db, X_q, **kw)
    t_plain = time.perf_counter() - t0
    path = os.path.join(folder, "cand.prcl")
    made = []
    make = ck.make
    ck.make = lambda *a, **k: made.append(make(*a, **k)) or made[-1]     # noqa: E731
    try:
        run = prcl.optimize_descriptors(X_db, X_q, checkpoint=path, checkpoint_every=0, **kw)
    finally:
        ck.make = make
    assert np.array_equal(run.values, plain.values)
    return {"n": n, "d": d, "K": K, "nnz": plain.nnz, "size": os.path.getsize(path),
            "per_save": made[0].seconds / made[0].saves, "t_plain": t_plain}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=5000, help="the dense run's M = N")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--every", type=float, default=5.0,
                    help="checkpoint interval of the timed run (s); the overhead column is "
                         "for 60 s")
    ap.add_argument("--online-M", type=int, default=100000)
    ap.add_argument("--online-d", type=int, default=256)
    ap.add_argument("--fast-gram", action="store_true")
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--no-runs", action="store_true", help="time the saves only")
    ap.add_argument("--skip-online", action="store_true")
    ap.add_argument("--candidates-n", type=int, default=0,
                    help="also a candidate run of this many database and query descriptors")
    ap.add_argument("--folder", default=None, help="where the files go (default: a temp dir)")
    a = ap.parse_args()
    print(f"CPU: {common.cpu_model()} ({common.cpu_isa()}), {os.cpu_count()} cores, "
          f"{common.load()}; device: {prcl.devices()[0] if prcl.devices() else '?'}")
    with tempfile.TemporaryDirectory(dir=a.folder) as folder:
        if not a.skip_batch:
            print("\n| M = N | accelerate | save (s) | checkpoint (MB) | s / iteration | "
                  "overhead at 60 s | run, plain (s) | run, checkpoint every "
                  f"{a.every:g} s (s) |")
            print("|---|---|---|---|---|---|---|---|")
            for acc in (False, True):
                r = batch(a.size, folder, a.iters, a.every, acc, not a.no_runs)
                print(f"| {r['n']} | {acc} | {r['per_save']:.3f} | {r['size'] / 1e6:.0f} | "
                      f"{r['per_iter']:.3f} | {100 * r['per_save'] / (60 + r['per_save']):.2f} % | "
                      f"{r['t_plain']:.2f} ({r['iters']} it.) | {r['t_ck']:.2f} |", flush=True)
        if a.candidates_n:
            r = candidates(a.candidates_n, a.online_d, 25, folder)
            print("\n| M = N | d | K | candidates | checkpoint (MB) | bytes / candidate | "
                  "s / save | run of 3 iterations (s) |")
            print("|---|---|---|---|---|---|---|---|")
            print(f"| {r['n']} | {r['d']} | {r['K']} | {r['nnz']} | {r['size'] / 1e6:.1f} | "
                  f"{r['size'] / r['nnz']:.0f} | {r['per_save']:.3f} | {r['t_plain']:.2f} |",
                  flush=True)
        if not a.skip_online:
            print("\n| M | d | mode | prepare (s) | save (s) | state (MB) | load (s) | "
                  "load to first answer (s) |")
            print("|---|---|---|---|---|---|---|---|")
            for cand in (None, 25):
                r = online(a.online_M, a.online_d, folder, 40, a.fast_gram, cand)
                mode = "dense (OpenCL)" if cand is None else f"candidates K = {cand}"
                print(f"| {r['M']} | {r['d']} | {mode} | {r['prep']:.2f} | {r['save']:.3f} | "
                      f"{r['size'] / 1e6:.1f} | {r['load']:.3f} | {r['first']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
