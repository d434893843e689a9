"""SeqConv on the device (kernels/seqconv.cl): the standalone sequence method and the line
geometry constants the ICM update shares with it."""
from __future__ import annotations

import numpy as np

from ..device import get_handle
from ..errors import InputError
from ..memory import device_matrix, empty_matrix
from ..params import make_params
from ..reference import icm as reference
from ..seqlines import seq_defines
from ..validate import as_matrix, min_max_finite


KERNEL_FILE = "seqconv.cl"


def seqconv(S, L: int = 11, causal: bool = False, backend: str = "opencl", device=None,
            target: str = "mean") -> np.ndarray:
    """Standalone SeqConv (SPEC 3): max over slopes of the mean of the in-range line samples.

    ``target="sum"`` gives SeqSum, the ICM target. S is used as given (no normalisation).
    Returns an M x N float32 matrix.
    """

    S = as_matrix(S, "S")
    make_params(L=L)                          # checks L
    if target not in ("mean", "sum"):
        raise InputError(f"target must be 'mean' or 'sum', got {target!r}")
    min_max_finite(S, "S")
    if backend == "numpy":
        f = reference.seqconv if target == "mean" else reference.seq_sum
        return f(S, L, causal).astype(np.float32)
    if backend != "opencl":
        raise InputError(f"backend must be 'opencl' or 'numpy', got {backend!r}")

    h = get_handle(device)
    cl = h.cl
    M, N = S.shape
    P = device_matrix(h, S)          # converted block by block into the buffer
    out = empty_matrix(h, M, N)
    try:
        kern = h.launcher(KERNEL_FILE, "prcl_seqconv", seq_defines(L, target == "mean", causal), "iibb")
        kern((N, M), M, N, P, out)
        res = np.empty(M * N, dtype=np.float32)
        cl.enqueue_copy(h.queue, res, out)
        return res.reshape(M, N)
    finally:
        for b in (P, out):
            b.release()
