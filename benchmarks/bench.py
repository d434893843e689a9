"""Dense ICM iteration: prcl's paths on every OpenCL device against a plain float32 numpy/BLAS
iteration, side by side in one table per size.

    python3 benchmarks/bench.py --devices 0:0,1:0 --sizes 2133x2253    # both PoCL builds, Oxford
    python3 benchmarks/bench.py --quick                                 # 300 and 500, default device
    python3 benchmarks/bench.py --sizes 1000 --converge                 # + prcl.optimize to convergence

Every configuration runs in a fresh subprocess, so its peak RSS (ru_maxrss of the child) is
its own: the inputs (S, S_db, S_q as float32, generated in the child by benchmarks/gen.py),
the OpenCL runtime and everything prcl allocates. The rounds are interleaved (each
configuration once per round, --repeat rounds, the best round counts) so that load from other
processes hits all of them alike. Columns:

  device      the OpenCL device id (`prcl devices`); numpy runs on the host
  config      numpy/BLAS (the baseline `mul` iteration, benchmarks/numpy_icm.py),
              prcl <path> (OpenCLStepper steps with DenseReducer(path=...)); blas/numpy:
              the blas path with numpy.matmul instead of scipy's sgemm (PRCL_HOST_BLAS),
              prcl default (the stepper prcl.optimize builds: default path and storage),
              prcl.optimize to convergence (--converge)
  s/iter      best wall time of one iteration over --iters iterations (after one warm-up)
  CPU s/iter  process CPU seconds (user + sys, all threads) per iteration, best iteration:
              the machine is shared, so compare this too; on an idle 2-core machine
              wall ~ CPU / 2 for work that keeps both cores busy
  vs numpy    s/iter / the numpy/BLAS `mul` iteration's s/iter (also for `min`); (CPU) the same
              ratio of CPU seconds
  GFLOP/s     4 M N (M + N) / (s/iter): the GEMM-equivalent work of a `mul` iteration
  reduce s    the reducer call alone (wall); update s: the rest of the iteration (SeqSum, the
              update, delta)
  RSS MB      peak resident set of that child process; "one driver" (--icds one): the child
              ran in prcl.device.one_driver_env(device) (`prcl devices --env ID`), so its ICD
              loader opened only the OpenCL driver of its device; otherwise every installed one
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import cpu_isa, cpu_model, cpu_seconds as _cpu, peak_rss_mb as _rss_mb  # noqa: E402
ROOT = HERE.parent
DEFAULT_SIZES = "500,1000,2133x2253"


def _inputs(M, N, seed, folder=None):
    """S, S_db, S_q (float32) from benchmarks/gen.py, read from the parent's .npy files where
    given (what a user's np.load does; generating them in the child would leave the
    generator's temporaries in its heap)."""
    import numpy as np
    if folder:
        return tuple(np.load(Path(folder) / f"{name}.npy") for name in ("S", "S_db", "S_q"))
    sys.path.insert(0, str(HERE))
    from gen import make_inputs
    S, S_db, S_q, gt = make_inputs(M, N, seed=seed)
    return S, S_db, S_q


def write_inputs(M, N, seed, folder):
    import numpy as np
    for name, A in zip(("S", "S_db", "S_q"), _inputs(M, N, seed)):
        np.save(Path(folder) / f"{name}.npy", A)


def _time_steps(step, iters):
    """(best wall, CPU of the best-wall iteration, best CPU) over iters calls after a warm-up."""
    step()                                       # warm-up (and kernel builds)
    best = (float("inf"), float("inf"))
    best_cpu = float("inf")
    for _ in range(iters):
        t, c = time.perf_counter(), _cpu()
        step()
        w, c = time.perf_counter() - t, _cpu() - c
        best = min(best, (w, c))
        best_cpu = min(best_cpu, c)
    return best[0], best[1], best_cpu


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
        t, c, cbest = _time_steps(lambda: np.matmul(A, B, out=C), cfg["iters"])
        out.update(seconds=t, cpu=cbest, gflops=2.0 * M * M * N / t / 1e9)
    elif kind == "numpy":
        sys.path.insert(0, str(HERE))
        from numpy_icm import NumpyMul
        from prcl import reference
        S, S_db, S_q = _inputs(M, N, cfg["seed"], cfg.get("inputs"))
        norm = lambda X: ((X - X.min()) / (X.max() - X.min())).astype(np.float32)   # noqa: E731
        it = NumpyMul(norm(S), norm(S_db), norm(S_q))
        state = {"P": it.shat}

        def step():
            state["S"], _ = it.step(state["P"], 0.5)
        t, c, cbest = _time_steps(step, cfg["iters"])
        out.update(seconds=t, cpu=cbest)
        if M * N <= 600 * 600:      # the baseline computes the same numbers as the reference
            ref = reference.icm_step(it.shat.astype(np.float64), reference.normalize(S),
                                     reference.normalize(S_db), reference.normalize(S_q),
                                     method="mul", w_seq=0.5)
            out["max_err_vs_reference"] = float(np.abs(state["S"] - ref).max())
    elif kind in ("path", "default"):
        import warnings
        from prcl.icm.dense import opencl_stepper
        from prcl.params import make_params
        from prcl.validate import check_inputs
        S, S_db, S_q = _inputs(M, N, cfg["seed"], cfg.get("inputs"))
        params = make_params(method=cfg["method"], storage=cfg.get("storage", "float"))
        S, S_db, S_q, _, _ = check_inputs(S, S_db, S_q)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            st = opencl_stepper(S, S_db, S_q, params, cfg.get("device"),
                                path=cfg.get("path") if kind == "path" else None)
        h, red = st.h, st.reducer
        try:
            st.reset()
            t, c, cbest = _time_steps(lambda: st.step(params.w_seq), cfg["iters"])

            def reduce_only():
                red(st.P, st.shat, st.S, st.den)   # the stepper passes S as num
                h.queue.finish()
            tr, _, _ = _time_steps(reduce_only, 1)
        finally:
            desc = st.reducer_description
            st.close()
        out.update(seconds=t, cpu=cbest, reduce_seconds=tr, update_seconds=max(t - tr, 0.0),
                   reducer=desc, device=h.description)
    elif kind == "converge":
        import prcl
        S, S_db, S_q = _inputs(M, N, cfg["seed"], cfg.get("inputs"))
        t0, c0 = time.perf_counter(), _cpu()
        r = prcl.optimize(S, S_db, S_q, method=cfg["method"], device=cfg.get("device"))
        t, c = time.perf_counter() - t0, _cpu() - c0
        out.update(seconds=t, cpu=c, iterations=r.iterations, converged=r.converged,
                   backoffs=r.backoffs, per_query=t / N, device=r.device)
    elif kind == "info":
        from prcl.device import get_handle
        h = get_handle(cfg.get("device"))
        out.update(device=h.description)
    out["rss_mb"] = _rss_mb()
    return out


def run_child(cfg, timeout):
    env = dict(os.environ)
    tree = cfg.get("tree") or str(ROOT)       # the prcl source tree the child imports
    env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    env.update(cfg.get("env", {}))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(cfg)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                           cwd=tempfile.gettempdir())   # not the checkout: PYTHONPATH decides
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


