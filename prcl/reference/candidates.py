"""The float64 reference of candidate ICM (SPEC.md section 9), written for clarity: a masked
dense M x N iterate in which the non-candidates stay at S_hat.

- :func:`candidate_mask`: SPEC 9's rule, the K rows of largest S_hat united with the K rows of
  largest SeqConv(S_hat) per column (ties to the lower row);
- :func:`masked_step`: SPEC 2 with the non-candidates held at S_hat (they enter every sum and
  every line with that value) and SPEC 9's exception for `min` (only candidates enter the
  comparison sums);
- :class:`CandidateReferenceStepper`: the stepper the shared host loop (prcl.icm.loop.run_icm)
  drives, delta = max over the candidates.

The candidate argument of the entry points (an int K, True for DEFAULT_K, or the caller's own
N x K' lists) is checked here (:func:`resolve_candidates`), for every backend.
"""
from __future__ import annotations

import numpy as np

from ..ann import check_lists
from ..errors import InputError
from ..params import Params
from .icm import ReferenceStepper, seq_sum, seqconv

#: K of candidates=True (chosen from the quality table of benchmarks/candidates_quality.py)
DEFAULT_K = 25


def resolve_candidates(candidates, M: int, N: int):
    """("k", K) for a count (True: DEFAULT_K; K >= M makes every node a candidate) or ("lists",
    L) for the caller's own lists: an N x K' integer array of database rows, -1 for none
    (checked: rows in 0..M-1, no row twice in a column)."""
    if candidates is True:
        return "k", DEFAULT_K
    if isinstance(candidates, (int, np.integer)) and not isinstance(candidates, (bool, np.bool_)):
        K = int(candidates)
        if K < 1:
            raise InputError(f"candidates must be a count K >= 1 (or True, or N x K' lists of "
                             f"database rows), got {K}")
        return "k", K
    if candidates is False or candidates is None or isinstance(candidates, (float, str, bytes)):
        raise InputError(f"candidates must be a count K >= 1, True (K = {DEFAULT_K}) or an N x K' "
                         f"integer array of database rows (-1 for none), got {candidates!r}")
    return "lists", check_lists(candidates, M, N)


def top_k_rows(V: np.ndarray, K: int) -> np.ndarray:
    """K x N: the K rows of largest V in every column, ties to the lower row."""
    order = np.argsort(-np.asarray(V, dtype=np.float64), axis=0, kind="stable")
    return order[:min(K, V.shape[0])]


def candidate_mask(S_hat: np.ndarray, K: int, L: int = 11, causal: bool = False) -> np.ndarray:
    """SPEC 9: M x N boolean, True where (i, j) is among the K largest S_hat of column j or the K
    largest SeqConv(S_hat) (section 3, mean of the lines) of column j, ties to the lower row."""
    S_hat = np.asarray(S_hat, dtype=np.float64)
    M, N = S_hat.shape
    mask = np.zeros((M, N), dtype=bool)
    cols = np.arange(N)[None, :]
    mask[top_k_rows(S_hat, K), cols] = True
    mask[top_k_rows(seqconv(S_hat, L, causal), K), cols] = True
    return mask


def lists_mask(lists: np.ndarray, M: int) -> np.ndarray:
    """The M x N mask of checked N x K' candidate lists (-1 entries name nothing)."""
    N = lists.shape[0]
    mask = np.zeros((M, N), dtype=bool)
    j, t = np.nonzero(lists >= 0)
    mask[lists[j, t], j] = True
    return mask


