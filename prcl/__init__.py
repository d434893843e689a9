"""prcl: robust visual place recognition by ICM graph optimization, in portable OpenCL.

Schubert, Neubert, Protzel: "Fast and Memory Efficient Graph Optimization via ICM for Visual
Place Recognition", RSS 2021. SPEC.md (shipped with the sources) fixes every number.
"""
from .errors import (BuildError, DeviceError, DeviceMemoryError, DivergenceError, InputError,
                     PrclError)
from .device import devices
from .params import Params
from .icm import Result, optimize, optimize_descriptors, seqconv
from .online import Online, OnlineResult, online_replay
from . import baselines
from .eval import metrics
from .eval.sparse import SparseResult
from . import ann
from .ann import CandidateLists

__version__ = "0.1.0"

__all__ = ["Params", "optimize", "optimize_descriptors", "seqconv", "Online", "OnlineResult", "online_replay", "devices", "metrics", "Result", "SparseResult", "PrclError", "InputError",
           "DeviceError", "BuildError", "DeviceMemoryError", "DivergenceError", "__version__"]
__all__ += ["ann", "CandidateLists"]
