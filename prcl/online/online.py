"""Online ICM (SPEC.md section 8): one query at a time, bounded latency and memory.

A robot sees query t after queries 0..t-1 and must answer within its frame time. An
:class:`Online` object keeps a window of the last ``window`` query columns in device memory
and, at each arrival, optimises only the newest ``active`` columns (default
max(lag + 1, L // 2 + 1), + 2 for `mul`), warm-started from their last iterate, for at most ``sweeps``
synchronous ICM sweeps (default 2 for `mul`, 3 for `min`: the latency targets at M = 2133
with the AP of 3 sweeps within 0.03); older window columns are frozen
and serve as the fixed values of the sequence lines and the query-side sums. The answer for
query j is its column at the arrival of query j + lag, divided by its largest value
(``calibrate="max"``, the default; "none": as optimised); it never changes.

The protocol, exactly (the float64 reference is ``prcl.reference.OnlineReference``,
``backend="numpy"``):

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
  samples outside the window or the matrix are dropped. ``start_lines="shift"`` (default):
  the stream's first columns, whose line would reach before query 0, have it shifted forward
  to keep L samples, at most min(lag, L // 2) queries ahead (prcl.reference.online.start_shift;
  "truncate": SPEC 3's border rule alone). Issue 21, measured in benchmarks/README-online.md.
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

Parameters: one :class:`prcl.Params` (the factors, L, causal, enhance, max_iter, ...) and one
:class:`prcl.params.Plan` (lag, window, active, sweeps, warmup, q_count, q_far, the ranges;
prcl.params.make_plan). ``Online(S_db, params=None, plan=None, **overrides)``: each keyword
goes to the one of the two that has it (prcl.params.online_run; any other name is an
InputError). Two Params fields default differently online: ``causal=True`` and
``max_iter=10`` (the warm-up budget). They apply where no Params is given (params=None); a
given Params is used as it is (Params() itself is batch's: causal=False, max_iter=200).

Everything runs in OpenCL kernels: the window (prcl/online/window.py, kernels/window.cl: the
query side, the sequence lines and the update in one kernel, the bookkeeping of an arrival
in one kernel), the database sums of the active columns (prcl/online/dense_side.py: one pass
over D per sweep, all active columns at once; prcl/online/descriptor_side.py with X_db); per
sweep one float is read back, per arrival the answer column. Every kernel is built in the
constructor.
The raw similarities are stored in float32 minus a float64 offset fixed by the host (the
minimum of query 0), so large offsets keep their digits; values beyond float32's range are an
InputError. With ``X_db`` the database side uses the low-rank identities of
prcl/icm/descriptors.py (O(M d) per column) in kernels, `min`'s comparison sums by a
per-column sort (host, on the mapped keys) and a scan (kernels/lowrank.cl); s and s_q of a new
descriptor are dot products on the device (X_db and a ring of the window's query descriptors).
``enhance="contrast"`` (SPEC 7, column-local) runs kernels/contrast.cl's z-score kernel on
each new column, normalised with the fixed range of the z-score bound.

``candidates=K`` (SPEC 9 per arriving query; prcl/online/candidates.py, the rule in
prcl/reference/online_candidates.py): the same protocol with only each window column's
top-K rows of S_hat and of its online SeqConv(S_hat) as variables, every other node at S_hat;
per arrival O(M d) (s = X_db x; `mul`: X_db^T s^2) + O(55 M) (one or two SeqConv columns) +
small work on the candidates, on the host (numpy), no OpenCL device.
"""
from __future__ import annotations

import time
from array import array

import numpy as np

from .. import persist
from ..device import get_handle
from ..errors import DivergenceError, InputError
from ..params import Params, Plan, base_active, online_run
from ..reference.icm import normalize as ref_norm
from ..reference.online import OnlineReference, calibrate_answer
from ..reference.online_candidates import OnlineCandidateReference
from ..validate import as_matrix, check_backend, normalization, warn_if_asymmetric
from .candidates import CandidateWindow, resolve_k
from .prepare import MapPrep
from .state import load_state, save_state
from .window import VECTOR_WIDTHS, Window

#: The largest magnitude a raw value may have on the device.
FLOAT32_MAX = float(np.finfo(np.float32).max)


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


#: The online candidate mode's own defaults, where the caller sets none of them (measured on
#: the packaged data, benchmarks/README-online.md): `mul` with lines reaching min(lag, L // 2)
#: queries ahead and the query factors of the window alone, weakly weighted (with the dense
#: mode's defaults the frozen S_hat of the non-candidates in the query sums and lines
#: outweighs the shrunk candidates: AP 0.48 / 0.81 / 0.89 / 0.01 against 0.97 / 0.91 / 1.00 /
#: 0.58). `min`: the dense mode's defaults (measured best).
CANDIDATE_DEFAULTS = {"mul": {"causal": False, "q_far": False, "q_count": 1000}, "min": {}}


