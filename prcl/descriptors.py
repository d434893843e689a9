"""Descriptor-space entry point: ICM from database / query descriptors.

Rows are L2-normalised; S = X_db X_q^T, S_db = X_db X_db^T, S_q = X_q X_q^T; then exactly
SPEC.md, i.e. the result equals prcl.optimize(S, S_db, S_q, ...) within float32 tolerance.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .validate import as_matrix, min_max_finite


def l2_normalize_rows(X, name: str) -> np.ndarray:
    X = as_matrix(X, name)
    min_max_finite(X, name)
    X = np.asarray(X, dtype=np.float32)
    norms = np.linalg.norm(X.astype(np.float64), axis=1)
    zero = np.flatnonzero(norms == 0)
    if zero.size:
        raise InputError(f"{name} has {zero.size} all-zero descriptor row(s) (first: row {zero[0]}); "
                         "they cannot be L2-normalised")
    return (X / norms[:, None]).astype(np.float32)


def similarities(X_db, X_q):
    """(S, S_db, S_q) of L2-normalised descriptors, float32 (dense, O(M N d + M^2 d + N^2 d))."""
    A = l2_normalize_rows(X_db, "X_db")
    B = l2_normalize_rows(X_q, "X_q")
    if A.shape[1] != B.shape[1]:
        raise InputError(f"X_db and X_q must have the same descriptor length, got {A.shape[1]} "
                         f"and {B.shape[1]}")
    return A @ B.T, A @ A.T, B @ B.T


def optimize_descriptors(X_db, X_q, **kwargs):
    """prcl.optimize on the similarities of the descriptors X_db (M x d) and X_q (N x d)."""
    from .optimize import optimize
    S, S_db, S_q = similarities(X_db, X_q)
    return optimize(S, S_db, S_q, **kwargs)
