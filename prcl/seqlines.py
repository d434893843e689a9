"""SeqConv line geometry (SPEC.md section 3), computed once on the host in exact integers.

Both the numpy reference and the OpenCL kernels take their sample positions from
:func:`line_offsets`; no other code computes o(v, d).
"""
from __future__ import annotations

import numpy as np

from .params import SLOPES_TENTHS


def round_half_away(numerator: int, denominator: int) -> int:
    """round(numerator / denominator) with halves away from zero, in exact integer arithmetic."""
    q, r = divmod(abs(numerator), denominator)
    if 2 * r >= denominator:
        q += 1
    return q if numerator >= 0 else -q


def line_offsets(L: int = 11, causal: bool = False, slopes_tenths=SLOPES_TENTHS):
    """Return (dcol, drow): dcol[t] is the query offset d of sample t (length L) and
    drow[s, t] = o(v_s, d_t) = round_half_away_from_zero(v_s * d_t) the database offset.

    Centred: d in -h..h with h = L // 2. Causal: d in -(L-1)..0.
    """
    if causal:
        d = np.arange(-(L - 1), 1, dtype=np.int64)
    else:
        h = L // 2
        d = np.arange(-h, h + 1, dtype=np.int64)
    drow = np.array([[round_half_away(p * int(dd), 10) for dd in d] for p in slopes_tenths],
                    dtype=np.int32)
    return d.astype(np.int32), drow


def seq_defines(L: int, mean: bool, causal: bool, slopes=SLOPES_TENTHS) -> dict:
    """-D constants of kernels/seqconv.cl: the exact offset table of prcl.seqlines, baked in
    (slopes as integer tenths; the Diagonal baseline uses (10,))."""
    dcol, drow = line_offsets(L, causal, tuple(slopes))
    table = lambda a: "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"
    return {"PRCL_SEQ_LEN": L, "PRCL_SEQ_SLOPES": len(slopes), "PRCL_SEQ_MEAN": int(mean),
            "PRCL_SEQ_DROW": table(drow), "PRCL_SEQ_DCOL": table(dcol),
            "PRCL_SEQ_RMIN": int(drow.min()), "PRCL_SEQ_RMAX": int(drow.max()),
            "PRCL_SEQ_CMIN": int(dcol.min()), "PRCL_SEQ_CMAX": int(dcol.max())}
