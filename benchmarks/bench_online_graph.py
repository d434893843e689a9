"""Per-query latency of `prcl online --method opr|vpr` (SPEC 10's searches, answers at arrival)
against online ICM (mul, min; lag 5) on the same stream (issue 19). Prints tables.

    python3 benchmarks/bench_online_graph.py --oxford      # M = 2133, N = 2253 (Oxford's size)
    python3 benchmarks/bench_online_graph.py --large       # X_db mode, M = 27,600, d = 256

--oxford: benchmarks/gen.py's route model (make_inputs(2133, 2253), with the descriptors it is
made of as D_db / D_q for VPR), every method through the command itself (`prcl online`,
a subprocess each); the latency facts it writes (median / p95 / p99 / max over every query,
min's warm-up queries included, their max also on its own) and the online matrix's AP.
--large: bench_online.py's synthetic descriptors at M = 27,600, d = 256; OPR / VPR through
the command's replay (cli/online_graph.replay: each query's A @ b and add() timed) over
--queries queries without writing the M x N matrix; online ICM (prcl.Online(X_db=...)) over
--icm-queries (its per-query work does not grow with t). The machine is shared: each line
prints the load average.
"""
from __future__ import annotations

import argparse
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
from gen import make_descriptors, make_inputs  # noqa: E402

import prcl                                    # noqa: E402
from prcl import io, metrics                   # noqa: E402

PRCL = [sys.executable, "-m", "prcl.cli.main"]


def table(header, rows):
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(map(str, r)) + " |")
    print()


def oxford_inputs(M, N, seed=0):
    """make_inputs(M, N) and the unit descriptors its S is made of (same draws)."""
    Xdb, Xq, _, _ = make_descriptors(M, N, seed)
    S, S_db, S_q, gt = make_inputs(M, N, seed=seed)
    assert np.array_equal(S, Xdb @ Xq.T)
    return S, S_db, S_q, gt, Xdb, Xq


def oxford(M=2133, N=2253, methods=("opr", "vpr", "mul", "min")):
    print(f"## prcl online at M = {M}, N = {N} (synthetic route, benchmarks/gen.py)\n")
    print(f"CPU {machine_line()} | {load()}\n")
    S, S_db, S_q, gt, Xdb, Xq = oxford_inputs(M, N)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "oxford.npz"
        np.savez(data, S=S, S_db=S_db, S_q=S_q, GThard=gt, D_db=Xdb, D_q=Xq)
        for m in methods:
            out = Path(tmp) / f"{m}.npz"
            t0 = time.perf_counter()
            subprocess.run(PRCL + ["online", str(data), "--method", m, "-q", "-o", str(out)], check=True)
            wall = time.perf_counter() - t0
            f = io.read_facts(out)
            with np.load(out) as z:
                ap = metrics.average_precision(z["S"], gt)
            lag = "0 (at arrival)" if m in ("opr", "vpr") else f"{f['param_lag']}"
            warm = f["latency_warmup_max"]
            rows.append([m, lag, *(f"{f[f'latency_{k}'] * 1e3:.3f}" for k in ("median", "p95", "p99", "max")),
                         "-" if warm != warm else f"{warm * 1e3:.0f}", f"{ap:.3f}", f"{wall:.0f}", load()])
            print("  ", " ".join(rows[-1]), flush=True)
    print(f"\nraw S AP {metrics.average_precision(S, gt):.3f}\n")
    table(["method", "answers at lag", "median ms", "p95", "p99", "max", "warm-up max ms",
           "online AP", "command s", "load"], rows)


def large(M=27600, d=256, queries=27600, icm_queries=300):
    from bench_online import synthetic_descriptors
    from prcl.cli.online_graph import Stream, replay

    print(f"## X_db mode: M = {M}, d = {d}; OPR / VPR over {queries} queries, online ICM over "
          f"{icm_queries}\n")
    print(f"CPU {machine_line()} | {load()}\n")
    Xdb, Xq = synthetic_descriptors(M, queries, d)

    class Problem:                                      # what load_problem hands the command
        descriptors = True
        inputs = dict(X_db=Xdb, X_q=Xq)

    rows = []
    for m in ("opr", "vpr"):
        stream = Stream(Problem, None, m, {})
        c0, r0 = cpu_seconds(), rss_mb()
        search, lat = replay(stream, m, 5, 0.7, 3.7, None)
        cpu = cpu_seconds() - c0
        lat = lat * 1e3
        extra = f", {len(search.lost)} relocalizations" if m == "vpr" else ""
        rows.append([m, f"{queries}", f"{np.median(lat):.3f}", f"{np.percentile(lat, 95):.3f}",
                     f"{np.percentile(lat, 99):.3f}", f"{lat.max():.2f}", f"{cpu / queries * 1e3:.3f}",
                     f"{rss_mb() - r0:+.0f}", f"{(np.asarray(search.answers) >= 0).sum()} matches{extra}",
                     load()])
        print("  ", " ".join(rows[-1]), flush=True)
        del search, stream
    for m in ("mul", "min"):
        on = prcl.Online(X_db=Xdb, method=m, lag=5)
        c0, r0 = cpu_seconds(), rss_mb()
        for t in range(icm_queries):
            on.add(x=Xq[t])
        cpu = cpu_seconds() - c0
        skip = max(on.plan.warmup, 1)
        lat = np.asarray(on.latency[skip:]) * 1e3
        rows.append([m, f"{icm_queries} (after {skip} warm-up)", f"{np.median(lat):.3f}",
                     f"{np.percentile(lat, 95):.3f}", f"{np.percentile(lat, 99):.3f}",
                     f"{lat.max():.2f}", f"{cpu / icm_queries * 1e3:.3f}", f"{rss_mb() - r0:+.0f}",
                     f"warm-up max {max(on.latency[:skip]) * 1e3:.0f} ms", load()])
        print("  ", " ".join(rows[-1]), flush=True)
        on.close()
    print()
    table(["method", "queries", "median ms", "p95", "p99", "max", "CPU ms/query", "RSS growth MB",
           "", "load"], rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--oxford", action="store_true")
    ap.add_argument("--large", action="store_true")
    ap.add_argument("--queries", type=int, default=27600)
    ap.add_argument("--icm-queries", type=int, default=300)
    a = ap.parse_args(argv)
    if a.oxford or not a.large:
        oxford()
    if a.large or not a.oxford:
        large(queries=a.queries, icm_queries=a.icm_queries)


if __name__ == "__main__":
    main()
