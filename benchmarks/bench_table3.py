"""Per-query time of the rest of the paper's Table III (SPEC 10): OPR, VPR, MCN (and ABLE).

    python3 benchmarks/bench_table3.py                         # Oxford size + 27,600 queries
    python3 benchmarks/bench_table3.py --big 27600x5000 --mcn 1000x1000

Inputs: benchmarks/gen.py's route-like problem (unit descriptors, d = 256, with revisits and a
detour), its descriptors rebuilt with gen's own functions in gen's order, so S = X_db X_q^T
is make_inputs' S bit for bit.

- Oxford size (2133 x 2253): OPR and VPR through their online classes with S's own range (the
  batch run exactly: the same path, checked against opr() / vpr()), each add() timed: mean,
  median, max ms per query; ABLE (= Diagonal, on the OpenCL device) its wall time / N.
- 27,600 queries (``--big M x N``, default 27600 x 27600): S is never held whole; its columns
  come from X_db X_q^T in blocks of 256 queries (that product is not timed) into OPR / VPR with
  the running range (the online form). OPR keeps every raw column (M float32 per query:
  3 GB at 27.6k^2).
- MCN (``--mcn M x N``, default the Oxford size): the database pass (learning) and the query
  pass (inference) timed apart; per query = the query pass / N (the database pass is the
  map-building cost, also per database image).
The max of a 2-core machine shared with other jobs is noisy (a descheduled process); p99 is
printed beside it, and (#k) the query or image of the max (query 0 expands the source: M children).
AP (SPEC 6, the route's ground truth) where the matrix is small enough to score.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import gen  # noqa: E402
from common import cpu_seconds, load, machine_line, peak_rss_mb  # noqa: E402

from prcl.baselines import able, opr, vpr  # noqa: E402
from prcl.baselines.opr import OPR  # noqa: E402
from prcl.baselines.vpr import VPR  # noqa: E402
from prcl.eval import metrics  # noqa: E402
from prcl.reference.mcn import MCNParams, project, projection_matrix  # noqa: E402

mcn_mod = sys.modules["prcl.baselines.mcn"]


def route_descriptors(M, N, seed=0):
    """gen.make_inputs' descriptors (float32) and ground truth, by its own steps in its order."""
    return gen.make_descriptors(M, N, seed)


def size(text):
    M, N = (int(v) for v in text.lower().split("x"))
    return M, N


def timed_run(search, columns, X_q=None):
    """Feed columns (an iterator of (j, s)) to an OPR / VPR; per-query add() times in ms."""
    lat = []
    for j, s in columns:
        t0 = time.perf_counter()
        if X_q is None:
            search.add(s)
        else:
            search.add(s, X_q[j])
        lat.append(time.perf_counter() - t0)
    return np.array(lat) * 1e3


HEADER = ("| method | M x N | mean ms / query | median | p99 | max | notes |\n"
          "|---|---|---|---|---|---|---|")


def row(name, size_txt, lat_ms, extra=""):
    print(f"| {name} | {size_txt} | {lat_ms.mean():.3f} | {np.median(lat_ms):.3f} | "
          f"{np.percentile(lat_ms, 99):.3f} | {lat_ms.max():.3f} (#{int(np.argmax(lat_ms))}) | "
          f"{extra} |", flush=True)


def oxford(M, N, device):
    Xdb, Xq, db, q = route_descriptors(M, N)
    S = Xdb @ Xq.T
    gt = db[:, None] == q[None, :]
    lo, hi = float(S.min()), float(S.max())
    cols = np.ascontiguousarray(S.T)
    print(f"\n### {M} x {N} (Oxford size), S's own range: the batch runs\n")
    print(HEADER)
    ap_raw = metrics.average_precision(S, gt)
    for name, make, xq, batch in (
            ("OPR", lambda: OPR(M, s_range=(lo, hi)), None, lambda: opr(S)),
            ("VPR", lambda: VPR(Xdb, s_range=(lo, hi)), Xq, lambda: vpr(S, Xdb, Xq))):
        search = make()
        c0 = cpu_seconds()
        lat = timed_run(search, enumerate(cols), xq)
        cpu = cpu_seconds() - c0
        res = search.result()
        t0 = time.perf_counter()
        same = np.array_equal(res, batch())
        tb = time.perf_counter() - t0
        lost = f", relocalized {len(search.lost)} queries" if hasattr(search, "lost") else ""
        row(name, f"{M} x {N}", lat,
            f"AP {metrics.average_precision(res, gt):.3f} (raw {ap_raw:.3f}); batch call "
            f"{tb:.2f} s = {tb / N * 1e3:.3f} ms/query, same result: {same}; CPU {cpu:.1f} s; "
            f"expanded {search.expanded}, nodes {len(search._node)}{lost}")
    try:
        able(S, device=device)                                # warm: kernel build
        t0 = time.perf_counter()
        A = able(S, device=device)
        ta = time.perf_counter() - t0
        lat = np.array([ta / N * 1e3])
        print(f"| ABLE | {M} x {N} | {lat[0]:.4f} | - | - | - | the whole matrix on the device "
              f"in {ta * 1e3:.1f} ms, / N; AP {metrics.average_precision(A, gt):.3f} |", flush=True)
    except Exception as e:                                    # no device: say so, go on
        print(f"| ABLE | {M} x {N} | - | - | - | - | not run: {e} |")


