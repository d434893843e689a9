"""Candidate ICM's quality (SPEC 9) on the packaged datasets: AP of candidate vs dense ICM
(SPEC 6's metric; SPEC 9's on the sparse result), both methods, K in {10, 25, 50}, and the
candidates' recall (the fraction of queries with a true match that have one among their
candidates: an upper bound of recall@1).

    python benchmarks/candidates_quality.py            # the table (device path)
    python benchmarks/candidates_quality.py --ks 5 10 25 50 100 --backend numpy

Nordland357 also runs from its descriptors (D_db / D_q: prcl.optimize_descriptors) where
--descriptors is given. Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import machine_line  # noqa: E402

import prcl  # noqa: E402
from prcl import metrics  # noqa: E402
from prcl.eval.sparse import candidate_recall  # noqa: E402

DATA = Path(prcl.__file__).resolve().parent / "data"


def short(name: str) -> str:
    return (name.replace("gardenspoint_", "GP ").replace("nordland357_", "Nordland357 ")
            .replace("__", " / ").replace("_", "-"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", type=int, nargs="+", default=[10, 25, 50])
    ap.add_argument("--methods", nargs="+", default=["mul", "min"])
    ap.add_argument("--backend", default="opencl", choices=["opencl", "numpy"])
    ap.add_argument("--descriptors", action="store_true",
                    help="also Nordland357 from its descriptors")
    args = ap.parse_args()
    print(f"# candidate ICM quality ({args.backend}); {machine_line()}")
    head = ["dataset", "method", "dense AP", "dense it."]
    for K in args.ks:
        head += [f"K={K} AP", f"K={K} recall", f"K={K} it."]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    t0 = time.perf_counter()
    for f in sorted(DATA.glob("*.npz")):
        z = np.load(f)
        GT, soft = z["GThard"], z["GTsoft"]
        runs = [("S", lambda **kw: prcl.optimize(z["S"], z["S_db"], z["S_q"],
                                                 backend=args.backend, **kw))]
        if args.descriptors and "D_db" in z.files:
            runs.append(("descriptors", lambda **kw: prcl.optimize_descriptors(
                z["D_db"], z["D_q"], backend=args.backend, **kw)))
        for source, run in runs:
            for method in args.methods:
                dense = run(method=method)
                row = [short(f.stem) + ("" if source == "S" else " (descriptors)"), method,
                       f"{metrics.average_precision(dense.S, GT, soft):.3f}",
                       f"{dense.iterations}{'' if dense.converged else '*'}"]
                for K in args.ks:
                    r = run(method=method, candidates=K)
                    row += [f"{metrics.average_precision(r, GT, soft):.3f}",
                            f"{candidate_recall(r, GT):.3f}",
                            f"{r.iterations}{'' if r.converged else '*'}"]
                print("| " + " | ".join(row) + " |", flush=True)
    print(f"\n(* = not converged within max_iter = 200; AP: SPEC 6 on the dense result, SPEC 9 on "
          f"the sparse one; {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
