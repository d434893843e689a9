"""AP with on_stall="stop" (SPEC 4) and on_stall="backoff" on every packaged dataset.

    python benchmarks/on_stall.py                      # both methods, raw and contrast-enhanced S
    python benchmarks/on_stall.py --enhance none       # raw S only

A run that converges is identical with both settings (the option only acts when a budget
runs out unconverged), so the table shows, per dataset and method, whether the run stalled,
the iterations, the final w_seq, backoffs and the AP of both settings.
"""
from __future__ import annotations

import argparse
import os

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="mul,min")
    ap.add_argument("--enhance", default="none,contrast", help="comma list of none / contrast / seqslam")
    ap.add_argument("--descriptors", action="store_true",
                    help="also Nordland from its pixel descriptors (optimize_descriptors)")
    args = ap.parse_args()
    import prcl
    from prcl.io import packaged_datasets, packaged_path
    from prcl.metrics import average_precision
    print(f"load average {os.getloadavg()[0]:.2f}")
    print("| dataset | input | method | stop: iters, conv, w_seq, backoffs | stop AP | "
          "backoff: iters, conv, w_seq, backoffs | backoff AP |")
    print("|---|---|---|---|---|---|---|")
    for name in packaged_datasets():
        z = np.load(packaged_path(name))
        cases = [("S", lambda **kw: prcl.optimize(z["S"], z["S_db"], z["S_q"], **kw))]
        if args.descriptors and "D_db" in z.files:
            cases.append(("D_db/D_q", lambda **kw: prcl.optimize_descriptors(z["D_db"], z["D_q"], **kw)))
        for label, run in cases:
            for enh in args.enhance.split(","):
                enhance = None if enh == "none" else enh
                for method in args.methods.split(","):
                    cells = []
                    for on_stall in ("stop", "backoff"):
                        kw = dict(method=method, on_stall=on_stall)
                        if enhance is not None:
                            kw["enhance"] = enhance
                        r = run(**kw)
                        a = average_precision(r.S, z["GThard"], z["GTsoft"])
                        cells += [f"{r.iterations}, {'yes' if r.converged else 'NO'}, {r.w_seq:g}, "
                                  f"{r.backoffs}", f"{a:.3f}"]
                    print(f"| {name} | {label}{'' if enhance is None else ' +' + enhance} | "
                          f"{method} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
