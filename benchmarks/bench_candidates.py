"""Candidate ICM at scale (SPEC 9; prcl.optimize_descriptors(..., candidates=K)) on route-like
descriptors (benchmarks/bench_descriptors.make_descriptors: the routes of gen.py, d = 256).

    python benchmarks/bench_candidates.py                      # 27,600^2, mul and min
    python benchmarks/bench_candidates.py --sizes 27600 100000 # and 100,000^2
    python benchmarks/bench_candidates.py --sizes 3000 --quick # a smoke run

Every case runs in its own subprocess (its peak RSS is its own), one at a time, and prints: the
machine (CPU model, cores, OpenCL device, load before / after), numpy's 4096^3 sgemm rate in the
same process before and after the run, wall and CPU seconds of the whole call (descriptors in,
SparseResult out: the pass included), the phases (the streaming pass, the Gram ranges, the
precomputation, the iterations), iterations / converged / backoffs, nnz, and the peak RSS. The
pass's GEMM limit is its GEMM flops (S = X_db X_q^T: 2 M N d; `mul` also X_db^T (T o T) and
(T o T) X_q: 4 M N d, or the third moments where cheaper: 2 e^3 (M + N) per side; the Gram
ranges: (M^2 + N^2) d) at the better sgemm rate; "of the limit"
is that over the measured time of those phases. AP / recall against the route's ground truth
where M N <= 4e8 (the dense ground truth is M x N booleans).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_descriptors import make_descriptors, sgemm_rate  # noqa: E402
from common import add_case_options, cpu_seconds, load, machine_line, peak_rss_mb, run_cases  # noqa: E402


def gemm_flops(M, N, d, method, tensor=False):
    """(pass GEMM flops, Gram-range flops); tensor: `mul`'s exclusion sums from the third
    moments (prcl.icm.moments) instead of the pass's accumulations."""
    if method == "min":
        return 2 * M * N * d, (M * M + N * N) * d
    if tensor:
        from prcl.icm.moments import third_moment_flops
        return 2 * M * N * d + third_moment_flops(M, N, d) + third_moment_flops(N, M, d), \
            (M * M + N * N) * d
    return 6 * M * N * d, (M * M + N * N) * d


def child(args):
    import prcl
    M = N = args.size
    d = args.d
    X_db, X_q, (db, q) = make_descriptors(M, N, d, seed=args.seed)
    rate0 = sgemm_rate()
    kw = dict(method=args.method, candidates=args.K, max_iter=args.max_iter)
    if args.accelerate:
        kw["accelerate"] = True
    if args.on_stall:
        kw["on_stall"] = args.on_stall
    trace = []
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    r = prcl.optimize_descriptors(X_db, X_q, progress=lambda i, delta, w: trace.append(delta), **kw)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    rate1 = sgemm_rate()
    out = dict(size=M, d=d, method=args.method, K=args.K, wall=wall, cpu=cpu,
               iterations=r.iterations, converged=r.converged, backoffs=r.backoffs, w_seq=r.w_seq,
               delta=r.delta, nnz=r.nnz, device=r.device, timings=r.timings,
               sgemm=[rate0, rate1], peak_rss_mb=peak_rss_mb(), accelerate=args.accelerate,
               on_stall=args.on_stall, max_iter=args.max_iter,
               trace=[float(x) for x in trace[:: max(1, len(trace) // 20)]])
    if M * N <= 4e8:
        from prcl import metrics
        from prcl.eval.sparse import candidate_recall
        GT = db[:, None] == q[None, :]
        out["AP"] = metrics.average_precision(r, GT)
        out["recall@1"] = metrics.recall_at_k(r, GT, 1)
        out["candidate recall"] = candidate_recall(r, GT)
    print("RESULT " + json.dumps(out), flush=True)


def report(res):
    M, d, method = res["size"], res["d"], res["method"]
    t = res["timings"]
    gflops, gram = gemm_flops(M, M, d, method, tensor="pass: third moments" in t)
    rate = max(res["sgemm"])
    pass_gemm = sum(v for k, v in t.items()
                    if k in ("pass: S blocks", "pass: accumulations", "pass: third moments"))
    pass_all = sum(v for k, v in t.items() if k.startswith("pass"))
    limit = (gflops + gram) / (rate * 1e9)
    print(f"\n## {M:,} x {M:,}, d = {d}, {method}, K = {res['K']}"
          f"{', accelerate' if res['accelerate'] else ''}"
          f"{', on_stall=' + res['on_stall'] if res['on_stall'] else ''}, max_iter {res['max_iter']}")
    print(f"- device: {res['device']}")
    print(f"- wall {res['wall']:.1f} s (CPU {res['cpu']:.1f} s), peak RSS {res['peak_rss_mb'] / 1024:.2f} GiB, "
          f"nnz {res['nnz']:,} ({res['nnz'] / M:.1f} per query)")
    print(f"- iterations {res['iterations']}, converged {res['converged']}, backoffs {res['backoffs']}, "
          f"final w_seq {res['w_seq']}, last delta {res['delta']:.3g}; "
          f"{t.get('iterations', 0) / max(1, res['iterations']):.3f} s per iteration")
    print(f"- sgemm 4096^3 before / after: {res['sgemm'][0]:.0f} / {res['sgemm'][1]:.0f} GFLOP/s")
    print(f"- the pass (incl. Gram ranges): {pass_all:.1f} s; its GEMMs {(gflops + gram) / 1e12:.2f} TFLOP "
          f"= {limit:.1f} s at {rate:.0f} GFLOP/s; S / accumulation / Gram phases "
          f"{pass_gemm + t.get('pass: Gram ranges', 0):.1f} s -> "
          f"{limit / max(1e-9, pass_gemm + t.get('pass: Gram ranges', 0)):.2f} of the GEMM limit, "
          f"whole pass {limit / max(1e-9, pass_all):.2f}")
    for k, v in t.items():
        print(f"    {k:<42} {v:8.2f} s")
    for k in ("AP", "recall@1", "candidate recall"):
        if k in res:
            print(f"- {k}: {res[k]:.3f}")
    print(f"- delta trace: {' '.join(f'{x:.2g}' for x in res['trace'])}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_case_options(ap, sizes=[27600], quick_size=2000)
    ap.add_argument("--accelerate", action="store_true", help="mul: accelerate=True")
    ap.add_argument("--on-stall", default=None, choices=["stop", "backoff"])
    args = ap.parse_args()
    if args.child:
        return child(args)

    def extra(method):
        return ((["--accelerate"] if args.accelerate and method == "mul" else [])
                + (["--on-stall", args.on_stall] if args.on_stall else []))

    print(f"# candidate ICM at scale; {machine_line()}; {load()}")
    run_cases(__file__, args, extra, report)


if __name__ == "__main__":
    main()
