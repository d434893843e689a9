"""The candidate stepper's buffers on page-aligned numpy arrays (prcl.memory.host_buffer,
USE_HOST_PTR) against PoCL's own allocations (COPY_HOST_PTR), side by side in one process on
one problem: route-like descriptors, K = 25 lists from prcl.ann (IVF at 10^5 and above), the
pass-free build (prcl.icm.indexed.build_indexed), then for each setting a fresh
CandidateStepper, one warm-up step and --steps timed steps, alternating twice.

    python benchmarks/bench_host_buffers.py --n 1000000 --method min     # ~10 min, 16 GiB
    python benchmarks/bench_host_buffers.py --n 100000
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_descriptors import make_descriptors  # noqa: E402
from bench_million import copy_rate  # noqa: E402
from common import machine_line, peak_rss_mb  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--d", type=int, default=256)
    ap.add_argument("--K", type=int, default=25)
    ap.add_argument("--method", default="min", choices=["min", "mul"])
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--cache", default=None, help="an .npz of lists (rows, ranges) to reuse")
    args = ap.parse_args()
    import prcl
    from prcl import memory
    from prcl.device import get_handle
    from prcl.icm.candidates.stepper import CandidateStepper
    from prcl.icm.indexed import build_indexed
    from prcl.validate import descriptor_pair

    print(machine_line())
    t = time.perf_counter()
    X_db, X_q, _ = make_descriptors(args.n, args.n, args.d, seed=0)
    print(f"descriptors {args.n:,} x {args.d}: {time.perf_counter() - t:.1f} s")
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.exists():
        z = np.load(cache)
        lists, ranges = z["rows"], (tuple(z["s_range"]), tuple(z["db_range"]), tuple(z["q_range"]))
    else:
        t = time.perf_counter()
        cl = prcl.ann.candidate_lists(X_db, X_q, args.K, index="ivf" if args.n >= 100_000 else "exact")
        lists, ranges = cl.rows, (cl.s_range, cl.db_range, cl.q_range)
        print(f"lists: {time.perf_counter() - t:.1f} s")
        if cache is not None:
            np.savez(cache, rows=lists, s_range=ranges[0], db_range=ranges[1], q_range=ranges[2])
    params = prcl.Params(method=args.method, seq=True)
    h = get_handle(None)
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    del X_db, X_q
    t = time.perf_counter()
    prob = build_indexed(h, A, B, np.asarray(lists), ranges, params)
    del A, B
    print(f"build: {time.perf_counter() - t:.1f} s; nnz {prob.nnz:,}; device {h.description}")
    bw = copy_rate()
    bound = prob.nnz * (240 + 16 * args.d) / (bw * 1e9)
    rows = []
    for flag in (False, True, False, True):
        memory.HOST_BUFFERS = flag
        st = CandidateStepper(h, prob, params)
        st.reset()
        st.step(1.0)
        t = time.perf_counter()
        for _ in range(args.steps):
            st.step(1.0)
        sec = (time.perf_counter() - t) / args.steps
        st.close()
        del st
        rows.append((flag, sec))
        print(f"  host buffers {flag}: {sec:.2f} s per step", flush=True)
    old = min(s for f, s in rows if not f)
    new = min(s for f, s in rows if f)
    print(f"\n| stepper buffers | s per step (best of 2 x {args.steps}) | bound (s) | time / bound |\n|---|---|---|---|")
    print(f"| PoCL's own (COPY_HOST_PTR) | {old:.2f} | {bound:.2f} | {old / bound:.1f}x |")
    print(f"| numpy's, page-aligned (USE_HOST_PTR) | {new:.2f} | {bound:.2f} | {new / bound:.1f}x |")
    print(f"\nratio {old / new:.2f}x; bound = nnz x (240 + 16 d) bytes at numpy's copy rate "
          f"{bw:.1f} GB/s; peak RSS {peak_rss_mb() / 1024:.2f} GiB")


if __name__ == "__main__":
    main()
