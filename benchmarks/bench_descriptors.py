"""Descriptor-space mode (prcl.optimize_descriptors, mode="lowrank") against the dense path.

    python benchmarks/bench_descriptors.py                 # equality, nordland, 10k rows
    python benchmarks/bench_descriptors.py --cases profile # one iteration, phase by phase, 6000^2
    python benchmarks/bench_descriptors.py --cases full    # 27,600 x 27,600, d = 256 (~10-13 GB!)
    python benchmarks/bench_descriptors.py --quick         # small sizes, a smoke run

`full` runs mul (accelerate=True) to convergence and min for --full-min-iters iterations, each in
its own process, after checking MemAvailable (>= 17 GiB); it prints the machine (CPU model,
PoCL, load), numpy's sgemm rate in the same process, wall and CPU seconds, the per-iteration
profile, the GEMM-limit check and the peak RSS. `profile` compares the layouts / options side by
side in one process (best of --rounds), with the sgemm rates measured between the runs.

Every heavy row runs in its own subprocess (one at a time) so that its peak RSS is its own.
Inputs are synthetic descriptor sequences with revisits (routes of benchmarks/gen.py; the latent
place descriptors drift along the route), plus the packaged Nordland descriptors. Prints tables;
timings are wall-clock seconds on whatever else the machine is running (the load is printed).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import cpu_isa, cpu_model, cpu_seconds  # noqa: E402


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


def machine():
    """CPU model, core count, OpenCL platform + device, load average, MemAvailable."""
    from prcl.device import get_handle
    h = get_handle()
    return (f"{cpu_model()} ({cpu_isa()}), {os.cpu_count()} cores; {h.description} "
            f"({h.device.platform.version}); load {', '.join(f'{x:.2f}' for x in os.getloadavg())}; "
            f"MemAvailable {mem_available() / 2 ** 30:.1f} GiB")


_SG = {}


def sgemm_rate(n=4096, reps=3):
    """numpy's sgemm rate in this process: best of reps n x n x n products, GFLOP/s."""
    if n not in _SG:
        rng = np.random.default_rng(0)
        _SG[n] = (rng.random((n, n), dtype=np.float32), rng.random((n, n), dtype=np.float32),
                  np.empty((n, n), dtype=np.float32))
    a, b, c = _SG[n]
    best = math.inf
    for _ in range(reps):
        t = time.perf_counter()
        np.matmul(a, b, out=c)
        best = min(best, time.perf_counter() - t)
    return 2.0 * n ** 3 / best / 1e9


def phase_work(M, N, d, method, stored_shat=False):
    """Flops (GEMMs) or bytes moved (elementwise passes) of each timed phase of one call."""
    K = d + 1
    work = {"gemm_Z": ("flop", 2 * M * N * K), "gemm_Y": ("flop", 2 * M * N * K),
            "gemm_num": ("flop", 4 * M * N * K),
            "update": ("byte", (16 + 4 * stored_shat) * M * N),
            "extrapolate": ("byte", 12 * M * N)}
    if method == "mul":
        work.update({"square": ("byte", 8 * M * N), "gemm_Z2": ("flop", 2 * M * N * K),
                     "gemm_Y2": ("flop", 2 * M * N * K), "gemm_den": ("flop", 2 * M * N * (2 * K + 2))})
    else:
        work.update({"pack": ("byte", 2 * 12 * M * N), "sort": ("key", 2 * M * N),
                     "scan": ("flop", 2 * 3 * M * N * d)})
    return work


def gemm_limit(M, N, d, rate):
    """Seconds of 16 M N d flops (a `mul` iteration's GEMMs) at rate GFLOP/s."""
    return 16.0 * M * N * d / (rate * 1e9)


