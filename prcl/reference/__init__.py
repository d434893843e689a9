"""The float64 numpy reference of everything prcl computes (SPEC.md), split as the engines
are: icm (sections 1-4), baselines (section 7), online (section 8). Every OpenCL path is
tested against it; it imports nothing but numpy and prcl's base layer."""
from .baselines import (contrast_enhance, delta, delta_descriptors, delta_filter, delta_matrix,
                        diagonal, enhanced, seqslam, window_zscore)
from .graph import GraphResult, graph_search, opr, vpr
from .icm import ReferenceStepper, icm_step, normalize, seq_lines, seq_sum, seqconv
from .mcn import MCNParams, mcn
from .online import OnlineReference, local_zscore, online_line_offsets

__all__ = ["normalize", "seq_lines", "seq_sum", "seqconv", "icm_step", "ReferenceStepper",
           "window_zscore", "contrast_enhance", "seqslam", "delta_filter", "delta_matrix", "delta",
           "delta_descriptors", "diagonal", "enhanced", "online_line_offsets", "local_zscore",
           "OnlineReference", "graph_search", "GraphResult", "opr", "vpr", "mcn", "MCNParams"]
