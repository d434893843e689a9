"""Online candidate ICM (prcl.Online(..., candidates=K): SPEC 8 + SPEC 9). Prints tables.

    python3 benchmarks/bench_online_candidates.py --large [--M 100000 --N 300]   # latency, RSS
    PRCL_DEVICE=1:0 python3 benchmarks/bench_online_candidates.py --large        # the wheel's PoCL
    python3 benchmarks/bench_online_candidates.py --ap                           # packaged data

--large: X_db M x 256 route-like descriptors (bench_descriptors.make_descriptors), lag 5: per
query latency (median / p95 / p99 after the first ``skip`` queries), process CPU per query, RSS
at three points of the stream, for the dense online window (OpenCL, the device of PRCL_DEVICE)
and the candidate mode (host numpy; it uses no OpenCL device, so its rows do not depend
on PRCL_DEVICE). SPEC 1's normalisation of D needs min / max of X_db X_db^T (O(M^2 d), ~100 s
at 100k on the loaded 2-core machine): both modes compute it in their constructor; here it is
computed once and cached in a file (GRAM_CACHE) so that the rows share it; the constructor
column then excludes it. The dense `min` rows run with warmup=0 (the default warm-up optimises
the whole 22-column window for 10 sweeps per arrival: minutes per arrival at 100k; the
steady-state arrival, which the latency is of, does the same work either way).

--ap: AP (SPEC 6) at lag 5 on the packaged datasets (S, S_db, S_q): batch centred (dense and
candidates K), batch causal, the dense online default, and the online candidate mode (its
answers as SPEC 9's sparse matrix: a non-candidate is never retrieved; and the dense answers,
non-candidates at their column's lowest candidate value).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
from common import cpu_seconds, load, machine_line, rss_mb  # noqa: E402

import prcl                                    # noqa: E402
import prcl.icm.factors as _desc               # noqa: E402
from prcl import metrics                       # noqa: E402
from prcl.io import packaged_datasets, packaged_path   # noqa: E402

GRAM_CACHE = Path("/tmp/prcl_bench_gram_range.json")


def machine() -> str:
    from prcl.device import get_handle
    return f"CPU {machine_line()}; device {get_handle(None).description}"


def table(header, rows):
    from cli.options import format_table
    print(format_table(header, rows))
    print()


def cached_gram_range():
    """prcl.icm.factors.gram_range memoised in GRAM_CACHE by (shape, a digest of X)."""
    orig = _desc.gram_range

    def gram_range(X, block=None):
        key = f"{X.shape[0]}x{X.shape[1]}:{float(np.float64(X[::997]).sum()):.9e}"
        data = json.loads(GRAM_CACHE.read_text()) if GRAM_CACHE.exists() else {}
        if key not in data:
            t0 = time.perf_counter()
            data[key] = list(orig(X, block))
            print(f"   (gram range {key}: {time.perf_counter() - t0:.1f} s, cached)", flush=True)
            GRAM_CACHE.write_text(json.dumps(data))
        return tuple(data[key])
    _desc.gram_range = gram_range


def stage_times(on, x, repeats=5) -> dict:
    """Best-of-repeats ms of the candidate mode's stages on its current window: the GEMVs of a
    new descriptor (s = X x, `mul`: X^T s^2), one SeqConv column over M rows with its two top-K,
    the column's frozen sums (G x and the candidates' rows), one arrival's sweep structures and
    one sweep."""
    from prcl.online.candidates import seqconv_fast, top_k_fast
    c = on._cand
    n = len(c.P)
    xn = (x / np.linalg.norm(x)).astype(np.float32)

    def best(f):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return min(ts) * 1e3

    def sel():
        v = seqconv_fast(c.shat, n - 1, c.dcol, c.drow)
        top_k_fast(v, c.Kc)
        top_k_fast(c.shat[n - 1], c.Kc)

    def terms():
        c.cols[n - 1] = None
        c.cache[n - 1] = None
        c._column_terms(n - 1)
    act = list(range(n - min(c.A, n), n))
    st = c._prepare(c._Q(), act)
    return {"gemv": best(lambda: c.side.similarities(xn)), "select": best(sel),
            "terms": best(terms), "prepare": best(lambda: c._prepare(c._Q(), act)),
            "sweep": best(lambda: c._fast_sweep(st)), "sweeps": c.K}


def run_stream(Xdb, Xq, skip, **kw):
    t0 = time.perf_counter()
    on = prcl.Online(X_db=Xdb, lag=5, **kw)
    setup = time.perf_counter() - t0
    N = Xq.shape[0]
    marks = []
    c0 = cpu_seconds()
    for t in range(N):
        on.add(x=Xq[t])
        if t + 1 in (skip + 10, N // 2, N):
            marks.append(rss_mb())
    cpu = cpu_seconds() - c0
    lat = np.asarray(on.latency[skip:]) * 1e3
    dev = on.device
    stages = stage_times(on, Xq[-1]) if on.candidates is not None else {}
    on.close()
    return setup, lat, cpu / N * 1e3, marks, dev, stages


def one(M, n, d, m, label, k):
    """One configuration in this (fresh) process: a JSON line. The candidate mode runs without
    any OpenCL handle in the process (a PoCL context in the same process was measured to slow
    numpy's BLAS GEMV up to 100x on the loaded machine: its worker threads compete with
    OpenBLAS's)."""
    from bench_descriptors import make_descriptors
    cached_gram_range()
    Xdb, Xq, _ = make_descriptors(M, n, d)
    kw = dict(candidates=k) if label == "cand" else (dict(warmup=0) if m == "min" else {})
    skip = 5 if label == "dense" else 25              # after min's 22-query warm-up
    setup, lat, cpu, marks, dev, stages = run_stream(Xdb, Xq, skip, method=m, **kw)
    print("RESULT " + json.dumps({"setup": setup, "lat": lat.tolist(), "cpu": cpu,
                                  "marks": marks, "dev": dev, "load": load(),
                                  "stages": stages}), flush=True)


def large(M=100000, N=300, N_dense=80, d=256, K=(25,), methods=("mul", "min"),
          modes=("cand", "dense")):
    import os
    import subprocess
    print(f"## X_db mode on a large map: M = {M}, d = {d}, lag 5, route-like descriptors\n")
    print(machine(), "|", load(), "| PRCL_DEVICE =", os.environ.get("PRCL_DEVICE", "(default)"), "\n")
    rows, stage_rows = [], []
    for m in methods:
        confs = [(f"candidates K={k}", "cand", k, N) for k in K] if "cand" in modes else []
        if "dense" in modes:
            confs.append(("dense window" + (" (warmup=0)" if m == "min" else ""), "dense", 0,
                          N_dense))
        for title, label, k, n in confs:
            r = subprocess.run([sys.executable, __file__, "--one", str(M), str(n), str(d), m, label,
                                str(k)], capture_output=True, text=True)
            line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
            if not line:
                print(r.stdout, r.stderr)
                continue
            res = json.loads(line[0][7:])
            lat = np.asarray(res["lat"])
            med = float(np.median(lat))
            p99 = float(np.percentile(lat, 99))
            marks = res["marks"]
            rows.append([m, title, res["dev"].split(",")[0][:40], f"{n}", f"{res['setup']:.1f}",
                         f"{med:.1f}", f"{np.percentile(lat, 95):.1f}", f"{p99:.1f}",
                         f"{p99 / med:.2f}", f"{res['cpu']:.1f}",
                         " / ".join(f"{v:.0f}" for v in marks), f"{marks[-1] - marks[0]:+.1f}",
                         res["load"]])
            print("  ", " | ".join(rows[-1]), flush=True)
            st = res.get("stages") or {}
            if st:
                stage_rows.append([m, title] + [f"{st[k]:.1f}" for k in
                                                ("gemv", "select", "terms", "prepare", "sweep")]
                                  + [f"{st['sweeps']}"])
                print("  ", " | ".join(stage_rows[-1]), flush=True)
    print()
    if stage_rows:
        table(["method", "mode", "GEMVs (s = X x, mul: X^T s^2) ms", "SeqConv column + top-K",
               "column sums (G x, candidate rows)", "sweep structures", "one sweep", "sweeps"],
              stage_rows)
    table(["method", "mode", "device", "queries", "constructor s (gram range cached)",
           "median ms", "p95", "p99", "p99 / median", "CPU ms / query",
           "RSS MB (skip+10 / N/2 / N)", "RSS growth MB", "load"], rows)


# ------------------------------------------------------------------------------ AP


def dataset(name):
    z = np.load(packaged_path(name))
    return {k: z[k] for k in z.files}


def short(name):
    return (name.replace("gardenspoint_", "gp ").replace("_spring__winter", "")
            .replace("day_left", "dl").replace("day_right", "dr").replace("night_right", "nr")
            .replace("__", "/"))


def ap(S, d):
    return metrics.average_precision(S, d["GThard"], d["GTsoft"])


#: Plan variants of the online candidate mode measured beside its defaults (prcl.online.online.
#: CANDIDATE_DEFAULTS: `mul` causal=False, q_far=False, q_count=1000; `min` the dense mode's).
VARIANTS = {"mul": [("dense mode's (causal, q_far, q_count 1)",
                     dict(causal=True, q_far=True, q_count=1)),
                    ("causal, q_far=False, q_count=1000", dict(causal=True))],
            "min": [("causal=False, q_count=1000", dict(causal=False, q_count=1000))]}


def quality(methods=("mul", "min"), K=(25,), lag=5):
    print(f"## AP at lag {lag} on the packaged data (S, S_db, S_q; default parameters)\n")
    print(machine(), "|", load(), "\n")
    rows = []
    for name in packaged_datasets():
        d = dataset(name)
        S, S_db, S_q = d["S"], d["S_db"], d["S_q"]
        for m in methods:
            bc = ap(prcl.optimize(S, S_db, S_q, method=m).S, d)
            bk = ap(prcl.optimize(S, S_db, S_q, method=m, causal=True).S, d)
            od = ap(prcl.online_replay(S, S_db, S_q, method=m, lag=lag).S, d)
            for k in K:
                bcc = ap(prcl.optimize(S, S_db, S_q, method=m, candidates=k), d)
                bkc = ap(prcl.optimize(S, S_db, S_q, method=m, candidates=k, causal=True), d)
                for label, kw in [("default", {})] + VARIANTS[m]:
                    t0 = time.perf_counter()
                    r = prcl.online_replay(S, S_db, S_q, method=m, lag=lag, candidates=k, **kw)
                    secs = time.perf_counter() - t0
                    osp = ap(r.to_sparse(), d)
                    ode = ap(r.S, d)
                    rows.append([short(name), m, f"{k}", f"{bc:.3f}", f"{bcc:.3f}", f"{bk:.3f}",
                                 f"{bkc:.3f}", f"{od:.3f}", label, f"{osp:.3f}", f"{ode:.3f}",
                                 f"{osp - bc:+.3f}", f"{osp - bcc:+.3f}", f"{osp - od:+.3f}",
                                 f"{np.median(r.latency) * 1e3:.2f}"])
                    print("  ", " | ".join(rows[-1]), flush=True)
    print()
    table(["dataset", "method", "K", "batch centred", "batch centred cand.", "batch causal",
           "batch causal cand.", "online dense", "online cand. plan", "online cand. (sparse AP)",
           "(dense answers)", "- batch centred", "- batch centred cand.", "- online dense",
           "median ms / query"], rows)


def main(argv=None):
    a = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a.add_argument("--large", action="store_true")
    a.add_argument("--ap", action="store_true")
    a.add_argument("--M", type=int, default=100000)
    a.add_argument("--N", type=int, default=300)
    a.add_argument("--N-dense", type=int, default=80)
    a.add_argument("--K", type=int, nargs="+", default=[25])
    a.add_argument("--methods", nargs="+", default=["mul", "min"])
    a.add_argument("--modes", nargs="+", default=["cand", "dense"], choices=["cand", "dense"])
    a.add_argument("--one", nargs=6, help=argparse.SUPPRESS)
    args = a.parse_args(argv)
    if args.one:
        M, n, d, m, label, k = args.one
        one(int(M), int(n), int(d), m, label, int(k))
        return
    if args.large:
        large(args.M, args.N, args.N_dense, K=tuple(args.K), methods=tuple(args.methods),
              modes=tuple(args.modes))
    if args.ap:
        quality(tuple(args.methods), K=tuple(args.K))
    if not (args.large or args.ap):
        a.print_help()


if __name__ == "__main__":
    main()
