"""What interrupting and resuming costs (docs/resume.md): the checkpoint of a dense batch run
(seconds per save, bytes, the overhead at a given interval: save / (interval + save), and a
short run with and without checkpoints), and a robot's restart of an online stream (X_db
descriptors: state load to first answer, the state's size).

    python benchmarks/bench_resume.py --size 5000 --online-M 100000
    python benchmarks/bench_resume.py --skip-batch --fast-gram --methods mul,min   # restarts
    python benchmarks/bench_resume.py --overhead-n 27600 --iters 100 --overhead-every none,60,0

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


def online(M: int, d: int, folder: str, n_before: int, fast_gram: bool, candidates,
           method: str = "mul"):
    """A robot's restart at M x d: the state saved after ``n_before`` queries, then reloaded
    twice, with the map's preparation file (Online.prepare(X_db, path=...): no pass over
    X_db) and from X_db alone (it normalises X_db and rebuilds the panels); the times to the
    first answer after each, which must equal the uncut stream's."""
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
    prep.moments()
    if candidates:
        prep.gram_matrix()
    prep_path = os.path.join(folder, "map.prep")
    prep.save(prep_path)
    t_prep = time.perf_counter() - t0
    kw = dict(method=method, lag=5, candidates=candidates)
    with Online(X_db=prep, **kw) as on:
        for t in range(n_before):
            on.add(x=Xq[t])
        path = os.path.join(folder, "state.prcl")
        t0 = time.perf_counter()
        on.save(path)
        t_save = time.perf_counter() - t0
        ref = on.add(x=Xq[n_before])
    out = {"M": M, "d": d, "candidates": candidates, "method": method, "prep": t_prep,
           "save": t_save, "size": os.path.getsize(path), "prep_size": os.path.getsize(prep_path)}
    for how in ("prep", "X_db"):
        t0 = time.perf_counter()
        m = Online.prepare(X, path=prep_path, candidates=bool(candidates)) if how == "prep" else X
        on2 = Online.load(path, X_db=m)
        out[f"load_{how}"] = time.perf_counter() - t0
        a = on2.add(x=Xq[n_before])
        out[f"first_{how}"] = time.perf_counter() - t0
        b = on2.add(x=Xq[n_before + 1])
        on2.close()
        del m, on2
        assert np.array_equal(a, ref) and b is not None
    out.update(fresh_process(folder, X, Xq[n_before], ref, path, prep_path, bool(candidates)))
    return out


FRESH = """
import sys, time
t0 = time.perf_counter()
import numpy as np
import prcl
from prcl.online import Online
t1 = time.perf_counter()
X = np.load(sys.argv[1], mmap_mode="r")
x = np.load(sys.argv[2])
t2 = time.perf_counter()
on = Online.load(sys.argv[3], X_db=Online.prepare(X, path=sys.argv[4], candidates=sys.argv[5] == "1"))
a = on.add(x=x)
t3 = time.perf_counter()
np.save(sys.argv[6], a)
print(t1 - t0, t2 - t1, t3 - t2)
"""


def fresh_process(folder, X, x, ref, path, prep_path, candidates) -> dict:
    """The restart as a new process does it: import prcl, open X_db's .npy (memory-mapped),
    Online.load with the map file, the first answer (the OpenCL context and the kernels'
    builds, from the driver's cache, included)."""
    import subprocess
    xp, qp, ap = (os.path.join(folder, n) for n in ("X_db.npy", "x.npy", "a.npy"))
    np.save(xp, X)
    np.save(qp, x)
    res = subprocess.run([sys.executable, "-c", FRESH, xp, qp, path, prep_path,
                          "1" if candidates else "0", ap], capture_output=True, text=True,
                         check=True)
    t_import, t_open, t_first = map(float, res.stdout.split())
    assert np.array_equal(np.load(ap), ref)
    return {"fresh_import": t_import, "fresh_first": t_first}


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


