"""The normalisation ranges of an online run (SPEC 8): how lo, hi of S_hat = (s - lo) / (hi - lo)
and of Q follow the stream (prcl.params.Plan's s_range / q_range / s_adapt; the float64
reference keeps its own copy, prcl/reference/online.py's _RunningRange)."""
from __future__ import annotations

import numpy as np

from ..params import ROBUST_K


class Range:
    """Min-max normalisation of the raw values: fixed, or the min / max of the values of the
    first ``until`` updates (None: of every update), each update counting with its k-th
    smallest and k-th largest value. scale 1 while the range is one value."""

    def __init__(self, fixed=None, until=None, k=1):
        self.fixed, self.until, self.k, self.n = fixed, until, k, 0
        self.lo, self.hi = (None, None) if fixed is None else fixed

    def update(self, values) -> bool:
        """Take in one update's values; True where the range changed (never when fixed)."""
        if self.fixed is not None or len(values) == 0:
            return False
        self.n += 1
        if self.until is not None and self.n > self.until:
            return False
        k = min(self.k, len(values))
        if k == 1:
            vmin, vmax = float(np.min(values)), float(np.max(values))
        else:
            part = np.partition(values, (k - 1, len(values) - k))
            vmin, vmax = float(part[k - 1]), float(part[len(values) - k])
        lo = vmin if self.lo is None else min(self.lo, vmin)
        hi = vmax if self.hi is None else max(self.hi, vmax)
        changed = (lo, hi) != (self.lo, self.hi)
        self.lo, self.hi = lo, hi
        return changed

    @property
    def scale(self) -> float:
        return 1.0 / (self.hi - self.lo) if self.lo is not None and self.hi > self.lo else 1.0


def s_range(plan) -> Range:
    """The range of S of a run: the plan's fixed one, or the robust min / max (ROBUST_K-th
    values of each column) of the first window of queries ("freeze") or of every query
    ("running")."""
    return Range(plan.s_range, until=None if plan.s_adapt == "running" else plan.window,
                 k=ROBUST_K)


def q_range(plan) -> Range:
    """The range of S_q of a run: the plan's fixed one, or the running min / max."""
    return Range(plan.q_range)