def shape_rates(M, N, d, reps=2):
    """numpy's sgemm rates (GFLOP/s) on host arrays of the iteration's own GEMM shapes, and the
    [P ; P^2] query-side compress as one GEMM against two."""
    rng = np.random.default_rng(1)
    K = d + 1
    P = rng.random((M, N), dtype=np.float32)
    Xa, Xq = rng.standard_normal((M, K)).astype(np.float32), rng.standard_normal((N, K)).astype(np.float32)
    L, R = rng.standard_normal((M, 2 * K)).astype(np.float32), rng.standard_normal((2 * K, N)).astype(np.float32)
    out = np.empty((M, N), dtype=np.float32)
    Z, Y = np.empty((K, N), dtype=np.float32), np.empty((M, K), dtype=np.float32)

    def best(f):
        b = math.inf
        for _ in range(reps):
            t = time.perf_counter()
            f()
            b = min(b, time.perf_counter() - t)
        return b
    r = {"compress Xa^T P": 2 * M * N * K / best(lambda: np.matmul(Xa.T, P, out=Z)) / 1e9,
         "compress P Xq": 2 * M * N * K / best(lambda: np.matmul(P, Xq, out=Y)) / 1e9,
         "expand L R": 4 * M * N * K / best(lambda: np.matmul(L, R, out=out)) / 1e9}
    out = None                                  # frees the M x N array before PP
    PP = np.empty((2 * M, N), dtype=np.float32)
    PP[:M] = P
    np.multiply(P, P, out=PP[M:])
    YY = np.empty((2 * M, K), dtype=np.float32)
    two = best(lambda: (np.matmul(PP[:M], Xq, out=YY[:M]), np.matmul(PP[M:], Xq, out=YY[M:])))
    one = best(lambda: np.matmul(PP, Xq, out=YY))
    r["[P;P^2] Xq one GEMM"] = 4 * M * N * K / one / 1e9
    r["[P;P^2] Xq two GEMMs"] = 4 * M * N * K / two / 1e9
    return r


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
    from prcl.icm import descriptors as desc
    est = desc.estimate_bytes(M, N, d, method)
    need = est["device"] + est["host"] + 4 * M * N          # + the host S_hat during the upload
    avail = mem_available()
    if need > avail - 2 * 2 ** 30:
        return {"error": f"needs ~{need / 2**30:.1f} GiB, only {avail / 2**30:.1f} GiB available"}
    X_db, X_q, _ = make_descriptors(M, N, d, seed=2)
    res, setup, per, total = timed_run(
        lambda pr: prcl.optimize_descriptors(X_db, X_q, method=method, max_iter=iters, tol=tol,
                                             progress=pr))
    tim = res.timings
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


def _run_profiled(X_db, X_q, method, max_iter, tol, accelerate, variant=None):
    """One optimize_descriptors run with per-iteration wall / CPU stamps and the phase timings."""
    import prcl
    from prcl.device import get_handle
    from prcl.icm import descriptors as desc
    from prcl.icm.loop import run_stepper
    from prcl.validate import descriptor_pair
    variant = variant or {}
    marks, first = [], {}
    t0, c0 = time.perf_counter(), cpu_seconds()
    # optimize_descriptors' run, with the stepper's layout / square / width options
    h = get_handle(None)
    params = prcl.Params(method=method, max_iter=max_iter, tol=tol, accelerate=accelerate)
    A, B = descriptor_pair(X_db, X_q)
    st = desc.descriptor_stepper(h, A, B, params, layout=variant.get("layout", "panel"),
                                 square=variant.get("square", "opencl"), cols=variant.get("vec", 16))
    del A, B

    def progress(it, delta, w):
        marks.append((time.perf_counter(), cpu_seconds(), delta))
        if it == 1:                    # the phases after the first iteration (page faults, builds)
            first.update(st.timings)
    res = run_stepper(st, params, progress, "opencl", h.description, t0)
    t1, c1 = time.perf_counter(), cpu_seconds()
    walls = np.diff([t0] + [m[0] for m in marks])
    cpus = np.diff([c0] + [m[1] for m in marks])
    tim = dict(res.timings)
    calls = tim.pop("calls", 1)
    if calls > 1:
        tim = {k: v - first.get(k, 0.0) for k, v in tim.items()}
        calls -= 1
    tim = {k: v for k, v in tim.items() if v > 0}
    return {"iterations": res.iterations, "converged": res.converged, "delta": res.delta,
            "backoffs": res.backoffs, "w_seq": res.w_seq,
            "total_s": t1 - t0, "total_cpu_s": c1 - c0,
            "first_s": float(walls[0]) if len(walls) else math.nan,
            "s_per_iter": float(np.median(walls[1:])) if len(walls) > 1 else float(walls[0]),
            "cpu_per_iter": float(np.median(cpus[1:])) if len(cpus) > 1 else float(cpus[0]),
            "phases": {k: v / calls for k, v in tim.items()},   # iterations 2.. (1 if only one)
            "deltas": [m[2] for m in marks]}, res


