"""Online ICM (SPEC.md section 8): one query at a time, bounded latency and memory.

A robot sees query t after queries 0..t-1 and must answer within its frame time. An
:class:`Online` object keeps a window of the last ``window`` query columns in device memory
and, at each arrival, optimises only the newest ``active`` columns (default
max(lag + 1, L // 2 + 1)), warm-started from their last iterate, for at most ``sweeps``
synchronous ICM sweeps (default 2 for `mul`, 3 for `min`: the latency targets at M = 2133
with the AP of 3 sweeps within 0.03); older window columns are frozen
and serve as the fixed values of the sequence lines and the query-side sums. The answer for
query j is a copy of its column at the arrival of query j + lag; it never changes.

The protocol, exactly (the float64 reference is ``prcl.reference.OnlineReference``):

- normalisation: S_hat = (s - lo) / (hi - lo). ``s_adapt`` says how lo, hi follow the stream:
  "freeze" (default): the min / max of every s of the first ``window`` queries, then fixed,
  and later values outside that range are clipped (S_hat in [0, 1]): one outlier entry
  after the first window changes nothing but its own node; "running": the min / max of every
  s seen so far (one outlier entry then compresses every later S_hat for good). A fixed
  ``s_range`` (clipped likewise) overrides both. When the range widens, the stored iterates
  are mapped to the new units. S_q: the running min / max of every s_q value (or a fixed,
  clipped ``q_range``). D = norm(S_db) as in SPEC 1. With ``normalize=False`` the inputs are
  used as given (S_hat = s, Q = S_q; s_range / q_range are then an error).
- database factors: SPEC 2 (they are column-local: sums over k of D_ik p_kj).
- query factors: over the window columns, with coefficients w / (n_q - 1). With ``q_far``
  (default for `mul`) n_q = max(queries seen, q_count) and the queries that left the window
  still count through their per-row sums with the mean similarity (`mul` needs their
  exclusion term to stay stable, as batch `mul` without S_q backs off to w_seq 0.1 on every
  packaged dataset); without it (default for `min`) n_q = q_count, fixed: the window alone,
  with weights that do not fade as the stream grows. Defaults, measured on the packaged data:
  `mul` q_count 1 with q_far; `min` q_count 200 without (its comparison sums of the window
  alone, weakly weighted).
- sequence: SPEC 3's lines, trailing (``causal=True``, the default online) or centred once
  L // 2 later queries are in (``causal=False``: offsets -(L-1-g)..g, g = min(lag, L // 2));
  samples outside the window or the matrix are dropped.
- while fewer than ``warmup`` queries have arrived every window column is active and each
  arrival runs SPEC 4 on them for up to ``max_iter`` sweeps (online default 10): `min` with
  the paper's w_seq = 0.2 is unstable (batch backs off on every packaged dataset), and only an
  iteration over the whole prefix shows it as SPEC 4's divergence before many answers are
  given (with frozen columns it grows along the query axis instead, and delta > 2 comes late).
  10 sweeps suffice for that (the same AP as 200 on the packaged data). Default warmup: 0 for
  `mul` (a warm-up measured worse there), the window for `min`.
- divergence: delta > 2 backs off w_seq (SPEC 4) and resets the window to S_hat. Non-finite
  with nothing left to back off is a DivergenceError, after which the object refuses work.
- ``flush()`` ends the stream: it returns the pending answers, and add() / flush() after it
  are errors (a column, once answered, never changes).

Everything runs in OpenCL kernels (kernels/online.cl): the database sums of the active
columns (one pass over D per sweep, all active columns at once), the query side, the sequence
lines and the update (one kernel), the bookkeeping of an arrival (one kernel); per sweep one
float is read back, per arrival the answer column. Every kernel is built in the constructor.
The raw similarities are stored in float32 minus a float64 offset fixed by the host (the
minimum of query 0), so large offsets keep their digits; values beyond float32's range are an
InputError. With ``X_db`` the database side uses the low-rank identities of
prcl/descriptors.py (O(M d) per column) in kernels, `min`'s comparison sums by a per-column
sort (host, on the mapped keys) and a scan (kernels/online.cl); s and s_q of a new descriptor
are dot products on the device (X_db and a ring of the window's query descriptors).
``enhance="contrast"`` (SPEC 7, column-local) runs kernels/baselines.cl's z-score kernel on
each new column, normalised with the fixed range of the z-score bound.
"""
from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass, field

import numpy as np

from ..baselines.contrast import _kernel as bl_kernel
from ..device import get_handle
from ..errors import DivergenceError, InputError
from ..icm.descriptors import Side, l2_normalize_rows
from ..icm.loop import Result
from ..icm.lowrank import scan_defines
from ..memory import _alloc
from ..params import (CLIP, DIVERGENCE_THRESHOLD, ROBUST_K, SEQSLAM_R, SLOPES_TENTHS, _number,
                      backoff, make_params)
from ..reference.icm import normalize as ref_norm
from ..reference.online import OnlineReference, online_line_offsets
from ..validate import (as_matrix, check_inputs, fill_normalized, normalization,
                        warn_if_asymmetric)

KERNEL_FILE = "online.cl"
BACKENDS = ("opencl", "numpy")
#: How the normalisation range of S follows the stream (see the module docstring).
S_ADAPT = ("freeze", "running")
#: Leading zero floats of every row (>= the largest |row offset| of a sequence line, 12 for L = 11).
PAD_LEFT = 16
#: Method-dependent defaults of the query factors and the warm-up (see the module docstring).
METHOD_DEFAULTS = {"mul": {"q_count": 1, "q_far": True, "warmup": 0, "sweeps": 2},
                   "min": {"q_count": 200, "q_far": False, "warmup": None, "sweeps": 3}}
#                                                         (warmup None: the window)
#: Float vector width of the row kernels: CPU devices (PoCL, AVX-512), other devices.
CPU_VEC, OTHER_VEC = 16, 4
#: The largest magnitude a raw value may have on the device.
FLOAT32_MAX = float(np.finfo(np.float32).max)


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


