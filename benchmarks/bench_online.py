"""Online mode (prcl.Online, SPEC 8): quality, design choices, latency, memory. Prints tables.

    python3 benchmarks/bench_online.py                  # everything (quality, choices, latency, memory)
    python3 benchmarks/bench_online.py --quality        # packaged data: batch vs online AP
    python3 benchmarks/bench_online.py --choices        # the design choices, one row each (lag 5)
    python3 benchmarks/bench_online.py --latency [--before]   # M = 2133 synthetic (benchmarks/gen.py)
    python3 benchmarks/bench_online.py --memory         # RSS over a 3000-query stream
    python3 benchmarks/bench_online.py --descriptors    # X_db mode, M = 27,600, d = 256
    python3 benchmarks/bench_online.py --lags [--short 100]   # issue 21: lags 0/2/5/10 x s_adapt vs batch
    python3 benchmarks/bench_online.py --causes [--prefix-oracle]   # issue 21: where the loss comes from
    python3 benchmarks/bench_online.py --first          # first add() with an empty PoCL kernel cache
    python3 benchmarks/bench_online.py --large [--M 100000]   # X_db 100k x 256: stages, CPU, RSS

Quality: AP (SPEC 6) of batch ICM (prcl.optimize, centred and causal) and of the online matrix
(prcl.online_replay) at lag 0 / 5 / 10, the paper's defaults, S_db and S_q in use.
Latency: seconds per add() (wall), after the warm-up (the first ``warmup`` queries of `min` run
SPEC 4 to convergence on the whole prefix: reported apart), median / p95 / p99 / max, and the
process CPU time per query (user + sys of this process: PoCL's threads included). Every timing
line prints the load average; the machine is shared, so compare rows of one run only.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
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


# ------------------------------------------------------------------------------ issue 21: lags


def short(name):
    return (name.replace("gardenspoint_", "gp ").replace("_spring__winter", "")
            .replace("day_left", "dl").replace("day_right", "dr").replace("night_right", "nr")
            .replace("__", "/"))


def cut(d, N):
    """The first N queries of a dataset (every query: N None)."""
    if not N:
        return d
    return dict(d, S=d["S"][:, :N], S_q=d["S_q"][:N, :N], GThard=d["GThard"][:, :N],
                GTsoft=d["GTsoft"][:, :N])


def lags(methods=("mul", "min"), N=None, lag_list=(0, 2, 5, 10)):
    """Online AP at each lag and both s_adapt modes beside batch centred and causal (the same
    queries: the first N alone with --short N), the gap to batch centred at lag 5 and whether
    the issue-21 bar holds (within 0.02 of batch centred, not below batch causal)."""
    what = f"the first {N} queries of each dataset alone" if N else "whole datasets"
    print(f"## Online vs batch, {what} (AP; default parameters, S_db and S_q)\n")
    rows = []
    for name in packaged_datasets():
        d = cut(dataset(name), N)
        for m in methods:
            bc = ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=m).S, d)
            bk = ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=m, causal=True).S, d)
            cells = {}
            for adapt in ("freeze", "running"):
                for lag in lag_list:
                    r = prcl.online_replay(d["S"], d["S_db"], d["S_q"], method=m, lag=lag,
                                           s_adapt=adapt)
                    cells[adapt, lag] = ap(r.S, d)
            a5 = cells["freeze", 5]
            ok = "yes" if a5 >= bc - 0.02 and a5 >= bk else "NO"
            rows.append([short(name), m, f"{bc:.3f}", f"{bk:.3f}"]
                        + [f"{cells[a, l]:.3f}" for a in ("freeze", "running") for l in lag_list]
                        + [f"{a5 - bc:+.3f}", ok])
            print("  ", " ".join(rows[-1]), flush=True)
    print()
    table(["dataset", "method", "batch centred", "batch causal"]
          + [f"{a} lag {l}" for a in ("freeze", "running") for l in lag_list]
          + ["lag 5 - centred", "bar met"], rows)


def prefix_oracle(d, m, lag=5):
    """The answers of batch ICM (centred lines) re-run on every prefix 0..t at the arrival of
    query t (column t - lag): everything an online method may know, optimised to convergence."""
    S, S_db, S_q = d["S"], d["S_db"], d["S_q"]
    M, N = S.shape
    out = np.zeros((M, N), dtype=np.float32)
    for t in range(lag + 2, N):
        r = prcl.optimize(S[:, :t + 1], S_db, S_q[:t + 1, :t + 1], method=m)
        out[:, t - lag] = r.S[:, t - lag]
        if t == lag + 2:
            out[:, :t - lag] = r.S[:, :t - lag]
    out[:, N - lag:] = r.S[:, N - lag:]
    return out


CAUSES = [
    ("default", {}),
    ("normalisation: batch's ranges (oracle s_range, q_range)", {"oracle": True}),
    ("normalisation: s_adapt='running'", {"s_adapt": "running"}),
    ("window 44", {"window": 44}),
    ("window 88", {"window": 88}),
    ("window 88, warm-up 22", {"window": 88, "warmup": 22}),
    ("warm-up 0", {"warmup": 0}),
    ("warm-up = window", {"warmup": None}),
    ("sweeps 1", {"sweeps": 1}),
    ("sweeps 3", {"sweeps": 3}),
    ("sweeps 5", {"sweeps": 5}),
    ("frozen columns: active 8", {"active": 8}),
    ("frozen columns: active 11", {"active": 11}),
    ("frozen columns: window 40, active 30", {"window": 40, "active": 30}),
    ("active 8, sweeps 3", {"active": 8, "sweeps": 3}),
    ("centred lines (causal=False: 5 queries ahead)", {"causal": False}),
]


def causes(methods=("mul", "min"), oracle=False):
    """One change from the default per row (online AP at lag 5), to find where the loss to
    batch centred comes from; --prefix-oracle adds batch ICM re-run on every prefix."""
    print("## Where the loss comes from: online AP at lag 5, one change per row\n")
    names = packaged_datasets()
    data = {n: dataset(n) for n in names}
    head = ["change"] + [short(n) for n in names]
    for m in methods:
        rows = [["batch centred"] + [f"{ap(prcl.optimize(data[n]['S'], data[n]['S_db'], data[n]['S_q'], method=m).S, data[n]):.3f}" for n in names],
                ["batch causal"] + [f"{ap(prcl.optimize(data[n]['S'], data[n]['S_db'], data[n]['S_q'], method=m, causal=True).S, data[n]):.3f}" for n in names]]
        print("  ", m, rows[0], rows[1], flush=True)
        for label, kw in CAUSES:
            aps = []
            for n in names:
                d, k = data[n], dict(kw)
                if k.pop("oracle", False):
                    k["s_range"] = (float(d["S"].min()), float(d["S"].max()))
                    k["q_range"] = (float(d["S_q"].min()), float(d["S_q"].max()))
                aps.append(ap(prcl.online_replay(d["S"], d["S_db"], d["S_q"], method=m, **k).S, d))
            rows.append([label] + [f"{a:.3f}" for a in aps])
            print("  ", m, " ".join(rows[-1]), flush=True)
        if oracle:
            rows.append(["batch ICM re-run on each prefix (lag 5)"]
                        + [f"{ap(prefix_oracle(data[n], m), data[n]):.3f}" for n in names])
            print("  ", m, " ".join(rows[-1]), flush=True)
        print(f"\nmethod {m}")
        table(head, rows)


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


#: --before: the protocol of before issue 21's defaults, measured beside them
BEFORE = {"active": 6, "start_lines": "truncate", "calibrate": "none"}


def latency(M=2133, N=600, methods=("mul", "min"), repeats=1, before=False):
    """Per-query latency after the warm-up; the constructor (every kernel is built there, the
    database uploaded) and the warm-up queries are reported in their own columns. before: each
    method also with BEFORE (rows interleaved, so that both see the same machine)."""
    print(f"## Latency per query at M = {M} (synthetic, benchmarks/gen.py), lag 5, N = {N}\n")
    print(machine(), "|", load(), "\n")
    S, S_db, S_q = synthetic(M, N)
    rows = []
    runs = [(m, {}) for m in methods]
    if before:
        runs = [r for m in methods for r in ((m, {}), (m, BEFORE))]
    for m, extra in runs:
        for rep in range(repeats):
            t0 = time.perf_counter()
            on = prcl.Online(S_db, method=m, lag=5, **extra)
            setup = time.perf_counter() - t0
            W, warm = on.plan.window, on.plan.warmup
            c0 = cpu_seconds()
            for t in range(N):
                on.add(S[:, t], S_q[t, max(0, t - W + 1):t])
            cpu = cpu_seconds() - c0
            skip = max(warm, 1)                 # the first query builds nothing, but warms caches
            lat = np.asarray(on.latency[skip:]) * 1e3
            ws = np.asarray(on.latency[:skip]) * 1e3
            rows.append([m + (" (before)" if extra else ""), f"{setup:.2f}", f"{ws[0]:.1f}", f"{np.median(lat):.2f}",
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
    from gen import make_descriptors
    Xdb, Xq, _, _ = make_descriptors(M, N, seed)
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


# ------------------------------------------------------------------------------ first answer

FIRST_CHILD = r"""
import sys, time, numpy as np
sys.path.insert(0, %(here)r)
import prcl
from bench_online import synthetic, synthetic_descriptors
kind, m = sys.argv[1], sys.argv[2]
if kind == "S_db":
    S, S_db, S_q = synthetic(2133, 200)
    t0 = time.perf_counter(); on = prcl.Online(S_db, method=m, lag=5); setup = time.perf_counter() - t0
    feed = lambda t: on.add(S[:, t], S_q[t, max(0, t - on.plan.window + 1):t])