def w_profile(M, N, d, method, iters, variants, rounds, shapes=True):
    """Every variant `rounds` times, interleaved, in this one process; the best round of each
    (the machine is shared), with numpy's sgemm rate measured just before and after it."""
    X_db, X_q, _ = make_descriptors(M, N, d, seed=2)
    best = {}
    for _ in range(rounds):
        for i, v in enumerate(variants):
            before = sgemm_rate()
            r, _ = _run_profiled(X_db, X_q, method, iters, 0.0, v.get("accelerate", False), v)
            r["sgemm"] = max(before, sgemm_rate())
            r["load"] = os.getloadavg()[0]
            if i not in best or r["s_per_iter"] < best[i]["s_per_iter"]:
                best[i] = r
    out = {"variants": [best[i] for i in range(len(variants))],
           "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}
    if shapes:
        out["shape_rates"] = shape_rates(M, N, d)
        out["sgemm_after_shapes"] = sgemm_rate()
    return out


def w_full(M, N, d, method, accelerate, max_iter, tol, min_free_gib=17.0, save=None):
    """The full-size case: refuses to start below min_free_gib of MemAvailable; ``save``: write
    the result there (.npy) for the accelerated / plain comparison."""
    from prcl.icm import descriptors as desc
    avail = mem_available() / 2 ** 30
    est = desc.estimate_bytes(M, N, d, method, accelerate)
    if avail < min_free_gib:
        return {"error": f"only {avail:.1f} GiB available (needs {min_free_gib:.0f}: the run takes "
                         f"~{(est['device'] + est['host']) / 2 ** 30:.1f} GiB)"}
    info = {"machine_before": machine(), "sgemm_before": sgemm_rate()}
    X_db, X_q, _ = make_descriptors(M, N, d, seed=2)
    r, res = _run_profiled(X_db, X_q, method, max_iter, tol, accelerate)
    if save:
        np.save(save, res.S)
    del res
    info.update(r)
    info["sgemm_after"] = sgemm_rate()
    info["machine_after"] = machine()
    info["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    info["est_gib"] = (est["device"] + est["host"]) / 2 ** 30
    return info


WORKERS = {"equality": w_equality, "nordland": w_nordland, "big": w_big, "dense_peer": w_dense_peer,
           "profile": w_profile, "full": w_full}


def spawn(name, env=None, **kw):
    cmd = [sys.executable, __file__, "--worker", name, json.dumps(kw)]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})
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
                    help="comma list of: equality, nordland, 10k, dense10k, profile, full")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--iters", type=int, default=3, help="iterations of the timed rows")
    ap.add_argument("--full-iters", type=int, default=200, help="max_iter of the full-size mul rows")
    ap.add_argument("--full-min-iters", type=int, default=3,
                    help="max_iter of the full-size min row (its iterations take minutes)")
    ap.add_argument("--full-plain", action="store_true",
                    help="also the plain mul run at full size, and the two results compared")
    ap.add_argument("--save-dir", default="/tmp", help="where --full-plain keeps the two results")
    ap.add_argument("--profile-n", type=int, default=6000, help="M = N of the profile case")
    ap.add_argument("--methods", default="mul,min", help="methods of the profile and full cases")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the profile case")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("args", nargs="?", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(WORKERS[a.worker](**json.loads(a.args))))
        return
    cases = a.cases.split(",")
    print(f"machine: {machine()}")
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

    if "profile" in cases:
        n = 1500 if a.quick else a.profile_n
        for method in a.methods.split(","):
            profile(n, n, 256, method, a.iters, a.rounds)

    if "full" in cases:
        full(full_n, a)


