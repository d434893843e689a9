"""The float64 reference of the sequence baselines (SPEC.md section 7) and of ICM's enhanced
inputs (enhance=)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..params import SEQSLAM_R
from ..seqlines import openseqslam_offsets
from .icm import normalize, seq_lines, seqconv


def window_zscore(D, R: int = 10) -> np.ndarray:
    """SPEC 7, SeqSLAM step 2 before the global shift: per column j,
    (D_ij - mean) / std over rows max(0, i - R//2) .. min(M - 1, i + R//2) (sample std,
    ddof = 1); 0 where that std is 0 or the window has one row. For odd R the half window is
    R // 2 (R rows). "std is 0" is decided exactly (every value of the window equal): np.std
    of a constant float64 window is not always exactly 0 (its mean rounds)."""
    D = np.asarray(D, dtype=np.float64)
    M, N = D.shape
    h = R // 2
    Z = np.zeros((M, N))
    for i in range(M):
        lo, hi = max(0, i - h), min(M - 1, i + h)
        v = D[lo:hi + 1]                          # up to R + 1 rows, cut at the borders
        if v.shape[0] < 2:
            continue                              # one row: 0
        constant = np.all(v == v[0], axis=0)      # std 0
        mean = v.mean(axis=0)
        std = np.where(constant, 1.0, v.std(axis=0, ddof=1))
        Z[i] = np.where(constant, 0.0, (D[i] - mean) / std)
    return Z


def contrast_enhance(S, R: int = 10) -> np.ndarray:
    """SPEC 7, SeqSLAM steps 1-2: D = 1 - norm(S); DD = the local z-score of D along the
    database axis (:func:`window_zscore`); then DD - min(DD)."""
    DD = window_zscore(1.0 - normalize(S, "S"), R)
    return DD - DD.min()


TRAJECTORIES = ("openseqslam", "centred")


def seqslam_centred(S, L: int = 11, R: int = 10, causal: bool = False) -> np.ndarray:
    """SPEC 7, trajectory="centred": -min over slopes of the MEAN of DD along the line
    (section 3 geometry)."""
    DD = contrast_enhance(S, R)
    sums, counts = seq_lines(DD, L, causal)
    return -(sums / counts).min(axis=0)


def openseqslam_scores(DD, L: int = 11) -> np.ndarray:
    """OpenSeqSLAM's per-cell scores (doFindMatches.m), M x N float64: for query j (window
    j - ds/2 .. j + ds/2) and start row s, min over slopes of the SUM of DD at rows
    s + floor(k v), k = 0..ds (+inf where a line runs past the last row), reported at row
    s + ds/2; NaN where the original reports nothing (the first / last ds/2 queries, the first
    ds/2 rows). Summed k = 0..ds in order, as the original's sum; vectorised over s only."""
    DD = np.asarray(DD, dtype=np.float64)
    M, N = DD.shape
    ds, drow = openseqslam_offsets(L)
    half = ds // 2
    out = np.full((M, N), np.nan)
    starts = np.arange(max(M - half, 0))         # start rows whose report row exists
    for j in range(half, N - half):
        best = np.full(starts.shape, np.inf)
        for off in drow:
            fits = starts + off[-1] <= M - 1
            s = starts[fits]
            total = np.zeros(s.shape)
            for k in range(ds + 1):
                total = total + DD[s + off[k], j - half + k]
            best[fits] = np.minimum(best[fits], total)
        out[starts + half, j] = best
    return out


def fill_unscored(score) -> np.ndarray:
    """SPEC 7: -score where the original scored a cell (finite), the minimum of those over the
    rest; all 0 where it scored none (fewer than L queries, or too few rows)."""
    out = -np.asarray(score, dtype=np.float64)
    ok = np.isfinite(out)
    out[~ok] = out[ok].min() if ok.any() else 0.0
    return out


def seqslam(S, L: int = 11, R: int = 10, causal: bool = False,
            trajectory: str = "openseqslam") -> np.ndarray:
    """SPEC 7's SeqSLAM: trajectory="openseqslam" (the default: the original's scores, borders
    and unscored cells) or "centred" (SeqConv's lines on -DD)."""
    if trajectory == "centred":
        return seqslam_centred(S, L, R, causal)
    if trajectory != "openseqslam":
        raise InputError(f"trajectory must be one of {', '.join(TRAJECTORIES)}, got "
                         f"{trajectory!r}")
    if causal:
        raise InputError("causal=True is for trajectory='centred' only (OpenSeqSLAM's window "
                         "is centred)")
    return fill_unscored(openseqslam_scores(contrast_enhance(S, R), L))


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
        return normalize(seqslam_centred(S, L, R, causal), "seqslam(S)")
    raise InputError(f"enhance must be 'contrast' or 'seqslam', got {enhance!r}")
