"""The documented import path ``prcl.metrics``: an alias of :mod:`prcl.eval.metrics`, the
authors' metric (SPEC 6), so that ``import prcl.metrics`` and ``from prcl.metrics import
average_precision`` work as the docs show them. The module object is the same one
(``prcl.metrics is prcl.eval.metrics``), so a patch of one is a patch of the other."""
import sys

from .eval import metrics as _metrics

sys.modules[__name__] = _metrics