def candidate_defaults(method, params, plan, overrides, lag=None, L=None) -> dict:
    """CANDIDATE_DEFAULTS of the method for the knobs the caller left open (causal only where
    no Params was given: a given Params is used as it is), and the active columns of before
    issue 21's `mul` default, max(lag + 1, L // 2 + 1) (the candidate mode was measured so)."""
    given = set(overrides) | (set(dict(plan.knobs)) if plan is not None else set())
    out = {}
    open_active = overrides.get("active") is None and (plan is None or dict(plan.knobs).get("active") is None)
    if lag is not None and open_active:
        out["active"] = base_active(lag, L)
    for k, v in CANDIDATE_DEFAULTS[method].items():
        if k in given or (k == "causal" and params is not None):
            continue
        out[k] = v
    return out


def resolve(params, plan, candidates, overrides):
    """(Params, Plan) of an Online run (prcl.params.online_run, then the candidate mode's
    defaults where the caller left them open)."""
    p, pl = online_run(params, plan, dict(overrides))
    if candidates is not None:
        extra = candidate_defaults(p.method, params, plan, overrides, pl.lag, p.L)
        if extra:
            p, pl = online_run(params, plan, {**overrides, **extra})
    return p, pl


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

    ``params`` (a prcl.Params, None: the online defaults) and ``plan`` (a prcl.params.Plan,
    None: make_plan's defaults) with ``overrides`` split between them by name (module
    docstring). ``vector_width``: the float vector width of the row kernels (1, 2, 4, 8 or
    16; None: 16 on CPU devices, 4 on others).

    ``candidates=K`` (or True: K = 25): SPEC 9 per arriving query, only each window column's
    K..2K candidate rows are variables (`mul` then defaults to causal=False, q_far=False,
    q_count=1000: CANDIDATE_DEFAULTS) (prcl/online/candidates.py; the rule and its float64
    reference: prcl/reference/online_candidates.py). The answer is then the dense column with
    the non-candidates at the column's lowest candidate value, and ``answer_rows`` holds the
    candidate rows of the answers last returned. It runs on the host (numpy: no OpenCL
    device is used; ``device`` names it), with S_db, X_db or neither.

    Interrupting and resuming (prcl/online/state.py): ``save(path)`` writes the stream's
    state (window, iterates, stream position, plan, the map's preparation), and
    ``Online.load(path, S_db=... or X_db=...)`` continues it: the answers are bit-identical to
    those of the uninterrupted stream. ``Online.prepare(X_db, path=...)``: X_db's one-time
    preparation (the range of X_db X_db^T), saved once; pass the result as ``X_db=``.
    """

    def __init__(self, S_db=None, *, X_db=None, params: Params | None = None,
                 plan: Plan | None = None, backend="opencl", device=None, vector_width=None,
                 candidates=None, **overrides):
        self._dev = None
        self._cand = None
        self.candidates = None if candidates is None else resolve_k(candidates)
        self.closed = False
        self.ended = False          # flush() was called: the stream is over
        self.failed = None          # the message of a DivergenceError: the object refuses work
        self.params, self.plan = resolve(params, plan, self.candidates, overrides)
        check_backend(backend)
        if vector_width is not None and vector_width not in VECTOR_WIDTHS:
            raise InputError(f"vector_width must be one of {', '.join(map(str, VECTOR_WIDTHS))} "
                             f"or None, got {vector_width!r}")
        if S_db is not None and X_db is not None:
            raise InputError("give S_db or X_db, not both")
        self.backend = backend
        self.vector_width = vector_width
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
        self.map = None                     # the map's name and fingerprint (save / load)
        if S_db is not None:
            self.map = {"kind": "S_db", "fingerprint": persist.fingerprint(S_db)}
        prep = None
        if X_db is not None:
            prep = X_db if isinstance(X_db, MapPrep) else MapPrep(X_db)
            X = prep.X
            self.M, self.d = X.shape
            self.map = {"kind": "X_db", "fingerprint": prep.fingerprint}
        self.prep = prep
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
            if self.candidates is not None:
                self.device += f", candidates K = {self.candidates}"
            return
        if self.candidates is not None:
            Dn = None
            if D is not None:
                S_db, lo, scale = D
                Dn = np.asarray(S_db, dtype=np.float64)
                if scale is not None:
                    Dn = (Dn - lo) * scale
                Dn = Dn.astype(np.float32)
            if self.M is not None:
                self._cand = CandidateWindow(
                    self.params, self.plan, self.candidates, self.M, D=Dn, X=X,
                    gram=prep.gram() if X is not None and self.params.normalize else None,
                    G=prep.gram_matrix() if X is not None else None,
                    moments=self._moments(prep))
            self.device = f"host (numpy), candidates K = {self.candidates}"
            return
        self.handle = get_handle(device)
        self.device = self.handle.description
        # every kernel is built here (the device buffers too once M is known), never in add()
        self._dev = Window(self.handle, self.params, self.plan, D, X, vector_width,
                           gram=prep.gram() if X is not None and self.params.normalize else None,
                           moments=self._moments(prep))

    @staticmethod
    def _moments(prep):
        """The map's row sums for its database factors (kept in its preparation and state:
        a restart does not recompute them), None without X_db or where Side reduces X."""
        if prep is None or prep.X.shape[1] > prep.X.shape[0]:
            return None
        return prep.moments()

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
            if xv.shape[0] != self.d:
                raise InputError(f"x must have the descriptor length d = {self.d} of X_db, got "
                                 f"{xv.shape[0]}")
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
                if self.backend == "opencl" and self.candidates is not None:
                    self._cand = CandidateWindow(self.params, self.plan, self.candidates, self.M)
                elif self.backend == "opencl":
                    self._dev.allocate(self.M)
            self._off = off
        if self.descriptors and t > 0:
            self.use_q = True
        self.t = t
        try:
            if self.backend == "numpy":
                out = self._add_numpy(sv, s_q, xn)
            elif self._cand is not None:
                if xn is not None:
                    out = self._cand.add_x(xn)
                else:
                    out = self._cand.add(sv, s_q if self.use_q else None)
            else:
                out = self._dev.add(sv, s_q, xn, bool(self.use_q), self._off)
        except DivergenceError as e:
            self.failed = f"DivergenceError at query {t}"
            raise e from None
        if out is not None and self._dev is not None:           # the OpenCL window; the
            out = calibrate_answer(out, self.plan.calibrate)   # references calibrate theirs
        self.latency.append(time.perf_counter() - t0)
        return out

    def _make_ref(self):
        if self.candidates is not None:
            self._ref = OnlineCandidateReference(self._ref_D, self.params, self.plan,
                                                 self.candidates, M=self.M)
        else:
            self._ref = OnlineReference(self._ref_D, self.params, self.plan, M=self.M)

    def _add_numpy(self, s, s_q, x):
        if self._ref is None:
            self._make_ref()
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
            return self._ref.flush()            # the references (and CandidateWindow, one of
        if self._cand is not None:              # them) calibrate their answers
            return self._cand.flush()
        return [calibrate_answer(a, self.plan.calibrate)
                for a in self._dev.flush(min(self.plan.lag, self.t + 1))]

    def _state(self, name, default):
        src = self._ref if self.backend == "numpy" else (
            self._cand if self.candidates is not None else self._dev)
        return getattr(src, name) if src is not None else default

    @property
    def answer_rows(self) -> list:
        """With candidates: the candidate rows (ascending) of each answer the last add() or
        flush() returned (oldest first); [] without candidates or while nothing was answered."""
        return list(self._state("answer_rows", [])) if self.candidates is not None else []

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

    # -- interrupting and resuming (prcl/online/state.py) --------------------------------------
    def save(self, path):
        """Write this stream's state to ``path`` (atomically); continue it with Online.load."""
        self.save_with(path)

    def save_with(self, path, extra: dict | None = None):
        """save(path) with ``extra`` arrays beside the state (Online.load ignores them;
        prcl.online.state.load_state returns them)."""
        save_state(self, path, extra)

    @classmethod
    def load(cls, path, S_db=None, *, X_db=None, params=None, plan=None, device=None,
             **overrides) -> "Online":
        """The stream saved at ``path``, continued: give the map it was saved with (S_db, or
        X_db: the descriptors or their MapPrep); params / plan / overrides, where given, must
        match the saved ones (an InputError names what differs)."""
        return load_state(cls, path, S_db=S_db, X_db=X_db, params=params, plan=plan, device=device,
                          overrides=overrides)[0]

    #: (Params, Plan) of the keywords (module function resolve)
    resolve = staticmethod(resolve)

    @staticmethod
    def prepare(X_db, path=None, candidates=False) -> MapPrep:
        """X_db's one-time preparation (L2-normalised rows, the range of X_db X_db^T; with
        ``candidates`` also X^T X for the candidate mode), read from ``path`` where it holds
        this map's and else computed (and written there). Pass it as ``Online(X_db=prep)``."""
        return MapPrep.prepare(X_db, path, candidates)

    def close(self):
        if self._dev is not None:
            self._dev.release()
            self._dev = None
        self._cand = None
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