def masked_step(P, S_hat, mask, D=None, Q=None, params: Params | None = None, *,
                w_seq: float | None = None) -> np.ndarray:
    """SPEC 9: one synchronous update of the candidates (mask) from the full iterate P, whose
    non-candidates hold S_hat; returns the new full iterate (non-candidates: S_hat).

    Every sum of SPEC 2 runs over all k != i (l != j) with the dense divisors, frozen nodes
    included with their S_hat; for `min` only candidates enter the comparison sums (a frozen
    node counts as less similar than every candidate). SeqSum / SeqConv run on the full P."""
    p = Params() if params is None else params
    w_seq = p.w_seq if w_seq is None else w_seq
    P = np.asarray(P, dtype=np.float64)
    S_hat = np.asarray(S_hat, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    M, N = P.shape
    a = np.ones((M, N))
    b = -2.0 * S_hat
    if D is not None:
        D0 = np.array(D, dtype=np.float64)
        np.fill_diagonal(D0, 0.0)
        W = (1.0 - np.asarray(D, dtype=np.float64)) * (1.0 - np.eye(M))   # (1 - D_ik), k != i
        c, e = p.w_loop_db / (M - 1), p.w_excl_db / (M - 1)
        a += c * D0.sum(axis=1)[:, None]
        b += -2.0 * c * (D0 @ P)
        if p.method == "mul":
            a += e * (W @ P ** 2)
        else:
            for j in range(N):
                # greater[i, k]: candidate k of column j with p_ij < p_kj (strict)
                greater = (P[:, j][:, None] < P[:, j][None, :]) & mask[:, j][None, :]
                a[:, j] += e * (W * greater).sum(axis=1)
    if Q is not None:
        Q0 = np.array(Q, dtype=np.float64)
        np.fill_diagonal(Q0, 0.0)
        W = (1.0 - np.asarray(Q, dtype=np.float64)) * (1.0 - np.eye(N))   # (1 - Q_jl), l != j
        c, e = p.w_loop_q / (N - 1), p.w_excl_q / (N - 1)
        a += c * Q0.sum(axis=1)[None, :]
        b += -2.0 * c * (P @ Q0.T)
        if p.method == "mul":
            a += e * (P ** 2 @ W.T)
        else:
            for i in range(M):
                # greater[j, l]: candidate (i, l) with p_ij < p_il
                greater = (P[i, :][:, None] < P[i, :][None, :]) & mask[i, :][None, :]
                a[i, :] += e * (W * greater).sum(axis=1)
    if p.seq and w_seq > 0:
        target = seq_sum(P, p.L, p.causal) if p.seq_target == "sum" else seqconv(P, p.L, p.causal)
        a += w_seq
        b += -2.0 * w_seq * target
    return np.where(mask, -b / (2.0 * a), S_hat)


def sparse_arrays(mask: np.ndarray, P: np.ndarray):
    """(indptr, rows, values float32) of the masked entries of P, column by column."""
    M, N = mask.shape
    cols, rows = np.nonzero(mask.T)                  # column-major: by column, rows ascending
    indptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols, minlength=N), out=indptr[1:])
    return indptr, rows.astype(np.int64), np.asarray(P)[rows, cols].astype(np.float32)


class CandidateReferenceStepper(ReferenceStepper):
    """The float64 candidate ICM behind the shared host loop: a full M x N iterate, the
    non-candidates held at S_hat; delta = max |S - P| over the candidates (reset / commit /
    close as the dense reference's)."""

    name = "numpy (float64 reference, candidates)"

    def __init__(self, S_hat, D, Q, mask, params: Params):
        super().__init__(S_hat, D, Q, params)
        self.mask = np.asarray(mask, dtype=bool)

    def step(self, w_seq: float) -> float:
        self.S = masked_step(self.P, self.S_hat, self.mask, self.D, self.Q, self.params,
                             w_seq=w_seq)
        if not self.mask.any():
            return 0.0
        with np.errstate(invalid="ignore"):
            return float(np.max(np.abs(self.S - self.P)[self.mask]))

    def extrapolate(self, omega: float):
        """accelerate=True: the candidates' next iterate omega S + (1 - omega) H."""
        nxt = np.where(self.mask, omega * self.S + (1.0 - omega) * self.H, self.S_hat)
        self.H, self.P = self.P, nxt

    def result(self):
        """(indptr, rows, values) of the candidates' values."""
        return sparse_arrays(self.mask, self.P)
