"""The sequence baselines of SPEC.md section 7 on the device, one module each: seqslam,
delta, diagonal (ABLE, SPEC 10), with SeqSLAM's contrast enhancement in contrast.

- :func:`seqslam`: SeqSLAM (Milford & Wyeth 2012): OpenSeqSLAM's local contrast enhancement
  along the database axis, then ``trajectory="openseqslam"`` (default: the original's
  start-anchored floor-rounded lines, the SUM of DD, its borders; kernels/contrast.cl
  prcl_openseq) or ``"centred"`` (SeqConv's line search on -DD, the mean, -min over slopes);
- :func:`delta` / :func:`delta_descriptors`: Delta descriptors (Garg et al. 2020) from the raw
  dot-product matrices S, S_db, S_q, or from the descriptors;
- :func:`diagonal`: the mean of norm(S) along the slope-1 diagonal over the trailing L frames.
- SPEC 10, host algorithms (numpy / heapq, no kernels): :func:`able` (= diagonal), :func:`opr`
  / :class:`OPR` and :func:`vpr` / :class:`VPR` (graph searches, batch and online), :func:`mcn`
  (the minicolumn network on descriptors).

Each returns a float32 M x N matrix, higher = more similar, so SPEC 6's metric applies.
``backend="numpy"`` runs the float64 reference (prcl.reference.baselines) instead of the kernels.

How the device computes them (never an M x M or N x N matrix, every pass O(M N window)):
- the contrast enhancement writes Z = -DD (before DD's global shift, which only moves the
  result by a constant: SeqConv(-DD) = SeqConv(Z) - max Z, norm(-DD) = norm(Z)), one
  work-item per entry over its window of up to R + 1 rows; min / max are a device reduction;
- SeqSLAM's line search and the Diagonal are SeqConv's line kernel (kernels/seqconv.cl with
  the exact offset table, prcl.seqconv.seq_defines; the Diagonal with the single slope 1.0,
  causal) through an affine map;
- Delta's K S K^T is two 1-D passes: the row pass K_db S on the host in float64 (prefix sums
  in row blocks, O(M N), :func:`delta_rows`), each row's mean subtracted before the single
  rounding to float32, then the column pass on the device fused with the cosine (the exact
  term mean_i (K_q 1)_u added back); the norms in float64 on the host from the band of
  S_db / S_q within L - 1 of the diagonal (O(M L^2), :func:`delta_sq_norms`). Dot products
  of descriptors that are not centred are large, nearly equal sums: K S K^T of S rounded to
  float32 lost up to 0.14 in the cosines for descriptors with an offset of 10 (see
  tests/test_baselines.py::test_delta_keeps_its_precision_for_offset_and_stationary_descriptors).
:func:`delta_descriptors` applies the same float64 row pass to the descriptors
(O((M + N) d)); the cosine similarities of the M x d and N x d results (an M x N x d product)
are computed by the host BLAS in float32, as in prcl's descriptor mode (no kernel runs).
"""
from __future__ import annotations

from ..params import SEQSLAM_R
from ..validate import BACKENDS
from .delta import delta, delta_descriptors, delta_rows, delta_sq_norms
from .diagonal import DIAGONAL_SLOPES, diagonal
from .seqslam import seqslam
from .able import able
from .opr import OPR, opr
from .vpr import VPR, vpr
from .mcn import mcn

__all__ = ["seqslam", "delta", "delta_descriptors", "diagonal", "SEQSLAM_R", "BACKENDS",
           "able", "opr", "OPR", "vpr", "VPR", "mcn"]
