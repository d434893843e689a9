"""Validated run parameters (SPEC.md section 5 defaults) shared by every backend."""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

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
    method: str = "mul"
    seq: bool = True
    w_seq: float = 0.5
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
    #: Chebyshev acceleration of the synchronous update (prcl/accelerate.py): the same fixed
    #: point and SPEC 4's stopping rule, fewer iterations; off by default.
    accelerate: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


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


def make_params(*, method="mul", seq=True, w_seq=None, w_loop_db=1.0, w_excl_db=20.0,
                w_loop_q=1.0, w_excl_q=20.0, max_iter=200, tol=1e-4, normalize=True,
                seq_target="sum", causal=False, L=11, enhance=None, on_stall="stop",
                storage="float", accelerate=False) -> Params:
    """Check every parameter and fill in the paper's defaults; raise InputError naming the bad one."""
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if seq_target not in SEQ_TARGETS:
        raise InputError(f"seq_target must be one of {', '.join(SEQ_TARGETS)}, got {seq_target!r}")
    for name, value, allowed in (("enhance", enhance, ENHANCES), ("on_stall", on_stall, ON_STALL),
                                 ("storage", storage, STORAGES)):
        if value not in allowed:
            raise InputError(f"{name} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    if w_seq is None:
        w_seq = DEFAULT_W_SEQ[method]
    weights = {}
    for name, value in (("w_seq", w_seq), ("w_loop_db", w_loop_db), ("w_excl_db", w_excl_db),
                        ("w_loop_q", w_loop_q), ("w_excl_q", w_excl_q)):
        weights[name] = _number(name, value, minimum=0.0)
    if not isinstance(accelerate, (bool, np.bool_)):
        raise InputError(f"accelerate must be True or False, got {accelerate!r}")
    if accelerate and method != "mul":
        # measured (prcl/accelerate.py): min's update is discontinuous and its accelerated
        # iterates settle on another fixed point than SPEC's plain iteration
        raise InputError("accelerate=True is for method 'mul' only: the `min` update is "
                         "discontinuous, and accelerated iterates reach another fixed point")
    L = _number("L", L, integer=True, minimum=1)
    if L % 2 == 0:
        raise InputError(f"L must be odd (a centred window has L // 2 samples each side), got {L}")
    max_iter = _number("max_iter", max_iter, integer=True, minimum=1)
    tol = _number("tol", tol, minimum=0.0)
    return Params(method=method, seq=bool(seq), normalize=bool(normalize), seq_target=seq_target,
                  causal=bool(causal), L=L, max_iter=max_iter, tol=tol, enhance=enhance,
                  on_stall=on_stall, storage=storage, accelerate=bool(accelerate), **weights)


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