else:
    X, Xq = synthetic_descriptors(27600, 200, 256)
    t0 = time.perf_counter(); on = prcl.Online(X_db=X, method=m, lag=5); setup = time.perf_counter() - t0
    feed = lambda t: on.add(x=Xq[t])
for t in range(200):
    feed(t)
lat = np.asarray(on.latency) * 1e3
print("RESULT", setup, lat[0], np.median(lat), lat[:on.plan.warmup].max() if on.plan.warmup else float("nan"))
"""


def first(methods=("mul", "min"), devices=("0:0", "1:0")):
    """The first add() of a new process with an empty PoCL kernel cache (POCL_CACHE_DIR): every
    kernel's work-group function is compiled in the constructor (Launcher.warm)."""
    print("## First answer: a new process, an empty PoCL kernel cache\n")
    rows = []
    for dev in devices:
        for kind in ("S_db", "X_db"):
            for m in methods:
                with tempfile.TemporaryDirectory() as cache:
                    env = dict(os.environ, POCL_CACHE_DIR=cache, PRCL_DEVICE=dev)
                    r = subprocess.run([sys.executable, "-c", FIRST_CHILD % {"here": str(HERE)}, kind, m],
                                       env=env, text=True, capture_output=True)
                line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")), None)
                if line is None:
                    print("  ", dev, kind, m, "failed:", r.stderr[-300:])
                    continue
                setup, first_ms, med, warm = (float(x) for x in line.split()[1:])
                rows.append([dev, "M = 2133 S_db" if kind == "S_db" else "M = 27,600 X_db", m,
                             f"{setup:.2f}", f"{first_ms:.1f}", f"{med:.2f}", f"{first_ms / med:.2f}",
                             "-" if np.isnan(warm) else f"{warm:.1f}", load()])
                print("  ", " ".join(rows[-1]), flush=True)
    print()
    table(["device", "input", "method", "constructor s", "first add() ms", "median ms",
           "first / median", "warm-up max ms", "load"], rows)


