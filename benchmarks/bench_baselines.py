"""The sequence baselines (prcl.baselines, SPEC 7) against plain vectorised numpy, same run.

    python3 benchmarks/bench_baselines.py                    # 2133 x 2253 (Oxford size)
    python3 benchmarks/bench_baselines.py --sizes 500,2133x2253 --repeat 7 --d 256

Inputs: benchmarks/gen.py (route-like S, S_db, S_q as dot products of unit descriptors) and,
for delta_descriptors, those descriptors (d = 256). Each call is timed warm (one untimed call
first: kernel builds, caches), best wall time of --repeat calls, with the process CPU time
(user + sys of this process: PoCL's threads and BLAS's included) of that same call.

The numpy column is how one would write each baseline in float32 numpy without prcl: sliding
window sums by cumulative sums, line means by shifted views of a padded matrix, K S K^T as
shifted adds along each axis (never a dense K), the norms from the band of S_db / S_q.
"max |diff|" is the largest difference between the two outputs (float32 both).

--precision also prints Delta's largest error against the float64 reference at that size for
unit descriptors plus an offset (0, 1, 10): dot products far from 0 are large, nearly equal
sums, which Delta's K cancels (prcl does the row pass and the norms in float64 on the host).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
from common import cpu_model, cpu_seconds  # noqa: E402

from prcl.seqlines import line_offsets  # noqa: E402

f32 = np.float32


# ------------------------------------------------------------------------------ plain numpy

def _line_means(P, L, causal, slopes=(8, 9, 10, 11, 12)):
    """max over slopes of the mean of the in-range samples of P along SeqConv's lines."""
    M, N = P.shape
    dcol, drow = line_offsets(L, causal, slopes)
    hr, hc = int(np.abs(drow).max()), int(np.abs(dcol).max())
    pad = np.zeros((M + 2 * hr, N + 2 * hc), dtype=f32)
    pad[hr:hr + M, hc:hc + N] = P
    best = None
    acc = np.empty_like(P)
    rows, cols = np.arange(M)[:, None], np.arange(N)[None, :]
    for s in range(drow.shape[0]):
        acc[...] = 0
        for t, d in enumerate(dcol):
            o = drow[s, t]
            acc += pad[hr + o:hr + o + M, hc + d:hc + d + N]
        # in-range samples per node: sum_t [row inside] [column inside], a rank-L product
        rin = ((rows + drow[s][None, :] >= 0) & (rows + drow[s][None, :] < M)).astype(f32)
        cin = ((cols + dcol[:, None] >= 0) & (cols + dcol[:, None] < N)).astype(f32)
        acc /= rin @ cin
        best = acc.copy() if best is None else np.maximum(best, acc, out=best)
    return best


def numpy_seqslam(S, L=11, R=10):
    lo, hi = S.min(), S.max()
    D = (1 - (S - lo) / (hi - lo)).astype(f32)
    M, N = D.shape
    h = R // 2
    c1 = np.zeros((M + 1, N)); c1[1:] = np.cumsum(D, axis=0, dtype=np.float64)
    c2 = np.zeros((M + 1, N)); c2[1:] = np.cumsum(D.astype(np.float64) ** 2, axis=0)
    i = np.arange(M)
    a, b = np.maximum(0, i - h), np.minimum(M - 1, i + h) + 1
    n = (b - a)[:, None].astype(np.float64)
    mean = (c1[b] - c1[a]) / n
    var = (c2[b] - c2[a] - n * mean ** 2) / np.maximum(n - 1, 1)
    std = np.sqrt(np.maximum(var, 0))
    ok = (std > 1e-7) & (n > 1)
    DD = np.where(ok, (D - mean) / np.where(ok, std, 1), 0).astype(f32)
    DD -= DD.min()
    return _line_means(-DD, L, False)


def numpy_diagonal(S, L=11):
    lo, hi = S.min(), S.max()
    return _line_means(((S - lo) / (hi - lo)).astype(f32), L, True, (10,))


def _delta_axis0(X, L):
    """K X along axis 0 by shifted adds (zero padding), float32."""
    n = X.shape[0]
    c, h = (L - 1) // 2, L // 2
    pad = np.zeros((n + L,) + X.shape[1:], dtype=f32)
    pad[L - 1 - c:L - 1 - c + n] = X                       # pad[r + L - 1 - c] = X[r]
    out = np.zeros(X.shape, dtype=f32)
    for k in range(L):                                      # row t takes X[t + c - k]
        sl = pad[L - 1 - k:L - 1 - k + n]
        if k < h:
            out += sl
        else:
            out -= sl
    out *= f32(2.0 / L)
    return out


def _band_norms(A, L):
    n = A.shape[0]
    c, h = (L - 1) // 2, L // 2
    v = np.array([1.0] * h + [-1.0] * (L - h)) * 2.0 / L
    i = np.arange(n)
    sq = np.zeros(n)
    for k in range(L):
        m = i + c - k
        for k2 in range(L):
            m2 = i + c - k2
            ok = (m >= 0) & (m < n) & (m2 >= 0) & (m2 < n)
            sq[ok] += v[k] * v[k2] * A[m[ok], m2[ok]]
    return np.where(sq > 0, 1 / np.sqrt(np.where(sq > 0, sq, 1)), 0).astype(f32)


