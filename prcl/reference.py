"""SPEC.md in plain float64 numpy: the oracle for the tests and the fallback without OpenCL.

Written for clarity, not speed: every formula is the one in SPEC.md, term by term.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .seqlines import line_offsets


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


def icm_step(P, S_hat, D=None, Q=None, *, method="mul", w_loop_db=1.0, w_excl_db=20.0,
             w_loop_q=1.0, w_excl_q=20.0, w_seq=0.0, seq=True, seq_target="sum",
             causal=False, L=11) -> np.ndarray:
    """SPEC 2: one synchronous ICM update s_ij = -b / (2a) computed from the previous iterate P.

    D, Q are the normalised intra-set matrices (or None). The `min` branch is decided by P
    itself, so feeding the float32 iterate of another backend reproduces its decisions exactly.
    """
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
    if seq:
        target = seq_sum(P, L, causal) if seq_target == "sum" else seqconv(P, L, causal)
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
        p = self.params
        self.S = icm_step(self.P, self.S_hat, self.D, self.Q, method=p.method,
                          w_loop_db=p.w_loop_db, w_excl_db=p.w_excl_db, w_loop_q=p.w_loop_q,
                          w_excl_q=p.w_excl_q, w_seq=w_seq, seq=p.seq and w_seq > 0,
                          seq_target=p.seq_target, causal=p.causal, L=p.L)
        with np.errstate(invalid="ignore"):
            return float(np.max(np.abs(self.S - self.P)))

    def commit(self):
        self.H, self.P = self.P, self.S

    def extrapolate(self, omega: float):
        """accelerate=True (prcl/accelerate.py): next iterate omega S + (1 - omega) H, H the
        iterate before P."""
        self.H, self.P = self.P, omega * self.S + (1.0 - omega) * self.H

    def result(self) -> np.ndarray:
        return self.P.astype(np.float32)

    def close(self):
        pass


# --- SPEC 7: sequence baselines ---
# Straight from SPEC.md section 7, in float64, written for clarity (explicit windows, the
# explicit K matrix); prcl/baselines.py computes the same on the device.


def contrast_enhance(S, R: int = 10) -> np.ndarray:
    """SPEC 7, SeqSLAM steps 1-2: D = 1 - norm(S); per column, DD_ij = (D_ij - mean) / std
    over rows max(0, i - R//2) .. min(M - 1, i + R//2) (sample std, ddof = 1); DD_ij = 0 where
    that std is 0 or the window has one row; then DD - min(DD). For odd R the half window is
    R // 2 (R rows). "std is 0" is decided exactly (every value of the window equal): np.std
    of a constant float64 window is not always exactly 0 (its mean rounds)."""
    D = 1.0 - normalize(S, "S")
    M, N = D.shape
    h = R // 2
    DD = np.zeros((M, N))
    for i in range(M):
        lo, hi = max(0, i - h), min(M - 1, i + h)
        v = D[lo:hi + 1]                          # up to R + 1 rows, cut at the borders
        if v.shape[0] < 2:
            continue                              # one row: DD = 0
        constant = np.all(v == v[0], axis=0)      # std 0
        mean = v.mean(axis=0)
        std = np.where(constant, 1.0, v.std(axis=0, ddof=1))
        DD[i] = np.where(constant, 0.0, (D[i] - mean) / std)
    return DD - DD.min()


def seqslam(S, L: int = 11, R: int = 10, causal: bool = False) -> np.ndarray:
    """SPEC 7: -min over slopes of the MEAN of DD along the line (section 3 geometry)."""
    DD = contrast_enhance(S, R)
    sums, counts = seq_lines(DD, L, causal)
    return -(sums / counts).min(axis=0)


def delta_filter(L: int = 16) -> np.ndarray:
    """SPEC 7: v = [+2/L] * (L // 2) + [-2/L] * (L - L // 2)."""
    return np.array([2.0 / L] * (L // 2) + [-2.0 / L] * (L - L // 2))


def delta_matrix(n: int, L: int = 16) -> np.ndarray:
    """SPEC 7: the n x n matrix K with K[t, m] = v[t + (L - 1) // 2 - m] where that index is
    in 0..L-1, else 0: K x = np.convolve(x, v, "same") for n >= L. For L > n np.convolve's
    "same" returns L values (the longer length); K keeps n (rows t = 0..n-1 of the same
    formula), which is what SPEC 7's definition of K gives."""
    v = delta_filter(L)
    k = np.arange(n)[:, None] + (L - 1) // 2 - np.arange(n)[None, :]
    inside = (k >= 0) & (k < L)
    return np.where(inside, v[np.clip(k, 0, L - 1)], 0.0)


def _cosine(num, sq_db, sq_q) -> np.ndarray:
    """num_ij / (|a_i| |b_j|), 0 where a norm is 0 (a squared norm <= 0)."""
    inv_db = np.where(sq_db > 0, 1.0 / np.sqrt(np.maximum(sq_db, 1e-300)), 0.0)
    inv_q = np.where(sq_q > 0, 1.0 / np.sqrt(np.maximum(sq_q, 1e-300)), 0.0)
    return num * inv_db[:, None] * inv_q[None, :]


def delta(S, S_db, S_q, L: int = 16) -> np.ndarray:
    """SPEC 7, Delta descriptors from raw dot products S = X_db X_q^T, S_db = X_db X_db^T,
    S_q = X_q X_q^T: num = K_db S K_q^T, |Delta_db,i|^2 = (K_db S_db K_db^T)_ii,
    |Delta_q,j|^2 = (K_q S_q K_q^T)_jj, cosine (0 where a norm is 0)."""
    S = np.asarray(S, dtype=np.float64)
    M, N = S.shape
    K_db, K_q = delta_matrix(M, L), delta_matrix(N, L)
    num = K_db @ S @ K_q.T
    sq_db = np.diag(K_db @ np.asarray(S_db, dtype=np.float64) @ K_db.T)
    sq_q = np.diag(K_q @ np.asarray(S_q, dtype=np.float64) @ K_q.T)
    return _cosine(num, sq_db, sq_q)


def delta_descriptors(X_db, X_q, L: int = 16) -> np.ndarray:
    """SPEC 7, Delta descriptors from the descriptors: cosine similarity of K X_db and K X_q."""
    X_db, X_q = np.asarray(X_db, dtype=np.float64), np.asarray(X_q, dtype=np.float64)
    A = delta_matrix(X_db.shape[0], L) @ X_db
    B = delta_matrix(X_q.shape[0], L) @ X_q
    return _cosine(A @ B.T, np.sum(A * A, axis=1), np.sum(B * B, axis=1))


def diagonal(S, L: int = 11) -> np.ndarray:
    """SPEC 7: the mean of norm(S) along the slope-1 diagonal over the trailing L frames,
    P[i + d, j + d] for d = -(L-1) .. 0, samples outside the matrix dropped."""
    P = normalize(S, "S")
    M, N = P.shape
    sums, counts = np.zeros((M, N)), np.zeros((M, N))
    for d in range(-(L - 1), 1):
        k = -d                                    # nodes i >= k, j >= k see P[i - k, j - k]
        if k >= M or k >= N:
            continue
        sums[k:, k:] += P[:M - k, :N - k]
        counts[k:, k:] += 1
    return sums / counts


def enhanced(S, enhance, L: int = 11, causal: bool = False, R: int = 10) -> np.ndarray:
    """SPEC 7: S_hat of ICM with enhance="contrast" (norm(-DD)) or "seqslam" (norm(seqslam(S)))."""
    if enhance == "contrast":
        return normalize(-contrast_enhance(S, R), "S after contrast enhancement (-DD)")
    if enhance == "seqslam":
        return normalize(seqslam(S, L, R, causal), "seqslam(S)")
    raise InputError(f"enhance must be 'contrast' or 'seqslam', got {enhance!r}")