def overhead(n: int, d: int, method: str, iters: int, every, folder: str, seed: int = 0,
             K: int = 25):
    """A descriptor-mode candidate run (K = 25, route-like descriptors as bench_million.py makes
    them, max_iter fixed and tol = 0: every run does the same iterations) without a checkpoint
    (``every`` None) or with checkpoint_every = ``every``: its wall time, the pass's and the
    iterations' seconds, and the saves it made (count, seconds each, the file's size)."""
    from bench_descriptors import make_descriptors
    X_db, X_q, _ = make_descriptors(n, n, d, seed=seed)
    kw = dict(candidates=K or None, method=method, max_iter=iters, tol=0.0)
    path = os.path.join(folder, f"over-{n}-{method}.prcl")
    made = []
    make = ck.make
    if every is not None:
        kw.update(checkpoint=path, checkpoint_every=every)
        ck.make = lambda *a, **k: made.append(make(*a, **k)) or made[-1]     # noqa: E731
    load0 = os.getloadavg()[0]
    try:
        t0 = time.perf_counter()
        r = prcl.optimize_descriptors(X_db, X_q, **kw)
        wall = time.perf_counter() - t0
    finally:
        ck.make = make
    c = made[0] if made else None
    tm = getattr(r, "timings", None) or {"iterations": float("nan")}
    return {"n": n, "method": method, "every": every, "iterations": r.iterations, "wall": wall,
            "iter_s": tm.get("iterations", float("nan")), "nnz": getattr(r, "nnz", n * n),
            "pass": wall - tm.get("iterations", float("nan")) - (c.seconds if c else 0.0),
            "saves": c.saves if c else 0, "save_s": c.seconds if c else 0.0,
            "size": os.path.getsize(path) if c and c.saves else 0,
            "load": f"{load0:.1f}-{os.getloadavg()[0]:.1f}"}


OVERHEAD_HEAD = ("| M = N | method | checkpoint_every | iterations | candidates | run (s) | "
                 "pass + setup (s) | iterations (s) | saves | s / save | checkpoint (MB) | "
                 "saves' share of the run | load |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def overhead_row(r) -> str:
    per = r["save_s"] / r["saves"] if r["saves"] else float("nan")
    ev = "none" if r["every"] is None else f"{r['every']:g} s"
    return (f"| {r['n']} | {r['method']} | {ev} | {r['iterations']} | {r['nnz']:,} | "
            f"{r['wall']:.1f} | {r['pass']:.1f} | {r['iter_s']:.1f} | {r['saves']} | {per:.2f} | "
            f"{r['size'] / 1e6:.0f} | {100 * r['save_s'] / r['wall']:.2f} % | {r['load']} |")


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
    ap.add_argument("--overhead-n", type=int, default=0,
                    help="only the checkpoint overhead of candidate runs of this size "
                         "(--overhead-every, --methods, --iters)")
    ap.add_argument("--overhead-every", default="none,60",
                    help="comma-separated checkpoint_every values, 'none': no checkpoint; the "
                         "runs alternate in this order, in one process")
    ap.add_argument("--methods", default="min,mul")
    ap.add_argument("--overhead-K", type=int, default=25,
                    help="candidates per query of the overhead runs (0: descriptor mode's dense "
                         "M x N iterate)")
    ap.add_argument("--folder", default=None, help="where the files go (default: a temp dir)")
    a = ap.parse_args()
    print(f"CPU: {common.cpu_model()} ({common.cpu_isa()}), {os.cpu_count()} cores, "
          f"{common.load()}; device: {prcl.devices()[0] if prcl.devices() else '?'}")
    with tempfile.TemporaryDirectory(dir=a.folder) as folder:
        if a.overhead_n:
            overhead(1000, a.online_d, "min", 2, None, folder)     # the kernels' first builds
            print("\n" + OVERHEAD_HEAD, flush=True)
            for method in a.methods.split(","):
                for ev in a.overhead_every.split(","):
                    every = None if ev == "none" else float(ev)
                    print(overhead_row(overhead(a.overhead_n, a.online_d, method, a.iters, every,
                                                folder, K=a.overhead_K)), flush=True)
            return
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
            print("\n| M | d | mode | method | prepare (s) | map.prep (MB) | save (s) | state (MB) | "
                  "restart with | load (s) | load to first answer (s) |")
            print("|---|---|---|---|---|---|---|---|---|---|---|")
            rows = []
            for method in a.methods.split(","):
                for cand in (None, 25):
                    r = online(a.online_M, a.online_d, folder, 40, a.fast_gram, cand, method)
                    rows.append(r)
                    mode = "dense (OpenCL)" if cand is None else f"candidates K = {cand}"
                    for how, name in (("prep", "map.prep"), ("X_db", "X_db alone")):
                        print(f"| {r['M']} | {r['d']} | {mode} | {method} | {r['prep']:.2f} | "
                              f"{r['prep_size'] / 1e6:.1f} | {r['save']:.3f} | "
                              f"{r['size'] / 1e6:.1f} | {name} | {r['load_' + how]:.3f} | "
                              f"{r['first_' + how]:.3f} |", flush=True)
            print("\nA new process (map.prep): | mode | method | import prcl (s) | load to first "
                  "answer (s) |\n|---|---|---|---|")
            for r in rows:
                mode = "dense (OpenCL)" if r["candidates"] is None else "candidates K = 25"
                print(f"| {mode} | {r['method']} | {r['fresh_import']:.2f} | "
                      f"{r['fresh_first']:.3f} |")

if __name__ == "__main__":
    main()