def _vector(v, name, n=None):
    a = np.asarray(v)
    if a.dtype.kind not in "fiu":
        raise InputError(f"{name} must hold real numbers, got dtype {a.dtype}")
    if a.ndim != 1:
        raise InputError(f"{name} must be a 1-D vector, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise InputError(f"{name} must have {n} values, got {a.shape[0]}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        k = int(np.flatnonzero(~np.isfinite(a))[0])
        raise InputError(f"{name} has non-finite values (NaN/inf); the first is {a[k]} at [{k}]")
    return a


def contrast_bound(R: int = SEQSLAM_R) -> float:
    """|z| <= (n - 1) / sqrt(n) for a z-score (ddof 1) over n = R + 1 rows (3.015 for R = 10)."""
    n = R + 1
    return (n - 1) / math.sqrt(n)


@dataclass(frozen=True)
class Plan:
    """The resolved protocol parameters of an online run (what the reference needs too).
    s_range / q_range are the ranges in use: the caller's, the contrast bound, (0, 1) without
    normalisation, or None (adapted to the stream, ``s_adapt``); s_clip / q_clip: S_hat / Q
    clipped to [0, 1] (a range that does not follow every value)."""
    lag: int
    window: int
    active: int
    sweeps: int
    warmup: int
    q_count: int
    q_far: bool
    causal: bool
    s_range: tuple | None
    q_range: tuple | None
    enhance: str | None
    s_adapt: str = "freeze"
    s_clip: bool = False
    q_clip: bool = False

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def make_plan(params, *, lag=5, window=None, active=None, sweeps=None, warmup="auto",
              q_count=None, q_far=None, causal=True, s_range=None, q_range=None,
              enhance=None, s_adapt="freeze") -> Plan:
    """Check the online parameters and fill in the defaults (see the module docstring)."""
    lag = _number("lag", lag, integer=True, minimum=0)
    # default: the answered column and every column within half a line of the newest stay
    # active (lag 0 with 1 active column measured far worse: mul AP 0.44 vs 0.74 on gp dl/dr)
    if active is None:
        active = max(lag + 1, params.L // 2 + 1)
    active = _number("active", active, integer=True, minimum=1)
    if active < lag + 1:
        raise InputError(f"active must be >= lag + 1 = {lag + 1} (the answered column must still "
                         f"be optimised when it is answered), got {active}")
    causal = bool(causal)
    L = params.L
    g = 0 if causal else min(lag, L // 2)
    need = active + (L - 1 - g)            # every active column sees its whole past line
    if window is None:
        window = max(need, 2 * L)
    window = _number("window", window, integer=True, minimum=2)
    if window < need:
        raise InputError(f"window must be >= active + (L - 1 - {g}) = {need} so that every active "
                         f"column's sequence lines see their past, got {window}")
    d = METHOD_DEFAULTS[params.method]
    sweeps = d["sweeps"] if sweeps is None else _number("sweeps", sweeps, integer=True, minimum=1)
    if isinstance(warmup, str) and warmup == "auto":
        warmup = d["warmup"]
    warmup = window if warmup is None else _number("warmup", warmup, integer=True, minimum=0)
    q_count = d["q_count"] if q_count is None else _number("q_count", q_count, integer=True, minimum=1)
    q_far = d["q_far"] if q_far is None else bool(q_far)
    if enhance not in (None, "contrast"):
        if enhance == "seqslam":
            raise InputError("enhance='seqslam' is not available online (SeqSLAM's centred line "
                             "search over S_hat would need the later queries); use "
                             "enhance='contrast' or None")
        raise InputError(f"enhance must be None or 'contrast' online, got {enhance!r}")
    if s_adapt not in S_ADAPT:
        raise InputError(f"s_adapt must be one of {', '.join(S_ADAPT)}, got {s_adapt!r}")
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
                q_count=q_count, q_far=q_far, causal=causal, s_range=s_range,
                q_range=q_range, enhance=enhance, s_adapt=s_adapt, s_clip=s_clip, q_clip=q_clip)


def line_defines(L: int, causal: bool, lag: int, mean: bool) -> dict:
    """-D constants of the sequence lines in kernels/online.cl (exact integer offsets)."""
    dcol, drow = online_line_offsets(L, causal, lag)
    table = lambda a: "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"   # noqa: E731
    return {"PRCL_SEQ_LEN": L, "PRCL_SEQ_SLOPES": len(SLOPES_TENTHS), "PRCL_SEQ_MEAN": int(mean),
            "PRCL_SEQ_DROW": table(drow), "PRCL_SEQ_DCOL": table(dcol)}


class _Range:
    """Min-max normalisation of the raw values: fixed, or the min / max of the values of the
    first ``until`` updates (None: of every update), each update counting with its k-th
    smallest and k-th largest value. scale 1 while the range is one value."""

    def __init__(self, fixed=None, until=None, k=1):
        self.fixed, self.until, self.k, self.n = fixed, until, k, 0
        self.lo, self.hi = (None, None) if fixed is None else fixed

    def update(self, values) -> bool:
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


# ------------------------------------------------------------------------------ Online


class Online:
    """ICM one query at a time (SPEC 8). See the module docstring for the protocol.

    ``Online(S_db, method=..., lag=5)`` then, per query t, ``add(s, s_q)`` with s the M
    similarities of query t to the database and s_q its similarities to the previous queries
    (most recent last; only the last ``window - 1`` are used; None or omitted for every query:
    no query factors); or ``add(x=descriptor)`` when built with ``X_db`` (database descriptors,
    M x d; s and s_q are then computed on the device from X_db and the stored recent query
    descriptors, all rows L2-normalised). Returns the float32 M scores of query t - lag (a new
    array, never changed later), or None while t < lag. ``flush()`` returns the pending answers
    and ends the stream. ``latency`` holds the seconds each add() took (every query, the
    warm-up included). Use as a context manager or call close().
    """

    def __init__(self, S_db=None, *, X_db=None, method="mul", lag=5, window=None, active=None,
                 sweeps=None, warmup="auto", q_count=None, q_far=None, s_range=None, q_range=None,
                 s_adapt="freeze", enhance=None, device=None, backend="opencl", seq=True,
                 w_seq=None, w_loop_db=1.0, w_excl_db=20.0, w_loop_q=1.0, w_excl_q=20.0,
                 max_iter=10, tol=1e-4, normalize=True, seq_target="sum", causal=True, L=11):
        self._dev = None
        self.closed = False
        self.ended = False          # flush() was called: the stream is over
        self.failed = None          # the message of a DivergenceError: the object refuses work
        self.params = make_params(method=method, seq=seq, w_seq=w_seq, w_loop_db=w_loop_db,
                                  w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q,
                                  max_iter=max_iter, tol=tol, normalize=normalize,
                                  seq_target=seq_target, causal=causal, L=L)
        self.plan = make_plan(self.params, lag=lag, window=window, active=active, sweeps=sweeps,
                              warmup=warmup, q_count=q_count, q_far=q_far, causal=causal,
                              s_range=s_range, q_range=q_range, enhance=enhance, s_adapt=s_adapt)
        if backend not in BACKENDS:
            raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if S_db is not None and X_db is not None:
            raise InputError("give S_db or X_db, not both")
        self.backend = backend
        self.latency = array("d")           # seconds per add(), 8 bytes a query
        self.t = -1
        self.use_q = None
        self.descriptors = X_db is not None
        self.M = None
        self._off = None                    # the float64 offset of the raw values (query 0's min)
        D = None
        if S_db is not None:
            S_db = as_matrix(S_db, "S_db")
            if S_db.shape[0] != S_db.shape[1]:
                raise InputError(f"S_db must be M x M, got {S_db.shape[0]} x {S_db.shape[1]}")
            if S_db.shape[0] < 2:
                raise InputError("S_db needs M >= 2 database images (its factors divide by M - 1)")
            warn_if_asymmetric(S_db, "S_db", stacklevel=3)
            lo, scale = normalization(S_db, "S_db", self.params.normalize)
            D = (S_db, lo, scale)           # normalised block by block where it is stored
            self.M = S_db.shape[0]
        X = None
        if X_db is not None:
            X = l2_normalize_rows(X_db, "X_db")
            if X.shape[0] < 2:
                raise InputError("X_db needs M >= 2 descriptors (the database factors divide by M - 1)")
            self.M = X.shape[0]
        if backend == "numpy":
            self._ref = None
            self._ref_D = None
            if D is not None:
                S_db, lo, scale = D
                self._ref_D = np.asarray(S_db, dtype=np.float64)
                if scale is not None:
                    self._ref_D = (self._ref_D - lo) * scale
            if X is not None:
                Xd = X.astype(np.float64)
                self._ref_D = Xd @ Xd.T
                if self.params.normalize:
                    self._ref_D = ref_norm(self._ref_D, "X_db X_db^T")
                self._X = X
                self._xq = []
            self.device = "numpy (float64 reference)"
            return
        self.handle = get_handle(device)
        self.device = self.handle.description
        # every kernel is built here (the device buffers too once M is known), never in add()
        self._dev = _DeviceState(self.handle, self.params, self.plan, D, X, self.M)

    # -- the public interface ---------------------------------------------------------------
    def _check_open(self):
        if self.closed:
            raise InputError("this Online object is closed")
        if self.failed is not None:
            raise InputError(f"this Online object failed ({self.failed}); start a new one")
        if self.ended:
            raise InputError("the stream has ended: flush() was called (a column, once "
                             "answered, never changes); start a new Online object")

    def add(self, s=None, s_q=None, *, x=None):
        """Query t: its M similarities s to the database (and s_q, see the class docstring),
        or its descriptor x with X_db. Returns the answer for query t - lag (float32, M) or None."""
        t0 = time.perf_counter()
        self._check_open()
        if self.descriptors:
            if s is not None or s_q is not None:
                raise InputError("this Online was built with X_db: pass the query descriptor "
                                 "as x=, not s / s_q")
            if x is None:
                raise InputError("x (the query descriptor) is required with X_db")
        else:
            if x is not None:
                raise InputError("x needs an Online built with X_db (descriptor mode); pass the "
                                 "similarities s (and s_q) instead")
            if s is None:
                raise InputError("s (the query's similarities to the database) is required")
        t = self.t + 1
        prev = min(t, self.plan.window - 1)
        sv = xn = None
        if self.descriptors:
            xv = _vector(x, "x")
            d = self._X.shape[1] if self.backend == "numpy" else self._dev.d_in
            if xv.shape[0] != d:
                raise InputError(f"x must have the descriptor length d = {d} of X_db, got {xv.shape[0]}")
            nrm = float(np.linalg.norm(xv.astype(np.float64)))
            if nrm == 0:
                raise InputError("x is an all-zero descriptor: it cannot be L2-normalised")
            xn = (xv / nrm).astype(np.float32)
        else:
            sv = np.asarray(_vector(s, "s", self.M), dtype=np.float64)
            big = np.abs(sv) > FLOAT32_MAX
            if big.any():
                k = int(np.flatnonzero(big)[0])
                raise InputError(f"s of query {t} has values beyond float32's range (the device "
                                 f"stores float32); the first is {sv[k]:g} at [{k}]")
            off = float(sv.min()) if self._off is None else self._off
            far = np.abs(sv - off) > FLOAT32_MAX
            if far.any():
                k = int(np.flatnonzero(far)[0])
                raise InputError(f"s of query {t}: {sv[k]:g} at [{k}] is too far from query 0's "
                                 f"minimum {off:g} for float32 (stored relative to it)")
            if s_q is not None:
                s_q = _vector(s_q, "s_q")
                if s_q.shape[0] > t:
                    raise InputError(f"s_q has {s_q.shape[0]} values but only {t} queries came "
                                     f"before query {t}")
                if s_q.shape[0] < prev:
                    raise InputError(f"s_q must hold the similarities to the {prev} most recent "
                                     f"previous queries (most recent last), got {s_q.shape[0]}")
            if t > 0:
                given = s_q is not None
                if self.use_q is None:
                    self.use_q = given
                elif given != self.use_q:
                    raise InputError(f"s_q {'given' if given else 'missing'} at query {t} but "
                                     f"{'not ' if given else ''}at query 1: the query factors are "
                                     "on or off for the whole run")
            if self.M is None:
                self.M = sv.shape[0]
                if self.backend == "opencl":
                    self._dev.allocate(self.M)
            self._off = off
        if self.descriptors and t > 0:
            self.use_q = True
        self.t = t
        try:
            if self.backend == "numpy":
                out = self._add_numpy(sv, s_q, xn)
            else:
                out = self._dev.add(sv, s_q, xn, bool(self.use_q), self._off)
        except DivergenceError as e:
            self.failed = f"DivergenceError at query {t}"
            raise e from None
        self.latency.append(time.perf_counter() - t0)
        return out

    def _add_numpy(self, s, s_q, x):
        if self._ref is None:
            p = self.plan
            self._ref = OnlineReference(self._ref_D, self.params, lag=p.lag, window=p.window,
                                        active=p.active, sweeps=p.sweeps, warmup=p.warmup,
                                        q_count=p.q_count, q_far=p.q_far, causal=p.causal,
                                        s_range=p.s_range, q_range=p.q_range, enhance=p.enhance,
                                        s_adapt=p.s_adapt, s_clip=p.s_clip, q_clip=p.q_clip,
                                        M=self.M)
        if x is not None:
            x64 = x.astype(np.float64)
            s = self._X.astype(np.float64) @ x64
            prev = min(self.t, self.plan.window - 1)
            s_q = np.array([float(q @ x64) for q in self._xq[len(self._xq) - prev:]]) if self.t else None
            self._xq.append(x.astype(np.float64))
            if len(self._xq) > self.plan.window:
                self._xq.pop(0)
        return self._ref.add(s, s_q if self.use_q else None)

    def flush(self) -> list:
        """The answers still pending at the end of a run (queries t - lag + 1 .. t), oldest
        first. It ends the stream: add() or flush() after it is an InputError."""
        self._check_open()
        self.ended = True
        if self.t < 0:
            return []
        if self.backend == "numpy":
            return self._ref.flush()
        return self._dev.flush(min(self.plan.lag, self.t + 1))

    def _state(self, name, default):
        src = self._ref if self.backend == "numpy" else self._dev
        return getattr(src, name) if src is not None else default

    @property
    def w_seq(self) -> float:
        """The current sequence weight (after backoffs)."""
        return self._state("w", self.params.w_seq if self.params.seq else 0.0)

    @property
    def backoffs(self) -> int:
        return self._state("backoffs", 0)

    @property
    def sweeps_done(self) -> list:
        """Sweeps run at each arrival after its last backoff (those the answer rests on)."""
        return list(self._state("sweeps_done", []))

    @property
    def sweeps_total(self) -> list:
        """Sweeps run at each arrival, those before a backoff included."""
        return list(self._state("sweeps_total", []))

    @property
    def stopped(self) -> list:
        """Per arrival: its last sweep moved no node by tol or more (SPEC 4's convergence)."""
        return list(self._state("stopped", []))

    def close(self):
        if self._dev is not None:
            self._dev.release()
            self._dev = None
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


# ------------------------------------------------------------------------------ device state


class _DeviceState:
    """Buffers, kernels and the per-arrival protocol of the OpenCL backend (one Online).
    The kernels are built at construction; the buffers once M is known (at construction
    with S_db or X_db, else at the first arrival: allocate())."""

    def __init__(self, h, params, plan: Plan, D=None, X=None, M=None):
        self.h, self.params, self.plan = h, params, plan
        self.bufs = []
        self.M = None
        try:
            side = None
            if X is not None:
                side = Side(X, "X_db", params.w_loop_db, params.w_excl_db, params.normalize)
            self._build_kernels(D is not None, side)
            if M is not None:
                self.allocate(M, D, X, side)
        except BaseException:
            self.release()
            raise

    # ---------------------------------------------------------------- setup
    def _build_kernels(self, dense_db: bool, side):
        h, p, plan = self.h, self.params, self.plan
        self.V = V = CPU_VEC if h.is_cpu else OTHER_VEC
        self.W = plan.window
        # pa / pn rows: the active columns (all of the window during the warm-up) and squares
        self.Acap = Acap = max(plan.active, min(plan.warmup, plan.window))
        self.lowrank = side is not None
        self.db_mode = 1 if dense_db else (0 if side is None else (2 if p.method == "mul" else 3))
        defines = {"PRCL_V": V, "PRCL_PADL": PAD_LEFT, "PRCL_MIN": int(p.method == "min"),
                   "PRCL_DB_MODE": self.db_mode, "PRCL_CLIP_LO": f"{CLIP[0]!r}f",
                   "PRCL_CLIP_HI": f"{CLIP[1]!r}f"}
        defines.update(line_defines(p.L, plan.causal, plan.lag, p.seq_target == "mean"))
        if dense_db:
            rows = 2 if h.is_cpu else 1
            cols = min(6, Acap) if h.is_cpu and V > 1 else 1
            self.db_rows, self.db_cols = rows, cols
            dd = dict(defines, PRCL_DB_ROWS=rows, PRCL_DB_COLS=cols)
            self.k_db = h.kernel([KERNEL_FILE], "prcl_online_db", dd)
            self.l_db = h.local_size(self.k_db, 8 if h.is_cpu else 64)
        if self.lowrank:
            # one group holds the rows of a steady-state sweep: [P; P^2] (mul), P (min)
            self.lr_rows = min(12, 2 * plan.active if self.db_mode == 2 else plan.active)
            lr = dict(defines, PRCL_LR_ROWS=self.lr_rows)
            self.k_comp = h.kernel([KERNEL_FILE], "prcl_online_lr_compress", lr)
            self.k_red = h.kernel([KERNEL_FILE], "prcl_online_lr_reduce", lr)
            self.k_exp = h.kernel([KERNEL_FILE], "prcl_online_lr_expand", lr)
            self.k_dots = h.kernel([KERNEL_FILE], "prcl_online_dots", defines)
            self.l_1d = h.local_size(self.k_red, 64)
            self.l_exp = h.local_size(self.k_exp, 16 if h.is_cpu else 64)
            if self.db_mode == 3:
                self.scan_dv = -(-side.d // 8)
                base = {**scan_defines(h, self.scan_dv), "PRCL_TILE": 1, "PRCL_FIRST": 1,
                        "PRCL_OUT_T": 1}
                self.k_scan = h.kernel(["lowrank.cl"], "prcl_min_scan", base)
                self.l_scan = h.local_size(self.k_scan, 1 if h.is_cpu else 64)
                self.k_pack = h.kernel([KERNEL_FILE], "prcl_online_pack", defines)
        self.k_sweep = h.kernel([KERNEL_FILE], "prcl_online_sweep", defines)
        self.k_arrive = h.kernel([KERNEL_FILE], "prcl_online_arrive", defines)
        self.k_affine = h.kernel([KERNEL_FILE], "prcl_online_affine", defines)
        self.k_reset = h.kernel([KERNEL_FILE], "prcl_online_reset", defines)
        self.k_acc = h.kernel([KERNEL_FILE], "prcl_online_acc_affine", defines)
        self.l_sweep = h.local_size(self.k_sweep, 16 if h.is_cpu else 64, local_bytes_per_item=4)
        self.l_row = h.local_size(self.k_arrive, 64)
        if plan.enhance == "contrast":
            self.k_z = bl_kernel(h, "prcl_zscore")
            self.l_z = h.local_size(self.k_z, 64)

    def _buf(self, nfloats, host=False, dtype=np.float32):
        cl = self.h.cl
        nbytes = int(nfloats) * np.dtype(dtype).itemsize
        if host or self.h.is_cpu:
            b = _alloc(self.h, -(-nbytes // 4))
        else:
            b = cl.Buffer(self.h.context, cl.mem_flags.READ_WRITE, nbytes)
        cl.enqueue_fill_buffer(self.h.queue, b, np.float32(0), 0, 4 * (-(-nbytes // 4)))
        self.bufs.append(b)
        return b

    def allocate(self, M, D=None, X=None, side=None):
        """The device buffers for M database images (and the uploads of D or the descriptors)."""
        h, p, plan, V, W, Acap = self.h, self.params, self.plan, self.V, self.W, self.Acap
        cl = h.cl
        self.M = M
        Ms = PAD_LEFT + -(-(M + 2 * V) // 32) * 32                # row stride (128-byte rows)
        if Ms % 256 == 0:               # rows a multiple of 1 KB apart share L1 sets (4K aliasing)
            Ms += 32
        self.Ms = Ms
        self.w = p.w_seq if p.seq else 0.0
        self.backoffs = 0
        self.sweeps_done = array("i")
        self.sweeps_total = array("i")
        self.stopped = array("b")
        self.t = -1
        self.na = 0                 # active columns now
        self.nw = 0                 # window columns now
        self.s_rng = _Range(plan.s_range, until=None if plan.s_adapt == "running" else W,
                            k=ROBUST_K)
        self.q_rng = _Range(plan.q_range)
        self.q_sum, self.q_n = 0.0, 0
        self.n_out = 0
        self.raw_off = 0.0          # the offset of the stored raw values (set per arrival)
        self.qraw = np.zeros((W, W), dtype=np.float64)    # raw S_q among the window slots
        # device buffers
        self.ring_p = self._buf(2 * W * Ms)
        self.ring_raw = self._buf(2 * W * Ms)
        self.pa = [self._buf(2 * Acap * Ms), self._buf(2 * Acap * Ms)]
        self.cur = 0
        self.dbv = self._buf(2 * Acap * Ms)
        self.snew = self._buf(max(Ms, M + W + 16))    # + the similarities to the query ring
        self.qw = self._buf(2 * Acap * W + Acap + 16)
        self.acc = self._buf(2 * Ms)
        self.flags = cl.Buffer(h.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                               hostbuf=np.zeros(2, dtype=np.int32))
        self.bufs.append(self.flags)
        self.slot = 0
        self._flags_host = np.zeros(1, dtype=np.int32)
        adb = np.ones(Ms, dtype=np.float32)
        gdb = np.zeros(Ms, dtype=np.float32)
        self.scan = None
        self.c_ldb = self.c_edb = 0.0
        if D is not None:
            S_db, lo, scale = D
            self.c_ldb = p.w_loop_db / (M - 1)
            self.c_edb = p.w_excl_db / (M - 1)
            idx = np.arange(M)
            Dp = np.ones((M, Ms), dtype=np.float32)             # padding 1: adds nothing
            view = Dp[:, PAD_LEFT:PAD_LEFT + M]
            fill_normalized(view, S_db, lo, scale)
            view[idx, idx] = 0.0
            rowsum = view.sum(axis=1, dtype=np.float64)
            self.Dbuf = cl.Buffer(h.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                  hostbuf=Dp)
            self.bufs.append(self.Dbuf)
            del Dp, view
            adb[:M] = 1.0 + self.c_ldb * rowsum
        elif X is not None:
            self._setup_lowrank(X, side, adb, gdb)
        self.adb = self._upload(adb)
        self.gdb = self._upload(gdb)
        if plan.enhance == "contrast":
            self.zin = self._buf(M + W + 16)
        h.queue.finish()

    def _upload(self, host):
        cl = self.h.cl
        b = cl.Buffer(self.h.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                      hostbuf=np.ascontiguousarray(host, dtype=np.float32))
        self.bufs.append(b)
        return b

    def _setup_lowrank(self, X, side, adb, gdb):
        M = self.M
        self.d_in = X.shape[1]                          # X: L2-normalised M x d (float32)
        self.c_ldb, self.c_edb = side.c_loop, side.c_excl
        K = side.d + 1
        adb[:M] = 1.0 + side.a
        gdb[:M] = side.g
        # dbv = D~ Y = Lb (Xa^T Y) in kernels (compress, reduce, expand): Xa (M x kp) and
        # LbT (K rows of Ms floats), zero-padded
        V = self.V
        kp = -(-K // V) * V
        self.K, self.kp = K, kp
        self.chunk = 512
        self.chunks = -(-M // self.chunk)
        self.mp = mp = self.chunks * self.chunk
        XaP = np.zeros((mp, kp), dtype=np.float32)            # panels: XaP[kb, i, t] = Xa[i, kb V + t]
        XaP[:M, :K] = side.Xa
        self.XaP = self._upload(np.ascontiguousarray(XaP.reshape(mp, kp // V, V).transpose(1, 0, 2)))
        nb = -(-M // V)
        LbP = np.zeros((nb * V, K), dtype=np.float32)         # panels: LbP[ib, k, t] = Lb[ib V + t, k]
        LbP[:M] = side.Lb
        self.Lb = self._upload(np.ascontiguousarray(LbP.reshape(nb, V, K).transpose(0, 2, 1)))
        self.part = self._buf(self.chunks * 2 * self.Acap * kp)
        self.Zb = self._buf(2 * self.Acap * kp)
        # the similarities of a new query: dots with X_db and with the window's query
        # descriptors (a device ring of W rows), zero-padded to dp
        dp = -(-X.shape[1] // V) * V
        self.dp = dp
        Xn = np.zeros((M, dp), dtype=np.float32)
        Xn[:, :X.shape[1]] = X
        self.Xn = self._upload(Xn)
        self.xq = self._buf(self.W * dp)
        self.xbuf = self._buf(dp)
        if self.db_mode == 3:
            self._setup_scan(side)

    def _setup_scan(self, side):
        """`min` with descriptors: sort each active column, scan it (lowrank.cl prcl_min_scan)."""
        h, cl, M = self.h, self.h.cl, self.M
        Xp = np.zeros((M, 8 * self.scan_dv), dtype=np.float32)
        Xp[:, :side.d] = side.X
        self.scan_X = self._upload(Xp)
        self.scan_a = self._upload(side.a.astype(np.float32))
        self.scan_zero = self._upload(np.zeros(self.Acap, dtype=np.float32))
        self.keys = cl.Buffer(h.context, cl.mem_flags.READ_WRITE | (cl.mem_flags.ALLOC_HOST_PTR if h.is_cpu else 0),
                              8 * self.Acap * M)
        self.bufs.append(self.keys)
        self.scan = self._buf(self.Acap * M + 16)
        self.scan_c_cnt = np.float32(side.c_excl * (1.0 + side.lo / side.s))
        self.scan_c_dot = np.float32(side.c_excl / side.s)

    # ---------------------------------------------------------------- helpers
    def _grid_rows(self):
        l0 = self.l_row
        return (-(-self.M // l0) * l0,), (l0,)

    def _read_row(self, buf, row) -> np.ndarray:
        out = np.empty(self.M, dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, out, buf, src_offset=4 * (row * self.Ms + PAD_LEFT))
        return out

    def _slot(self, col) -> int:
        return col % self.W

    def _norm_args(self):
        """lo, scale, clip of S_hat for the kernels (lo in the units of the stored raw values:
        minus their offset)."""
        return (np.float32(self.s_rng.lo - self.raw_off), np.float32(self.s_rng.scale),
                np.int32(int(self.plan.s_clip)))

    # ---------------------------------------------------------------- one arrival
    def add(self, s, s_q, x, use_q, off):
        """Query t: s (float64, M) with s_q, or the descriptor x (X_db mode); off: the run's
        offset of the raw similarities (float64), subtracted before they are stored in float32."""
        h, M, W, plan = self.h, self.M, self.W, self.plan
        i32 = np.int32
        self.t += 1
        t = self.t
        # 1. the new column's raw values (similarities, or their contrast enhancement)
        on_device = x is not None                   # X_db: s was computed in device memory
        if on_device:
            s, s_q = self._similarities(x)
            off = 0.0
        raw, values, on_device = self._raw(s, off, on_device)
        old_lo, old_scale = self.s_rng.lo, self.s_rng.scale
        changed = self.s_rng.update(values)
        if changed and old_lo is not None:
            self._rescale(old_lo, old_scale)
        # 2. S_q of the new column
        prev = min(t, W - 1)
        if use_q and t > 0:
            sq = np.asarray(s_q, dtype=np.float64)[len(s_q) - prev:]
            self.q_rng.update(sq)
            self.q_sum += float(sq.sum())
            self.q_n += sq.size
            u = self._slot(t)
            for k in range(prev):                   # column t - prev + k
                v = self._slot(t - prev + k)
                self.qraw[u, v] = self.qraw[v, u] = sq[k]
        # 3. window bookkeeping: who freezes, who leaves
        c0_old = max(0, t - W)                      # the window before this arrival: c0_old .. t-1
        c0 = max(0, t - W + 1)
        nw = t + 1 - c0
        na_old = self.na
        na = nw if t < plan.warmup else min(plan.active, nw)
        first_old_active = t - na_old               # old active columns: t - na_old .. t - 1
        n_leave = na_old - (na - 1)                 # old active columns that stop being active
        retire_first = int(n_leave > 0 and first_old_active < c0)
        retire_ring = -1
        if c0 > c0_old and not retire_first and t > 0:
            retire_ring = self._slot(c0_old)        # a frozen column leaves the window
        use_acc = int(plan.q_far)
        pa, pn = self.pa[self.cur], self.pa[1 - self.cur]
        if not on_device:
            self._write_snew(raw)
        g, l = self._grid_rows()
        self.k_arrive(h.queue, g, l, i32(M), i32(self.Ms), i32(W), i32(max(n_leave, 0)),
                      i32(self._slot(max(first_old_active, 0))),
                      i32(retire_first), i32(retire_ring), i32(use_acc), i32(na_old), i32(na),
                      i32(self._slot(t)), self.ring_p, self.ring_raw, pa, pn, self.acc,
                      self.snew, *self._norm_args())
        if retire_first or retire_ring >= 0:
            self.n_out += 1
        self.cur = 1 - self.cur
        self.na, self.nw = na, nw
        self.wbase = self._slot(c0)
        # 4. the query-side weights of this arrival
        self._q_weights(use_q)
        # 5. sweeps
        budget = self.params.max_iter if t < plan.warmup else plan.sweeps
        done = total = 0
        delta = math.inf
        while done < budget:
            delta = self._sweep()
            done += 1
            total += 1
            if not delta <= DIVERGENCE_THRESHOLD and self.w > 0:
                self.w = backoff(self.w)
                self.backoffs += 1
                self._reset()
                self._q_weights(use_q)
                done = 0
                continue
            if not math.isfinite(delta):
                raise DivergenceError(f"the online iterate became non-finite at query {t} with "
                                      f"w_seq = {self.w} and nothing left to back off")
            self.cur = 1 - self.cur             # commit
            if delta < self.params.tol:
                break
        self.sweeps_done.append(done)
        self.sweeps_total.append(total)
        self.stopped.append(int(delta < self.params.tol))
        if t >= plan.lag:
            return self._column(t - plan.lag)
        return None

    def _write_snew(self, raw):
        # not blocking: the host copy lives until the next arrival, and the flags read of the
        # first sweep (in-order queue) completes the transfer first
        self._snew_host = np.ascontiguousarray(raw, dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, self.snew, self._snew_host, is_blocking=False)

    def _raw(self, s, off, on_device):
        """The new column's raw values as stored (float64 on the host), the values in the
        units of the range, and whether they are in snew already: s - off, or the contrast
        enhancement -DD of s (SPEC 7, computed by kernels/baselines.cl's prcl_zscore from
        s - off on the M x 1 column in zin: with X_db the dots wrote s there; -DD does not
        depend on the offset). Sets raw_off, the offset of the stored values."""
        if self.plan.enhance != "contrast":
            self.raw_off = off
            return s - off, s, on_device
        self.raw_off = 0.0
        h, cl, M = self.h, self.h.cl, self.M
        if not on_device:
            self._z_host = np.ascontiguousarray(s - off, dtype=np.float32)
            cl.enqueue_copy(h.queue, self.zin, self._z_host, is_blocking=False)
        l0 = self.l_z
        self.k_z(h.queue, (l0, M), (l0, 1), np.int32(M), np.int32(1), np.int32(SEQSLAM_R // 2),
                 self.zin, self.snew)
        z = np.empty(M, dtype=np.float32)
        cl.enqueue_copy(h.queue, z, self.snew)
        z = z.astype(np.float64)
        return z, z, True

    def _rescale(self, old_lo, old_scale):
        """The range widened: map every stored iterate x to the new units."""
        h, i32, f32 = self.h, np.int32, np.float32
        lo, scale = self.s_rng.lo, self.s_rng.scale
        a = scale / old_scale
        b = (old_lo - lo) * scale
        g, l = self._grid_rows()
        ms = i32(self.Ms)
        self.k_affine(h.queue, g, l, i32(self.M), ms, self.ring_p, i32(0), i32(2 * self.W), f32(a),
                      f32(b), i32(0))
        self.k_affine(h.queue, g, l, i32(self.M), ms, self.pa[self.cur], i32(0), i32(self.na), f32(a),
                      f32(b), i32(self.na))
        if self.plan.q_far and self.n_out:
            self.k_acc(h.queue, g, l, i32(self.M), ms, self.acc, f32(a), f32(b), f32(self.n_out))

    def _q_weights(self, use_q):
        """qw = [c_lq Q (A x W) | c_eq (1 - Q) (A x W) | row sums of the first] for this arrival."""
        A, W, na, nw = self.Acap, self.W, self.na, self.nw
        w = np.zeros(2 * A * W + A + 16, dtype=np.float32)
        self.use_q_now = bool(use_q and nw > 1 and self.q_rng.lo is not None)
        self.use_far = False
        self.far = (0.0, 0.0, 0.0)
        if self.use_q_now:
            p, plan = self.params, self.plan
            # with the far field every seen query counts; without it the window's weight is fixed
            nq = max(self.t + 1, plan.q_count, 2) if plan.q_far else max(plan.q_count, 2)
            c_lq, c_eq = p.w_loop_q / (nq - 1), p.w_excl_q / (nq - 1)
            lo, sc = self.q_rng.lo, self.q_rng.scale
            slots = (np.arange(nw) + (self.t + 1 - nw)) % W
            q = (self.qraw[np.ix_(slots[nw - na:], slots)] - lo) * sc     # na x nw
            if plan.q_clip:                 # weights: Q and 1 - Q in [0, 1]
                np.clip(q, 0.0, 1.0, out=q)
            e = 1.0 - q
            own = (np.arange(na), np.arange(nw - na, nw))                 # each column itself
            q[own] = 0.0
            e[own] = 0.0
            ql = w[:A * W].reshape(A, W)
            qe = w[A * W:2 * A * W].reshape(A, W)
            ql[:na, :nw] = c_lq * q
            qe[:na, :nw] = c_eq * e
            w[2 * A * W:2 * A * W + na] = c_lq * q.sum(axis=1)
            if plan.q_far and self.n_out:
                qbar = (self.q_sum / self.q_n - lo) * sc if self.q_n else 0.0
                if plan.q_clip:
                    qbar = min(max(qbar, 0.0), 1.0)
                self.use_far = True
                self.far = (c_lq * qbar, c_lq * qbar * self.n_out,
                            c_eq * (1.0 - qbar) if p.method == "mul" else 0.0)
        self._qw_host = w                   # kept alive: the copy is not blocking
        self.h.cl.enqueue_copy(self.h.queue, self.qw, w, is_blocking=False)

    def _db_sums(self, pa):
        """The database-side sums of the active columns of iterate pa into dbv."""
        h, M, na = self.h, self.M, self.na
        if self.db_mode == 1:
            l0 = self.l_db
            g0 = -(-(-(-M // self.db_rows)) // l0) * l0
            g1 = -(-na // self.db_cols)
            self.k_db(h.queue, (g0, g1), (l0, 1), np.int32(M), np.int32(self.Ms), np.int32(na),
                      self.Dbuf, pa, self.dbv)
        else:
            self._lowrank_sums(pa)

    def _lowrank_sums(self, pa):
        """dbv = D~ [P; P^2] (`mul`) or D~ P (`min`, then its scan) from the descriptors."""
        h, M, na, i32 = self.h, self.M, self.na, np.int32
        R = 2 * na if self.db_mode == 2 else na
        V, kp, G = self.V, self.kp, -(-R // self.lr_rows)
        self.k_comp(h.queue, (kp // V, self.chunks, G), None, i32(M), i32(self.Ms), i32(R),
                    i32(self.mp), i32(kp), i32(self.chunk), pa, self.XaP, self.part)
        n = R * kp
        l0 = self.l_1d
        self.k_red(h.queue, (-(-n // l0) * l0,), (l0,), i32(R), i32(kp), i32(self.chunks),
                   self.part, self.Zb)
        l0 = self.l_exp
        g0 = -(-(-(-M // V)) // l0) * l0
        self.k_exp(h.queue, (g0, G), (l0, 1), i32(M), i32(self.Ms), i32(R), i32(self.K),
                   self.Zb, self.Lb, self.dbv)
        if self.db_mode == 3:
            self._min_scan(pa)

    def _aux(self):
        """(buffer, offset) of colsum(P^2) of the active columns for the descriptor-mode `mul`
        exclusion: the ones column of Xa in Z, Z[r][d] = sum_i Y_r[i] (rows na.. of [P; P^2]);
        unused (a placeholder) in the other modes."""
        if self.db_mode == 2:
            return self.Zb, np.int32((self.K - 1) * 2 * self.na + self.na)
        return self.dbv, np.int32(0)

    def _min_scan(self, pa):
        h, cl, M, na = self.h, self.h.cl, self.M, self.na
        self.k_pack(h.queue, (-(-M // self.l_row) * self.l_row, na), (self.l_row, 1),
                    np.int32(M), np.int32(self.Ms), np.int32(na), pa, self.keys)
        arr, _ = cl.enqueue_map_buffer(h.queue, self.keys, cl.map_flags.READ | cl.map_flags.WRITE,
                                       0, (na, M), np.uint64)
        try:
            arr.sort(axis=1)
        finally:
            arr.base.release(h.queue)
        ls = self.l_scan
        self.k_scan(h.queue, (-(-na // ls) * ls,), (ls,), np.int32(M), np.int32(na), np.int32(0),
                    self.keys, self.scan_X, self.scan_a, self.scan_zero, self.scan_c_cnt,
                    self.scan_c_dot, np.int64(M), np.int64(1), self.scan)

    def _sweep(self) -> float:
        h, cl, M = self.h, self.h.cl, self.M
        i32, f32 = np.int32, np.float32
        pa, pn = self.pa[self.cur], self.pa[1 - self.cur]
        if self.db_mode:
            self._db_sums(pa)
        l0 = self.l_sweep
        g0 = -(-(-(-M // self.V)) // l0) * l0
        nf = self.nw - self.na
        far = self.far
        self.k_sweep(h.queue, (g0, self.na), (l0, 1), i32(M), i32(self.Ms), i32(self.W),
                     i32(self.Acap), i32(nf), i32(self.na),
                     i32(self.wbase), self.ring_p, self.ring_raw, pa, pn,
                     *self._norm_args(), self.dbv, *self._aux(),
                     self.adb, self.gdb,
                     self.scan if self.scan is not None else self.gdb,
                     f32(self.c_ldb), f32(self.c_edb), self.qw, i32(int(self.use_q_now)),
                     self.acc, i32(int(self.use_far)), f32(far[0]), f32(far[1]), f32(far[2]),
                     f32(self.w), self.flags, i32(self.slot), cl.LocalMemory(4 * l0))
        cl.enqueue_copy(h.queue, self._flags_host, self.flags, src_offset=4 * self.slot)
        self.slot = 1 - self.slot
        return float(self._flags_host.view(np.float32)[0])

    def _reset(self):
        """Divergence: every window column back to its S_hat (frozen ones in the ring too)."""
        h, i32 = self.h, np.int32
        g, l = self._grid_rows()
        self.k_reset(h.queue, g, l, i32(self.M), i32(self.Ms), i32(self.W), i32(self.wbase),
                     i32(self.nw - self.na), i32(self.na), self.ring_p, self.ring_raw,
                     self.pa[self.cur], *self._norm_args())

    def _column(self, col) -> np.ndarray:
        """A copy of the current iterate of window column col."""
        first_active = self.t + 1 - self.na
        if col >= first_active:
            return self._read_row(self.pa[self.cur], col - first_active)
        return self._read_row(self.ring_p, self._slot(col))

    def flush(self, k) -> list:
        return [self._column(self.t - k + 1 + i) for i in range(k)]

    def _similarities(self, x):
        """s = X_db x and s_q = (the window's query descriptors) x on the device, for the
        L2-normalised descriptor x of query t; x joins the ring of query descriptors."""
        h, cl, t, W, M, i32 = self.h, self.h.cl, self.t, self.W, self.M, np.int32
        xp = np.zeros(self.dp, dtype=np.float32)
        xp[:x.shape[0]] = x
        self._x_host = xp                   # kept alive: the uploads are not blocking
        cl.enqueue_copy(h.queue, self.xbuf, xp, is_blocking=False)
        l0 = self.l_row
        out = self.zin if self.plan.enhance == "contrast" else self.snew
        # s into out[0:M], the similarities to the ring of query descriptors after it
        self.k_dots(h.queue, (-(-M // l0) * l0,), (l0,), i32(M), i32(self.dp), self.Xn, self.xbuf,
                    out, i32(0))
        self.k_dots(h.queue, (-(-W // l0) * l0,), (l0,), i32(W), i32(self.dp), self.xq, self.xbuf,
                    out, i32(M))
        both = np.empty(M + W, dtype=np.float32)
        cl.enqueue_copy(h.queue, both, out)           # one read (blocking) for both
        cl.enqueue_copy(h.queue, self.xq, xp, dst_offset=4 * self._slot(t) * self.dp,
                        is_blocking=False)
        prev = min(t, W - 1)
        s_q = both[M + np.array([self._slot(t - prev + k) for k in range(prev)], dtype=np.int64)]
        return both[:M].astype(np.float64), s_q.astype(np.float64)

    def release(self):
        for b in self.bufs:
            try:
                b.release()
            except Exception:
                pass
        self.bufs = []


# ------------------------------------------------------------------------------ replay


@dataclass(repr=False)
class OnlineResult(Result):
    """What online_replay returns: a Result whose S is the online matrix (SPEC 8: column j is
    the answer given at the arrival of query j + lag, the last ones from flush()), with the
    seconds each query took (``latency``, every query: the warm-up included) and per arrival
    the sweeps its answer rests on (``sweeps``: after its last backoff).

    ``iterations`` is every sweep run (those before a backoff included, SPEC 4's total);
    ``converged`` is True when every arrival stopped on SPEC 4's rule (its last sweep moved
    no node by tol or more) rather than on its sweep budget (rare with the default 2 or 3
    sweeps: the online mode bounds the work, it does not iterate to convergence);
    ``converged_queries`` counts the arrivals that did; ``delta`` is not tracked (NaN)."""
    latency: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sweeps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    converged_queries: int = 0

    def __repr__(self):
        lat = self.latency
        med = float(np.median(lat)) * 1e3 if lat.size else math.nan
        return (f"OnlineResult(S={self.S.shape[0]}x{self.S.shape[1]}, sweeps={self.iterations}, "
                f"w_seq={self.w_seq}, backoffs={self.backoffs}, median latency={med:.2f} ms, "
                f"device={self.device!r})")


def latency_stats(latency, warmup: int = 0) -> dict:
    """median, p95, p99 and max of per-query seconds over every query (NaN for an empty run),
    and the max of the first ``warmup`` queries (NaN without)."""
    lat = np.asarray(latency, dtype=np.float64)
    if lat.size == 0:
        out = {k: math.nan for k in ("median", "p95", "p99", "max")}
    else:
        out = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
               "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
    w = lat[:max(0, int(warmup))]
    out["warmup_max"] = float(w.max()) if w.size else math.nan
    return out


def online_replay(S=None, S_db=None, S_q=None, *, X_db=None, X_q=None, progress=None,
                  **kwargs) -> OnlineResult:
    """Replay a recorded run query by query through :class:`Online` (same keyword arguments).

    S (M x N, rows = database) with optional S_db (M x M) and S_q (N x N), or descriptors
    X_db (M x d) and X_q (N x d). ``progress(t, answer_column_index, answer, seconds)`` is
    called after each query (answer None while t < lag). Returns an :class:`OnlineResult`.
    """
    if progress is not None and not callable(progress):
        raise InputError("progress must be a callable (t, j, answer, seconds) or None")
    t0 = time.perf_counter()
    if X_db is not None or X_q is not None:
        if S is not None or S_db is not None or S_q is not None:
            raise InputError("give S (with S_db, S_q) or X_db and X_q, not both")
        if X_db is None or X_q is None:
            raise InputError("X_db and X_q go together: give both")
        X_q = as_matrix(X_q, "X_q")
        N = X_q.shape[0]
        feed = lambda t: {"x": X_q[t]}                       # noqa: E731
        on = Online(X_db=X_db, **kwargs)
        M = on.M
    else:
        if S is None:
            raise InputError("S (M x N similarities) is required, or X_db and X_q")
        S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
        on = Online(S_db, **kwargs)
        W = on.plan.window
        feed = lambda t: {"s": S[:, t],                      # noqa: E731
                          "s_q": None if S_q is None else S_q[t, max(0, t - W + 1):t]}
    out = np.empty((M, N), dtype=np.float32)
    lag = on.plan.lag
    try:
        for t in range(N):
            a = on.add(**feed(t))
            if a is not None:
                out[:, t - lag] = a
            if progress is not None:
                progress(t, t - lag if a is not None else None, a, on.latency[-1])
        for k, col in enumerate(on.flush()):
            out[:, N - min(lag, N) + k] = col
        stopped = np.asarray(on.stopped, dtype=bool)
        params = dict(on.params.as_dict(), **on.plan.as_dict())
        return OnlineResult(S=out, iterations=int(np.sum(on.sweeps_total)),
                            converged=bool(stopped.size and stopped.all()),
                            w_seq=on.w_seq, backoffs=on.backoffs, backend=on.backend,
                            device=on.device, seconds=time.perf_counter() - t0, params=params,
                            latency=np.asarray(on.latency, dtype=np.float64),
                            sweeps=np.asarray(on.sweeps_done, dtype=np.int64),
                            converged_queries=int(stopped.sum()))
    finally:
        on.close()
