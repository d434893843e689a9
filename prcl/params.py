"""Validated run parameters (SPEC.md section 5 defaults) shared by every backend."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .errors import InputError

METHODS = ("mul", "min")
SEQ_TARGETS = ("sum", "mean")
#: SPEC 7: S_hat from norm(S) (None), norm(-DD) of SeqSLAM's contrast enhancement, or norm(seqslam(S)).
ENHANCES = (None, "contrast", "seqslam")
#: What happens when the iteration budget runs out unconverged: stop there (SPEC 4), or back
#: off w_seq as for a divergence and restart (as long as w_seq > 0).
ON_STALL = ("stop", "backoff")
#: Device storage of the normalised S_db / S_q: float32, or half precision (vload_half).
STORAGES = ("float", "half")
DEFAULT_W_SEQ = {"mul": 0.5, "min": 0.2}
#: Slopes of SeqConv as integer tenths: v = p / 10 (exact, never a float on the device).
SLOPES_TENTHS = (8, 9, 10, 11, 12)
DIVERGENCE_THRESHOLD = 2.0
BACKOFF_STEP = 0.1


@dataclass(frozen=True)
class Params:
    """Every knob of one ICM run, validated once, here (SPEC.md section 5's defaults).

    ``Params(method="min")`` checks every value (InputError naming the bad one) and fills in the
    method's default w_seq where it is None. Every entry point (prcl.optimize,
    prcl.optimize_descriptors, prcl.Online, the float64 reference) takes ``params=None,
    **overrides``: the object, with the overrides applied by :meth:`replace` (see
    :func:`resolve`). Frozen: a run never changes its parameters.
    """
    method: str = "mul"
    seq: bool = True
    #: None: the method's default (DEFAULT_W_SEQ: 0.5 for mul, 0.2 for min)
    w_seq: float | None = None
    w_loop_db: float = 1.0
    w_excl_db: float = 20.0
    w_loop_q: float = 1.0
    w_excl_q: float = 20.0
    max_iter: int = 200
    tol: float = 1e-4
    normalize: bool = True
    seq_target: str = "sum"
    causal: bool = False
    L: int = 11
    enhance: str | None = None
    on_stall: str = "stop"
    storage: str = "float"
    #: Chebyshev acceleration of the synchronous update (prcl/icm/accelerate.py): the same fixed
    #: point and SPEC 4's stopping rule, fewer iterations; off by default.
    accelerate: bool = False
    #: SPEC 11: "max" divides each query's column of the result by its largest value (stored
    #: values for candidate ICM); "none" is the result as SPEC 2-4 and 9 define it (the paper's
    #: output). prcl.optimize's defaults choose it from the answer (prcl/auto.py) where the
    #: caller gives no Params object; the online mode has its own (Plan.calibrate).
    calibrate: str = "none"

    def __post_init__(self):
        for name, value in _validated(self).items():
            object.__setattr__(self, name, value)

    def as_dict(self) -> dict:
        return asdict(self)

    def replace(self, **overrides) -> "Params":
        """A new Params with the overrides (validated). A new method without a new w_seq takes
        the new method's default w_seq where this object had its own method's default."""
        check_names(overrides)
        values = self.as_dict()
        if ("method" in overrides and "w_seq" not in overrides
                and values["w_seq"] == DEFAULT_W_SEQ.get(values["method"])):
            values["w_seq"] = None
        values.update(overrides)
        return Params(**values)


#: The names of Params' fields, in order.
PARAM_NAMES = tuple(f.name for f in fields(Params))


def check_names(overrides: dict, allowed=PARAM_NAMES, what="parameter"):
    """InputError for a keyword that is not a parameter (a typo must not pass unnoticed)."""
    for name in overrides:
        if name not in allowed:
            raise InputError(f"unknown {what} {name!r}; the {what}s are: {', '.join(allowed)}")


def resolve(params=None, overrides: dict | None = None) -> Params:
    """The Params of one run: ``params`` (a Params, or None for the defaults) with the keyword
    ``overrides`` applied; every entry point calls this once."""
    overrides = overrides or {}
    if params is None:
        check_names(overrides)
        return Params(**overrides)
    if not isinstance(params, Params):
        raise InputError(f"params must be a prcl.Params or None, got {type(params).__name__}")
    return params.replace(**overrides) if overrides else params


def _number(name, value, *, integer=False, minimum=None, strict=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise InputError(f"{name} must be a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise InputError(f"{name} must be finite, got {value!r}")
    if integer:
        if x != int(x):
            raise InputError(f"{name} must be an integer, got {value!r}")
        x = int(x)
    if minimum is not None and (x <= minimum if strict else x < minimum):
        rel = ">" if strict else ">="
        raise InputError(f"{name} must be {rel} {minimum}, got {value!r}")
    return x


def _validated(p: Params) -> dict:
    """Every field of p checked and converted (InputError naming the bad one)."""
    method = p.method
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if p.seq_target not in SEQ_TARGETS:
        raise InputError(f"seq_target must be one of {', '.join(SEQ_TARGETS)}, got {p.seq_target!r}")
    for name, value, allowed in (("enhance", p.enhance, ENHANCES), ("on_stall", p.on_stall, ON_STALL),
                                 ("storage", p.storage, STORAGES), ("calibrate", p.calibrate, CALIBRATE)):
        if value not in allowed:
            raise InputError(f"{name} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    out = {}
    w_seq = DEFAULT_W_SEQ[method] if p.w_seq is None else p.w_seq
    for name, value in (("w_seq", w_seq), ("w_loop_db", p.w_loop_db), ("w_excl_db", p.w_excl_db),
                        ("w_loop_q", p.w_loop_q), ("w_excl_q", p.w_excl_q)):
        out[name] = _number(name, value, minimum=0.0)
    if not isinstance(p.accelerate, (bool, np.bool_)):
        raise InputError(f"accelerate must be True or False, got {p.accelerate!r}")
    if p.accelerate and method != "mul":
        # measured (prcl/icm/accelerate.py): min's update is discontinuous and its accelerated
        # iterates settle on another fixed point than SPEC's plain iteration
        raise InputError("accelerate=True is for method 'mul' only: the `min` update is "
                         "discontinuous, and accelerated iterates reach another fixed point")
    L = _number("L", p.L, integer=True, minimum=1)
    if L % 2 == 0:
        raise InputError(f"L must be odd (a centred window has L // 2 samples each side), got {L}")
    out.update(L=L, max_iter=_number("max_iter", p.max_iter, integer=True, minimum=1),
               tol=_number("tol", p.tol, minimum=0.0), seq=bool(p.seq),
               normalize=bool(p.normalize), causal=bool(p.causal), accelerate=bool(p.accelerate))
    return out


def make_params(**kwargs) -> Params:
    """Params(**kwargs), the keywords checked by name first: kept for callers of the old API."""
    check_names(kwargs)
    return Params(**kwargs)


def backoff(w: float) -> float:
    """SPEC section 4: w - 0.1, floored at 0, rounded to 1e-9 so five steps from 0.5 give 0.0."""
    return round(max(w - BACKOFF_STEP, 0.0), 9)


def _count(name, value) -> int:
    """An integer >= 1 (prcl.params' check)."""
    return _number(name, value, integer=True, minimum=1)


def _seq_length(L, causal) -> int:
    L = _count("L", L)
    if not causal and L % 2 == 0:
        raise InputError(f"L must be odd for a centred window (L // 2 samples each side), got {L}; "
                         "causal=True takes any L >= 1")
    return L


#: OpenSeqSLAM's contrast-enhancement window (R_window): rows i - R//2 .. i + R//2.
SEQSLAM_R = 10


#: A column widens the range by its ROBUST_K-th smallest / largest value (not by an isolated
#: extreme entry; that one is clipped).
ROBUST_K = 2


#: The bounds of a clipped S_hat (s_clip): one range width beyond [0, 1], so values a little
#: outside a frozen range keep their order and an outlier weighs at most that much. (A
#: clipped Q, q_clip, is clamped to [0, 1]: Q and 1 - Q are factor weights.)
CLIP = (-1.0, 2.0)


# ------------------------------------------------------------------------------ online (SPEC 8)
# The online protocol's knobs: a Plan, resolved against the run's Params by make_plan. The
# Params fields (method, factors, L, causal, enhance, max_iter, ...) live in Params only; a
# Plan holds what batch ICM does not have (the lag, the window, the sweeps per arrival ...).

#: How the normalisation range of S follows the stream: "freeze" (the min / max of the first
#: window of queries, then fixed, S_hat clipped) or "running" (of every value seen).
S_ADAPT = ("freeze", "running")

#: Method-dependent defaults of the online protocol (prcl/online/online.py says why);
#: warmup None: the window.
#: active_extra: columns kept active beyond max(lag + 1, L // 2 + 1) (`mul`: 2, measured:
#: lag-5 AP on the packaged data's first 100 queries 0.95 -> 0.99 on gardens point, above batch
#: causal; benchmarks/README-online.md).
ONLINE_METHOD_DEFAULTS = {"mul": {"q_count": 1, "q_far": True, "warmup": 0, "sweeps": 2,
                                  "active_extra": 2},
                          "min": {"q_count": 200, "q_far": False, "warmup": None, "sweeps": 3,
                                  "active_extra": 0}}

#: The two Params fields whose online default differs from batch's: trailing sequence lines
#: (a centred line needs later queries) and a warm-up budget of 10 sweeps. They apply where
#: the caller gives no Params object (params=None); a given Params is taken as it is.
ONLINE_PARAM_DEFAULTS = {"causal": True, "max_iter": 10}


@dataclass(frozen=True)
class Plan:
    """The resolved online protocol of one run (prcl.Online and the float64 reference
    prcl.reference.OnlineReference take the same object). Made by :func:`make_plan` from the
    run's Params and the caller's knobs; ``knobs`` keeps those (make_plan(params, **knobs)
    gives this Plan again, or its resolution for other Params).

    s_range / q_range are the ranges in use: the caller's, the contrast bound, (0, 1)
    without normalisation, or None (adapted to the stream, ``s_adapt``); s_clip / q_clip:
    S_hat / Q clipped (a range that does not follow every value)."""
    lag: int
    window: int
    active: int
    sweeps: int
    warmup: int
    q_count: int
    q_far: bool
    s_range: tuple | None
    q_range: tuple | None
    s_adapt: str = "freeze"
    start_lines: str = "shift"
    calibrate: str = "max"
    s_clip: bool = False
    q_clip: bool = False
    knobs: tuple = field(default=(), compare=False, repr=False)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "knobs"}


