"""ICM, the paper's method: the host loop (loop), the update (update), the intra-set sums
(reduce: dense S_db / S_q, blas: the host-BLAS path, lowrank: descriptor space), SeqConv
(seqconv), the dense entry point (dense: prcl.optimize) and descriptor mode (descriptors:
prcl.optimize_descriptors)."""
from .descriptors import optimize_descriptors
from .dense import optimize
from .loop import Result
from .seqconv import seqconv

__all__ = ["optimize", "optimize_descriptors", "seqconv", "Result"]