def big(M, N):
    Xdb, Xq, db, q = route_descriptors(M, N, seed=1)
    print(f"\n### {M} x {N} with descriptors d = {Xdb.shape[1]}: online, the running range\n")
    print(HEADER)

    def columns():
        for j0 in range(0, N, 256):
            block = np.ascontiguousarray((Xdb @ Xq[j0:j0 + 256].T).T)
            for t in range(block.shape[0]):
                yield j0 + t, block[t]

    for name, make, xq in (("OPR", lambda: OPR(M), None), ("VPR", lambda: VPR(Xdb), Xq)):
        search = make()
        t0 = time.perf_counter()
        lat = timed_run(search, columns(), xq)
        wall = time.perf_counter() - t0
        rows, match = search.path()
        true = db[rows[match]] == q[np.flatnonzero(match)]
        lost = f", relocalized {len(search.lost)}" if hasattr(search, "lost") else ""
        row(name, f"{M} x {N}", lat,
            f"wall {wall:.1f} s with the S blocks; final path: {int(match.sum())} matches, "
            f"{int(true.sum())} at the true place; expanded {search.expanded}, nodes "
            f"{len(search._node)}{lost}; peak RSS {peak_rss_mb():.0f} MB")
        del search


def mcn_time(M, N):
    Xdb, Xq, db, q = route_descriptors(M, N)
    gt = db[:, None] == q[None, :]
    p = MCNParams()
    print(f"\n### MCN, {M} x {N}, d = {Xdb.shape[1]}, RA-L parameters, seed 0\n")
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    P = projection_matrix(rng, Xdb.shape[1], p.n_proj)
    B_db = mcn_mod.slsbh(project(Xdb, P), p)
    B_q = mcn_mod.slsbh(project(Xq, P), p)
    t_enc = time.perf_counter() - t0
    net = mcn_mod.Network(p, rng, B_db.shape[1])
    lat_db, lat_q, W_db, W_q = [], [], [], []
    for t in range(M):
        t0 = time.perf_counter()
        W_db.append(net.step(B_db[t], True))
        lat_db.append(time.perf_counter() - t0)
    net.reset_context()
    for t in range(N):
        t0 = time.perf_counter()
        W_q.append(net.step(B_q[t], False))
        lat_q.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    S = mcn_mod.jaccard(W_db, W_q, net.n_cols * p.n_cells)       # = mcn(Xdb, Xq, seed=0)
    t_sim = time.perf_counter() - t0
    lat_db, lat_q = np.array(lat_db) * 1e3, np.array(lat_q) * 1e3
    total = t_enc + (lat_db.sum() + lat_q.sum()) / 1e3 + t_sim
    print(HEADER)
    row("MCN query pass", f"{M} x {N}", lat_q,
        f"{net.n_cols} minicolumns; AP {metrics.average_precision(S, gt):.3f} (raw "
        f"{metrics.average_precision(Xdb @ Xq.T, gt):.3f})")
    row("MCN database pass (per image)", f"{M} x {N}", lat_db,
        f"sLSBH encoding of both sets {t_enc:.2f} s; Jaccard {t_sim:.2f} s; all {total:.1f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--oxford", type=size, default=(2133, 2253))
    ap.add_argument("--big", type=size, default=(27600, 27600))
    ap.add_argument("--mcn", type=size, default=(2133, 2253))
    ap.add_argument("--skip", default="", help="comma list of oxford, big, mcn")
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    print(f"CPU: {machine_line()}; numpy {np.__version__}; {load()} before")
    if "oxford" not in skip:
        oxford(*args.oxford, args.device)
    if "mcn" not in skip:
        mcn_time(*args.mcn)
    if "big" not in skip:
        big(*args.big)
    print(f"\n{load()} after; peak RSS {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
