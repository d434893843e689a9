"""The float64 reference of dense ICM (SPEC.md sections 1-4): normalisation, SeqConv's lines,
one synchronous update, and the stepper the shared host loop (prcl.icm.loop) drives."""
from __future__ import annotations

import numpy as np

from ..errors import DivergenceError, InputError
from ..params import DIVERGENCE_THRESHOLD, Params, backoff, resolve
from ..seqlines import line_offsets


def normalize(X, name: str = "matrix") -> np.ndarray:
    """SPEC 1: global min-max over the whole matrix, diagonal included."""
    X = np.asarray(X, dtype=np.float64)
    lo, hi = X.min(), X.max()
    if hi == lo:
        raise InputError(f"{name} is constant (every value is {lo:g}): it cannot be min-max normalised")
    return (X - lo) / (hi - lo)


def seq_lines(P: np.ndarray, L: int = 11, causal: bool = False):
    """For every node and slope, the sum and the count of the in-range samples on its line.

    Returns (sums, counts), each of shape (n_slopes, M, N).
    """
    P = np.asarray(P, dtype=np.float64)
    M, N = P.shape
    dcol, drow = line_offsets(L, causal)
    sums = np.zeros((drow.shape[0], M, N))
    counts = np.zeros((drow.shape[0], M, N))
    rows = np.arange(M)[:, None]
    cols = np.arange(N)[None, :]
    for s in range(drow.shape[0]):
        for t in range(dcol.shape[0]):
            r = rows + drow[s, t]
            c = cols + dcol[t]
            inside = (r >= 0) & (r < M) & (c >= 0) & (c < N)   # border: the line is truncated
            vals = P[np.clip(r, 0, M - 1), np.clip(c, 0, N - 1)]
            sums[s] += np.where(inside, vals, 0.0)
            counts[s] += inside
    return sums, counts


def seq_sum(P, L: int = 11, causal: bool = False) -> np.ndarray:
    """SPEC 3: max over slopes of the SUM of the in-range samples (the ICM target)."""
    sums, _ = seq_lines(P, L, causal)
    return sums.max(axis=0)


def seqconv(P, L: int = 11, causal: bool = False) -> np.ndarray:
    """SPEC 3: max over slopes of the MEAN of the in-range samples (standalone SeqConv)."""
    sums, counts = seq_lines(P, L, causal)
    return (sums / counts).max(axis=0)


def icm_step(P, S_hat, D=None, Q=None, params: Params | None = None, *, w_seq=None,
             **overrides) -> np.ndarray:
    """SPEC 2: one synchronous ICM update s_ij = -b / (2a) computed from the previous iterate P.

    D, Q are the normalised intra-set matrices (or None); ``params`` / ``overrides`` as in
    prcl.optimize; ``w_seq`` is the sequence weight of this step (default params.w_seq; the
    host loop passes its backed-off weight): the seq factor is used where params.seq and
    w_seq > 0. The `min` branch is decided by P itself, so feeding the float32 iterate of
    another backend reproduces its decisions exactly.
    """
    p = resolve(params, overrides)
    w_seq = p.w_seq if w_seq is None else w_seq
    method, L, causal = p.method, p.L, p.causal
    w_loop_db, w_excl_db, w_loop_q, w_excl_q = p.w_loop_db, p.w_excl_db, p.w_loop_q, p.w_excl_q
    P = np.asarray(P, dtype=np.float64)
    S_hat = np.asarray(S_hat, dtype=np.float64)
    M, N = P.shape
    a = np.ones((M, N))                 # prior: a_f = 1
    b = -2.0 * S_hat                    #        b_f = -2 s_hat
    if D is not None:
        D0 = np.array(D, dtype=np.float64)
        np.fill_diagonal(D0, 0.0)       # sums over k != i
        off = 1.0 - np.eye(M)           # 1 for k != i
        c = w_loop_db / (M - 1)
        a += c * D0.sum(axis=1)[:, None]
        b += -2.0 * c * (D0 @ P)
        e = w_excl_db / (M - 1)
        W = (1.0 - np.asarray(D, dtype=np.float64)) * off      # (1 - D_ik), k != i
        if method == "mul":
            a += e * (W @ P ** 2)
        else:
            for j in range(N):
                # greater[i, k] = p_ij < p_kj  (strict: ties add nothing)
                greater = P[:, j][:, None] < P[:, j][None, :]
                a[:, j] += e * (W * greater).sum(axis=1)
    if Q is not None:
        Q0 = np.array(Q, dtype=np.float64)
        np.fill_diagonal(Q0, 0.0)       # sums over l != j
        off = 1.0 - np.eye(N)
        c = w_loop_q / (N - 1)
        a += c * Q0.sum(axis=1)[None, :]                       # sum_l Q_jl
        b += -2.0 * c * (P @ Q0.T)                             # sum_l Q_jl p_il
        e = w_excl_q / (N - 1)
        W = (1.0 - np.asarray(Q, dtype=np.float64)) * off      # (1 - Q_jl), l != j
        if method == "mul":
            a += e * (P ** 2 @ W.T)
        else:
            for i in range(M):
                # greater[j, l] = p_ij < p_il
                greater = P[i, :][:, None] < P[i, :][None, :]
                a[i, :] += e * (W * greater).sum(axis=1)
    if p.seq and w_seq > 0:
        target = seq_sum(P, L, causal) if p.seq_target == "sum" else seqconv(P, L, causal)
        a += w_seq
        b += -2.0 * w_seq * target
    return -b / (2.0 * a)


class ReferenceStepper:
    """The numpy backend behind the shared host loop (prcl.optimize.run_icm)."""

    name = "numpy (float64 reference)"

    def __init__(self, S_hat, D, Q, params):
        self.S_hat = np.asarray(S_hat, dtype=np.float64)
        self.D, self.Q, self.params = D, Q, params
        self.P = self.S_hat
        self.S = self.H = None

    def reset(self):
        self.P = self.S_hat
        self.H = None

    def step(self, w_seq: float) -> float:
        self.S = icm_step(self.P, self.S_hat, self.D, self.Q, self.params, w_seq=w_seq)
        with np.errstate(invalid="ignore"):
            return float(np.max(np.abs(self.S - self.P)))

    def commit(self):
        self.H, self.P = self.P, self.S

    def extrapolate(self, omega: float):
        """accelerate=True (prcl/accelerate.py): next iterate omega S + (1 - omega) H, H the
        iterate before P."""
        self.H, self.P = self.P, omega * self.S + (1.0 - omega) * self.H

    def get_state(self):
        """(small values, arrays) of a checkpoint: P and H (accelerate's iterate before P)."""
        return {}, {k: v for k, v in (("P", self.P), ("H", self.H)) if v is not None}

    def set_state(self, small, arrays):
        self.P = np.array(arrays["P"], dtype=np.float64)
        self.H = np.array(arrays["H"], dtype=np.float64) if "H" in arrays else None

    def result(self) -> np.ndarray:
        return self.P.astype(np.float32)

    def close(self):
        pass


# --- SPEC 7: sequence baselines ---
# Straight from SPEC.md section 7, in float64, written for clarity (explicit windows, the
# explicit K matrix); prcl/baselines.py computes the same on the device (Delta partly on the
# host in float64).


# --- SPEC 8: online operation ---
# The online protocol of prcl/online.py in float64, written for clarity: explicit windows,
# explicit loops over the active columns. backend="numpy" of prcl.Online / online_replay runs
# it; the tests hold the OpenCL path to it.



