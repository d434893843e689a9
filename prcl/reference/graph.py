"""The float64 reference of SPEC.md section 10's graph searches: OPR (Vysotska & Stachniss
2016, PRBonn/online_place_recognition) and VPR (Vysotska & Stachniss 2017,
PRBonn/vpr_relocalization: OPR plus a hash-vote relocalization).

Written to be obviously SPEC 10, not fast, so that prcl.baselines.opr / vpr (a heap, one dict
of nodes, the path mean from acc) can be tested path for path against it:
- the frontier is a plain list, scanned for its least (acc, query, row) at every pop;
- the mean cost of best's path is the sum of c walked along the path from the source (in the
  path's order, so it is the same float as acc(best)), divided by best.j + 1 as SPEC 10 says;
- "lost" walks the last 5 nodes of best's path; the result walks the path back to query 0;
- the hash vote loops over database images and bits.

Nodes are (j, i) = (query, row); the source is (-1, 0), so "the old best's row" at query 0 is 0.

One piece is shared with the fast version, because it is a choice of arithmetic and must be
bit-identical on both sides: :func:`idf_weights` (ln(M / n_b), rounded to a multiple of 2^-k
with k chosen so that every sum of the weights is exact in float64; a vote is then independent
of the summation order -- a BLAS product or this loop -- and equal bit sets score equally).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .icm import normalize

#: SPEC 10's defaults: fan-out F, expansion rate e, non-match cost h; the lost window; the
#: hash vote's acceptance fraction; the cost floor.
OPR_F, OPR_E, OPR_H = 5, 0.7, 3.7
LOST_WINDOW = 5
VOTE_FRACTION = 0.7
COST_FLOOR = 1e-9

SOURCE = (-1, 0)


@dataclass
class GraphResult:
    """What the reference reports. ``scores``: SPEC 10's M x N matrix (float64). ``path_rows``:
    for each query the row of best's path node after the last query (-1 where the path has
    none); ``path_match``: that node's c <= h. ``online_rows`` / ``online_match``: best's row
    at the arrival of each query (-1 where best was not at that query), and whether c <= h.
    ``lost``: the queries that were relocalized (VPR)."""
    scores: np.ndarray
    path_rows: np.ndarray
    path_match: np.ndarray
    online_rows: np.ndarray
    online_match: np.ndarray
    lost: list


def node_costs(S_hat) -> np.ndarray:
    """SPEC 10: c = 1 / ŝ, +inf where ŝ < 1e-9."""
    S_hat = np.asarray(S_hat, dtype=np.float64)
    C = np.full(S_hat.shape, np.inf)
    ok = S_hat >= COST_FLOOR
    C[ok] = 1.0 / S_hat[ok]
    return C


def descriptor_bits(X) -> np.ndarray:
    """SPEC 10's hash bits, one descriptor at a time: bit b of x is
    floor((x_b - min x) / (max x - min x) * 255) >= 127; a constant descriptor has no bits."""
    X = np.asarray(X, dtype=np.float64)
    B = np.zeros(X.shape, dtype=bool)
    for r in range(X.shape[0]):
        x = [float(v) for v in X[r]]
        lo, hi = min(x), max(x)
        if hi == lo:
            continue
        for b, v in enumerate(x):
            B[r, b] = math.floor((v - lo) / (hi - lo) * 255) >= 127
    return B


def idf_weights(counts, M: int) -> np.ndarray:
    """ln(M / n_b) for each bit b (0 where no database image has the bit: it never votes),
    rounded to a multiple of q = 2^-k, k = 51 - ceil(log2(sum + 1)): every partial sum of the
    weights is then an integer multiple of q below 2^53 q, exact in float64, whatever the order.
    (The quantum is ~1e-12 for d = 256, M = 2133.) Shared by the reference and the fast VPR."""
    n = np.asarray(counts, dtype=np.float64)
    w = np.zeros(n.shape)
    nz = n > 0
    w[nz] = np.log(float(M) / n[nz])
    total = float(w.sum())
    k = 51 - math.ceil(math.log2(total + 1.0))
    q = math.ldexp(1.0, -k)
    return np.round(w / q) * q


def hash_candidates(B_db, idf, q_bits, fallback_row: int) -> list:
    """SPEC 10's hash vote for one query (bits q_bits): database image r scores the sum of idf_b
    over the query's set bits b that r has set; the candidates are the images sharing at least
    one set bit with the query whose score is >= min + 0.7 (max - min) over those images; none
    sharing: [fallback_row]. Rows ascending."""
    M, d = B_db.shape
    score, shares = [0.0] * M, [False] * M
    for r in range(M):
        for b in range(d):
            if q_bits[b] and B_db[r, b]:
                shares[r] = True
                score[r] += float(idf[b])
    voters = [r for r in range(M) if shares[r]]
    if not voters:
        return [fallback_row]
    lo = min(score[r] for r in voters)
    hi = max(score[r] for r in voters)
    threshold = lo + VOTE_FRACTION * (hi - lo)
    return [r for r in voters if score[r] >= threshold]


def graph_search(S, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H, X_db=None,
                 X_q=None) -> GraphResult:
    """OPR (SPEC 10) on ŝ = norm(S); with descriptors X_db (M x d), X_q (N x d) VPR (OPR plus
    SPEC 10's relocalization). Plain lists and explicit path walks throughout."""
    S_hat = normalize(S, "S")
    M, N = S_hat.shape
    C = node_costs(S_hat)
    vpr = X_db is not None
    if vpr:
        B_db = descriptor_bits(X_db)
        B_q = descriptor_bits(X_q)
        counts = [sum(1 for r in range(M) if B_db[r, b]) for b in range(B_db.shape[1])]
        idf = idf_weights(counts, M)

    def cost(node):
        j, i = node
        return float(C[i, j])

    acc = {SOURCE: 0.0}
    parent = {SOURCE: None}
    frontier = [SOURCE]
    best = SOURCE

    def path_of(node):
        """best's path from the source's child to node, in the path's order."""
        out = []
        while node != SOURCE:
            out.append(node)
            node = parent[node]
        return out[::-1]

    def mean_cost():
        total = 0.0
        for node in path_of(best):
            total = total + cost(node)
        return total / (best[0] + 1)

    def worth(x):
        if x == SOURCE or x == best:
            return True
        d = best[0] - x[0]
        term = 0.0 if d == 0 else d * mean_cost() * e
        return acc[x] + term < acc[best]

    def children(x):
        j, i = x
        if x == SOURCE:
            return [(0, r) for r in range(M)]
        return [(j + 1, r) for r in range(max(0, i - F), min(M - 1, i + F) + 1)]

    def is_lost(j):
        if j == 0:
            return True
        last = path_of(best)[-LOST_WINDOW:]
        return len(last) == LOST_WINDOW and all(cost(n) > h for n in last)

    online_rows, online_match, lost = [], [], []
    for j in range(N):
        if vpr and is_lost(j):
            lost.append(j)
            old = best
            rows = hash_candidates(B_db, idf, B_q[j], old[1])
            # SPEC 10: the frontier cleared; only the candidate of least c (ties: lower row)
            # becomes a child (of the old best), is pushed, and is best
            best = min(((j, r) for r in rows), key=lambda n: (cost(n), n[1]))
            parent[best] = old
            acc[best] = acc[old] + cost(best)
            frontier = [best]
        else:
            while frontier:
                x = min(frontier, key=lambda n: (acc[n], n[0], n[1]))
                frontier.remove(x)
                if not worth(x):
                    continue
                kids = children(x)
                for k in kids:
                    if k not in acc:
                        acc[k] = acc[x] + cost(k)
                        parent[k] = x
                        frontier.append(k)
                p = min(kids, key=lambda n: (cost(n), n[1]))
                if p[0] > best[0] or (p[0] == best[0] and acc[p] <= acc[best]):
                    best = p
                if x[0] == j - 1:
                    break
        if best[0] == j:
            online_rows.append(best[1])
            online_match.append(cost(best) <= h)
        else:
            online_rows.append(-1)
            online_match.append(False)

    lo = S_hat.min()
    scores = np.full((M, N), lo)
    path_rows = np.full(N, -1, dtype=np.int64)
    path_match = np.zeros(N, dtype=bool)
    for node in path_of(best):
        j, i = node
        path_rows[j] = i
        path_match[j] = cost(node) <= h
        if path_match[j]:
            scores[i, j] = S_hat[i, j]
    return GraphResult(scores, path_rows, path_match, np.array(online_rows, dtype=np.int64),
                       np.array(online_match, dtype=bool), lost)


def opr(S, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H) -> np.ndarray:
    """SPEC 10's OPR score matrix (float64): best's path matches hold ŝ, the rest min(ŝ)."""
    return graph_search(S, F, e, h).scores


def vpr(S, X_db, X_q, F: int = OPR_F, e: float = OPR_E, h: float = OPR_H) -> np.ndarray:
    """SPEC 10's VPR score matrix (float64): OPR plus the hash-vote relocalization."""
    return graph_search(S, F, e, h, X_db=X_db, X_q=X_q).scores
