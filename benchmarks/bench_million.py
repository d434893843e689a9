"""Pass-free candidate ICM (prcl.icm.indexed) from an approximate nearest-neighbour index
(prcl.ann.candidate_lists) on route-like descriptors (bench_descriptors.make_descriptors, d = 256).

    python benchmarks/bench_million.py --sizes 100000 --index exact --compare   # + the pass path
    python benchmarks/bench_million.py --sizes 1000000 --index ivf               # 10^6 x 10^6
    python benchmarks/bench_million.py --sizes 3000 --quick                      # a smoke run

Every case runs in its own subprocess (its peak RSS is its own), one at a time. The candidate
lists and ranges of a size are made once (the first case) and kept in --cache (an .npz per
size, index and K), so both methods run on the same lists. Each case prints: the machine,
numpy's 4096^3 sgemm rate in the same process before and after, the index's phases (from the
run that built the lists), the pass-free build's phases, the iterations, nnz, peak RSS, and
per phase its flops and bytes (prcl.icm.indexed.work) with the time a GPU would need at the
rates given (--gpu-tflops, --gpu-tbs: an H100 SXM's fp32 non-tensor rate and HBM bandwidth by
default; an estimate, not a measurement). --compare also runs the streaming pass path
(candidates=K) on the same descriptors and reports the index lists' recall of its candidates.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_descriptors import make_descriptors, sgemm_rate  # noqa: E402
from common import add_case_options, cpu_seconds, load, machine_line, peak_rss_mb, run_cases  # noqa: E402


def lists_for(args, X_db, X_q):
    """(CandidateLists, index timings): from the cache, or built and cached."""
    import prcl
    thr = f"-t{args.ann_threads}" if args.ann_threads else ""
    nq = f"x{args.queries}" if args.queries else ""
    scan = "" if args.scan == "gemm" else f"-{args.scan}"
    path = Path(args.cache) / f"lists-{args.size}{nq}-{args.index}{scan}-K{args.K}-s{args.seed}{thr}.npz"
    if path.exists():
        z = np.load(path, allow_pickle=False)
        tm = json.loads(str(z["timings"]))
        cl = prcl.CandidateLists(z["rows"], tuple(z["s_range"]), tuple(z["db_range"]),
                                 tuple(z["q_range"]), M=X_db.shape[0])
        return cl, tm, True
    tm = {}
    t = time.perf_counter()
    cl = prcl.ann.candidate_lists(X_db, X_q, args.K, index=args.index, nprobe=args.nprobe,
                                  timings=tm, threads=args.ann_threads, scan=args.scan)
    tm["ann: total"] = time.perf_counter() - t
    tm["ann: peak RSS MB"] = peak_rss_mb()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, rows=cl.rows.astype(np.int32), s_range=cl.s_range, db_range=cl.db_range,
             q_range=cl.q_range, timings=json.dumps(tm))
    return cl, tm, False


def copy_rate(mb=512, reps=3):
    """numpy's copy rate (one thread): best of reps copies of mb MB, GB/s read + written."""
    a = np.ones(mb << 18, dtype=np.float32)
    b = np.empty_like(a)
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return 2 * a.nbytes / best / 1e9


def sample_recall(args, X_db, X_q, cl, db=None, q=None):
    """[queries, recall@K, GT hit rate of the lists, of the exact top-K]: the lists' recall of
    the exact top-K on a sample of queries, and the share of the sample's queries whose list
    (or exact top-K) holds a database row of the query's own place."""
    from prcl.ann import candidate_recall, exact_topk
    from prcl.validate import descriptor_pair
    rng = np.random.default_rng(1)
    n = min(args.recall_sample, X_q.shape[0])
    js = np.sort(rng.choice(X_q.shape[0], n, replace=False))
    A, B = descriptor_pair(X_db, X_q[js])
    t = time.perf_counter()
    _, top = exact_topk(A, B, args.K)
    print(f"  recall@{args.K} on {n} queries (exact search {time.perf_counter() - t:.0f} s)",
          file=sys.stderr, flush=True)
    out = [n, candidate_recall(cl.rows[js], top)]
    if db is not None:
        place = np.append(np.asarray(db), -1)      # row -1 (none): no place
        for L in (cl.rows[js], top):
            out.append(float((place[L] == np.asarray(q)[js][:, None]).any(axis=1).mean()))
    return out


