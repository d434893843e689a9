"""The float64 reference of online candidate ICM (SPEC.md sections 8 and 9 together): the
protocol of :class:`prcl.reference.OnlineReference` (normalisation, window, active columns,
sweeps, warm-up, divergence, the query factors and their far field, flush) in which only each
window column's candidates are variables. Written for clarity: masked dense columns of M values
whose non-candidates hold S_hat, as prcl/reference/candidates.py does for batch.

The rule, exactly (prcl.online.candidates computes the same with low-rank sums):

- **Candidates of a column.** C_j = the K rows of largest S_hat_j united with the K rows of
  largest SeqConv(S_hat)_j (SPEC 3: the max over slopes of the *mean* of the in-range samples;
  ties to the lower row), K..2K rows. The lines are the online lines of the run
  (:func:`prcl.reference.online.online_line_offsets`: trailing with ``causal=True``, reaching
  g = min(lag, L // 2) queries ahead with ``causal=False``), on S_hat of the window columns,
  samples outside the window (older than its first column or newer than the last arrival) or
  outside 0..M-1 dropped.
- **When it is fixed.** C_j is chosen at the arrival of query j (its lines truncated at query
  j) and, with lines reaching g > 0 queries ahead (g + the start shift of
  :func:`prcl.reference.online.start_shift` for the stream's first columns), chosen once more
  at the arrival of j + g (its lines complete); then it never changes (trailing lines, g = 0,
  no shift: fixed at its arrival).
  One or two choices per arrival (each one O(55 M) SeqConv column), not g + 1; up to L // 2 + 1
  at the arrivals where the shifted lines of the stream's first columns complete. A node that
  leaves C_j returns to S_hat; a node that joins starts from S_hat. g <= lag, so an answered
  column's set is fixed.
- **Frozen nodes.** Every non-candidate node of a window column holds S_hat_ij (in the current
  units: after the range widens it is S_hat again, not the mapped value) and enters every sum
  and every line with it; the candidates of the columns that are not active hold their last
  iterate, as in the dense online mode.
- **Update.** A candidate node of an active column follows the dense online update (SPEC 2
  database side, the window query side with its far field, the online lines), except for
  `min` (SPEC 9): a non-candidate node k of column j, or a non-candidate (i, l) of another
  window column, adds nothing to the comparison sums. delta = max over the candidates.
- **Answer.** Column j at the arrival of j + lag: its candidates' values; where the dense
  column is returned the non-candidates hold the lowest candidate value of that column
  (SPEC 9's dense form, column-local: the lowest stored value of the whole online matrix is
  not known when a column is answered). With K >= M every node is a candidate: the dense
  online mode exactly.
"""
from __future__ import annotations

import numpy as np

from .online import OnlineReference, calibrate_answer, line_best


def top_k(v: np.ndarray, K: int) -> np.ndarray:
    """The K rows of largest v (ties to the lower row), ascending."""
    v = np.asarray(v, dtype=np.float64)
    order = np.argsort(-v, kind="stable")
    return np.sort(order[:min(K, v.size)])


def online_seqconv(shat_cols, j: int, dcol, drow) -> np.ndarray:
    """SeqConv (line means, max over slopes) of window column j from the window's S_hat columns
    (oldest first), with the online line offsets dcol (query offsets) and drow (slopes x
    offsets); samples outside the window or 0..M-1 are dropped."""
    return line_best(shat_cols, j, dcol, drow, mean=True)


def select(shat_cols, j: int, K: int, dcol, drow) -> np.ndarray:
    """C_j: the union of the top-K rows of S_hat_j and of SeqConv(S_hat)_j, ascending."""
    a = top_k(shat_cols[j], K)
    b = top_k(online_seqconv(shat_cols, j, dcol, drow), K)
    return np.union1d(a, b)


def chosen_at(t: int, n: int, lead) -> list:
    """The window columns (of n, the newest is query t) whose candidate set is chosen at this
    arrival: the newest, and each column c whose lines reach lead(a) > 0 queries ahead (a its
    query index, lead = g + its start shift) and are complete now (t - a == lead(a))."""
    out = {n - 1}
    for c in range(n - 1):
        a = t - n + 1 + c
        d = lead(a)
        if d > 0 and t - a == d:
            out.add(c)
    return sorted(out)


def fill_answer(col: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The dense answer of a column: candidates' values, the lowest of them elsewhere."""
    out = np.array(col, dtype=np.float64)
    if not mask.all():
        out[~mask] = out[mask].min()
    return out


class OnlineCandidateReference(OnlineReference):
    """The rule of the module docstring in float64: ``OnlineCandidateReference(D, params,
    plan, K)`` (D the normalised S_db, M x M, or None). ``masks`` holds each window column's
    candidate mask (oldest first); ``answer_rows`` the candidate rows of the answers given by
    the last add() / flush()."""

    def __init__(self, D, params, plan, K: int, **kw):
        super().__init__(D, params, plan, **kw)
        self.Kc = int(K)
        self.g = 0 if params.causal else min(plan.lag, params.L // 2)
        self.masks = []
        self.answer_rows = []

    # the window's bookkeeping around the base protocol
    def add(self, s, s_q=None):
        out = super().add(s, s_q)
        if out is not None:
            j = len(self.P) - 1 - self.lag
            m = self.masks[j]
            self.answer_rows = [np.flatnonzero(m)]
            return calibrate_answer(fill_answer(self.P[j], m), self.plan.calibrate)
        self.answer_rows = []
        return None

    def flush(self):
        k = min(self.lag, self.t + 1)
        cols = range(len(self.P) - k, len(self.P))
        self.answer_rows = [np.flatnonzero(self.masks[c]) for c in cols]
        return [calibrate_answer(fill_answer(self.P[c], self.masks[c]), self.plan.calibrate)
                for c in cols]

    def _optimise(self):
        n = len(self.P)
        M = self.P[0].shape[0]
        # the window moved: the new column joined (and the oldest left) in the base add()
        self.masks.append(np.zeros(M, dtype=bool))
        if len(self.masks) > n:
            self.masks.pop(0)
        S_hat = [self.s_norm(r) for r in self.raw]
        for c in range(n):                          # non-candidates hold S_hat (current units)
            m = self.masks[c]
            self.P[c] = np.where(m, self.P[c], S_hat[c])
        for c in self._chosen(n):                   # columns whose set is chosen now
            rows = select(S_hat, c, self.Kc, *self._lines(c, n))
            m = np.zeros(M, dtype=bool)
            m[rows] = True
            self.P[c] = np.where(m & self.masks[c], self.P[c], S_hat[c])
            self.masks[c] = m
        super()._optimise()

    def _lead(self, a: int) -> int:
        """How far ahead the lines of query a reach: g, + its start shift."""
        return self.g + self._shift(a)

    def _chosen(self, n: int) -> list:
        return chosen_at(self.t, n, self._lead)

    def _sweep(self, Pw, Q, act, w, S_hat):
        """The dense online update of the active columns with SPEC 9's `min` exception; the
        non-candidates keep S_hat."""
        return super()._sweep(Pw, Q, act, w, S_hat, masks=self.masks)
