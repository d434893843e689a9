"""Validated run parameters (SPEC.md section 5 defaults) shared by every backend."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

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
                                 ("storage", p.storage, STORAGES)):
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
