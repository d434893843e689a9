"""Measure reducer Plans (register blocking, panel layout) of the pure-OpenCL path.

    python3 benchmarks/tune_plan.py                 # 1024 x 1100, both methods, default device
    python3 benchmarks/tune_plan.py --size 2133x2253 --devices 0:0,1:0

Prints, per device, plan and method, the reducer time of the pure-OpenCL path (one call: both
sides, best of --iters) as wall seconds and as GFLOP per CPU-second (process CPU time of all
threads), which is stable on a shared machine where wall time is not. The plans are measured
interleaved (--repeat rounds). Plan.for_device (prcl/reduce.py, PLAN_TABLE) takes the winners.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

PLANS = ["16,3,4,p", "16,4,4,p", "16,6,4,p", "16,8,4,p", "16,10,4,p", "16,8,8,p", "8,4,8,p",
         "8,8,8,p", "8,12,8,p", "16,8,4,r", "4,4,64,r"]


def main(argv=None):
    from gen import make_inputs
    from prcl.device import get_handle
    from prcl.params import make_params
    from prcl.icm.reduce import DenseReducer, Plan
    from prcl.memory import device_matrix, empty_matrix
    from prcl.validate import normalized_float32

    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="1024x1100")
    ap.add_argument("--plans", default=",".join(p.replace(",", ":") for p in PLANS),
                    help="vec:rows:local0:p|r list (p = panels, r = row-major)")
    ap.add_argument("--methods", default="mul,min")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--devices", "--device", dest="devices", default=None)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    a, _, b = args.size.partition("x")
    M, N = int(a), int(b or a)
    S, S_db, S_q, _ = make_inputs(M, N)
    flops = 4.0 * M * N * (M + N)
    print(f"{M} x {N}; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print("| device | method | plan | wall s | GFLOP/s | GFLOP per CPU-s |")
    print("|---|---|---|---|---|---|")
    best = {}
    for rep in range(args.repeat):
        for dev in (args.devices.split(",") if args.devices else [None]):
            h = get_handle(dev)
            shat = device_matrix(h, normalized_float32(S, "S", True))
            P = device_matrix(h, normalized_float32(S, "S", True))
            num, den = empty_matrix(h, M, N), empty_matrix(h, M, N)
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
                        w0, c0 = time.perf_counter(), _cpu()
                        red(P, shat, num, den)
                        h.queue.finish()
                        wall = min(wall, time.perf_counter() - w0)
                        cpu = min(cpu, _cpu() - c0)
                    red.release()
                    key = (dev, method, spec)
                    old = best.get(key, (float("inf"), float("inf")))
                    best[key] = (min(old[0], wall), min(old[1], cpu))
                    if rep == args.repeat - 1:
                        w, c = best[key]
                        print(f"| {dev or 'default'} | {method} | {spec} | {w:.3f} | "
                              f"{flops / w / 1e9:.1f} | {flops / c / 1e9:.1f} |", flush=True)
            for buf in (shat, P, num, den):
                buf.release()
    return 0


def _cpu():
    import resource
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


if __name__ == "__main__":
    sys.exit(main())