# ------------------------------------------------------------------------------ 100k map


def large(M=100000, N=200, d=256, methods=("mul", "min")):
    """X_db M x d: per-query wall and CPU time, the share of each stage (one sweep timed
    stage by stage with the queue drained in between), RSS over the stream."""
    print(f"## X_db mode on a large map: M = {M}, d = {d}, N = {N}, lag 5\n")
    print(machine(), "|", load(), "\n")
    Xdb, Xq = synthetic_descriptors(M, N, d)
    rows, stages = [], []
    for m in methods:
        t0 = time.perf_counter()
        on = prcl.Online(X_db=Xdb, method=m, lag=5)
        setup = time.perf_counter() - t0
        warm = on.plan.warmup
        marks = {}
        c0 = cpu_seconds()
        for t in range(N):
            on.add(x=Xq[t])
            if t + 1 in (warm + 10, N // 2, N):
                marks[t + 1] = rss_mb()
        cpu = cpu_seconds() - c0
        skip = max(warm, 5)
        lat = np.asarray(on.latency[skip:]) * 1e3
        med = float(np.median(lat))
        rows.append([m, f"{setup:.1f}", f"{med:.1f}", f"{np.percentile(lat, 95):.1f}",
                     f"{np.percentile(lat, 99):.1f}", f"{np.percentile(lat, 99) / med:.2f}",
                     f"{cpu / N * 1e3:.1f}", " / ".join(f"{v:.0f}" for v in marks.values()), load()])
        print("  ", " ".join(rows[-1]), flush=True)
        stages.append([m] + [f"{v:.1f}" for v in stage_times(on)])
        print("  ", " ".join(stages[-1]), flush=True)
        on.close()
    print()
    table(["method", "setup s", "median ms", "p95", "p99", "p99 / median", "CPU ms / query",
           "RSS MB (after warm-up / N/2 / N)", "load"], rows)
    table(["method", "dots (s, s_q) ms", "arrive", "low-rank sums / sweep", "min sort + scan / sweep",
           "sweep kernel", "sweeps / query"], stages)


def stage_times(on, repeats=5):
    """Best-of-repeats milliseconds of the stages of one query of a running Online (X_db):
    the dots of a new descriptor, the arrival, one sweep's low-rank sums, `min`'s sort + scan,
    the rest of the sweep (the update kernel and the read of delta)."""
    w = on._dev
    s, h = w.side, w.h
    pa = w.pa[w.cur]
    R = w.na if s.min else 2 * w.na
    G = -(-R // s.lr_rows)

    def best(f):
        ts = []
        for _ in range(repeats):
            h.queue.finish()
            t = time.perf_counter()
            f()
            h.queue.finish()
            ts.append(time.perf_counter() - t)
        return min(ts) * 1e3

    def lowrank():
        s.k_comp((s.kp // s.V, s.chunks, G), M=s.M, ms=s.ms, R=R, mp=s.mp, kp=s.kp, chunk=512,
                 Y=pa, XaP=s.XaP, part=s.part)
        s.k_red((R * s.kp,), R=R, kp=s.kp, chunks=s.chunks, part=s.part, ZT=s.Zb)
        s.k_exp((-(-s.M // s.V), G), M=s.M, ms=s.ms, R=R, K=s.K, ZT=s.Zb, LbP=s.Lb, dbv=w.dbv)

    def arrive():
        w.k_arrive((s.M,), M=s.M, ms=w.Ms, W=w.W, n_leave=0, slot0=0, retire_first=0,
                   retire_ring=-1, use_acc=0, na_old=w.na, na_new=w.na, new_slot=w._slot(w.t),
                   ring_p=w.ring_p, ring_raw=w.ring_raw, pa=pa, pn=w.pa[1 - w.cur], acc=w.acc,
                   snew=w.snew, **w._norm())
    x = np.zeros(s.d_in, dtype=np.float32)
    x[0] = 1.0
    dots = best(lambda: s.similarities(x, w.t, w.snew, w._slot))
    lr = best(lowrank)
    scan = best(lambda: s._min_scan(pa, w.na)) if s.min else 0.0
    whole = best(w._sweep)
    return [dots, best(arrive), lr, scan, whole - lr - scan, on.plan.sweeps]


def main(argv=None):
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag in ("quality", "choices", "latency", "memory", "descriptors", "lags", "causes",
                 "first", "large"):
        ap_.add_argument(f"--{flag}", action="store_true")
    ap_.add_argument("--methods", default="mul,min")
    ap_.add_argument("--M", type=int, default=2133)
    ap_.add_argument("--N", type=int, default=600)
    ap_.add_argument("--repeats", type=int, default=1)
    ap_.add_argument("--before", action="store_true",
                     help="latency: each method also with the protocol of before issue 21 (BEFORE)")
    ap_.add_argument("--only", default=None, help="choices: comma-separated row labels")
    ap_.add_argument("--short", type=int, default=None, help="lags: the first SHORT queries alone")
    ap_.add_argument("--prefix-oracle", action="store_true",
                     help="causes: also batch ICM re-run on every prefix (minutes)")
    ap_.add_argument("--enhance", default=None, choices=["contrast"],
                     help="quality: batch and online ICM on the contrast-enhanced S (SPEC 7)")
    a = ap_.parse_args(argv)
    methods = tuple(a.methods.split(","))
    every = not (a.quality or a.choices or a.latency or a.memory or a.descriptors or a.lags
                 or a.causes or a.first or a.large)
    print(machine(), "|", load(), "\n")
    if a.quality or every:
        quality(methods=methods, enhance=a.enhance)
    if a.choices or every:
        choices(methods=methods, only=a.only.split(",") if a.only else None)
    if a.latency or every:
        latency(M=a.M, N=a.N, methods=methods, repeats=a.repeats, before=a.before)
    if a.memory or every:
        memory(M=a.M, methods=methods)
    if a.descriptors:
        descriptors(methods=methods)
    if a.lags:
        lags(methods=methods, N=a.short)
    if a.causes:
        causes(methods=methods, oracle=a.prefix_oracle)
    if a.first:
        first(methods=methods)
    if a.large:
        large(M=a.M if a.M != 2133 else 100000, methods=methods)


if __name__ == "__main__":
    main()
