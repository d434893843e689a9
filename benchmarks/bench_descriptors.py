"""Descriptor-space mode (prcl.optimize_descriptors, mode="lowrank") against the dense path.

    python benchmarks/bench_descriptors.py                 # equality, nordland, 10k rows
    python benchmarks/bench_descriptors.py --cases full    # 27,600 x 27,600, d = 256 (15+ GB!)
    python benchmarks/bench_descriptors.py --quick         # small sizes, a smoke run

Every heavy row runs in its own subprocess (one at a time) so that its peak RSS is its own.
Inputs are synthetic descriptor sequences with revisits (routes of benchmarks/gen.py; the latent
place descriptors drift along the route), plus the packaged Nordland descriptors. Prints tables;
timings are wall-clock seconds on whatever else the machine is running (the load is printed).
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

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def make_descriptors(M, N, d, seed=0):
    """(X_db, X_q, gt): the routes of gen.py (a database loop, shuffled query stretches, a
    revisit and a detour), latent descriptors as an AR(1) walk in d dimensions."""
    from gen import routes
    rng = np.random.default_rng(seed)
    db, q, n_places = routes(M, N, rng)
    smooth = 0.9
    noise = rng.standard_normal((n_places, d)).astype(np.float32)
    places = np.empty((n_places, d), dtype=np.float32)
    x = rng.standard_normal(d).astype(np.float32)
    c = np.float32(np.sqrt(1 - smooth ** 2))
    for k in range(n_places):
        x = smooth * x + c * noise[k]
        places[k] = x
    drift = rng.standard_normal(d).astype(np.float32)
    X_db = places[db] + 0.6 * rng.standard_normal((M, d)).astype(np.float32)
    X_q = places[q] + 0.8 * drift[None, :] + 0.9 * rng.standard_normal((N, d)).astype(np.float32)
    return X_db, X_q, (db, q)


def load_avg():
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def mem_available():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


def timed_run(fn):
    """Run fn(progress); returns (result, setup seconds, per-iteration seconds list)."""
    stamps = []
    t0 = time.perf_counter()
    res = fn(lambda it, delta, w: stamps.append(time.perf_counter()))
    t1 = time.perf_counter()
    its = np.diff([t0] + stamps).tolist()
    per = its[1:] if len(its) > 1 else its
    setup = its[0] - float(np.median(per)) if its else 0.0
    return res, max(setup, 0.0), per, t1 - t0


# ---------------------------------------------------------------------------------------------
# workers (each in its own process)

def w_equality(M, N, d, iters, method):
    import prcl
    from prcl import metrics
    X_db, X_q, (db, q) = make_descriptors(M, N, d, seed=1)
    gt = db[:, None] == q[None, :]
    kw = dict(method=method, max_iter=iters, tol=0.0)
    a, sa, pa, _ = timed_run(lambda pr: prcl.optimize_descriptors(X_db, X_q, progress=pr, **kw))
    b, sb, pb, _ = timed_run(lambda pr: prcl.optimize_descriptors(X_db, X_q, progress=pr,
                                                                  mode="dense", **kw))
    diff = np.abs(a.S - b.S)
    return {"max_abs_diff": float(diff.max()), "frac_gt_2e-4": float((diff > 2e-4).mean()),
            "lowrank_s_per_iter": float(np.median(pa)), "dense_s_per_iter": float(np.median(pb)),
            "lowrank_setup_s": sa, "dense_setup_s": sb,
            "ap_lowrank": metrics.average_precision(a.S, gt), "ap_dense": metrics.average_precision(b.S, gt)}


def w_nordland(method):
    import prcl
    from prcl import metrics
    z = np.load(Path(prcl.__file__).resolve().parent / "data" / "nordland357_spring__winter.npz")
    a, _, pa, ta = timed_run(lambda pr: prcl.optimize_descriptors(z["D_db"], z["D_q"], method=method,
                                                                  progress=pr))
    b, _, pb, tb = timed_run(lambda pr: prcl.optimize(z["S"], z["S_db"], z["S_q"], method=method,
                                                      progress=pr))
    ap = lambda S: metrics.average_precision(S, z["GThard"], z["GTsoft"])
    return {"ap_raw": ap(z["S"]), "ap_lowrank": ap(a.S), "ap_dense": ap(b.S),
            "it_lowrank": a.iterations, "it_dense": b.iterations,
            "conv": f"{a.converged}/{b.converged}", "s_lowrank": ta, "s_dense": tb,
            "max_abs_diff": float(np.abs(a.S - b.S).max())}


def w_big(M, N, d, iters, method, tol):
    import prcl
    from prcl import descriptors as desc
    est = desc.estimate_bytes(M, N, d, method)
    need = est["device"] + est["host"] + 4 * M * N          # + the host S_hat during the upload
    avail = mem_available()
    if need > avail - 2 * 2 ** 30:
        return {"error": f"needs ~{need / 2**30:.1f} GiB, only {avail / 2**30:.1f} GiB available"}
    X_db, X_q, _ = make_descriptors(M, N, d, seed=2)
    res, setup, per, total = timed_run(
        lambda pr: prcl.optimize_descriptors(X_db, X_q, method=method, max_iter=iters, tol=tol,
                                             progress=pr))
    tim = desc.last_timings
    calls = max(1, tim.get("calls", 1))
    reducer = sum(v for k, v in tim.items() if k != "calls") / calls
    return {"s_per_iter": float(np.median(per)), "reducer_s": reducer,
            "phases": {k: round(v / calls, 3) for k, v in tim.items() if k != "calls"},
            "setup_s": setup, "total_s": total, "iterations": res.iterations,
            "converged": res.converged, "delta": res.delta,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
            "est_device_gib": est["device"] / 2 ** 30, "est_host_gib": est["host"] / 2 ** 30,
            "gflop_per_iter": est["flops_per_iteration"] / 1e9}


def w_dense_peer(M, N, d, iters, method):
    """The dense path on the same descriptors (M x M and N x N similarity matrices)."""
    import prcl
    X_db, X_q, _ = make_descriptors(M, N, d, seed=2)
    res, setup, per, total = timed_run(
        lambda pr: prcl.optimize_descriptors(X_db, X_q, method=method, max_iter=iters, tol=0.0,
                                             progress=pr, mode="dense"))
    return {"s_per_iter": float(np.median(per)), "setup_s": setup,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}


WORKERS = {"equality": w_equality, "nordland": w_nordland, "big": w_big, "dense_peer": w_dense_peer}


def spawn(name, **kw):
    cmd = [sys.executable, __file__, "--worker", name, json.dumps(kw)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------

def table(title, header, rows):
    print(f"\n### {title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="equality,nordland,10k",
                    help="comma list of: equality, nordland, 10k, dense10k, full")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--iters", type=int, default=3, help="iterations of the timed rows")
    ap.add_argument("--full-iters", type=int, default=200, help="max_iter of the full-size row")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("args", nargs="?", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(WORKERS[a.worker](**json.loads(a.args))))
        return
    cases = a.cases.split(",")
    import prcl
    from prcl.device import get_handle
    print(f"device: {get_handle().description}; {os.cpu_count()} CPUs; load average at start "
          f"{load_avg():.2f}")
    eq_n, big_n, full_n = (300, 1500, 3000) if a.quick else (2000, 10000, 27600)

    if "equality" in cases:
        rows = []
        for method in ("mul", "min"):
            r = spawn("equality", M=eq_n, N=eq_n, d=128, iters=a.iters, method=method)
            if "error" in r:
                rows.append([method, r["error"]] + [""] * 6)
                continue
            rows.append([f"{method}+seq", f"{r['max_abs_diff']:.2e}", f"{r['frac_gt_2e-4']:.2e}",
                         f"{r['ap_lowrank']:.4f} / {r['ap_dense']:.4f}",
                         f"{r['lowrank_s_per_iter']:.3f}", f"{r['dense_s_per_iter']:.3f}",
                         f"{r['dense_s_per_iter'] / r['lowrank_s_per_iter']:.1f}x"])
        table(f"Equality, {eq_n} x {eq_n}, d = 128, after {a.iters} iterations (load {load_avg():.1f})",
              ["method", "max abs diff", "fraction > 2e-4", "AP lowrank / dense",
               "lowrank s/iter", "dense s/iter", "speed-up"], rows)

    if "nordland" in cases:
        rows = []
        for method in ("mul", "min"):
            r = spawn("nordland", method=method)
            if "error" in r:
                rows.append([method, r["error"]] + [""] * 5)
                continue
            rows.append([f"{method}+seq", f"{r['ap_raw']:.4f}", f"{r['ap_lowrank']:.4f} / {r['ap_dense']:.4f}",
                         f"{r['it_lowrank']} / {r['it_dense']} ({r['conv']})",
                         f"{r['max_abs_diff']:.2e}", f"{r['s_lowrank']:.2f} / {r['s_dense']:.2f}"])
        table(f"Nordland 357 x 357 (D_db, D_q: d = 2048, run on the exact rank-357 factors) "
              f"(load {load_avg():.1f})",
              ["method", "AP raw", "AP lowrank / dense", "iterations (converged)",
               "max abs diff", "seconds lowrank / dense"], rows)

    if "10k" in cases or "dense10k" in cases:
        rows, res = [], {}
        for method in ("mul", "min"):
            if "10k" not in cases:
                break
            r = spawn("big", M=big_n, N=big_n, d=128, iters=a.iters, method=method, tol=0.0)
            res[method] = r
            if "error" in r:
                rows.append([f"{method}+seq lowrank", r["error"]] + [""] * 5)
                continue
            ratio = (f"{r['s_per_iter'] / res['mul']['s_per_iter']:.2f}x mul"
                     if method == "min" and "error" not in res.get("mul", {"error": 1}) else "")
            rows.append([f"{method}+seq lowrank", f"{r['s_per_iter']:.2f}", f"{r['reducer_s']:.2f}",
                         " ".join(f"{k} {v}" for k, v in r["phases"].items()),
                         f"{r['setup_s']:.1f}", f"{r['peak_rss_gib']:.2f}", ratio])
        if "dense10k" in cases:
            r = spawn("dense_peer", M=big_n, N=big_n, d=128, iters=2, method="mul")
            if "error" in r:
                rows.append(["mul+seq dense", r["error"]] + [""] * 5)
            else:
                rows.append(["mul+seq dense", f"{r['s_per_iter']:.2f}", "", "", f"{r['setup_s']:.1f}",
                             f"{r['peak_rss_gib']:.2f}", ""])
        table(f"{big_n} x {big_n}, d = 128, {a.iters} iterations (load {load_avg():.1f})",
              ["run", "s/iter (all)", "s/iter reducer", "reducer phases (s/iter)", "setup s",
               "peak RSS GiB", "ratio"], rows)

    if "full" in cases:
        r = spawn("big", M=full_n, N=full_n, d=256, iters=a.full_iters, method="mul", tol=1e-4)
        if "error" in r:
            rows = [["mul+seq", r["error"]] + [""] * 7]
        else:
            rows = [["mul+seq", f"{r['iterations']} ({'converged' if r['converged'] else 'not converged'})",
                     f"{r['total_s']:.0f}", f"{r['s_per_iter']:.1f}", f"{r['reducer_s']:.1f}",
                     f"{r['setup_s']:.0f}", f"{r['peak_rss_gib']:.2f}",
                     f"{r['est_device_gib']:.2f} + {r['est_host_gib']:.2f}", f"{r['gflop_per_iter']:.0f}"]]
        table(f"{full_n} x {full_n}, d = 256, synthetic sequences with revisits (load {load_avg():.1f})",
              ["run", "iterations", "total s", "s/iter", "reducer s/iter", "setup s", "peak RSS GiB",
               "estimate device + host GiB", "GEMM Gflop/iter"], rows)


if __name__ == "__main__":
    main()
