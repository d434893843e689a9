"""Online mode (prcl.Online, SPEC 8): quality, design choices, latency, memory. Prints tables.

    python3 benchmarks/bench_online.py                  # everything (quality, choices, latency, memory)
    python3 benchmarks/bench_online.py --quality        # packaged data: batch vs online AP
    python3 benchmarks/bench_online.py --choices        # the design choices, one row each (lag 5)
    python3 benchmarks/bench_online.py --latency        # M = 2133 synthetic (benchmarks/gen.py)
    python3 benchmarks/bench_online.py --memory         # RSS over a 3000-query stream
    python3 benchmarks/bench_online.py --descriptors    # X_db mode, M = 27,600, d = 256

Quality: AP (SPEC 6) of batch ICM (prcl.optimize, centred and causal) and of the online matrix
(prcl.online_replay) at lag 0 / 5 / 10, the paper's defaults, S_db and S_q in use.
Latency: seconds per add() (wall), after the warm-up (the first ``warmup`` queries of `min` run
SPEC 4 to convergence on the whole prefix: reported apart), median / p95 / p99 / max, and the
process CPU time per query (user + sys of this process: PoCL's threads included). Every timing
line prints the load average; the machine is shared, so compare rows of one run only.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
from common import cpu_seconds, load, machine_line, rss_mb  # noqa: E402

import prcl                                    # noqa: E402
from prcl import metrics                       # noqa: E402
from prcl.io import packaged_datasets, packaged_path   # noqa: E402


def machine() -> str:
    from prcl.device import get_handle
    return f"CPU {machine_line()}; device {get_handle(None).description}"


def table(header, rows):
    from cli.options import format_table
    print(format_table(header, rows))
    print()


def dataset(name):
    z = np.load(packaged_path(name))
    return {k: z[k] for k in z.files}


def ap(S, d):
    return metrics.average_precision(S, d["GThard"], d["GTsoft"])


# ------------------------------------------------------------------------------ quality


def quality(lags=(0, 5, 10), methods=("mul", "min"), enhance=None):
    what = f", enhance={enhance!r} (batch and online)" if enhance else ""
    print(f"## Quality: AP on the packaged data (batch = prcl.optimize; online = online_replay){what}\n")
    rows = []
    for name in packaged_datasets():
        d = dataset(name)
        for m in methods:
            kw = {"enhance": enhance} if enhance else {}
            bc = ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=m, **kw).S, d)
            bk = ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=m, causal=True, **kw).S, d)
            on = []
            for lag in lags:
                r = prcl.online_replay(d["S"], d["S_db"], d["S_q"], method=m, lag=lag, **kw)
                on.append(ap(r.S, d))
            i5 = lags.index(5) if 5 in lags else None
            ok = "yes" if i5 is None or on[i5] >= bk - 0.02 else "NO"
            rows.append([name, m, f"{bc:.3f}", f"{bk:.3f}"] + [f"{a:.3f}" for a in on] + [ok])
            print("  ", " ".join(rows[-1]), flush=True)
    print()
    table(["dataset", "method", "batch centred", "batch causal"] + [f"online lag {l}" for l in lags]
          + ["lag 5 >= causal - 0.02"], rows)


# ------------------------------------------------------------------------------ design choices

CHOICES = [
    ("default", {}),
    ("centred lines (causal=False)", {"causal": False}),
    ("sweeps=1", {"sweeps": 1}),
    ("sweeps=2", {"sweeps": 2}),
    ("sweeps=3", {"sweeps": 3}),
    ("sweeps=6", {"sweeps": 6}),
    ("active=8", {"active": 8}),
    ("active=11", {"active": 11}),
    ("sweeps=1, active=11", {"sweeps": 1, "active": 11}),
    ("window=44", {"window": 44}),
    ("no warm-up (warmup=0)", {"warmup": 0}),
    ("warm-up = window", {"warmup": None}),
    ("q_far on", {"q_far": True}),
    ("q_far off", {"q_far": False}),
    ("q_count=1 (all seen)", {"q_count": 1}),
    ("q_count=200", {"q_count": 200}),
    ("q_count=1000", {"q_count": 1000}),
    ("s_range, q_range = batch's (oracle)", {"oracle": True}),
    ("running S range (s_adapt='running')", {"s_adapt": "running"}),
    ("warm-up budget max_iter=200", {"max_iter": 200}),
    ("no S_q", {"no_q": True}),
]


def choices(methods=("mul", "min"), only=None):
    print("## Design choices: online AP at lag 5, one change from the default per row\n")
    names = packaged_datasets()
    data = {n: dataset(n) for n in names}
    for m in methods:
        rows = []
        for label, kw in CHOICES:
            if only and label not in only:
                continue
            aps = []
            t0 = time.perf_counter()
            for n in names:
                d = data[n]
                k = dict(kw)
                S_q = None if k.pop("no_q", False) else d["S_q"]
                if k.pop("oracle", False):
                    k["s_range"] = (float(d["S"].min()), float(d["S"].max()))
                    k["q_range"] = (float(d["S_q"].min()), float(d["S_q"].max()))
                r = prcl.online_replay(d["S"], d["S_db"], S_q, method=m, lag=5, **k)
                aps.append(ap(r.S, d))
            rows.append([label] + [f"{a:.3f}" for a in aps] + [f"{np.mean(aps):.3f}",
                                                               f"{time.perf_counter() - t0:.1f}"])
            print("  ", m, " ".join(rows[-1]), flush=True)
        print()
        print(f"method {m}")
        table(["choice"] + [n.replace("gardenspoint_", "gp_").replace("_spring__winter", "")
                            for n in names] + ["mean", "s"], rows)


# ------------------------------------------------------------------------------ latency


def synthetic(M, N, seed=0):
    from gen import make_inputs
    S, S_db, S_q, gt = make_inputs(M, N, seed=seed)
    return S, S_db, S_q


def latency(M=2133, N=600, methods=("mul", "min"), repeats=1):
    """Per-query latency after the warm-up; the constructor (every kernel is built there, the
    database uploaded) and the warm-up queries are reported in their own columns."""
    print(f"## Latency per query at M = {M} (synthetic, benchmarks/gen.py), lag 5, N = {N}\n")
    print(machine(), "|", load(), "\n")
    S, S_db, S_q = synthetic(M, N)
    rows = []
    for m in methods:
        for rep in range(repeats):
            t0 = time.perf_counter()
            on = prcl.Online(S_db, method=m, lag=5)
            setup = time.perf_counter() - t0
            W, warm = on.plan.window, on.plan.warmup
            c0 = cpu_seconds()
            for t in range(N):
                on.add(S[:, t], S_q[t, max(0, t - W + 1):t])
            cpu = cpu_seconds() - c0
            skip = max(warm, 1)                 # the first query builds nothing, but warms caches
            lat = np.asarray(on.latency[skip:]) * 1e3
            ws = np.asarray(on.latency[:skip]) * 1e3
            rows.append([m, f"{setup:.2f}", f"{ws[0]:.1f}", f"{np.median(lat):.2f}",
                         f"{np.percentile(lat, 95):.2f}", f"{np.percentile(lat, 99):.2f}",
                         f"{lat.max():.2f}", f"{np.percentile(lat, 99) / np.median(lat):.2f}",
                         f"{cpu / N * 1e3:.2f}", f"{np.mean(on.sweeps_done[skip:]):.2f}",
                         f"{warm}", f"{ws.max():.0f}", load()])
            print("  ", " ".join(rows[-1]), flush=True)
            on.close()
    print()
    table(["method", "constructor s", "first query ms", "median ms", "p95", "p99", "max",
           "p99/median", "CPU ms/query", "sweeps", "warm-up queries", "warm-up max ms", "load"], rows)


# ------------------------------------------------------------------------------ memory


def memory(M=2133, N=3000, methods=("mul", "min")):
    print(f"## Memory: RSS over a {N}-query stream at M = {M} (synthetic)\n")
    S, S_db, S_q = synthetic(M, 600)
    rows = []
    for m in methods:
        on = prcl.Online(S_db, method=m, lag=5)
        W = on.plan.window
        marks = {}
        for t in range(N):
            j = t % S.shape[1]                     # the 600 synthetic queries, cycled
            prev = min(t, W - 1)
            s_q = S_q[j, :][np.arange(j - prev, j) % S.shape[1]]
            on.add(S[:, j], s_q)
            if t + 1 in (W, 2 * W, 500, 1000, 2000, N):
                marks[t + 1] = rss_mb()
        growth = marks[N] - marks[2 * W]
        rows.append([m, f"{marks[W]:.1f}", f"{marks[2 * W]:.1f}", f"{marks[1000]:.1f}",
                     f"{marks[2000]:.1f}", f"{marks[N]:.1f}", f"{growth:+.2f}",
                     f"{np.median(on.latency) * 1e3:.2f}"])
        print("  ", " ".join(rows[-1]), flush=True)
        on.close()
    print()
    table(["method", "RSS MB at W", "at 2W", "at 1000", "at 2000", f"at {N}",
           f"growth 2W..{N} MB", "median ms"], rows)


# ------------------------------------------------------------------------------ descriptors


def synthetic_descriptors(M, N, d=256, seed=0):
    """Route-like unit descriptors (benchmarks/gen.py's model) without any M x M matrix."""
    from gen import routes, _latent, _unit, DIM
    rng = np.random.default_rng(seed)
    db, q, n_places = routes(M, N, rng)
    places = _latent(n_places, rng)
    drift = rng.standard_normal(DIM)
    Xdb = _unit(places[db] + 0.6 * rng.standard_normal((M, DIM))).astype(np.float32)
    Xq = _unit(places[q] + 0.8 * drift[None, :] + 0.9 * rng.standard_normal((N, DIM))).astype(np.float32)
    return Xdb[:, :d], Xq[:, :d]


def descriptors(M=27600, N=300, d=256, methods=("mul", "min")):
    print(f"## X_db mode: M = {M}, d = {d}, N = {N}, lag 5\n")
    print(machine(), "|", load(), "\n")
    Xdb, Xq = synthetic_descriptors(M, N, d)
    rows = []
    for m in methods:
        t0 = time.perf_counter()
        on = prcl.Online(X_db=Xdb, method=m, lag=5)
        setup = time.perf_counter() - t0
        warm = on.plan.warmup
        c0 = cpu_seconds()
        for t in range(N):
            on.add(x=Xq[t])
        cpu = cpu_seconds() - c0
        skip = max(warm, 1)
        lat = np.asarray(on.latency[skip:]) * 1e3
        rows.append([m, f"{setup:.1f}", f"{np.median(lat):.2f}", f"{np.percentile(lat, 95):.2f}",
                     f"{np.percentile(lat, 99):.2f}", f"{lat.max():.2f}", f"{cpu / N * 1e3:.2f}",
                     f"{warm}", f"{max(on.latency[:skip]) * 1e3:.0f}", f"{rss_mb():.0f}", load()])
        print("  ", " ".join(rows[-1]), flush=True)
        on.close()
    print()
    table(["method", "setup s", "median ms", "p95", "p99", "max", "CPU ms/query",
           "warm-up queries", "warm-up max ms", "RSS MB", "load"], rows)


def main(argv=None):
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag in ("quality", "choices", "latency", "memory", "descriptors"):
        ap_.add_argument(f"--{flag}", action="store_true")
    ap_.add_argument("--methods", default="mul,min")
    ap_.add_argument("--M", type=int, default=2133)
    ap_.add_argument("--N", type=int, default=600)
    ap_.add_argument("--repeats", type=int, default=1)
    ap_.add_argument("--only", default=None, help="choices: comma-separated row labels")
    ap_.add_argument("--enhance", default=None, choices=["contrast"],
                     help="quality: batch and online ICM on the contrast-enhanced S (SPEC 7)")
    a = ap_.parse_args(argv)
    methods = tuple(a.methods.split(","))
    every = not (a.quality or a.choices or a.latency or a.memory or a.descriptors)
    print(machine(), "|", load(), "\n")
    if a.quality or every:
        quality(methods=methods, enhance=a.enhance)
    if a.choices or every:
        choices(methods=methods, only=a.only.split(",") if a.only else None)
    if a.latency or every:
        latency(M=a.M, N=a.N, methods=methods, repeats=a.repeats)
    if a.memory or every:
        memory(M=a.M, methods=methods)
    if a.descriptors:
        descriptors(methods=methods)


if __name__ == "__main__":
    main()
