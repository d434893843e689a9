"""What the first Quick start install ('.[pocl]', no scipy) costs: the host-BLAS reduce path
with numpy.matmul (row-block temporaries) against scipy's sgemm accumulating in place (beta=1).

    python benchmarks/bench_blas_fallback.py                      # Oxford size, mul and min
    python benchmarks/bench_blas_fallback.py --size 1000x1100 --iters 4 --repeat 2

Every run is a fresh child process; in the "numpy" child `import scipy` fails (as in an
install without scipy). Configurations alternate (A B A B ...) so that a changing background
load hits both alike; per-iteration wall and process CPU seconds are the medians over the
timed iterations (the first iteration of every run is left out: it includes the setup).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import cpu_model  # noqa: E402

CHILD = r"""
import json, resource, sys, time
if sys.argv[1] == "numpy":
    sys.modules["scipy"] = None            # as if scipy were not installed
sys.path.insert(0, sys.argv[5])
import numpy as np, prcl
from gen import make_inputs
M, N = map(int, sys.argv[2].split("x"))
S, S_db, S_q, _ = make_inputs(M, N)
marks = []
def progress(it, delta, w):
    ru = resource.getrusage(resource.RUSAGE_SELF)
    marks.append((time.perf_counter(), ru.ru_utime + ru.ru_stime))
r = prcl.optimize(S, S_db, S_q, method=sys.argv[3], max_iter=int(sys.argv[4]), tol=0.0,
                  progress=progress)
wall = [b[0] - a[0] for a, b in zip(marks, marks[1:])]
cpu = [b[1] - a[1] for a, b in zip(marks, marks[1:])]
from prcl.icm.blas import _scipy_sgemm
print(json.dumps({"wall": wall, "cpu": cpu, "device": r.device, "scipy": _scipy_sgemm() is not None,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="2133x2253")
    ap.add_argument("--iters", type=int, default=5, help="iterations per run (the first is not timed)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--methods", default="mul,min")
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}")
    rows = []
    for method in args.methods.split(","):
        runs = {"scipy": [], "numpy": []}
        for _ in range(args.repeat):
            for cfg in ("scipy", "numpy"):
                out = subprocess.run([sys.executable, "-c", CHILD, cfg, args.size, method,
                                      str(args.iters), str(HERE)],
                                     capture_output=True, text=True, check=True)
                runs[cfg].append(json.loads(out.stdout.strip().splitlines()[-1]))
        for cfg, rs in runs.items():
            wall = statistics.median(w for r in rs for w in r["wall"])
            cpu = statistics.median(c for r in rs for c in r["cpu"])
            rows.append((method, cfg, rs[0]["scipy"], wall, cpu, max(r["rss_mb"] for r in rs),
                         rs[0]["device"]))
    print(f"load average at the end {os.getloadavg()[0]:.2f}; size {args.size}, "
          f"{args.repeat} alternating runs x {args.iters - 1} timed iterations\n")
    print("| method | install | sgemm from scipy | s/iter (wall) | CPU s/iter | vs scipy (wall) | vs scipy (CPU) | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    base = {m: (w, c) for m, cfg, _, w, c, _, _ in rows if cfg == "scipy"}
    for method, cfg, has, wall, cpu, rss, _ in rows:
        bw, bc = base[method]
        name = "[test] (scipy sgemm, beta=1)" if cfg == "scipy" else "[pocl] (numpy.matmul)"
        print(f"| {method} | {name} | {has} | {wall:.3f} | {cpu:.3f} | {wall / bw:.2f}x | "
              f"{cpu / bc:.2f}x | {rss:.0f} |")
    print(f"\ndevice: {rows[0][6]}")


if __name__ == "__main__":
    main()