def child(args):
    T0 = time.perf_counter()
    import prcl
    from prcl.icm.candidates import split
    from prcl.icm.indexed import work
    if args.split_min is not None:
        split.SPLIT_MIN = args.split_min
    M = args.size
    N = args.queries or M
    d = args.d
    t = time.perf_counter()
    X_db, X_q, (db, q) = make_descriptors(M, N, d, seed=args.seed)
    t_gen = time.perf_counter() - t
    rate0 = sgemm_rate()
    bw0 = copy_rate()
    print(f"  [{args.size} {args.method}] descriptors in {t_gen:.0f} s; lists ...", file=sys.stderr,
          flush=True)
    cl, ann_t, cached = lists_for(args, X_db, X_q)
    cl_ann = cl
    rec = sample_recall(args, X_db, X_q, cl, db, q) if args.recall_sample else None
    if args.lists_only:
        print("RESULT " + json.dumps(dict(
            lists_only=True, size=M, queries=N, index=args.index, scan=args.scan, ann=ann_t,
            recall=rec, sgemm=[rate0], copy_gbs=[bw0], peak_rss_mb=peak_rss_mb(),
            longest_list=int(np.bincount(cl.rows[cl.rows >= 0].ravel()).max()))), flush=True)
        return
    if args.seqconv:
        from prcl.icm.indexed import add_seqconv_candidates
        t = time.perf_counter()
        cl = add_seqconv_candidates(X_db, X_q, cl, args.K)
        ann_t = dict(ann_t, **{"ann: SeqConv pool (this run)": time.perf_counter() - t})
    rate_mid = sgemm_rate()
    kw = dict(method=args.method, max_iter=args.max_iter)
    if args.accelerate and args.method == "mul":
        kw["accelerate"] = True          # mul only (prcl/icm/accelerate.py)
    trace = []
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    def progress(i, delta, w):
        trace.append(delta)
        if i % 10 == 0:              # to the terminal (the parent passes stderr through)
            print(f"  [{args.size} {args.method}] iteration {i}, delta {delta:.3g}, "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    r = prcl.optimize_descriptors(X_db, X_q, candidates=cl, progress=progress, **kw)
    # the queries and database rows that own a candidate node (the build's per-row sums)
    owned = [int((cl.rows >= 0).any(axis=1).sum()), int(np.unique(cl.rows[cl.rows >= 0]).size)]
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    rate1 = sgemm_rate()
    out = dict(size=M, queries=N, d=d, method=args.method, K=args.K, index=args.index,
               seqconv=args.seqconv, scan=args.scan, recall=rec, copy_gbs=[bw0, copy_rate()],
               nprobe=args.nprobe or 16, nlist=prcl.ann.ivf_nlist(M),
               wall=wall, cpu=cpu,
               generate=t_gen, ann=ann_t, ann_cached=cached, iterations=r.iterations,
               converged=r.converged, backoffs=r.backoffs, w_seq=r.w_seq, delta=r.delta,
               nnz=r.nnz, device=r.device, split_min=split.SPLIT_MIN, wall_total=time.perf_counter() - T0,
               longest_list=int(np.bincount(cl.rows[cl.rows >= 0].ravel()).max()),
               timings=r.timings, sgemm=[rate0, rate_mid, rate1],
               accelerate=bool(kw.get("accelerate")),
               peak_rss_mb=peak_rss_mb(), max_iter=args.max_iter, ranges=[cl.s_range, cl.db_range,
                                                                          cl.q_range],
               owned=owned,
               work={k: list(v) for k, v in work(M, N, d, r.nnz, args.method, owned=owned).items()},
               trace=[float(x) for x in trace[:: max(1, len(trace) // 20)]])
    if args.compare:
        from prcl.ann import candidate_recall
        t = time.perf_counter()
        rp = prcl.optimize_descriptors(X_db, X_q, candidates=args.K, **kw)
        out["pass"] = dict(wall=time.perf_counter() - t, iterations=rp.iterations, nnz=rp.nnz,
                           timings=rp.timings, sgemm=sgemm_rate(),
                           recall=candidate_recall(cl, rp),
                           recall_ann=candidate_recall(cl_ann, rp))
        if M * N <= 4e8:
            # the lists' recall of the exact top-K of S (the pass path's first half)
            from prcl.ann import exact_topk
            from prcl.validate import descriptor_pair
            _, top = exact_topk(*descriptor_pair(X_db, X_q), args.K)
            out["pass"]["recall of exact top-K"] = candidate_recall(cl, top)
    if M * N <= 4e8:
        from prcl import metrics
        from prcl.eval.sparse import candidate_recall as gt_recall
        GT = db[:, None] == q[None, :]
        out["AP"] = metrics.average_precision(r, GT)
        out["recall@1"] = metrics.recall_at_k(r, GT, 1)
        out["GT candidate recall"] = gt_recall(r, GT)
    print("RESULT " + json.dumps(out), flush=True)


def parts(res):
    """[(part, seconds, bound seconds, what the bound is)]: the lists' phases at the sgemm rate
    measured in the run (before the index), the build's flops at that rate, an iteration's
    memory traffic at the copy rate measured in the run."""
    M, N, d = res["size"], res.get("queries") or res["size"], res["d"]
    a, t = res["ann"], res["timings"]
    gf = max(res["sgemm"][0], 1e-9) * 1e9
    bw = max(res["copy_gbs"][0], 1e-9) * 1e9
    out = []
    if res["index"] == "ivf" and "ann: search" in a:
        nlist, nprobe = res["nlist"], res["nprobe"]
        per = M / nlist
        out.append(("lists: index (k-means on <= 131,072 rows, 25 rounds; assign M rows)",
                    a.get("ann: database index", 0.0),
                    (2 * 25 * min(M, 1 << 17) * nlist * d + 2 * M * nlist * d) / gf, "sgemm"))
        out.append((f"lists: search ({nprobe} of {nlist} lists per query)", a["ann: search"],
                    2 * N * (nprobe * per + nlist) * d / gf, "sgemm"))
        rn = min(nlist, 4)
        out.append((f"lists: ranges (S, X_db X_db^T, X_q X_q^T: {rn} anti-aligned lists each)",
                    a.get("ann: S range", 0.0) + a.get("ann: Gram ranges", 0.0),
                    2 * (2 * N + M) * (rn * per + nlist) * d / gf, "sgemm"))
    build = sum(v for k, v in t.items() if k != "iterations")
    flops = sum(f for f, _ in res["work"].values())
    out.append(("build (T, lines, loop sums, sides" + (", `mul`'s exclusion sums"
                                                       if res["method"] == "mul" else "") + ")",
                build, flops / gf, "sgemm"))
    if res["method"] == "mul":
        for side in ("database", "query"):
            sec = sum(v for k, v in t.items() if k.startswith("indexed: mul:") and side in k
                      and "exclusion" not in k)
            out.append((f"  of it: `mul`'s sums, {side} side", sec, None, ""))
    it = t.get("iterations", 0.0) / max(1, res["iterations"])
    kernel = res["nnz"] * (240 + 2 * 2 * 4 * d)
    out.append((f"one iteration (of {res['iterations']}): 60 words of state per node + each "
                "side's two reads of the member's descriptor", it, kernel / bw, "copy"))
    out.append(("  the same, each descriptor read once per side", it,
                res["nnz"] * (240 + 2 * 4 * d) / bw, "copy"))
    return out


def report_lists(res):
    a = res["ann"]
    print(f"\n## lists only: {res['size']:,} x {res['queries']:,}, index={res['index']} (scan "
          f"{res['scan']}); sgemm 4096^3 {res['sgemm'][0]:.0f} GFLOP/s, copy "
          f"{res['copy_gbs'][0]:.1f} GB/s; peak RSS {res['peak_rss_mb'] / 1024:.2f} GiB; the "
          f"longest list {res['longest_list']:,}")
    print("- " + ", ".join(f"{k[5:]} {v:.1f} s" for k, v in a.items()
                           if k.startswith("ann: ") and "RSS" not in k))
    if res.get("recall"):
        print(f"- recall (queries, recall@K, own-place hit rate of the lists, of the exact top-K): "
              f"{res['recall']}")


def report(res, gpu_flops, gpu_bytes, gpu_mem):
    if res.get("lists_only"):
        return report_lists(res)
    M, d, method = res["size"], res["d"], res["method"]
    N = res.get("queries") or M
    t = res["timings"]
    a = res["ann"]
    lists_s = a.get("ann: total", 0.0)
    print(f"\n## {M:,} x {N:,}, d = {d}, {method}, K = {res['K']} from index={res['index']}"
          f" (scan {res.get('scan', 'faiss')})"
          f"{' + SeqConv pool' if res.get('seqconv') else ''}, "
          f"max_iter {res['max_iter']}{', accelerate=True' if res.get('accelerate') else ''}")
    print(f"- device: {res['device']}")
    print(f"- end to end (lists + optimize_descriptors): **{lists_s + res['wall']:.0f} s** "
          f"(lists {lists_s:.0f} s{', cached from an earlier case' if res['ann_cached'] else ''}"
          f", optimize {res['wall']:.0f} s); peak RSS {res['peak_rss_mb'] / 1024:.2f} GiB"
          + (f" (the lists' run {a['ann: peak RSS MB'] / 1024:.2f} GiB)" if "ann: peak RSS MB" in a else ""))
    if res.get("recall"):
        r = res["recall"]
        print(f"- recall@{res['K']} of the lists against the exact top-{res['K']} on "
              f"{r[0]:,} queries: {r[1]:.4f}"
              + (f"; queries whose list holds a row of their own place: {r[2]:.4f} (the exact "
                 f"top-{res['K']}: {r[3]:.4f})" if len(r) > 2 else ""))
    print(f"- rates measured in this run: sgemm 4096^3 {res['sgemm'][0]:.0f} GFLOP/s, numpy copy "
          f"(one thread) {res['copy_gbs'][0]:.1f} / {res['copy_gbs'][1]:.1f} GB/s before / after")
    print("\n| part | time (s) | bound (s) | time / bound | bound from |\n|---|---|---|---|---|")
    for name, sec, bound, what in parts(res):
        if bound is None:
            print(f"| {name} | {sec:.2f} | | | |")
        else:
            print(f"| {name} | {sec:.2f} | {bound:.2f} | {sec / max(bound, 1e-9):.1f}x | {what} |")
    print(f"\nThe longest list (a database row in that many queries' lists): "
          f"{res.get('longest_list', 0):,}"
          + (f"; rows owning a candidate node: {res['owned'][0]:,} of {N:,} queries, "
             f"{res['owned'][1]:,} of {M:,} database rows" if "owned" in res else "") + "\n")
    print("- sgemm 4096^3 before / after the index / after the run: "
          + " / ".join(f"{x:.0f}" for x in res["sgemm"]) + " GFLOP/s")
    a = res["ann"]
    print(f"- candidate lists: {'cached, built by an earlier case: ' if res['ann_cached'] else ''}"
          + ", ".join(f"{k[5:]} {v:.1f} s" for k, v in a.items() if k.startswith("ann: ") and "RSS" not in k)
          + (f"; peak RSS then {a['ann: peak RSS MB'] / 1024:.2f} GiB" if "ann: peak RSS MB" in a else ""))
    rg = res["ranges"]
    print(f"- ranges (raw cosine): S {rg[0][0]:.4f}..{rg[0][1]:.4f}, X_db X_db^T {rg[1][0]:.4f}..{rg[1][1]:.4f}, "
          f"X_q X_q^T {rg[2][0]:.4f}..{rg[2][1]:.4f}")
    print(f"- optimize_descriptors: wall {res['wall']:.1f} s (CPU {res['cpu']:.1f} s), peak RSS "
          f"{res['peak_rss_mb'] / 1024:.2f} GiB (descriptors generated in {res['generate']:.1f} s), "
          f"nnz {res['nnz']:,} ({res['nnz'] / N:.1f} per query); the longest list (a database "
          f"row in that many queries' lists) {res.get('longest_list', 0):,}, hub rows in chunks "
          f"above {res.get('split_min', 0):,}")
    print(f"- iterations {res['iterations']}, converged {res['converged']}, backoffs {res['backoffs']}, "
          f"final w_seq {res['w_seq']}, last delta {res['delta']:.3g}; "
          f"{t.get('iterations', 0) / max(1, res['iterations']):.3f} s per iteration")
    print("- phases (measured; then the work and what a GPU at "
          f"{gpu_flops / 1e12:.0f} TFLOP/s fp32, {gpu_bytes / 1e12:.2f} TB/s would need, the larger of the two):")
    for k, v in t.items():
        print(f"    {k:<52} {v:8.2f} s")
    total_f = total_b = 0
    for k, (f, b) in res["work"].items():
        total_f += f
        total_b += b
        print(f"    work {k:<40} {f / 1e12:8.3f} TFLOP {b / 1e9:8.2f} GB -> GPU "
              f"{max(f / gpu_flops, b / gpu_bytes):7.3f} s")
    it_bytes = 4 * res["nnz"] * 60   # per iteration: ~60 floats touched per node (stepper)
    print(f"    work per iteration (~60 words per node read / written) {it_bytes / 1e9:.2f} GB -> GPU "
          f"{it_bytes / gpu_bytes:.4f} s per iteration")
    stepper = 184 * res["nnz"] + 8 * M * d
    print(f"- device memory a GPU would need: the stepper ~184 bytes per node + both sides' descriptors "
          f"= {stepper / 2**30:.1f} GiB (fits {gpu_mem / 2**30:.0f} GiB: {stepper < gpu_mem}); the build "
          f"also the nodes' line outputs in chunks")
    for k in ("AP", "recall@1", "GT candidate recall"):
        if k in res:
            print(f"- {k}: {res[k]:.3f}")
    if "pass" in res:
        p = res["pass"]
        print(f"- the streaming pass path (candidates={res['K']}): wall {p['wall']:.1f} s, "
              f"{p['iterations']} iterations, nnz {p['nnz']:,}; sgemm after {p['sgemm']:.0f} GFLOP/s; "
              f"the lists hold {p['recall']:.3f} of its candidates (the index's top-K alone "
              f"{p['recall_ann']:.3f})"
              + (f", {p['recall of exact top-K']:.3f} of the exact top-{res['K']} of S"
                 if "recall of exact top-K" in p else ""))
        for k, v in p["timings"].items():
            print(f"    pass path: {k:<41} {v:8.2f} s")
    print(f"- delta trace: {' '.join(f'{x:.2g}' for x in res['trace'])}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_case_options(ap, sizes=[1000000], quick_size=3000)
    ap.add_argument("--index", default="auto", choices=["auto", "exact", "ivf", "hnsw"])
    ap.add_argument("--nprobe", type=int, default=None)
    ap.add_argument("--compare", action="store_true", help="also the streaming pass path")
    ap.add_argument("--seqconv", action="store_true",
                    help="add SPEC 9's SeqConv top-K from the pool (prcl.icm.indexed.add_seqconv_candidates)")
    ap.add_argument("--cache", default=str(HERE / ".cache-million"))
    ap.add_argument("--gpu-tflops", type=float, default=67.0)
    ap.add_argument("--gpu-tbs", type=float, default=3.35)
    ap.add_argument("--gpu-gib", type=float, default=80.0)
    ap.add_argument("--split-min", type=int, default=None,
                    help="hub rows: segments longer than this run in chunks (prcl.icm.candidates."
                         "split.SPLIT_MIN; a huge value: one work-item per segment, as before)")
    ap.add_argument("--queries", type=int, default=None,
                    help="queries N (default: the size, M = N)")
    ap.add_argument("--scan", default="gemm", choices=["gemm", "faiss"],
                    help="index=ivf: list-by-list GEMMs (prcl.ivf) or faiss's own search")
    ap.add_argument("--lists-only", action="store_true",
                    help="make (and cache) the lists, print their phases, and stop")
    ap.add_argument("--recall-sample", type=int, default=0,
                    help="print the lists' recall@K against exact search on this many queries")
    ap.add_argument("--accelerate", action="store_true",
                    help="`mul` with accelerate=True (Chebyshev steps, SPEC 4's stopping rule)")
    ap.add_argument("--ann-threads", type=int, default=None,
                    help="faiss's threads for the lists (default: every core)")
    args = ap.parse_args()
    if args.child:
        return child(args)

    def extra(method):
        return (["--index", args.index, "--cache", args.cache, "--scan", args.scan,
                 "--recall-sample", str(args.recall_sample)]
                + (["--queries", str(args.queries)] if args.queries else [])
                + (["--lists-only"] if args.lists_only else [])
                + (["--nprobe", str(args.nprobe)] if args.nprobe else [])
                + (["--compare"] if args.compare else []) + (["--seqconv"] if args.seqconv else [])
                + (["--accelerate"] if args.accelerate else [])
                + [x for flag, v in (("--split-min", args.split_min),
                                     ("--ann-threads", args.ann_threads))
                   if v is not None for x in (flag, str(v))])

    print(f"# pass-free candidate ICM from an index; {machine_line()}; {load()}")
    run_cases(__file__, args, extra,
              lambda res: report(res, args.gpu_tflops * 1e12, args.gpu_tbs * 1e12, args.gpu_gib * 2**30),
              capture_stderr=False)


if __name__ == "__main__":
    main()
