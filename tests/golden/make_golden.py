"""Write tests/golden/golden.npz: prcl's results on fixed random inputs, made with the code
before the layout change of issue 17 (commit 905c7aa), so that test_golden.py can check that
a refactor changes no bit. Run: python tests/golden/make_golden.py (it overwrites the file).

The results depend on the CPU (PoCL compiles for it, OpenBLAS picks its kernels): one file per
CPU target, named by PRCL_GOLDEN (golden.npz: AMD EPYC, haswell; golden-skylake-avx512.npz:
Intel Xeon, skylake-avx512; both made from the code of cc37e45, before issue 26)."""
import os
from pathlib import Path

import numpy as np

import prcl
from prcl import baselines


def problem(M, N, seed):
    rng = np.random.default_rng(seed)
    S = rng.random((M, N))
    S_db = rng.random((M, M)); S_db = (S_db + S_db.T) / 2; np.fill_diagonal(S_db, 1.0)
    S_q = rng.random((N, N)); S_q = (S_q + S_q.T) / 2; np.fill_diagonal(S_q, 1.0)
    return S, S_db, S_q


def descriptors(M, N, d, seed):
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((max(M, N) + 8, d))
    X_db = base[:M] + 0.3 * rng.standard_normal((M, d))
    X_q = base[3:N + 3] + 0.5 * rng.standard_normal((N, d))
    return X_db, X_q


#: the paper's configuration (uncalibrated, dense), what the code of 905c7aa computed; issue 26's
#: defaults choose a configuration from the data
PAPER = "paper"


def cases():
    S, S_db, S_q = problem(37, 53, 1)
    X_db, X_q = descriptors(41, 29, 16, 2)
    for backend in ("opencl", "numpy"):
        for method in ("mul", "min"):
            yield f"optimize/{backend}/{method}", lambda m=method, b=backend: prcl.optimize(
                S, S_db, S_q, method=m, backend=b, max_iter=30, preset=PAPER).S
            yield f"optimize/{backend}/{method}/causal-contrast", lambda m=method, b=backend: prcl.optimize(
                S, S_db, None, method=m, backend=b, causal=True, enhance="contrast", max_iter=30,
                preset=PAPER).S
            yield f"descriptors/{backend}/{method}", lambda m=method, b=backend: prcl.optimize_descriptors(
                X_db, X_q, method=m, backend=b, max_iter=30, preset=PAPER).S
        yield f"seqconv/{backend}", lambda b=backend: prcl.seqconv(S, backend=b)
        yield f"seqslam/{backend}", lambda b=backend: baselines.seqslam(S, backend=b,
                                                                        trajectory="centred")
        yield f"diagonal/{backend}", lambda b=backend: baselines.diagonal(S, backend=b)
        yield f"delta/{backend}", lambda b=backend: baselines.delta(S, S_db, S_q, backend=b)
        yield f"delta_descriptors/{backend}", lambda b=backend: baselines.delta_descriptors(
            X_db, X_q, backend=b)
        for method in ("mul", "min"):
            # the protocol of 905c7aa: truncated start lines, answers as optimised, 6 active
            # columns (the defaults since issue 21: start_lines="shift", calibrate="max", mul 8)
            old = dict(start_lines="truncate", calibrate="none", active=6)
            yield f"online/{backend}/{method}", lambda m=method, b=backend: prcl.online_replay(
                S, S_db, S_q, method=m, backend=b, lag=3, **old).S
            yield f"online-desc/{backend}/{method}", lambda m=method, b=backend: prcl.online_replay(
                X_db=X_db, X_q=X_q, method=m, backend=b, lag=2, **old).S


def main():
    out = {name: np.asarray(f()) for name, f in cases()}
    h = prcl.device.get_handle(None)
    out["__device__"] = np.array(h.description)
    path = Path(__file__).with_name(os.environ.get("PRCL_GOLDEN", "golden.npz"))
    np.savez_compressed(path, **out)
    print(f"wrote {len(out) - 1} results to {path} ({h.description})")


if __name__ == "__main__":
    main()
