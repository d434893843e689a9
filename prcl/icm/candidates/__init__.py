"""Candidate (sparse) ICM, SPEC.md section 9: ``prcl.optimize(..., candidates=K)`` and
``prcl.optimize_descriptors(..., candidates=K)``. Only the candidate nodes are variables; every
other node keeps S_hat for ever, and still enters every sum and every line with it.

Never an M x N buffer. Three phases:

1. **The streaming pass** over S in column blocks (from descriptors: GEMM blocks X_db X_q[J]^T
   into a mapped device buffer; a block carries the halo columns of SeqConv's lines, its
   columns laid out on whole float8 vectors): SeqConv(T) of the block's own columns runs on the
   device (prcl_cand_seqconv: the lines' shared positions summed once) and a device scan
   (prcl_cand_topk) picks every column's K best rows of T and of SeqConv(T) (ties to the lower
   row) and T's min / max; the host keeps their union; prcl_cand_lines takes T at the
   candidates and the raw line sums through them. From descriptors the sums that are not
   low-rank ([X_db, 1]^T (T - c0)^2 and (T - c0)^2 [X_q, 1] for `mul`; with enhance= also the
   linear ones) are float32 GEMMs on the centred block (prcl_cand_square), added in float64.
   T is S, or with ``enhance=`` the column-local z-score (contrast) / its SeqConv (seqslam),
   whose global normalisation norm(T) = S_hat is an affine map with a positive scale: it
   commutes with the ranking, the line means and every sum, so one pass suffices (the affine
   map is applied afterwards). The Gram ranges (SPEC 1 on S_db, S_q) are one more blocked GEMM
   pass per side. From dense S_db / S_q (where no descriptors exist) a second pass computes the
   frozen sums with GEMM blocks (S_db S_hat[:, J], S_hat[I, :] S_q^T).
2. **Precomputed per candidate node** (float64 on the host; the per-node dot products on the
   device, prcl_cand_dots): nbase = s_hat + the loop factors' sums over all nodes at s_hat,
   dbase = 1 + the loop row sums + the `mul` exclusion sums over all nodes at s_hat, the line
   sums of s_hat for each slope, and the references of its lines to other candidates
   (prcl_cand_refs). From descriptors the full sums are low-rank:
   sum_{k != i} D_ik s_kj = (x_i . sum_k x_k s_kj - lo c_j) / s - g_i s_ij, with
   sum_k x_k s_kj = sc (G_db x_q,j - lo sum_k x_k) (G_db = X_db^T X_db) for S_hat = norm(X_db X_q^T).
3. **Each iteration** touches only the candidates (kernels/candidates.cl): y = p - s_hat,
   y2 = p^2 - s_hat^2; the database side sums over each column's candidates, the query side over
   each row's, either from stored pair weights (prcl_cand_pairs, float8 vectors: a segment of n
   nodes costs n per node; weights made on the device from descriptors, prcl_cand_pairw) or
   from the side's descriptors (prcl_cand_lowrank: ~4 d per node, two reads of its descriptor;
   `min` keeps each segment sorted by p, insertion sort from the last order). The query side
   is split where rows are very unequal (hub rows: a database image among thousands of
   queries' candidates): pairs for rows of <= n_max candidates, descriptors for the rest. Then
   the update with the lines (23 distinct positions for L = 11, loaded once) and delta = max
   over the candidates. Work per iteration O(sum_j n_j^2 + sum_i min(r_i^2, 4 d r_i) + 55 nnz).

The float64 reference is prcl/reference/candidates.py (masked dense); backend="numpy" runs it.

The subpackage, one job a module: api (the entry points), problem (Problem and SideData),
stream (the streaming pass), dense_inputs and descriptor_inputs (the two builds of a Problem),
stepper (the iterations' buffers and launches), defines (the kernels' line tables).
"""
# the private names are re-exported for prcl.icm.indexed, which runs its problems through them
from .api import (_check_params, _device_run, _reference_run, _saved_problem, _sparse_result,
                  optimize_candidates, optimize_descriptors_candidates, run_problem)
from .defines import KERNEL_FILE, line_defines, line_positions, shared_lines
from .dense_inputs import build_dense
from .descriptor_inputs import (MOMENT_KINDS, PAIR_BYTES, SIDE_KINDS, _descriptor_side,
                                _split_side, build_descriptors, gram_range, tensor_cheaper)
from .problem import Problem, SideData, _side_used
from .stepper import CandidateStepper, check_stepper_memory, stepper_bytes
from .stream import _lists_rows, _union

__all__ = ["CandidateStepper", "KERNEL_FILE", "MOMENT_KINDS", "PAIR_BYTES", "Problem", "SIDE_KINDS",
           "SideData", "build_dense", "build_descriptors", "check_stepper_memory", "gram_range",
           "line_defines", "line_positions", "optimize_candidates", "optimize_descriptors_candidates",
           "run_problem", "shared_lines", "stepper_bytes", "tensor_cheaper"]
