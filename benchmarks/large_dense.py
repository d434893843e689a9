"""Dense ICM at 10,000 x 10,000 with S_db and S_q from memory-mapped .npy files (issue 5).

Shows that a large dense run either fits (and runs: one iteration here, the dense cost is
O(M N (M + N)) = 8e12 flops per `mul` iteration) or fails up front with prcl's memory message,
never by the operating system killing it. Prints the estimate, the peak RSS and the time.

    python3 benchmarks/large_dense.py [--size 10000] [--iters 1] [--method mul] [--dir /tmp]
"""
import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def make_inputs(n, folder):
    """Route-like similarities (cosines of 64-d drifting descriptors), written as float32 .npy."""
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.normal(size=(n, 64)).astype(np.float32), axis=0) / 20.0
    db = t + 0.3 * rng.normal(size=t.shape).astype(np.float32)
    q = t + 0.3 * rng.normal(size=t.shape).astype(np.float32)
    for X in (db, q):
        X /= np.linalg.norm(X, axis=1, keepdims=True)
    paths = {}
    for name, A, B in (("S", db, q), ("S_db", db, db), ("S_q", q, q)):
        p = Path(folder) / f"{name}.npy"
        out = np.lib.format.open_memmap(p, mode="w+", dtype=np.float32, shape=(n, n))
        for r0 in range(0, n, 1024):
            out[r0:r0 + 1024] = A[r0:r0 + 1024] @ B.T
        out.flush()
        del out
        paths[name] = p
    return paths


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=10000)
    ap.add_argument("--iters", type=int, default=1)
    ap.add_argument("--method", default="mul")
    ap.add_argument("--dir", default=None)
    a = ap.parse_args()
    import prcl
    from prcl.device import get_handle
    from prcl.icm.reduce import DenseReducer
    from prcl.memory import check_memory
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        t0 = time.perf_counter()
        paths = make_inputs(a.size, d)
        print(f"inputs: 3 x {a.size} x {a.size} float32 .npy ({3 * 4 * a.size ** 2 / 2 ** 30:.2f} GiB on disk),"
              f" written in {time.perf_counter() - t0:.1f} s")
        S, D, Q = (np.load(paths[k], mmap_mode="r") for k in ("S", "S_db", "S_q"))
        h = get_handle(None)
        n = a.size
        need = check_memory(h, n, n, DenseReducer.nbytes(n, n, True, True), largest_side=n * n)
        print(f"device: {h.description}; estimated device bytes {need / 2 ** 30:.2f} GiB")
        t0 = time.perf_counter()
        try:
            r = prcl.optimize(S, D, Q, method=a.method, max_iter=a.iters, tol=0)
        except prcl.PrclError as e:
            print(f"failed up front: {type(e).__name__}: {e}")
            return
        dt = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
        print(f"{a.method}: {r.iterations} iteration(s) in {dt:.1f} s (incl. upload and builds); "
              f"finite: {bool(np.isfinite(r.S).all())}; peak RSS {rss:.2f} GiB; {r.device}")


if __name__ == "__main__":
    main()
