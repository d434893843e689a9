"""The defaults that need no ground truth (issue 26): what ``prcl.optimize(S, S_db, S_q)`` and
``prcl optimize`` choose when the caller does not say, from the data alone.

The rule, measured on the packaged data and on generated routes of four kinds
(benchmarks/auto_rule.py prints the table; docs/defaults.md explains it):

- **method** ``"min"``: calibrated `min` is at or above calibrated `mul` on every dataset we
  have, and candidate `mul` collapses on route-like data (SPEC 9); the method is not a
  function of the data because no statistic we measured picks `mul` where it wins.
- **dense or candidates** by size: dense ICM where its per-iteration work
  ``M N (M + N)`` (the intra-set sums) is at most :data:`DENSE_WORK` (about 3700 x 3700),
  else candidate ICM with K = 25 (SPEC 9); from descriptors, dense while the M x N iterate is
  at most :data:`DENSE_NODES_DESCRIPTORS` nodes.
- **enhance** ``None``: contrast enhancement was within 0.02 of raw in dense `min` on every
  dataset, and far below it with candidates on Gardens Point (0.26 against 0.99).
- **calibrate** (SPEC 11) from the uncalibrated answer: ``"max"`` unless the columns' maxima
  split into two well-separated groups (Otsu's effectiveness of their logarithms >=
  :data:`BIMODAL_ETA`, the lower group's at most :data:`BIMODAL_RATIO` of the upper's), the
  signature of queries without a match in the map (a detour): then
  a column's own maximum carries the evidence and ``"none"`` keeps it (generated routes with
  detours: 0.97 uncalibrated against 0.85 calibrated).

``preset="paper"`` is the paper's literal configuration (SPEC 5: `mul`, no enhancement, no
calibration, dense; a given :class:`prcl.Params` object is taken as it is). A field the caller
gives is never changed; a given Params object is taken as it is (with preset "auto" only the
dense-or-candidates choice is still made, by size).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .calibrate import calibrate_result, column_maxima
from .errors import InputError
from .reference.candidates import DEFAULT_K

PRESETS = ("auto", "paper")
#: The Params fields the defaults choose (where the caller does not give them).
AUTO_FIELDS = ("method", "enhance", "calibrate")
AUTO_METHOD = "min"
#: Dense ICM while M N (M + N) <= this (its per-iteration intra-set work); candidates above.
DENSE_WORK = 1.0e11
#: From descriptors (the low-rank dense path: O(M N d) a step), dense while M N <= this.
DENSE_NODES_DESCRIPTORS = 2.5e7
#: calibrate="none" only where the logs of the column maxima split this well (Otsu's
#: effectiveness), the lower group at most BIMODAL_RATIO of the upper (geometric means) and
#: holding a fraction LOW_GROUP of the queries. Measured (benchmarks/auto_rule.py): routes with
#: a detour 0.82-0.85 / 0.45-0.60 / 0.28-0.36; every other dataset <= 0.70 / >= 0.64.
BIMODAL_ETA = 0.8
BIMODAL_RATIO = 0.62
LOW_GROUP = (0.05, 0.5)


@dataclass
class Choice:
    """What the defaults chose and why (Result.choice / SparseResult.choice)."""
    preset: str
    method: str
    enhance: str | None
    calibrate: str
    candidates: int | None
    given: tuple = ()
    reasons: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["given"] = list(self.given)
        return d

    def line(self) -> str:
        """One line for stderr: the configuration and the reasons for what was chosen."""
        mode = ("dense" if self.candidates is None else "candidates (the caller's lists)"
                if self.candidates == -1 else f"candidates K={self.candidates}")
        parts = [f"method={self.method}", mode, f"enhance={self.enhance}",
                 f"calibrate={self.calibrate}"]
        why = "; ".join(f"{k}: {v}" for k, v in self.reasons.items())
        return f"prcl: {self.preset} configuration: {', '.join(parts)}" + (f" ({why})" if why else "")


def check_preset(preset):
    if preset not in PRESETS:
        raise InputError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")


def dense_fits(M, N, descriptors: bool = False) -> tuple[bool, str]:
    """(dense?, why) of candidates="auto" for an M x N problem (from descriptors or not)."""
    if descriptors:
        nodes = float(M) * float(N)
        ok = nodes <= DENSE_NODES_DESCRIPTORS
        return ok, f"M N = {nodes:.3g} {'<=' if ok else '>'} {DENSE_NODES_DESCRIPTORS:.3g}"
    work = float(M) * float(N) * float(M + N)
    ok = work <= DENSE_WORK
    return ok, f"M N (M + N) = {work:.3g} {'<=' if ok else '>'} {DENSE_WORK:.3g}"


def configure(shape, params, overrides: dict, candidates, preset: str = "auto",
              descriptors: bool = False):
    """(overrides, candidates, Choice or None) of one run before it starts. ``candidates``
    "auto" becomes None (dense) or DEFAULT_K by size (:data:`DENSE_WORK`); with preset "auto"
    and no Params object, method and enhance not in ``overrides`` are set, and calibrate not in
    them is decided after the run (:func:`finish`)."""
    check_preset(preset)
    M, N = (int(v) for v in shape)
    overrides = dict(overrides)
    reasons = {}
    if isinstance(candidates, str):
        if candidates != "auto":
            raise InputError(f"candidates must be 'auto', None, a count K >= 1, True or N x K' "
                             f"lists of database rows, got {candidates!r}")
        if preset == "paper":
            candidates = None
        else:
            fits, why = dense_fits(M, N, descriptors)
            candidates = None if fits else DEFAULT_K
            reasons["size"] = why
    elif candidates is False:
        candidates = None
    if preset == "paper":                # SPEC 5 literally: Params' own defaults
        return overrides, candidates, None
    if params is not None:
        return overrides, candidates, None
    given = tuple(k for k in AUTO_FIELDS if k in overrides)
    if "method" not in overrides:
        if overrides.get("accelerate"):
            overrides["method"] = "mul"
            reasons["method"] = "mul: accelerate=True is for mul only"
        else:
            overrides["method"] = AUTO_METHOD
            reasons["method"] = "min: at or above mul calibrated on every measured dataset"
    if "enhance" not in overrides:
        overrides["enhance"] = None
        reasons["enhance"] = "raw: contrast within 0.02 dense, far below with candidates"
    pending = "calibrate" not in overrides
    if pending:
        overrides["calibrate"] = "none"          # decided after the run (finish)
    choice = Choice(preset="auto", method=overrides["method"], enhance=overrides["enhance"],
                    calibrate="auto" if pending else overrides["calibrate"],
                    candidates=_candidate_count(candidates), given=given, reasons=reasons)
    return overrides, candidates, choice


def _candidate_count(candidates):
    """K of a candidates argument (None: dense; -1: the caller's own lists)."""
    if candidates is None:
        return None
    if candidates is True:
        return DEFAULT_K
    if isinstance(candidates, (int, np.integer)) and not isinstance(candidates, (bool, np.bool_)):
        return int(candidates)
    return -1


def _otsu_split(x):
    """(effectiveness, k, lower mean, upper mean) of Otsu's best split of the sorted sample x
    into x[:k] and x[k:]; (0.0, 0, nan, nan) for fewer than 8 values or no spread."""
    n = x.size
    if n < 8 or not x.var() > 0:
        return 0.0, 0, np.nan, np.nan
    c = np.cumsum(x)
    k = np.arange(1, n)
    mu0 = c[:-1] / k
    mu1 = (c[-1] - c[:-1]) / (n - k)
    between = (k / n) * (1 - k / n) * (mu0 - mu1) ** 2
    i = int(np.argmax(between))
    return float(min(between[i] / x.var(), 1.0)), i + 1, mu0[i], mu1[i]


def otsu_effectiveness(x) -> float:
    """Otsu's effectiveness of a 1-D sample: the largest between-class variance of a split into
    a lower and an upper group, over the total variance (0..1; about 0.64 for a normal sample,
    near 1 for two well-separated groups). 0 for fewer than 8 values or no spread."""
    return _otsu_split(np.sort(np.asarray(x, dtype=np.float64)))[0]


def split_stats(maxima) -> dict:
    """Otsu's split of the logs of the positive column maxima: eta (its effectiveness), low
    (the fraction of columns in the lower group) and ratio (the lower group's geometric mean
    over the upper's)."""
    m = np.asarray(maxima, dtype=np.float64)
    x = np.sort(np.log(m[np.isfinite(m) & (m > 0)]))
    eta, k, mu0, mu1 = _otsu_split(x)
    if eta == 0.0:
        return {"eta": eta, "low": 0.0, "ratio": 1.0}
    return {"eta": eta, "low": k / x.size, "ratio": float(np.exp(mu0 - mu1))}


def choose_calibration(maxima) -> tuple[str, dict]:
    """("max" or "none", split_stats) from the columns' maxima of an uncalibrated answer:
    "none" only where they split into two well-separated groups (eta >= BIMODAL_ETA), the
    lower one at most BIMODAL_RATIO of the upper and holding LOW_GROUP of the columns (queries
    that left the map); else "max"."""
    st = split_stats(maxima)
    bimodal = (st["eta"] >= BIMODAL_ETA and st["ratio"] <= BIMODAL_RATIO
               and LOW_GROUP[0] <= st["low"] <= LOW_GROUP[1])
    return ("none" if bimodal else "max"), st


def finish(result, choice: Choice | None, params):
    """Calibrate the result as the run asked (params.calibrate, or the defaults' choice from
    the answer) and record the choice in it. Returns the result."""
    how = params.calibrate
    if choice is not None and choice.calibrate == "auto":
        how, st = choose_calibration(column_maxima(result))
        choice.calibrate = how
        choice.reasons["calibrate"] = (
            f"column maxima {'in two groups' if how == 'none' else 'in one group'} (eta "
            f"{st['eta']:.2f}, lower group {st['low']:.0%} at {st['ratio']:.2f} of the upper; "
            f"two groups: eta >= {BIMODAL_ETA}, ratio <= {BIMODAL_RATIO})")
    calibrate_result(result, how)
    if choice is not None:
        result.choice = choice
    return result
