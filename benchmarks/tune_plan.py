"""Measure reducer Plans (register blocking, panel layout) of the pure-OpenCL path.

    python3 benchmarks/tune_plan.py                 # 1024 x 1100, both methods, default device
    python3 benchmarks/tune_plan.py --size 2133x2253 --device 1:0

Prints, per plan and method, the reducer time (one call: both sides, best of --iters) as wall
seconds and as GFLOP per CPU-second (process CPU time of all threads), which is stable on a
shared machine where wall time is not. Plan.for_device (prcl/reduce.py) takes the CPU winner.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

PLANS = ["8,4,8,p", "8,6,8,p", "16,2,4,p", "16,3,4,p", "8,4,8,r", "8,8,8,r", "16,4,4,r", "4,4,64,r"]


def main(argv=None):
    from gen import make_inputs
    from prcl.device import get_handle
    from prcl.params import make_params
    from prcl.reduce import DenseReducer, Plan, empty_matrix, device_matrix
    from prcl.validate import normalized_float32

    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="1024x1100")
    ap.add_argument("--plans", default=",".join(p.replace(",", ":") for p in PLANS),
                    help="vec:rows:local0:p|r list (p = panels, r = row-major)")
    ap.add_argument("--methods", default="mul,min")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--device", default=None)
    args = ap.parse_args(argv)
    a, _, b = args.size.partition("x")
    M, N = int(a), int(b or a)
    S, S_db, S_q, _ = make_inputs(M, N)
    h = get_handle(args.device)
    shat = device_matrix(h, normalized_float32(S, "S", True))
    P = device_matrix(h, normalized_float32(S, "S", True))
    num, den = empty_matrix(h, M, N), empty_matrix(h, M, N)
    flops = 4.0 * M * N * (M + N)
    print(f"{M} x {N} on {h.description}")
    print("| method | plan | wall s | GFLOP/s | GFLOP per CPU-s |")
    print("|---|---|---|---|---|")
    for method in args.methods.split(","):
        params = make_params(method=method)
        for spec in args.plans.split(","):
            v, r, l0, kind = spec.split(":")
            plan = Plan(vec=int(v), rows=int(r), local0=int(l0), panel=(kind == "p"))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                red = DenseReducer(h, M, N, S_db, S_q, params, plan=plan, path="opencl")
            red(P, shat, num, den)
            h.queue.finish()
            wall = cpu = float("inf")
            for _ in range(args.iters):
                w0, c0 = time.perf_counter(), time.process_time()
                red(P, shat, num, den)
                h.queue.finish()
                wall = min(wall, time.perf_counter() - w0)
                cpu = min(cpu, time.process_time() - c0)
            red.release()
            print(f"| {method} | {spec} | {wall:.3f} | {flops / wall / 1e9:.1f} | "
                  f"{flops / cpu / 1e9:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
