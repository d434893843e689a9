"""The reference of MCN (SPEC.md section 10; Neubert, Schubert, Protzel, "A neurologically
inspired sequence processing model for mobile robot place recognition", RA-L 4(4) 2019): the
minicolumn network of prcl.baselines.mcn written as plain loops over columns, cells and
winner pairs, for small problems; prcl.baselines.mcn is tested against it output for output.
Every rule and choice is listed in prcl.baselines.mcn's docstring.

Shared with the fast version, because it is the same arithmetic and must be bit-identical:
the random projection matrix (:func:`projection_matrix`, the generator's first draw) and the
projection product (:func:`project`: X @ P on the whole descriptor matrix, so BLAS sums in the
same order on both sides). Every later random draw is made by each implementation itself, in
the order the docstring fixes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MCNParams:
    """MCN's parameters (RA-L 2019, as in prcl.baselines.mcn)."""
    n_proj: int = 4096              # sLSBH: projected dimensions (2 * n_proj bits)
    sparsity: float = 0.25          # sLSBH: the fraction of largest / of smallest set
    n_cells: int = 32               # cells per minicolumn
    n_con: int = 200                # feed-forward connections per minicolumn
    min_col_activity: float = 0.75  # a column is active above this fraction of active inputs
    n_col_per_pattern: int = 50     # at least this many active columns while learning
    k_active: int = 100             # at most this many (the k most active)
    p_add_con: float = 0.05         # probability of an additional prediction connection


def projection_matrix(rng, d: int, n_proj: int) -> np.ndarray:
    """sLSBH's random projection: d x n_proj standard normal, each column of unit length."""
    P = rng.standard_normal((d, n_proj))
    P /= np.linalg.norm(P, axis=0, keepdims=True)
    return P


def project(X, P) -> np.ndarray:
    """X @ P in float64 (the whole descriptor matrix at once)."""
    return np.asarray(X, dtype=np.float64) @ P


def n_set(params: MCNParams) -> int:
    """Bits set in each half of an sLSBH code: round(sparsity * n_proj), at least 1."""
    return max(1, int(round(params.sparsity * params.n_proj)))


def slsbh(Y, params: MCNParams) -> np.ndarray:
    """sLSBH of projected descriptors Y (rows): bit k of the first half for the n largest
    values, bit n_proj + k of the second half for the n smallest (ties: the lower index)."""
    Y = np.asarray(Y, dtype=np.float64)
    n = n_set(params)
    B = np.zeros((Y.shape[0], 2 * Y.shape[1]), dtype=bool)
    for r in range(Y.shape[0]):
        y = [float(v) for v in Y[r]]
        idx = list(range(len(y)))
        for k in sorted(idx, key=lambda t: (-y[t], t))[:n]:
            B[r, k] = True
        for k in sorted(idx, key=lambda t: (y[t], t))[:n]:
            B[r, len(y) + k] = True
    return B


class ReferenceMCN:
    """The network, one step at a time (see prcl.baselines.mcn for the rules)."""

    def __init__(self, params: MCNParams, rng):
        self.p, self.rng = params, rng
        self.FF = []            # per column: its n_con input indices (with repeats)
        self.conn = []          # per cell c * n_cells + k: the cells it predicts (a list)
        self.P = set()          # predicted cells (for the next step)
        self.winners = []

    def reset_context(self):
        self.P, self.winners = set(), []

    def _activate(self, cell, P):
        for t in self.conn[cell]:
            P.add(t)

    def step(self, sdr, learn: bool) -> set:
        p, nc, rng = self.p, self.p.n_cells, self.rng
        prev_winners, prev_P = self.winners, self.P
        winners, P, bursted = [], set(), []
        n = len(self.FF)
        counts = [sum(1 for k in self.FF[c] if sdr[k]) for c in range(n)]
        top = sorted(range(n), key=lambda c: (-counts[c], c))[:p.k_active]
        if learn:
            active = sorted(c for c in top if counts[c] / p.n_con > p.min_col_activity)
            n_new = max(0, p.n_col_per_pattern - len(active))
            if n_new:
                nz = [k for k in range(len(sdr)) if sdr[k]]
                draws = rng.integers(0, len(nz), size=(n_new, p.n_con))
                for r in range(n_new):
                    self.FF.append([nz[int(v)] for v in draws[r]])
                    self.conn.extend([] for _ in range(nc))
                    active.append(len(self.FF) - 1)
        else:
            active = sorted(top)
        for c in active:
            predicted = [k for k in range(nc) if c * nc + k in prev_P]
            if predicted:
                for k in predicted:
                    self._activate(c * nc + k, P)
                    winners.append(c * nc + k)
                continue
            bursted.append(c)
            for k in range(nc):
                self._activate(c * nc + k, P)
            n_out = [len(self.conn[c * nc + k]) for k in range(nc)]
            if learn:
                for w in prev_winners:
                    if w // nc == c:
                        n_out[w % nc] += nc
                least = min(n_out)
                cand = [k for k in range(nc) if n_out[k] == least]
                k = cand[0] if len(cand) == 1 else cand[int(rng.integers(0, len(cand)))]
                winners.append(c * nc + k)
            else:
                used = [k for k in range(nc) if n_out[k] > 0]
                if used:
                    winners.extend(c * nc + k for k in used)
                else:
                    winners.append(c * nc + int(rng.integers(0, nc)))
        if learn:
            for pw in prev_winners:
                pcol = pw // nc
                for cw in winners:
                    if pcol == cw // nc:
                        continue
                    existing = any(cw in self.conn[pcol * nc + k] for k in range(nc))
                    if not existing or rng.random() <= p.p_add_con:
                        if cw not in self.conn[pw]:
                            self.conn[pw].append(cw)
            for c in bursted:
                for k in range(nc):
                    self._activate(c * nc + k, P)
        self.winners, self.P = winners, P
        return set(winners)


def jaccard(A, B) -> np.ndarray:
    """|a ∩ b| / |a ∪ b| for every pair of winner sets (rows: A)."""
    out = np.zeros((len(A), len(B)))
    for i, a in enumerate(A):
        for j, b in enumerate(B):
            u = len(a | b)
            out[i, j] = len(a & b) / u if u else 0.0
    return out


def mcn(X_db, X_q, seed: int = 0, params: MCNParams = MCNParams()) -> np.ndarray:
    """MCN's M x N similarity (float64): sLSBH codes, the database pass with learning, the
    query pass without (its context reset first), the Jaccard similarity of winner cells."""
    rng = np.random.default_rng(seed)
    X_db = np.asarray(X_db, dtype=np.float64)
    P = projection_matrix(rng, X_db.shape[1], params.n_proj)
    B_db = slsbh(project(X_db, P), params)
    B_q = slsbh(project(X_q, P), params)
    net = ReferenceMCN(params, rng)
    W_db = [net.step(B_db[t].tolist(), True) for t in range(B_db.shape[0])]
    net.reset_context()
    W_q = [net.step(B_q[t].tolist(), False) for t in range(B_q.shape[0])]
    return jaccard(W_db, W_q)