#: The keywords make_plan takes (the caller's knobs of a Plan), in order.
PLAN_NAMES = ("lag", "window", "active", "sweeps", "warmup", "q_count", "q_far", "s_range",
              "q_range", "s_adapt", "start_lines", "calibrate")
#: How the sequence lines of the stream's first columns are formed (Plan.start_lines):
#: "shift" (default): a column whose line would reach before query 0 is shifted forward so
#: that it keeps L samples, at most min(lag, L // 2) queries ahead (it is answered at lag);
#: "truncate": the samples before query 0 are dropped (SPEC 3's border rule alone).
START_LINES = ("shift", "truncate")
#: How an answer column is scaled when it is given (Plan.calibrate): "max" (default): divided
#: by its largest value where that is positive (column-local, so causal; the ranking inside the
#: column is unchanged, the columns become comparable under one threshold); "none": as optimised.
CALIBRATE = ("max", "none")


def contrast_bound(R: int = SEQSLAM_R) -> float:
    """|z| <= (n - 1) / sqrt(n) for a z-score (ddof 1) over n = R + 1 rows (3.015 for R = 10)."""
    n = R + 1
    return (n - 1) / math.sqrt(n)


def _range(name, value):
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a pair (lo, hi) of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not hi > lo:
        raise InputError(f"{name} must be finite with lo < hi, got {value!r}")
    return lo, hi


