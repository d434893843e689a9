"""SeqSLAM (Milford & Wyeth 2012; SPEC 7): OpenSeqSLAM's local contrast enhancement along the
database axis, then SeqConv's line search on -DD."""
from __future__ import annotations

import numpy as np

from ..params import SEQSLAM_R, _count, _seq_length
from ..reference import baselines as reference
from ..validate import as_matrix, check_backend, min_max_finite, normalization
from .contrast import device_input, minmax, read_matrix, seq_affine, zscore


KERNEL_FILE = "baselines.cl"
BACKENDS = ("opencl", "numpy")


# ------------------------------------------------------------------------------ checks


# ------------------------------------------------------------------------------ Delta on the host


# ------------------------------------------------------------------------------ device steps


# ------------------------------------------------------------------------------ the baselines

def seqslam(S, L: int = 11, R: int = SEQSLAM_R, causal: bool = False, device=None,
            backend: str = "opencl") -> np.ndarray:
    """SeqSLAM (SPEC 7): D = 1 - norm(S); per column, DD = (D - mean) / std over the rows
    i - R//2 .. i + R//2 (cut at the borders; 0 where the std is 0), DD - min DD; then
    -min over slopes of the mean of DD along SeqConv's lines (L odd, centred; ``causal``
    as in SeqConv). Returns float32 M x N, higher = more similar."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    causal = bool(causal)
    L = _seq_length(L, causal)
    R = _count("R", R)
    lo, scale = normalization(S, "S", True, purpose="SeqSLAM (D = 1 - norm(S))")
    if backend == "numpy":
        return reference.seqslam(S, L, R, causal).astype(np.float32)
    M, N = S.shape
    h, X = device_input(S, device, lo, scale)
    Z = None
    try:
        Z = zscore(h, X, M, N, R)
        _, zmax = minmax(h, Z, M * N)
        seq_affine(h, Z, X, M, N, L, causal, lo=zmax)     # SeqConv(-DD) = SeqConv(Z) - max Z
        return read_matrix(h, X, M, N)
    finally:
        for b in (X, Z):
            if b is not None:
                b.release()


