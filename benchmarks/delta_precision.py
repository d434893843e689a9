"""Delta's precision on data whose dot products are large, nearly equal sums.

    python3 benchmarks/delta_precision.py

For each case: max abs error of prcl.baselines.delta (from S, S_db, S_q) and of
delta_descriptors against the float64 reference (prcl.reference.delta), the share of queries
whose top-1 database image is worse than the reference's best by more than 1e-6, and the
entries that came out 0 where the reference is not (a norm rounded to <= 0). Cases: Nordland's
packaged pixel descriptors L2-normalised plus an offset of 0 / 1 / 10; near-stationary frames
(x0 + 1e-3 noise, d = 64); a smooth random walk (d = 6, d = 32 + 10); an integrated random
walk + 1; x0 + a slow drift + 1e-4 noise. L = 16. To see the first version's numbers, run it
with that version of prcl first on sys.path (e.g. a `git archive` of commit 7943a8e).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(1, str(Path(__file__).resolve().parent.parent))

from prcl import baselines, reference  # noqa: E402
from prcl.io import packaged_path  # noqa: E402


def unit(X):
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def cases():
    z = np.load(packaged_path("nordland357_spring__winter"))
    D_db, D_q = unit(z["D_db"].astype(np.float64)), unit(z["D_q"].astype(np.float64))
    for off in (0, 1, 10):
        yield f"nordland + {off}", D_db + off, D_q + off
    rng = np.random.default_rng(0)
    x0 = unit(rng.standard_normal((1, 64)))[0]
    yield "x0 + 1e-3 noise", x0 + 1e-3 * rng.standard_normal((300, 64)), x0 + 1e-3 * rng.standard_normal((280, 64))
    w = np.cumsum(rng.standard_normal((600, 6)), 0) * 0.3 + 2
    yield "walk d=6", w[:300] + 0.2 * rng.standard_normal((300, 6)), w[::-1][:280] + 0.2 * rng.standard_normal((280, 6))
    rng = np.random.default_rng(1)
    w = np.cumsum(rng.standard_normal((1200, 32)), 0) * 0.05
    yield "smooth walk + 10", w[:500] + 10, w[::-1][:450] + 10
    w2 = np.cumsum(np.cumsum(rng.standard_normal((1200, 32)), 0), 0) * 1e-3
    yield "integrated walk + 1", w2[:500] + 1, w2[::-1][:450] + 1
    x0 = rng.standard_normal(64)
    drift = np.linspace(0, 1e-2, 400)[:, None] * rng.standard_normal(64)
    yield ("x0 + drift + 1e-4 noise", x0 + drift + 1e-4 * rng.standard_normal((400, 64)),
           x0 + drift[::-1][:350] + 1e-4 * rng.standard_normal((350, 64)))


def main():
    print(f"prcl from {Path(baselines.__file__).parent}")
    print("| data | M x N x d | delta: max err | top-1 worse | false 0 | delta_descriptors: max err | top-1 worse |")
    print("|---|---|---|---|---|---|---|")
    for name, X_db, X_q in cases():
        S, S_db, S_q = X_db @ X_q.T, X_db @ X_db.T, X_q @ X_q.T
        ref = reference.delta(S, S_db, S_q, 16)
        a = baselines.delta(S, S_db, S_q)
        b = baselines.delta_descriptors(X_db, X_q)
        cols = np.arange(ref.shape[1])
        worse = lambda g: 100 * np.mean(ref.max(0) - ref[g.argmax(0), cols] > 1e-6)
        print(f"| {name} | {X_db.shape[0]} x {X_q.shape[0]} x {X_db.shape[1]} | "
              f"{np.abs(a - ref).max():.1e} | {worse(a):.2f} % | {int(np.sum((a == 0) & (ref != 0)))} | "
              f"{np.abs(b - ref).max():.1e} | {worse(b):.2f} % |", flush=True)


if __name__ == "__main__":
    main()
