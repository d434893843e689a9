"""Dense ICM iteration: prcl's paths against a plain float32 numpy/BLAS iteration, side by side.

    python3 benchmarks/bench.py                      # sizes 500, 1000, 2133x2253, 4000
    python3 benchmarks/bench.py --sizes 2133x2253    # the paper's largest (Oxford)
    python3 benchmarks/bench.py --quick              # 300 and 500, 2 timed iterations

Every configuration runs in a fresh subprocess, so its peak RSS (ru_maxrss of the child) is
its own: the inputs (S, S_db, S_q as float32, generated in the child by benchmarks/gen.py),
the OpenCL runtime and everything prcl allocates. Per size it prints one table:

  config      what ran: numpy/BLAS (the baseline `mul` iteration, benchmarks/numpy_icm.py),
              prcl <path> (one OpenCLStepper iteration with DenseReducer(path=...)),
              prcl default (prcl.optimize to convergence with the default path)
  s/iter      best per-iteration wall time of `--iters` iterations (after one warm-up)
  vs numpy    s/iter divided by the numpy/BLAS `mul` iteration of the same run
  GFLOP/s     4 M N (M + N) / (s/iter): the GEMM-equivalent work of a `mul` iteration
  %GEMM       that rate against a float32 numpy GEMM (D0 @ P) timed in the same run
  iters, s/query   to convergence (prcl.optimize defaults; s/query = wall seconds / N)
  RSS MB      peak resident set of that child process
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_SIZES = "500,1000,2133x2253,4000"


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _inputs(M, N, seed):
    sys.path.insert(0, str(HERE))
    from gen import make_inputs
    S, S_db, S_q, gt = make_inputs(M, N, seed=seed)
    return S, S_db, S_q


def _time_steps(step, iters):
    step()                                       # warm-up (and kernel builds)
    best = float("inf")
    for _ in range(iters):
        t = time.perf_counter()
        step()
        best = min(best, time.perf_counter() - t)
    return best


def child(cfg):
    """Run one configuration; return a dict (printed as JSON by the child process)."""
    import numpy as np
    M, N, kind = cfg["M"], cfg["N"], cfg["kind"]
    out = {"kind": kind}
    if kind == "gemm":
        rng = np.random.default_rng(0)
        A = rng.random((M, M), dtype=np.float32)
        B = rng.random((M, N), dtype=np.float32)
        C = np.empty((M, N), dtype=np.float32)
        t = _time_steps(lambda: np.matmul(A, B, out=C), cfg["iters"])
        out.update(seconds=t, gflops=2.0 * M * M * N / t / 1e9)
    elif kind == "numpy":
        sys.path.insert(0, str(HERE))
        from numpy_icm import NumpyMul
        from prcl import reference
        S, S_db, S_q = _inputs(M, N, cfg["seed"])
        norm = lambda X: ((X - X.min()) / (X.max() - X.min())).astype(np.float32)   # noqa: E731
        it = NumpyMul(norm(S), norm(S_db), norm(S_q))
        state = {"P": it.shat}

        def step():
            state["S"], _ = it.step(state["P"], 0.5)
        t = _time_steps(step, cfg["iters"])
        out.update(seconds=t)
        if M * N <= 600 * 600:      # the baseline computes the same numbers as the reference
            ref = reference.icm_step(it.shat.astype(np.float64), reference.normalize(S),
                                     reference.normalize(S_db), reference.normalize(S_q),
                                     method="mul", w_seq=0.5)
            out["max_err_vs_reference"] = float(np.abs(state["S"] - ref).max())
    elif kind == "path":
        from prcl.device import get_handle
        from prcl.optimize import make_stepper
        from prcl.params import make_params
        from prcl.reduce import DenseReducer
        from prcl.validate import normalized_float32
        S, S_db, S_q = _inputs(M, N, cfg["seed"])
        h = get_handle(cfg.get("device"))
        params = make_params(method=cfg["method"])
        shat = normalized_float32(S, "S", True)
        holder = {}

        def make():
            holder["r"] = DenseReducer(h, M, N, S_db, S_q, params, path=cfg["path"])
            return holder["r"]
        st = make_stepper(h, shat, make, params)
        del shat
        red = holder["r"]
        desc = red.description
        try:
            st.reset()
            t = _time_steps(lambda: st.step(params.w_seq), cfg["iters"])

            def reduce_only():
                red(st.P, st.shat, st.S, st.den)   # the stepper passes S as num
                h.queue.finish()
            tr = _time_steps(reduce_only, 1)
        finally:
            st.close()
        out.update(seconds=t, reduce_seconds=tr, update_seconds=max(t - tr, 0.0),
                   reducer=desc, device=h.description)
    elif kind == "converge":
        import prcl
        S, S_db, S_q = _inputs(M, N, cfg["seed"])
        t0 = time.perf_counter()
        r = prcl.optimize(S, S_db, S_q, method=cfg["method"], device=cfg.get("device"))
        t = time.perf_counter() - t0
        out.update(seconds=t, iterations=r.iterations, converged=r.converged,
                   backoffs=r.backoffs, per_query=t / N, device=r.device)
    elif kind == "build":
        from prcl.device import get_handle
        from prcl.optimize import OpenCLStepper
        from prcl.params import make_params
        from prcl.reduce import DenseReducer
        import warnings
        h = get_handle(cfg.get("device"))
        params = make_params(method=cfg["method"])
        S, S_db, S_q = (np.random.default_rng(1).random((n1, n2)) for n1, n2 in
                        ((40, 50), (40, 40), (50, 50)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            red = DenseReducer(h, 40, 50, S_db, S_q, params, path=cfg["path"])
            st = OpenCLStepper(h, S.astype(np.float32), red, params)
            t = time.perf_counter() - t0
        st.close()
        out.update(seconds=t, programs=len(h._programs))
    out["rss_mb"] = _rss_mb()
    return out


def run_child(cfg, timeout):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(cfg)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"error": " | ".join(tail) or f"exit {p.returncode}"}
    return json.loads(lines[-1])


def parse_size(text):
    a, _, b = text.lower().partition("x")
    return int(a), int(b or a)


def fmt(x, spec):
    return "-" if x is None else format(x, spec)


def bench_size(M, N, args):
    base = {"M": M, "N": N, "seed": args.seed, "iters": args.iters, "device": args.device}
    flops = 4.0 * M * N * (M + N)
    res = {}
    order = []
    for rep in range(args.repeat):       # interleaved: each configuration once per round
        jobs = [("gemm", dict(base, kind="gemm")), ("numpy", dict(base, kind="numpy"))]
        for method in args.methods:
            for path in args.paths:
                jobs.append((f"{method} {path}", dict(base, kind="path", method=method, path=path)))
        for name, cfg in jobs:
            r = run_child(cfg, args.timeout)
            if name not in res or ("seconds" in r and r["seconds"] < res[name].get("seconds", 1e99)):
                res[name] = dict(r, rss_mb=max(r.get("rss_mb", 0), res.get(name, {}).get("rss_mb", 0)))
            if name not in order:
                order.append(name)
    if args.converge:
        for method in args.methods:
            name = f"{method} converge"
            res[name] = run_child(dict(base, kind="converge", method=method), args.timeout)
            order.append(name)
    builds = {m: run_child(dict(base, kind="build", method=m, path="opencl"), args.timeout)
              for m in args.methods}
    gemm = res["gemm"].get("gflops")
    t_np = res["numpy"].get("seconds")
    dev = next((r.get("device") for r in res.values() if r.get("device")), "?")
    print(f"\n### {M} x {N}  (S_db and S_q, seq on; {4 * M * N * (M + N) / 1e9:.1f} GFLOP per mul "
          f"iteration; device {dev})")
    print(f"float32 numpy GEMM (D0 @ P): {fmt(gemm, '.1f')} GFLOP/s; "
          f"numpy/BLAS mul iteration: {fmt(t_np, '.3f')} s")
    if "max_err_vs_reference" in res["numpy"]:
        print(f"(numpy baseline vs the float64 reference: max abs error "
              f"{res['numpy']['max_err_vs_reference']:.1e})")
    hdr = ("| method | config | s/iter | vs numpy | GFLOP/s | %GEMM | reduce s | update s "
           "| iters | s/query | RSS MB |")
    print(hdr)
    print("|" + "---|" * (hdr.count("|") - 1))
    rows = [("mul", "numpy/BLAS", res["numpy"])]
    for method in args.methods:
        for path in args.paths:
            rows.append((method, f"prcl {path}", res[f"{method} {path}"]))
        if args.converge:
            rows.append((method, "prcl default, to convergence", res[f"{method} converge"]))
    for method, name, r in rows:
        if "error" in r:
            print(f"| {method} | {name} | error: {r['error'][:80]} |||||||||")
            continue
        if r["kind"] == "converge":
            it = r["iterations"]
            note = "" if r["converged"] else " (not converged)"
            if r["backoffs"]:
                note += f", {r['backoffs']} backoff{'s' * (r['backoffs'] > 1)}"
            per_it = r["seconds"] / it
            print(f"| {method} | {name} | {per_it:.3f} | "
                  f"{fmt(per_it / t_np if t_np else None, '.2f')}x | | | | "
                  f"| {it}{note} | {r['per_query'] * 1e3:.1f} ms | {r['rss_mb']:.0f} |")
            continue
        t = r["seconds"]
        g = flops / t / 1e9
        label = name if r["kind"] != "path" else f"{name}: {r['reducer']}"
        print(f"| {method} | {label} | {t:.3f} | {fmt(t / t_np if t_np else None, '.2f')}x "
              f"| {g:.1f} | {fmt(100 * g / gemm if gemm else None, '.0f')}% "
              f"| {fmt(r.get('reduce_seconds'), '.3f')} | {fmt(r.get('update_seconds'), '.3f')} "
              f"| | | {r['rss_mb']:.0f} |")
    b = ", ".join(f"{m}: {fmt(builds[m].get('seconds'), '.3f')} s" for m in args.methods)
    print(f"kernel builds (all programs of the opencl path) + reducer/stepper setup in a new "
          f"process, warm cache: {b}")
    sys.stdout.flush()
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=None, help=f"comma list of N or MxN (default {DEFAULT_SIZES})")
    ap.add_argument("--methods", default="mul,min")
    ap.add_argument("--paths", default="blas,opencl")
    ap.add_argument("--iters", type=int, default=3, help="timed iterations per configuration")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds over all configurations (interleaved; the best round counts)")
    ap.add_argument("--no-converge", dest="converge", action="store_false",
                    help="skip the runs to convergence")
    ap.add_argument("--device", default=None, help="OpenCL device id (see `prcl devices`)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per child process")
    ap.add_argument("--quick", action="store_true", help="sizes 300,500 and 2 timed iterations")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    if args.quick:
        args.sizes = args.sizes or "300,500"
        args.iters = min(args.iters, 2)
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    args.paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    sizes = [parse_size(s) for s in (args.sizes or DEFAULT_SIZES).split(",")]
    print(f"prcl dense ICM benchmark; {os.cpu_count()} CPUs; python {sys.version.split()[0]}; "
          f"command: {' '.join([Path(sys.argv[0]).name] + sys.argv[1:])}")
    for M, N in sizes:
        bench_size(M, N, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