def fmt_rate(kind, amount, seconds):
    if seconds <= 0 or not math.isfinite(seconds):
        return ""
    unit = {"flop": "GFLOP/s", "byte": "GB/s", "key": "Mkeys/s"}[kind]
    scale = 1e6 if kind == "key" else 1e9
    return f"{amount / seconds / scale:.1f} {unit}"


def phase_rows(r, M, N, d, method, stored_shat=False):
    work = phase_work(M, N, d, method, stored_shat)
    rows = []
    for k, v in r["phases"].items():
        kind, amount = work.get(k, (None, 0))
        rows.append([k, f"{v:.3f}", fmt_rate(kind, amount, v) if kind else ""])
    rows.append(["sum of phases", f"{sum(r['phases'].values()):.3f}", ""])
    return rows


PROFILE_VARIANTS = {
    "mul": [("blocks (16 MB row blocks, numpy elementwise, S_hat buffer)", {"layout": "blocks"}),
            ("panel, fused, P^2 by OpenCL", {"layout": "panel", "square": "opencl"}),
            ("panel, fused, P^2 by numpy (1 thread)", {"layout": "panel", "square": "numpy"}),
            ("panel, fused, update kernel 8 wide", {"layout": "panel", "vec": 8}),
            ("panel + accelerate (extrapolate pass)", {"layout": "panel", "accelerate": True})],
    "min": [("blocks", {"layout": "blocks"}), ("panel, fused", {"layout": "panel"})],
}
ENV_VARIANTS = [("OpenBLAS default", {}), ("OPENBLAS_THREAD_TIMEOUT=4", {"OPENBLAS_THREAD_TIMEOUT": "4"})]


def profile(M, N, d, method, iters, rounds):
    names = [n for n, _ in PROFILE_VARIANTS[method]]
    r = spawn("profile", M=M, N=N, d=d, method=method, iters=iters, rounds=rounds,
              variants=[v for _, v in PROFILE_VARIANTS[method]])
    if "error" in r:
        print(f"\nprofile {method}: {r['error']}")
        return
    rows = []
    for name, v in zip(names, r["variants"]):
        lim = gemm_limit(M, N, d, v["sgemm"])
        rows.append([name, f"{v['s_per_iter']:.3f}", f"{v['cpu_per_iter']:.2f}", f"{v['sgemm']:.0f}",
                     f"{lim:.3f}", f"{lim / v['s_per_iter']:.2f}" if method == "mul" else "",
                     f"{v['load']:.1f}"])
    table(f"{M} x {N}, d = {d}, {method}+seq: {iters} iterations per run, best of {rounds} interleaved "
          f"rounds in one process; {machine()}",
          ["variant", "s/iter", "CPU s/iter", "numpy sgemm GFLOP/s (same process)",
           "GEMM limit 16 M N d s", "of the limit", "load"], rows)
    for name, v in zip(names, r["variants"]):
        table(f"phases of '{name}' (s per iteration)", ["phase", "s", "rate"],
              phase_rows(v, M, N, d, method, stored_shat=v is r["variants"][0]))
    if "shape_rates" in r:
        table(f"numpy sgemm on host arrays of the iteration's shapes ({M} x {N}, K = {d + 1}); "
              f"square 4096 sgemm just after: {r['sgemm_after_shapes']:.0f} GFLOP/s",
              ["GEMM", "GFLOP/s"], [[k, f"{v:.1f}"] for k, v in r["shape_rates"].items()])
    if method == "mul":           # BLAS / PoCL thread settings: one process each, alternating
        best = {}
        for _ in range(rounds):
            for name, env in ENV_VARIANTS:
                e = spawn("profile", env=env, M=M, N=N, d=d, method=method, iters=iters, rounds=1,
                          variants=[{"layout": "panel"}], shapes=False)
                if "error" not in e:
                    v = e["variants"][0]
                    if name not in best or v["s_per_iter"] < best[name]["s_per_iter"]:
                        best[name] = v
        rows = []
        for name, v in best.items():
            lim = gemm_limit(M, N, d, v["sgemm"])
            ph = v["phases"]
            gemm = sum(t for k, t in ph.items() if k.startswith("gemm"))
            rows.append([name, f"{v['s_per_iter']:.3f}", f"{v['cpu_per_iter']:.2f}", f"{gemm:.3f}",
                         f"{ph.get('update', 0):.3f}", f"{v['sgemm']:.0f}", f"{lim / v['s_per_iter']:.2f}"])
        table(f"BLAS thread settings (panel layout, separate processes, best of {rounds})",
              ["OpenBLAS", "s/iter", "CPU s/iter", "GEMMs s", "update kernel s", "sgemm GFLOP/s",
               "of the limit"], rows)


