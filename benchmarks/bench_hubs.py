"""`min`'s sort of hub rows: one work-item per long row (the insertion sort before issue 30's
split, prcl.icm.candidates.split.SERIAL_SORT) against the split sort (per-chunk insertion sorts,
then merge passes), side by side in one process on the same problem: 10^6's list-length shape
at a small scale (route-like descriptors, d = 256, K = 25; one database row in --hub-frac of
the queries' lists, --hubs rows in more than 500 each, the rest uniform).

    python benchmarks/bench_hubs.py                      # 10^5 x 10^5, 5 iterations each
    python benchmarks/bench_hubs.py --n 20000 --hubs 400 --iters 3     # a smoke run

Both steppers are built from one Problem and stepped alternately (old, new, old, new, ...), so
each iteration sorts the same p; the table gives each iteration's time (the stepper's step:
prep, both sides, update) and, inside it, the sort kernels' time (the queue finished before
and after the sort's launches). The last line checks that both iterates are bit-identical.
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
from common import load, machine_line, peak_rss_mb  # noqa: E402


def hub_lists(N, M, K, hub_frac, hubs, seed):
    """N x K distinct rows per query: row 0 in hub_frac of the lists, rows 1..hubs in 501 +
    a Pareto tail (at most 4,000) of them each, the other slots uniform over the other rows."""
    rng = np.random.default_rng(seed)
    counts = [int(hub_frac * N)] + list(np.minimum(4000, 501 + (rng.pareto(3.0, hubs) * 200)).astype(int))
    q = np.concatenate([rng.choice(N, c, replace=False) for c in counts])
    r = np.repeat(np.arange(len(counts)), counts)
    o = np.lexsort((r, q))
    q, r = q[o], r[o]
    start = np.searchsorted(q, np.arange(N))
    rank = np.arange(q.size) - start[q]
    keep = rank < K
    lists = np.empty((N, K), dtype=np.int64)
    pool = M - len(counts)
    lists[:] = len(counts) + rng.integers(0, pool, size=(N, K))
    lists[q[keep], rank[keep]] = r[keep]
    for j in np.flatnonzero([len(set(row)) < K for row in lists]):
        row, seen = lists[j], set()
        for k in range(K):
            while row[k] in seen:
                row[k] = len(counts) + rng.integers(0, pool)
            seen.add(row[k])
    return lists


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100000, help="M = N")
    ap.add_argument("--d", type=int, default=256)
    ap.add_argument("--K", type=int, default=25)
    ap.add_argument("--hub-frac", type=float, default=0.05)
    ap.add_argument("--hubs", type=int, default=2000)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import prcl
    from prcl.device import get_handle
    from prcl.icm.candidates import split
    from prcl.icm.candidates.stepper import CandidateStepper
    from prcl.icm.indexed import build_indexed
    from prcl.params import Params
    from prcl.validate import descriptor_pair

    n = args.n
    t = time.perf_counter()
    X_db, X_q, _ = make_descriptors(n, n, args.d, seed=args.seed)
    lists = hub_lists(n, n, args.K, args.hub_frac, args.hubs, args.seed)
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    del X_db, X_q
    h = get_handle()
    params = Params(method="min")
    prob = build_indexed(h, A, B, lists, ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)), params)
    del A, B
    t_build = time.perf_counter() - t
    sizes = prob.q.sizes
    long_ = sizes[sizes > split.SPLIT_MIN]
    ch = split.chunk_size(long_.max())
    print(f"# min's sort of hub rows: serial (one work-item per row) vs split\n")
    print(f"- machine: {machine_line()}; {load()}")
    print(f"- device: {h.description}")
    print(f"- {n:,} x {n:,}, d = {args.d}, K = {args.K}, nnz {prob.nnz:,}; the query side's rows: "
          f"longest {sizes.max():,}, {np.sum(sizes > 500):,} over 500, {long_.size:,} over "
          f"SPLIT_MIN = {split.SPLIT_MIN} ({int(long_.sum()):,} members, "
          f"{int(np.sum(-(-long_ // ch))):,} chunks of {ch}, {split.merge_passes(-(-long_ // ch))} "
          f"merge passes); built in {t_build:.1f} s")

    sort_s = {}
    orig = split.sort_call

    def timed(*a, **k):
        inner, name = orig(*a, **k), "serial" if split.SERIAL_SORT else "split"

        def call():
            h.queue.finish()
            t0 = time.perf_counter()
            inner()
            h.queue.finish()
            sort_s[name] = sort_s.get(name, 0.0) + time.perf_counter() - t0
        return call
    split.sort_call = timed
    steppers = {}
    for name in ("serial", "split"):
        split.SERIAL_SORT = name == "serial"
        steppers[name] = CandidateStepper(h, prob, params)
        steppers[name].reset()
    split.SERIAL_SORT = False
    rows = []
    for it in range(args.iters):
        row = [it + 1]
        for name, st in steppers.items():
            sort_s[name] = 0.0
            t0 = time.perf_counter()
            delta = st.step(params.w_seq)
            h.queue.finish()
            row += [time.perf_counter() - t0, sort_s[name]]
            st.commit()
        rows.append(row + [delta])
    same = np.array_equal(steppers["serial"].read("P").view(np.uint32),
                          steppers["split"].read("P").view(np.uint32))
    print("\n| iteration | serial: step | serial: sort | split: step | split: sort | delta |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.3f} s | {r[2]:.3f} s | {r[3]:.3f} s | {r[4]:.3f} s | {r[5]:.3g} |")
    med = np.median(np.array([r[1:5] for r in rows]), axis=0)
    print(f"| median | {med[0]:.3f} s | {med[1]:.3f} s | {med[2]:.3f} s | {med[3]:.3f} s | |")
    print(f"\n- both iterates bit-identical after {args.iters} iterations: {same}; "
          f"peak RSS {peak_rss_mb() / 1024:.2f} GiB; prcl {prcl.__version__}")
    for st in steppers.values():
        st.close()
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