def _ratio(a, b):
    return None if a is None or not b else a / b


#: path variants: "<path>[/numpy|/scipy]" (the host GEMM of the blas path, PRCL_HOST_BLAS)
def _path_env(path):
    path, _, blas = path.partition("/")
    return path, ({"PRCL_HOST_BLAS": blas} if blas else {})


def _with_icd(cfg, icd, args):
    """cfg for a child that loads every OpenCL driver (icd "all") or only its device's: the
    environment of prcl.device.one_driver_env, where the device has another id."""
    if icd != "one":
        return cfg
    one = args.one_env[cfg.get("device")]
    return dict(cfg, device=one["PRCL_DEVICE"], env=dict(cfg.get("env", {}), **one))


def bench_size(M, N, args, devices):
    import tempfile
    with tempfile.TemporaryDirectory(prefix="prcl-bench-") as folder:
        write_inputs(M, N, args.seed, folder)
        return _bench_size(M, N, args, devices, folder)


def _bench_size(M, N, args, devices, folder):
    base = {"M": M, "N": N, "seed": args.seed, "iters": args.iters, "inputs": folder}
    flops = 4.0 * M * N * (M + N)
    res, order = {}, []
    for rep in range(args.repeat):       # interleaved: each configuration once per round
        jobs = [("gemm", dict(base, kind="gemm")), ("numpy", dict(base, kind="numpy"))]
        for dev in devices:
            for method in args.methods:
                for label, tree in args.trees:        # other prcl trees: their default only
                    jobs.append(((dev, method, f"default [{label}]", "float", "all"),
                                 dict(base, kind="default", method=method, device=dev, tree=tree)))
                for pspec in args.paths:
                    path, env = _path_env(pspec)
                    kind = "default" if path == "default" else "path"
                    for storage in args.storages:
                        for icd in args.icds:
                            if storage == "half" and path != "default":
                                continue         # half storage runs the opencl path anyway
                            if icd == "all" and len(args.icds) > 1 and (
                                    path != "default" or storage != "float"):
                                continue         # the ICD comparison: default float only
                            jobs.append(((dev, method, pspec, storage, icd),
                                         _with_icd(dict(base, kind=kind, method=method, path=path,
                                                        device=dev, storage=storage, env=env),
                                                   icd, args)))
        for name, cfg in jobs:
            r = run_child(cfg, args.timeout)
            old = res.get(name)
            if old is None or ("seconds" in r and r["seconds"] < old.get("seconds", 1e99)):
                keep = dict(r)
                if old is not None:
                    keep["rss_mb"] = max(r.get("rss_mb", 0), old.get("rss_mb", 0))
                    if "cpu" in old and "cpu" in r:
                        keep["cpu"] = min(r["cpu"], old["cpu"])
                res[name] = keep
            elif "cpu" in r and "cpu" in old:
                old["cpu"] = min(old["cpu"], r["cpu"])
            if name not in order:
                order.append(name)
    if args.converge:
        for dev in devices:
            for method in args.methods:
                name = (dev, method, "converge", "float", args.icds[-1])
                res[name] = run_child(_with_icd(dict(base, kind="converge", method=method,
                                                     device=dev), args.icds[-1], args),
                                      args.timeout)
                order.append(name)
    gemm = res["gemm"].get("gflops")
    t_np, c_np = res["numpy"].get("seconds"), res["numpy"].get("cpu")
    print(f"\n### {M} x {N}  (S_db and S_q, seq on; {flops / 1e9:.1f} GFLOP per mul iteration; "
          f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())})")
    print(f"float32 numpy GEMM (D0 @ P): {fmt(gemm, '.1f')} GFLOP/s; numpy/BLAS mul iteration: "
          f"{fmt(t_np, '.3f')} s wall, {fmt(c_np, '.3f')} s CPU")
    if "max_err_vs_reference" in res["numpy"]:
        print(f"(numpy baseline vs the float64 reference: max abs error "
              f"{res['numpy']['max_err_vs_reference']:.1e})")
    hdr = ("| device | method | config | s/iter | CPU s/iter | vs numpy | vs numpy (CPU) | GFLOP/s "
           "| reduce s | update s | iters | s/query | RSS MB |")
    print(hdr)
    print("|" + "---|" * (hdr.count("|") - 1))
    rows = [("host", "mul", "numpy/BLAS", res["numpy"])]
    for name in order:
        if isinstance(name, tuple):
            dev, method, path, storage, icd = name
            label = ("prcl.optimize to convergence" if path == "converge"
                     else f"prcl {path}" + (f", storage={storage}" if storage != "float" else ""))
            if len(args.icds) > 1 or icd == "one":
                label += ", one driver" if icd == "one" else ", all drivers"
            rows.append((dev, method, label, res[name]))
    for dev, method, label, r in rows:
        if "error" in r:
            print(f"| {dev} | {method} | {label} | error: {r['error'][:100]} |||||||||||")
            continue
        if r["kind"] == "converge":
            it = r["iterations"]
            note = "" if r["converged"] else " (not converged)"
            if r["backoffs"]:
                note += f", {r['backoffs']} backoff{'s' * (r['backoffs'] > 1)}"
            per_it, cpu_it = r["seconds"] / it, r["cpu"] / it
            print(f"| {dev} | {method} | {label} | {per_it:.3f} | {cpu_it:.3f} "
                  f"| {fmt(_ratio(per_it, t_np), '.2f')}x | {fmt(_ratio(cpu_it, c_np), '.2f')}x "
                  f"| | | | {it}{note} | {r['per_query'] * 1e3:.1f} ms | {r['rss_mb']:.0f} |")
            continue
        t, c = r["seconds"], r.get("cpu")
        if r["kind"] in ("path", "default"):
            label = f"{label}: {r['reducer']}"
        print(f"| {dev} | {method} | {label} | {t:.3f} | {fmt(c, '.3f')} "
              f"| {fmt(_ratio(t, t_np), '.2f')}x | {fmt(_ratio(c, c_np), '.2f')}x "
              f"| {flops / t / 1e9:.1f} | {fmt(r.get('reduce_seconds'), '.3f')} "
              f"| {fmt(r.get('update_seconds'), '.3f')} | | | {r['rss_mb']:.0f} |")
    sys.stdout.flush()
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=None, help=f"comma list of N or MxN (default {DEFAULT_SIZES})")
    ap.add_argument("--methods", default="mul,min")
    ap.add_argument("--paths", default="default",
                    help="comma list of default, blas, opencl (default: default)")
    ap.add_argument("--storages", default="float", help="comma list of float, half")
    ap.add_argument("--icds", default="all",
                    help="comma list of all, one: the child loads every installed OpenCL driver, "
                         "or (one) only its device's, in prcl.device.one_driver_env(device)")
    ap.add_argument("--iters", type=int, default=3, help="timed iterations per configuration")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds over all configurations (interleaved; the best round counts)")
    ap.add_argument("--converge", action="store_true",
                    help="also run prcl.optimize to convergence (defaults) per device and method")
    ap.add_argument("--devices", "--device", dest="devices", default=None,
                    help="comma list of OpenCL device ids (see `prcl devices`; default: the default)")
    ap.add_argument("--tree", dest="trees", action="append", default=[], metavar="LABEL=PATH",
                    help="also run the default stepper of the prcl source tree at PATH (e.g. an "
                         "older commit from `git archive`), labelled LABEL, in the same table")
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
    args.storages = [p.strip() for p in args.storages.split(",") if p.strip()]
    args.icds = [p.strip() for p in args.icds.split(",") if p.strip()]
    if not args.icds or set(args.icds) - {"all", "one"}:
        ap.error(f"--icds takes a comma list of all, one; got {','.join(args.icds)!r}")
    args.trees = [tuple(t.split("=", 1)) for t in args.trees]
    devices = [d.strip() for d in args.devices.split(",")] if args.devices else [None]
    sizes = [parse_size(s) for s in (args.sizes or DEFAULT_SIZES).split(",")]
    import numpy as np
    try:
        b = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        blas = f"{b.get('name')} {b.get('version')}"
    except Exception:
        blas = "?"
    print(f"prcl dense ICM benchmark; CPU: {cpu_model()} ({cpu_isa()}); {os.cpu_count()} CPUs; "
          f"python {sys.version.split()[0]}; numpy {np.__version__} (BLAS: {blas}); "
          f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    args.one_env = {}
    if "one" in args.icds:       # the parent lists every driver; the children need not
        from prcl.device import one_driver_env
        args.one_env = {dev: one_driver_env(dev) for dev in devices}
    for dev in devices:
        for icd in args.icds:
            info = run_child(_with_icd({"M": 2, "N": 2, "kind": "info", "device": dev}, icd, args),
                             300)
            extra = (f" (one driver: {' '.join(f'{k}={v}' for k, v in args.one_env[dev].items())})"
                     if icd == "one" else "")
            print(f"device {dev or '(default)'}: {info.get('device', info.get('error'))}{extra}; "
                  f"RSS after creating the context: {fmt(info.get('rss_mb'), '.0f')} MB")
    print(f"command: {' '.join([Path(sys.argv[0]).name] + sys.argv[1:])}")
    for M, N in sizes:
        bench_size(M, N, args, devices)
    return 0


if __name__ == "__main__":
    sys.exit(main())
