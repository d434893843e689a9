"""Real-looking benchmark inputs: cosine similarities of descriptor sequences with revisits.

A route is a sequence of places; every place has a latent descriptor that drifts smoothly
along the route (neighbouring places look alike). The database drives the route once, with
one loop that revisits an earlier stretch (so S_db has an off-diagonal band); the query drives
it again under changed appearance (a global drift plus per-image noise), with stretches taken
in another order, a revisit, and a detour through places the database never saw. The result
has the structure ICM works on: diagonal-ish bands of high similarity in S, loops in S_db and
S_q, and noise everywhere else. Deterministic for a given (M, N, seed).
"""
from __future__ import annotations

import numpy as np

DIM = 256


def _latent(n_places, rng, smooth=0.9):
    """Place descriptors that drift along the route (AR(1) walk), unit-normalised later."""
    out = np.empty((n_places, DIM), dtype=np.float64)
    x = rng.standard_normal(DIM)
    for k in range(n_places):
        x = smooth * x + np.sqrt(1 - smooth ** 2) * rng.standard_normal(DIM)
        out[k] = x
    return out


def _unit(X):
    X = np.asarray(X, dtype=np.float64)
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def routes(M, N, rng):
    """Place indices visited by the database (M) and the query (N) traversals."""
    n_places = M + N // 4 + 16
    # database: places 0..M-1 in order, but one stretch of ~M/8 images revisits earlier places
    db = np.arange(M)
    L = max(2, M // 8)
    a = M // 2
    if a + L <= M:
        db[a:a + L] = np.arange(M // 8, M // 8 + L)
    # query: three stretches of the route in a shuffled order, a revisit, and a detour to new places
    q = []
    cuts = np.linspace(0, M, 4).astype(int)
    for s in (1, 0, 2):
        q.extend(range(cuts[s], cuts[s + 1]))
    q = np.array(q)
    q = np.resize(q, N).copy()                       # wrap around: more revisits when N > M
    d0, dl = N // 3, max(1, N // 10)
    q[d0:d0 + dl] = M + np.arange(dl) % (n_places - M)   # the detour: never seen by the database
    r0, rl = (2 * N) // 3, max(1, N // 12)
    if r0 + rl <= N:
        q[r0:r0 + rl] = q[max(0, r0 - 3 * rl):max(0, r0 - 3 * rl) + rl]   # revisit a recent stretch
    return db, q, n_places


def make_descriptors(M, N, seed=0):
    """(X_db, X_q, db, q): the unit descriptors (float32, M x DIM and N x DIM) make_inputs'
    matrices are the dot products of, and each image's place."""
    rng = np.random.default_rng(seed)
    db, q, n_places = routes(M, N, rng)
    places = _latent(n_places, rng)
    drift = rng.standard_normal(DIM)                         # appearance change of the query run
    Xdb = _unit(places[db] + 0.6 * rng.standard_normal((M, DIM)))
    Xq = _unit(places[q] + 0.8 * drift[None, :] + 0.9 * rng.standard_normal((N, DIM)))
    return Xdb.astype(np.float32), Xq.astype(np.float32), db, q


def make_inputs(M, N, seed=0, dtype=np.float32):
    """(S, S_db, S_q) as float32: S is M x N (rows = database), S_db M x M, S_q N x N."""
    Xdb32, Xq32, db, q = make_descriptors(M, N, seed)
    S = (Xdb32 @ Xq32.T).astype(dtype, copy=False)
    S_db = (Xdb32 @ Xdb32.T).astype(dtype, copy=False)
    S_q = (Xq32 @ Xq32.T).astype(dtype, copy=False)
    gt = (db[:, None] == q[None, :])
    return S, S_db, S_q, gt


if __name__ == "__main__":   # a quick look at what it makes
    S, S_db, S_q, gt = make_inputs(500, 520)
    print("S", S.shape, S.min(), S.max(), "mean on GT", S[gt].mean(), "off GT", S[~gt].mean())
    print("queries with a true match:", int(gt.any(axis=0).sum()), "of", gt.shape[1])


# ------------------------------------------------------------------------------ route kinds
#: Generated routes of the kinds issue 26 designs the defaults on (beside make_inputs' "loops"):
#: "shift": the scale bars' route (an AR(1) walk; the queries are the route shifted by 3 plus
#: noise and an appearance drift); "rowbias": Nordland-like (database and queries drive the
#: route once in order; stretches of database images share a component with every query, so
#: those rows are similar to everything: per-place row bias); "daynight": Gardens-Point-like
#: (a lateral shift blends each query's place with the next, and the light changes along the
#: query run: a per-query appearance drift and noise level, so columns differ in scale).
KINDS = ("loops", "shift", "rowbias", "daynight")


def _smooth_walk(n, rng, smooth=0.95):
    """A scalar AR(1) walk of n steps with unit variance."""
    out = np.empty(n)
    x = rng.standard_normal()
    for k in range(n):
        x = smooth * x + np.sqrt(1 - smooth ** 2) * rng.standard_normal()
        out[k] = x
    return out


def route_descriptors(M, N, kind="shift", seed=0, d=DIM, noise=1.0):
    """(X_db, X_q, GThard, GTsoft) of one generated route of the given kind (KINDS): float32
    unit descriptors (M x d, N x d) and bool M x N ground truth (hard: the same place; soft:
    places at most 2 apart); noise scales the queries' noise. Deterministic for (M, N, kind,
    seed, d, noise)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    if kind == "loops":
        db, q, n_places = routes(M, N, rng)
    else:
        off = 3 if kind == "shift" else int(rng.integers(0, 4))
        n_places = max(M, N + off) + 2
        db = np.arange(M)
        q = (np.arange(N) + off) % M
    places = np.empty((n_places, d))
    x = rng.standard_normal(d)
    for k in range(n_places):
        x = 0.9 * x + np.sqrt(1 - 0.81) * rng.standard_normal(d)
        places[k] = x
    drift = rng.standard_normal(d)
    if kind in ("loops", "shift"):
        Xdb = places[db] + 0.6 * rng.standard_normal((M, d))
        Xq = places[q] + 0.8 * drift[None, :] + 0.9 * noise * rng.standard_normal((N, d))
    elif kind == "rowbias":
        b = np.maximum(_smooth_walk(M, rng), 0.0) ** 2            # stretches of biased rows
        Xdb = places[db] + 0.6 * rng.standard_normal((M, d)) + 1.2 * b[:, None] * drift[None, :]
        Xq = places[q] + 0.8 * drift[None, :] + 0.9 * noise * rng.standard_normal((N, d))
    else:                                                          # daynight
        light = 1.0 / (1.0 + np.exp(-3.0 * _smooth_walk(N, rng, 0.98)))   # 0 day .. 1 night
        nxt = np.minimum(q + 1, n_places - 1)
        view = 0.65 * places[q] + 0.35 * places[nxt]                       # lateral shift
        Xdb = places[db] + 0.5 * rng.standard_normal((M, d))
        Xq = (view + (0.4 + 1.2 * light)[:, None] * drift[None, :]
              + noise * (0.6 + 0.9 * light)[:, None] * rng.standard_normal((N, d)))
    gap = np.abs(db[:, None] - q[None, :])
    return (_unit(Xdb).astype(np.float32), _unit(Xq).astype(np.float32), gap == 0, gap <= 2)


def route_inputs(M, N, kind="shift", seed=0, noise=1.0):
    """(S, S_db, S_q, GThard, GTsoft) of route_descriptors' route (float32 cosine similarities)."""
    Xdb, Xq, hard, soft = route_descriptors(M, N, kind, seed, noise=noise)
    return Xdb @ Xq.T, Xdb @ Xdb.T, Xq @ Xq.T, hard, soft