def full(n, a):
    d = 256
    runs = [("mul+seq, accelerate=True", "mul", True, a.full_iters)]
    if a.full_plain:
        runs.append(("mul+seq, plain SPEC", "mul", False, a.full_iters))
    runs.append(("min+seq (plain SPEC; accelerate is mul-only)", "min", False, a.full_min_iters))
    runs = [r for r in runs if r[1] in a.methods.split(",")]
    rows, profiles, saved = [], [], {}
    for name, method, acc, iters in runs:
        save = None
        if a.full_plain and method == "mul":
            save = str(Path(a.save_dir) / f"prcl_full_{n}_{'acc' if acc else 'plain'}.npy")
        r = spawn("full", M=n, N=n, d=d, method=method, accelerate=acc, max_iter=iters, tol=1e-4,
                  min_free_gib=17.0 if n >= 20000 else 2.0, save=save)
        if save and "error" not in r:
            saved[acc] = (save, r)
        if "error" in r:
            rows.append([name, r["error"]] + [""] * 10)
            continue
        rate = max(r["sgemm_before"], r["sgemm_after"])
        lim = gemm_limit(n, n, d, rate)
        ratio = lim / r["s_per_iter"]
        check = (f"{ratio:.2f} ({'>=' if ratio >= 0.8 else '<'} 0.8)" if method == "mul" else "")
        rows.append([name, f"{r['iterations']} ({'converged' if r['converged'] else 'not converged'}, "
                     f"delta {r['delta']:.2e}, backoffs {r['backoffs']})",
                     f"{r['total_s']:.0f}", f"{r['total_cpu_s']:.0f}", f"{r['first_s']:.0f}",
                     f"{r['s_per_iter']:.1f}", f"{r['cpu_per_iter']:.1f}",
                     f"{r['sgemm_before']:.0f} / {r['sgemm_after']:.0f}", f"{lim:.1f}", check,
                     f"{r['peak_rss_gib']:.2f} (est. {r['est_gib']:.2f})"])
        profiles.append((name, method, r))
        print(f"\n{name}: before: {r['machine_before']}\n{' ' * len(name)}  after:  {r['machine_after']}")
        print(f"  delta per iteration: {' '.join(f'{x:.2e}' for x in r['deltas'])}", flush=True)
    table(f"{n} x {n}, d = {d}, synthetic route descriptors (make_descriptors, seed 2), tol 1e-4",
          ["run", "iterations", "wall s", "CPU s", "setup + 1st iteration s", "s/iter (median)",
           "CPU s/iter", "numpy sgemm GFLOP/s before / after", "GEMM limit s (16 M N d)",
           "of the limit", "peak RSS GiB"], rows)
    for name, method, r in profiles:
        table(f"phases of '{name}' (s per iteration, mean over the run)", ["phase", "s", "rate"],
              phase_rows(r, n, n, d, method))
    if len(saved) == 2:             # the accelerated result against SPEC's plain iteration
        A, B = (np.load(saved[k][0], mmap_mode="r") for k in (True, False))
        worst = max(float(np.abs(A[i:i + 1024] - B[i:i + 1024]).max()) for i in range(0, n, 1024))
        dp = saved[False][1]["deltas"]
        rho = (dp[-1] / dp[-11]) ** 0.1 if len(dp) > 11 else float("nan")
        print(f"\naccelerated vs plain at {n} x {n}: max abs difference {worst:.2e} "
              f"(tol 1e-4; plain run's final decay rate {rho:.3f}, tol / (1 - rate) = "
              f"{1e-4 / (1 - rho):.1e}); iterations {saved[True][1]['iterations']} vs "
              f"{saved[False][1]['iterations']}")
        del A, B
        for k in saved:
            os.remove(saved[k][0])

if __name__ == "__main__":
    main()
