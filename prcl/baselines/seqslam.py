"""SeqSLAM (Milford & Wyeth 2012; SPEC 7): OpenSeqSLAM's local contrast enhancement along the
database axis, then one of SPEC 7's two trajectory searches on DD: ``trajectory="openseqslam"``
(the default, the original doFindMatches.m: start-anchored floor-rounded lines, the SUM of DD,
its borders and its unscored cells) or ``"centred"`` (SeqConv's lines on -DD, prcl's stronger
variant). The device path (kernels/contrast.cl) and the float64 reference
(prcl.reference.baselines) compute both."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..params import SEQSLAM_R, _count, _seq_length
from ..reference import baselines as reference
from ..validate import as_matrix, check_backend, normalization
from .contrast import device_input, minmax, openseq, read_matrix, seq_affine, zscore

KERNEL_FILE = "contrast.cl"
BACKENDS = ("opencl", "numpy")
TRAJECTORIES = reference.TRAJECTORIES


def check_trajectory(trajectory, causal: bool) -> str:
    """trajectory one of TRAJECTORIES; causal only with "centred" (InputError otherwise)."""
    if not isinstance(trajectory, str) or trajectory not in TRAJECTORIES:
        raise InputError(f"trajectory must be one of {', '.join(TRAJECTORIES)}, got "
                         f"{trajectory!r}")
    if causal and trajectory != "centred":
        raise InputError("causal=True is for trajectory='centred' only (OpenSeqSLAM's window "
                         "is centred)")
    return trajectory


def seqslam(S, L: int = 11, R: int = SEQSLAM_R, causal: bool = False, device=None,
            backend: str = "opencl", trajectory: str = "openseqslam") -> np.ndarray:
    """SeqSLAM (SPEC 7): D = 1 - norm(S); per column, DD = (D - mean) / std over the rows
    i - R//2 .. i + R//2 (cut at the borders; 0 where the std is 0), DD - min DD; then
    ``trajectory="openseqslam"`` (default): OpenSeqSLAM's scores, -(min over slopes of the SUM
    of DD along the start-anchored lines s + floor(k v), k = 0..ds, ds = L - 1 rounded up to
    even) at row s + ds/2, the unscored cells (first / last ds/2 queries, border rows) at the
    minimum of the scored ones (all 0 where none is scored); ``"centred"``: -min over slopes of
    the mean of DD along SeqConv's lines (L odd, centred; ``causal`` as in SeqConv). Returns
    float32 M x N, higher = more similar."""
    check_backend(backend, None)
    S = as_matrix(S, "S")
    causal = bool(causal)
    trajectory = check_trajectory(trajectory, causal)
    L = _seq_length(L, causal)
    R = _count("R", R)
    lo, scale = normalization(S, "S", True, purpose="SeqSLAM (D = 1 - norm(S))")
    if backend == "numpy":
        return reference.seqslam(S, L, R, causal, trajectory).astype(np.float32)
    M, N = S.shape
    h, X = device_input(S, device, lo, scale)
    Z = None
    try:
        Z = zscore(h, X, M, N, R)
        _, zmax = minmax(h, Z, M * N)
        if trajectory == "centred":
            seq_affine(h, Z, X, M, N, L, causal, lo=zmax)   # SeqConv(-DD) = SeqConv(Z) - max Z
            return read_matrix(h, X, M, N)
        openseq(h, Z, X, M, N, L, zmax)                    # X is free after the z-score
        out = read_matrix(h, X, M, N)
        unscored = np.isinf(out)                           # SPEC 7: the min of the scored
        out[unscored] = out[~unscored].min() if not unscored.all() else 0.0
        return out
    finally:
        for b in (X, Z):
            if b is not None:
                b.release()
