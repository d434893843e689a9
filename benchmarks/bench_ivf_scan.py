"""index="ivf"'s two scans side by side on one index: faiss's IndexIVFFlat search (query by
query) and prcl.ivf's list-by-list GEMMs, on the same trained centroids and the same queries.

    python benchmarks/bench_ivf_scan.py --n 1000000 --queries 50000     # a 10^6 database
    python benchmarks/bench_ivf_scan.py --n 20000 --queries 5000        # a smoke run

Route-like descriptors (bench_descriptors.make_descriptors, d = 256). Prints the machine, the
sgemm rate in the same process, each scan's wall and CPU seconds for the lists (K = 25, nprobe
16) and for a range search (the top-1 of -y over 4 lists), the ratio, and how many of faiss's
list entries the GEMM scan also finds.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_descriptors import make_descriptors, sgemm_rate  # noqa: E402
from common import cpu_seconds, load, machine_line  # noqa: E402


def timed(f):
    t, c = time.perf_counter(), cpu_seconds()
    out = f()
    return out, time.perf_counter() - t, cpu_seconds() - c


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000000, help="database rows")
    ap.add_argument("--queries", type=int, default=50000)
    ap.add_argument("--K", type=int, default=25)
    ap.add_argument("--nprobe", type=int, default=16)
    ap.add_argument("--range-nprobe", type=int, default=4)
    args = ap.parse_args()
    import faiss
    from prcl import ann
    from prcl.ivf import IVF
    from prcl.validate import descriptor_pair
    print(f"# ivf scans side by side; {machine_line()}; {load()}; faiss {faiss.__version__}, "
          f"{ann.search_threads()} threads")
    X_db, X_q, _ = make_descriptors(args.n, args.queries, 256, seed=0)
    A, B = descriptor_pair(X_db, X_q)
    del X_db, X_q
    rate = sgemm_rate()
    idx, t_build, _ = timed(lambda: ann.build_index(A, "ivf"))
    C = idx.quantizer.reconstruct_n(0, idx.nlist)
    threads = ann.search_threads()
    ix, t_add, _ = timed(lambda: IVF(A, C, threads=threads))
    with ann._Threads(faiss, threads):
        idx.nprobe = args.nprobe
        (Df, If), tf, cf = timed(lambda: ann._search(idx, B, args.K))
        (Dg, Ig, _, far), tg, cg = timed(lambda: ix.search(B, args.K, args.nprobe, far=args.range_nprobe))
        idx.nprobe = args.range_nprobe
        (Dr, Ir), trf, crf = timed(lambda: ann._search(idx, -B, 1))
        lo_g, trg, crg = timed(lambda: ix.extreme(B, far))
    same = ann.candidate_recall(Ig, If)
    print(f"\n{args.n:,} database rows, {args.queries:,} queries, d = 256, nlist {idx.nlist}, "
          f"K = {args.K}, nprobe {args.nprobe}; sgemm 4096^3 {rate:.0f} GFLOP/s; faiss train + add "
          f"{t_build:.1f} s, prcl.ivf's sorted copy {t_add:.1f} s\n")
    print("| part | faiss wall (CPU) s | prcl.ivf wall (CPU) s | faiss / prcl.ivf |\n|---|---|---|---|")
    print(f"| lists (top-{args.K}, {args.nprobe} lists) | {tf:.1f} ({cf:.1f}) | {tg:.1f} ({cg:.1f}) "
          f"| {tf / tg:.2f}x |")
    print(f"| range search (min over {args.range_nprobe} anti-aligned lists) | {trf:.1f} ({crf:.1f}) "
          f"| {trg:.1f} ({crg:.1f}) | {trf / trg:.2f}x |")
    print(f"\nfaiss's list entries the GEMM scan finds: {same:.6f}; range: faiss {-float(Dr[:, 0].max()):.6f}, "
          f"prcl.ivf {lo_g:.6f}; {load()}")


if __name__ == "__main__":
    main()
