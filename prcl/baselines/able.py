"""ABLE (Arroyo et al. 2015, ABLE-M; SPEC.md section 10): the concatenated descriptors of the
last L frames compared, which for real-valued unit descriptors is the mean of norm(S) along the
slope-1 diagonal over the trailing L frames -- SPEC 7's Diagonal under ABLE's name, L = 11."""
from __future__ import annotations

import numpy as np

from .diagonal import diagonal


def able(S, L: int = 11, device=None, backend: str = "opencl") -> np.ndarray:
    """ABLE (SPEC 10) = :func:`prcl.baselines.diagonal` (SPEC 7): the mean of norm(S) along
    the slope-1 diagonal over the trailing L frames. float32 M x N, higher = more similar;
    ``backend="numpy"`` runs the float64 reference. Every check is the Diagonal's."""
    return diagonal(S, L=L, device=device, backend=backend)
