"""SeqConv on the device (kernels/seqconv.cl): the standalone sequence method and the line
geometry constants the ICM update shares with it."""
from __future__ import annotations

import numpy as np

from .params import SLOPES_TENTHS
from .seqlines import line_offsets

KERNEL_FILE = "seqconv.cl"


def seq_defines(L: int, mean: bool, causal: bool, slopes=SLOPES_TENTHS) -> dict:
    """-D constants of kernels/seqconv.cl: the exact offset table of prcl.seqlines, baked in
    (slopes as integer tenths; the Diagonal baseline uses (10,))."""
    dcol, drow = line_offsets(L, causal, tuple(slopes))
    table = lambda a: "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"
    return {"PRCL_SEQ_LEN": L, "PRCL_SEQ_SLOPES": len(slopes), "PRCL_SEQ_MEAN": int(mean),
            "PRCL_SEQ_DROW": table(drow), "PRCL_SEQ_DCOL": table(dcol),
            "PRCL_SEQ_RMIN": int(drow.min()), "PRCL_SEQ_RMAX": int(drow.max()),
            "PRCL_SEQ_CMIN": int(dcol.min()), "PRCL_SEQ_CMAX": int(dcol.max())}


def seqconv(S, L: int = 11, causal: bool = False, backend: str = "opencl", device=None,
            target: str = "mean") -> np.ndarray:
    """Standalone SeqConv (SPEC 3): max over slopes of the mean of the in-range line samples.

    ``target="sum"`` gives SeqSum, the ICM target. S is used as given (no normalisation).
    Returns an M x N float32 matrix.
    """
    from . import reference
    from .errors import InputError
    from .params import make_params
    from .validate import as_matrix, min_max_finite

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
    from .device import get_handle
    from .reduce import device_matrix, empty_matrix

    h = get_handle(device)
    cl = h.cl
    M, N = S.shape
    P = device_matrix(h, S)          # converted block by block into the buffer
    out = empty_matrix(h, M, N)
    try:
        kern = h.kernel([KERNEL_FILE], "prcl_seqconv", seq_defines(L, target == "mean", causal))
        l0 = h.local_size(kern, 64)
        kern(h.queue, (-(-N // l0) * l0, M), (l0, 1), np.int32(M), np.int32(N), P, out)
        res = np.empty(M * N, dtype=np.float32)
        cl.enqueue_copy(h.queue, res, out)
        return res.reshape(M, N)
    finally:
        for b in (P, out):
            b.release()
