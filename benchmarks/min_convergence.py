"""Why `min` takes long to converge: a per-iteration trace of SPEC 4's loop on one input.

    python benchmarks/min_convergence.py --size 2133x2253            # generated Oxford-size input
    python benchmarks/min_convergence.py --dataset gardenspoint_day_right__night_right

For every iteration it prints delta = max |S - P|, how many nodes moved by more than tol, how
many of them also moved by more than tol two iterations back in the opposite direction
(period-2 flip-flops), max |S_t - P_{t-1}| (the two-step change: small when the iterate
alternates between two states), and the number of `min` comparisons that flipped. The
iterates are read back from the OpenCL stepper, so the loop is exactly prcl.optimize's.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def comparisons_flipped(A, B, sample_cols):
    """How many database-side comparisons p_ij < p_kj differ between iterates A and B, over
    a sample of columns (all pairs i, k of each sampled column)."""
    n = 0
    for j in sample_cols:
        a, b = A[:, j], B[:, j]
        n += int(np.count_nonzero((a[:, None] < a[None, :]) != (b[:, None] < b[None, :])))
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default=None, help="MxN of a generated input (benchmarks/gen.py)")
    ap.add_argument("--dataset", default=None, help="a packaged dataset instead")
    ap.add_argument("--method", default="min")
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument("--w-seq", type=float, default=None)
    ap.add_argument("--every", type=int, default=5, help="print every k-th iteration")
    args = ap.parse_args()
    import prcl
    from prcl.icm.dense import opencl_stepper
    from prcl.params import DIVERGENCE_THRESHOLD, backoff, make_params
    from prcl.validate import check_inputs
    if args.dataset:
        from prcl.io import packaged_path
        z = np.load(packaged_path(args.dataset))
        S, S_db, S_q = z["S"], z["S_db"], z["S_q"]
        gt, soft = z["GThard"], z["GTsoft"]
    else:
        from gen import make_inputs
        M, N = map(int, (args.size or "1000x1100").split("x"))
        S, S_db, S_q, gt = make_inputs(M, N)
        soft = None
    params = make_params(method=args.method, w_seq=args.w_seq, max_iter=args.max_iter)
    S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
    st = opencl_stepper(S, S_db, S_q, params)
    tol = params.tol
    rng = np.random.default_rng(0)
    cols = rng.choice(N, size=min(N, 8), replace=False)
    print(f"{args.method} on {M} x {N}, w_seq {params.w_seq}, tol {tol:g}; {st.h.description}")
    print(f"{'it':>4} {'w':>4} {'delta':>9} {'moved>tol':>10} {'flip-flop':>10} "
          f"{'max|S_t-P_t-1|':>15} {'cmp flips':>10} {'AP':>6}")
    w = params.w_seq
    st.reset()
    prev = None
    prev_step = None
    budget = it = 0
    try:
        P = st.read("P")
        while budget < params.max_iter:
            delta = st.step(w)
            it += 1
            budget += 1
            if not delta <= DIVERGENCE_THRESHOLD and w > 0:
                print(f"{it:>4} {w:>4} {delta:9.3g}  diverged: backoff")
                w = backoff(w)
                st.reset()
                P, prev, prev_step, budget = st.read("P"), None, None, 0
                continue
            Snew = st.read("S")
            step = Snew - P
            moved = np.abs(step) > tol
            flip = 0
            if prev_step is not None:
                flip = int(np.count_nonzero(moved & (np.abs(prev_step) > tol)
                                            & (np.sign(step) != np.sign(prev_step))))
            two = float(np.max(np.abs(Snew - prev))) if prev is not None else float("nan")
            flips = comparisons_flipped(P, Snew, cols)
            if it % args.every == 0 or delta < tol or budget == params.max_iter or it <= 3:
                ap_ = prcl.metrics.average_precision(Snew, gt, soft)
                print(f"{it:>4} {w:>4} {delta:9.3g} {int(moved.sum()):>10} {flip:>10} {two:15.3g} "
                      f"{flips:>10} {ap_:6.3f}")
            st.commit()
            prev, P, prev_step = P, Snew, step
            if delta < tol:
                print("converged")
                break
    finally:
        st.close()
    # which nodes keep moving at the end: where are they, how large are their values?
    if prev_step is not None:
        idx = np.argwhere(np.abs(prev_step) > tol)
        if idx.size:
            vals = P[idx[:, 0], idx[:, 1]]
            print(f"nodes still moving: {len(idx)}; their values: median {np.median(vals):.3g}, "
                  f"max {vals.max():.3g}; matrix median {np.median(P):.3g}")
            col_counts = np.bincount(idx[:, 1], minlength=N)
            print(f"columns with moving nodes: {int((col_counts > 0).sum())} of {N}; "
                  f"most in one column: {col_counts.max()}")


if __name__ == "__main__":
    main()