def numpy_delta(S, S_db, S_q, L=16):
    T = _delta_axis0(np.asarray(S, dtype=f32), L)
    num = _delta_axis0(np.ascontiguousarray(T.T), L).T
    return num * _band_norms(S_db, L)[:, None] * _band_norms(S_q, L)[None, :]


def numpy_delta_descriptors(X_db, X_q, L=16):
    A, B = _delta_axis0(X_db.astype(f32), L), _delta_axis0(X_q.astype(f32), L)
    na, nb = np.linalg.norm(A, axis=1), np.linalg.norm(B, axis=1)
    A /= np.where(na > 0, na, 1)[:, None]
    B /= np.where(nb > 0, nb, 1)[:, None]
    return A @ B.T


# ------------------------------------------------------------------------------ timing

def timed(f, repeat):
    out = f()                                    # warm: builds, caches, first-touch
    best = (float("inf"), 0.0)
    for _ in range(repeat):
        c, t = cpu_seconds(), time.perf_counter()
        out = f()
        w = time.perf_counter() - t
        if w < best[0]:
            best = (w, cpu_seconds() - c)
    return best, out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="2133x2253")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--d", type=int, default=256, help="descriptor length for delta_descriptors")
    ap.add_argument("--device", default=None)
    ap.add_argument("--precision", action="store_true",
                    help="also Delta's error against the float64 reference for offset descriptors")
    args = ap.parse_args()

    from gen import make_inputs
    import prcl
    from prcl import baselines
    from prcl.device import get_handle

    h = get_handle(args.device)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} logical cores; numpy {np.__version__}")
    print(f"device: {h.description}")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for size in args.sizes.split(","):
        M, N = (int(x) for x in size.lower().split("x")) if "x" in size else (int(size),) * 2
        S, S_db, S_q, _ = make_inputs(M, N)
        rng = np.random.default_rng(1)
        X_db = rng.standard_normal((M, args.d)).astype(f32)
        X_q = rng.standard_normal((N, args.d)).astype(f32)
        cases = [
            ("seqslam/centred", lambda: baselines.seqslam(S, device=h.device, trajectory="centred"),
             lambda: numpy_seqslam(S)),
            ("seqslam (openseqslam; numpy: the float64 reference)",
             lambda: baselines.seqslam(S, device=h.device),
             lambda: baselines.seqslam(S, backend="numpy")),
            ("delta", lambda: baselines.delta(S, S_db, S_q, device=h.device),
             lambda: numpy_delta(S, S_db, S_q)),
            (f"delta_descriptors (d={args.d})", lambda: baselines.delta_descriptors(X_db, X_q, device=h.device),
             lambda: numpy_delta_descriptors(X_db, X_q)),
            ("diagonal", lambda: baselines.diagonal(S, device=h.device), lambda: numpy_diagonal(S)),
            ("seqconv (existing, for scale)", lambda: prcl.seqconv(S, device=h.device),
             lambda: _line_means(S, 11, False)),
        ]
        print(f"\n{M} x {N}, best of {args.repeat} warm calls (wall; process CPU of that call)\n")
        print("| baseline | prcl s | prcl CPU s | numpy s | numpy CPU s | numpy / prcl | max abs diff |")
        print("|---|---|---|---|---|---|---|")
        for name, fp, fn in cases:
            (wp, cp), a = timed(fp, args.repeat)
            (wn, cn), b = timed(fn, args.repeat)
            diff = float(np.abs(a.astype(np.float64) - b).max())
            print(f"| {name} | {wp:.3f} | {cp:.3f} | {wn:.3f} | {cn:.3f} | {wn / wp:.1f}x | {diff:.1e} |",
                  flush=True)
        if args.precision:
            precision(M, N, args.d, h)
    print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def precision(M, N, d, h):
    """Delta's max abs error vs the float64 reference, unit descriptors + offset."""
    from prcl import baselines, reference
    print(f"\nDelta, {M} x {N}, d = {d}: max abs error against the float64 reference "
          "(unit descriptors plus an offset)\n")
    print("| offset | delta (S, S_db, S_q) | delta_descriptors | plain float32 numpy (dots) |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(2)
    walk = np.cumsum(rng.standard_normal((M + N, d)), axis=0)
    for off in (0.0, 1.0, 10.0):
        X = walk + 3.0 * rng.standard_normal(walk.shape)
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        X_db, X_q = X[:M] + off, X[M:][::-1] + off
        want = reference.delta_descriptors(X_db, X_q)
        S, S_db, S_q = X_db @ X_q.T, X_db @ X_db.T, X_q @ X_q.T
        errs = [np.abs(f().astype(np.float64) - want).max() for f in (
            lambda: baselines.delta(S, S_db, S_q, device=h.device),
            lambda: baselines.delta_descriptors(X_db, X_q, device=h.device),
            lambda: numpy_delta(S, S_db, S_q))]
        print(f"| {off:g} | " + " | ".join(f"{e:.1e}" for e in errs) + " |", flush=True)


if __name__ == "__main__":
    main()
