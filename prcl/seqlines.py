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


def openseqslam_offsets(L: int = 11, slopes_tenths=SLOPES_TENTHS):
    """OpenSeqSLAM's trajectories (SPEC 7, ``trajectory="openseqslam"``): (ds, drow) with
    ds = L - 1 rounded up to even and drow[s, k] = floor(k * v_s) for k = 0..ds, exact on the
    rational v = p / 10. The line of start row s at query window j - ds/2 .. j + ds/2 samples
    rows s + drow[., k] at queries j - ds/2 + k."""
    ds = (L - 1) + (L - 1) % 2
    drow = np.array([[(p * k) // 10 for k in range(ds + 1)] for p in slopes_tenths],
                    dtype=np.int32)
    return ds, drow


def openseqslam_defines(L: int, slopes=SLOPES_TENTHS) -> dict:
    """-D constants of kernels/contrast.cl's prcl_openseq: ds and the floor offset table."""
    ds, drow = openseqslam_offsets(L, tuple(slopes))
    return {"PRCL_OSEQ_DS": ds, "PRCL_OSEQ_SLOPES": len(slopes),
            "PRCL_OSEQ_DROW": "{" + ",".join(str(int(v)) for v in drow.ravel()) + "}"}
