"""How many iterations candidate `mul` (SPEC 9) needs to converge under SPEC 4, by map size.

    python benchmarks/mul_convergence.py                                # 10^4, 3 x 10^4
    python benchmarks/mul_convergence.py --sizes 100000 --max-iter 4000
    python benchmarks/mul_convergence.py --sizes 30000 --accelerate     # + accelerate=True

Square route-like descriptors (bench_descriptors.make_descriptors, d = 256), K = 25 lists from
prcl.ann.candidate_lists (faiss IVF-flat; cached in --cache per size), the paper's defaults
(w_seq 0.5, tol 1e-4), SPEC 4's loop as prcl.optimize_descriptors runs it. For every run it
prints the iterations (and whether it converged within --max-iter), the first iteration whose
delta fell below 1e-2 and 1e-3, the largest candidate value at the end and the share of
candidate nodes above 1 and above 5 (ŝ is in [0, 1]), the own-place recall@1 of the result,
the seconds per iteration, and a delta trace. This is what docs/candidates.md ("Candidate
`mul` at scale") quotes: why `mul` at 10^6 x 10^6 cannot finish in 30 minutes here.

    python benchmarks/mul_convergence.py --sizes 30000 --nodes 700 --every 35

--nodes T instead runs T plain updates of the first size with the OpenCL stepper itself
(prcl.icm.indexed.build_indexed, CandidateStepper: SPEC 4's loop without its stop) and prints,
every --every updates, delta, the node that carries it (database row, query, how many queries'
lists hold that row, its value before and after the update), how many nodes moved by more
than half of delta, and the iterate's largest value and its shares above 1 and 5.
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
from common import load, machine_line  # noqa: E402


def lists(M, K, cache):
    """The K-lists of the size-M problem: bench_million.lists_for's (the same cache files)."""
    from types import SimpleNamespace
    from bench_million import lists_for
    X_db, X_q, (db, q) = make_descriptors(M, M, 256, seed=0)
    args = SimpleNamespace(size=M, queries=None, index="ivf", scan="gemm", K=K, seed=0,
                           ann_threads=None, nprobe=None, cache=str(cache))
    cl, _, _ = lists_for(args, X_db, X_q)
    return X_db, X_q, np.asarray(db), np.asarray(q), cl


def recall_at_1(r, db, q):
    """The share of queries whose largest stored value is a database row of their own place."""
    cols = np.repeat(np.arange(r.shape[1]), np.diff(r.indptr))
    order = np.lexsort((-r.values, cols))
    first = np.r_[0, np.flatnonzero(np.diff(cols[order])) + 1]
    best = np.full(r.shape[1], -1)
    best[cols[order][first]] = r.rows[order][first]
    place = np.append(db, -1)
    return float((place[best] == q).mean())


def first_below(trace, x):
    hit = np.flatnonzero(np.asarray(trace) < x)
    return int(hit[0]) + 1 if hit.size else None


def trace_nodes(X_db, X_q, cl, updates, every):
    """The plain updates of one problem, iterate by iterate (see the module's docstring)."""
    from prcl.device import get_handle
    from prcl.icm.candidates.stepper import CandidateStepper
    from prcl.icm.indexed import build_indexed
    from prcl.params import make_params
    from prcl.validate import descriptor_pair
    params = make_params(method="mul")
    handle = get_handle(None)
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    lists = cl.checked(A.shape[0], B.shape[0])
    st = CandidateStepper(handle, build_indexed(handle, A, B, lists, (cl.s_range, cl.db_range,
                                                                      cl.q_range), params), params)
    rows, cols = (np.empty(st.nnz, np.int32) for _ in range(2))
    handle.cl.enqueue_copy(handle.queue, rows, st.rows)
    handle.cl.enqueue_copy(handle.queue, cols, st.cols)
    count = np.bincount(rows, minlength=A.shape[0])
    print("| update | delta | database row | query | lists holding the row | P | S | nodes > delta / 2 "
          "| largest value | > 1 | > 5 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    st.reset()
    for t in range(1, updates + 1):
        delta = st.step(params.w_seq)
        if t % every == 0 or t == 1 or t == updates:
            P, S = st.read("P"), st.read("S")
            moved = np.abs(S - P)
            n = int(moved.argmax())
            print(f"| {t} | {delta:.4g} | {rows[n]} | {cols[n]} | {count[rows[n]]} | {P[n]:.3f} | "
                  f"{S[n]:.3f} | {int((moved > delta / 2).sum())} | {S.max():.1f} | "
                  f"{(S > 1).mean():.1%} | {(S > 5).mean():.1%} |", flush=True)
        if not delta <= 2:
            print(f"delta {delta:.3g} > 2 at update {t}: SPEC 4 would back off here")
            break
        st.commit()
    st.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 30000])
    ap.add_argument("--max-iter", type=int, default=6000)
    ap.add_argument("--K", type=int, default=25)
    ap.add_argument("--accelerate", action="store_true", help="also accelerate=True")
    ap.add_argument("--cache", default=str(HERE / ".cache-million"))
    ap.add_argument("--nodes", type=int, default=0, metavar="T",
                    help="trace T plain updates of the first size node by node instead")
    ap.add_argument("--every", type=int, default=50, help="--nodes: print every this many")
    args = ap.parse_args(argv)
    import prcl
    if args.nodes:
        print(f"# candidate `mul`, {args.sizes[0]:,}^2, plain updates node by node; "
              f"{machine_line()}; {load()}")
        X_db, X_q, _, _, cl = lists(args.sizes[0], args.K, args.cache)
        return trace_nodes(X_db, X_q, cl, args.nodes, args.every)
    print(f"# candidate `mul` to convergence (SPEC 4, tol 1e-4); {machine_line()}; {load()}")
    rows = []
    for M in args.sizes:
        X_db, X_q, db, q, cl = lists(M, args.K, args.cache)
        for acc in ([False, True] if args.accelerate else [False]):
            trace = []
            t = time.perf_counter()
            r = prcl.optimize_descriptors(X_db, X_q, candidates=cl, method="mul",
                                          max_iter=args.max_iter, accelerate=acc,
                                          progress=lambda i, d, w: trace.append(d))
            wall = time.perf_counter() - t
            v = r.values
            rows.append((M, "mul" + (" acc" if acc else ""), r.iterations, r.converged, r.delta,
                         first_below(trace, 1e-2), first_below(trace, 1e-3), float(v.max()),
                         float((v > 1).mean()), float((v > 5).mean()), recall_at_1(r, db, q),
                         r.timings.get("iterations", wall) / max(1, r.iterations)))
            step = max(1, len(trace) // 20)
            print(f"  {M} {rows[-1][1]}: delta trace (every {step}): "
                  + " ".join(f"{x:.2g}" for x in trace[::step]), flush=True)
    print("\n| M = N | method | iterations | converged | last delta | delta < 1e-2 at | "
          "delta < 1e-3 at | largest value | nodes > 1 | nodes > 5 | R@1 | s / iteration |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (M, m, it, conv, d, a, b, vmax, g1, g5, r1, spi) in rows:
        print(f"| {M:,} | {m} | {it} | {conv} | {d:.2g} | {a} | {b} | {vmax:.1f} | {g1:.1%} | "
              f"{g5:.1%} | {r1:.3f} | {spi:.3f} |")
    print(f"\n{load()}")


if __name__ == "__main__":
    main()
