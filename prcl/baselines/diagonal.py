"""The Diagonal (SPEC 7; ABLE's sequence matching, SPEC 10): the mean of norm(S) along the
slope-1 diagonal over the trailing L frames."""
from __future__ import annotations

import numpy as np

from ..params import _count
from ..reference import baselines as reference
from ..validate import as_matrix, check_backend, normalization
from .contrast import device_input, new_matrix, read_matrix, seq_affine


#: The Diagonal baseline's single slope, in tenths (v = 1.0).
DIAGONAL_SLOPES = (10,)


def diagonal(S, L: int = 11, device=None, backend: str = "opencl") -> np.ndarray:
    """Diagonal (SPEC 7): the mean of norm(S) along the slope-1 diagonal over the trailing L
    frames (SeqConv with the single slope 1.0, causal; any L >= 1). float32 M x N."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    L = _count("L", L)
    lo, scale = normalization(S, "S", True, purpose="Diagonal")
    if backend == "numpy":
        return reference.diagonal(S, L).astype(np.float32)
    M, N = S.shape
    h, X = device_input(S, device, lo, scale)
    out = None
    try:
        out = new_matrix(h, M, N)
        seq_affine(h, X, out, M, N, L, True, DIAGONAL_SLOPES)
        return read_matrix(h, out, M, N)
    finally:
        for b in (X, out):
            if b is not None:
                b.release()