def base_active(lag: int, L: int) -> int:
    """The active columns every method keeps at least by default: the answered column and
    every column within half a line of the newest, max(lag + 1, L // 2 + 1)."""
    return max(int(lag) + 1, int(L) // 2 + 1)


def make_plan(params: Params, *, lag=5, window=None, active=None, sweeps=None, warmup="auto",
              q_count=None, q_far=None, s_range=None, q_range=None, s_adapt="freeze",
              start_lines="shift", calibrate="max") -> Plan:
    """Check the online knobs against ``params`` and fill in the defaults.

    lag: query j is answered at the arrival of query j + lag. active (default
    max(lag + 1, L // 2 + 1), + 2 for `mul`): the newest columns optimised at an arrival. window (default
    max(active + L - 1 - g, 2 L), g = 0 for trailing lines, min(lag, L // 2) centred): the
    columns kept. sweeps: per arrival (default 2 for `mul`, 3 for `min`). warmup: the first
    queries that optimise the whole window for up to params.max_iter sweeps ("auto": 0 for
    `mul`, the window for `min`; None: the window). q_count, q_far: the query factors' n_q and
    far field (defaults ONLINE_METHOD_DEFAULTS). s_range / q_range: fixed (clipped) ranges;
    s_adapt: how an adapted S range follows the stream (S_ADAPT). start_lines: the lines of the
    stream's first columns (START_LINES); calibrate: the scaling of an answer (CALIBRATE).
    params.enhance must be None or "contrast" (column-local)."""
    if not isinstance(params, Params):
        raise InputError(f"params must be a prcl.Params, got {type(params).__name__}")
    knobs = (("lag", lag), ("window", window), ("active", active), ("sweeps", sweeps),
             ("warmup", warmup), ("q_count", q_count), ("q_far", q_far), ("s_range", s_range),
             ("q_range", q_range), ("s_adapt", s_adapt), ("start_lines", start_lines),
             ("calibrate", calibrate))
    lag = _number("lag", lag, integer=True, minimum=0)
    L = params.L
    # default: the answered column and every column within half a line of the newest stay
    # active (lag 0 with 1 active column measured far worse: mul AP 0.44 vs 0.74 on gp dl/dr)
    if active is None:
        active = base_active(lag, L) + ONLINE_METHOD_DEFAULTS[params.method]["active_extra"]
    active = _number("active", active, integer=True, minimum=1)
    if active < lag + 1:
        raise InputError(f"active must be >= lag + 1 = {lag + 1} (the answered column must still "
                         f"be optimised when it is answered), got {active}")
    g = 0 if params.causal else min(lag, L // 2)
    need = active + (L - 1 - g)            # every active column sees its whole past line
    if window is None:
        window = max(need, 2 * L)
    window = _number("window", window, integer=True, minimum=2)
    if window < need:
        raise InputError(f"window must be >= active + (L - 1 - {g}) = {need} so that every active "
                         f"column's sequence lines see their past, got {window}")
    d = ONLINE_METHOD_DEFAULTS[params.method]
    sweeps = d["sweeps"] if sweeps is None else _number("sweeps", sweeps, integer=True, minimum=1)
    if isinstance(warmup, str) and warmup == "auto":
        warmup = d["warmup"]
    warmup = window if warmup is None else _number("warmup", warmup, integer=True, minimum=0)
    q_count = d["q_count"] if q_count is None else _number("q_count", q_count, integer=True, minimum=1)
    q_far = d["q_far"] if q_far is None else bool(q_far)
    enhance = params.enhance
    if enhance not in (None, "contrast"):
        raise InputError("enhance='seqslam' is not available online (SeqSLAM's centred line "
                         "search over S_hat would need the later queries); use "
                         "enhance='contrast' or None")
    if s_adapt not in S_ADAPT:
        raise InputError(f"s_adapt must be one of {', '.join(S_ADAPT)}, got {s_adapt!r}")
    if start_lines not in START_LINES:
        raise InputError(f"start_lines must be one of {', '.join(START_LINES)}, got {start_lines!r}")
    if calibrate not in CALIBRATE:
        raise InputError(f"calibrate must be one of {', '.join(CALIBRATE)}, got {calibrate!r}")
    s_range, q_range = _range("s_range", s_range), _range("q_range", q_range)
    s_clip, q_clip = s_range is not None, q_range is not None
    if not params.normalize:
        for name, r in (("s_range", s_range), ("q_range", q_range)):
            if r is not None:
                raise InputError(f"{name} needs normalize=True: with normalize=False the inputs "
                                 "are used as given (already in [0, 1])")
        q_range = (0.0, 1.0)
        if enhance is None:
            s_range = (0.0, 1.0)
    if enhance == "contrast" and s_range is None:
        # -DD is a z-score over at most n = R + 1 rows: |z| <= (n - 1) / sqrt(n) (3.015 for
        # R = 10; the packaged data reach 2.76..3.00). A fixed range from the bound instead of
        # a running one: measured far better (the running range of z-scores keeps widening).
        # Batch ICM normalises -DD whatever normalize says (SPEC 7), so this range does too.
        b = contrast_bound()
        s_range = (-b, b)
    if s_range is None:
        s_clip = True
    return Plan(lag=lag, window=window, active=active, sweeps=sweeps, warmup=warmup,
                q_count=q_count, q_far=q_far, s_range=s_range, q_range=q_range, s_adapt=s_adapt,
                start_lines=start_lines, calibrate=calibrate, s_clip=s_clip, q_clip=q_clip,
                knobs=knobs)


def online_run(params=None, plan=None, overrides: dict | None = None):
    """(Params, Plan) of one online run: the keyword ``overrides`` split by name between the
    Params fields (PARAM_NAMES) and the Plan's knobs (PLAN_NAMES), any other name an
    InputError. ``params`` None: Params with ONLINE_PARAM_DEFAULTS (causal=True,
    max_iter=10) under the overrides; a Params: taken as it is, the overrides applied.
    ``plan`` None: make_plan(params, **knobs); a Plan: its knobs with the overrides,
    resolved again against params."""
    overrides = dict(overrides or {})
    check_names(overrides, PARAM_NAMES + PLAN_NAMES, "online parameter")
    knobs = {k: overrides.pop(k) for k in PLAN_NAMES if k in overrides}
    if params is None:
        params = Params(**{**ONLINE_PARAM_DEFAULTS, **overrides})
    else:
        params = resolve(params, overrides)
    if plan is not None:
        if not isinstance(plan, Plan):
            raise InputError(f"plan must be a prcl.params.Plan (from make_plan) or None, got "
                             f"{type(plan).__name__}")
        knobs = {**dict(plan.knobs), **knobs}
    return params, make_plan(params, **knobs)
