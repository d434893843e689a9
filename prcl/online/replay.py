"""Replaying a recorded run through prcl.Online (:func:`online_replay`), its result
(:class:`OnlineResult`) and the latency statistics (:func:`latency_stats`); with ``state=``
the replay saves its stream (prcl/online/state.py) every ``save_every`` queries and when it
is interrupted, and continues from that file when it exists."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .. import interrupt, persist
from ..errors import InputError
from ..eval.sparse import SparseResult
from ..icm.loop import Result
from ..params import Params, Plan
from ..validate import as_matrix, check_inputs
from .online import Online
from .state import load_state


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
    #: with candidates=K: per query, the candidate rows of its answer (ascending)
    candidate_rows: list | None = None

    def to_sparse(self):
        """With candidates: the online matrix as a prcl SparseResult (SPEC 9's metric: an entry
        that is not a candidate is never retrieved)."""
        if self.candidate_rows is None:
            raise InputError("to_sparse() needs a run with candidates=K")
        M, N = self.S.shape
        indptr = np.zeros(N + 1, dtype=np.int64)
        np.cumsum([r.size for r in self.candidate_rows], out=indptr[1:])
        rows = np.concatenate(self.candidate_rows).astype(np.int64)
        cols = np.repeat(np.arange(N), np.diff(indptr))
        return SparseResult(shape=(M, N), indptr=indptr, rows=rows,
                            values=self.S[rows, cols].astype(np.float32),
                            iterations=self.iterations, converged=self.converged,
                            w_seq=self.w_seq, backoffs=self.backoffs, backend=self.backend,
                            device=self.device)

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


def _replay_facts(on, out, crow, lag, N, query_fp) -> dict:
    """The extra arrays of a replay's state: the answers so far (and their candidate rows)
    and the fingerprint of the query stream."""
    n = N if on.ended else max(0, on.t + 1 - lag)
    extra = {"answers": out[:, :n], "queries": np.array(query_fp)}
    if crow is not None:
        rows = crow[:n]
        extra["rows"] = np.concatenate(rows).astype(np.int64) if n else np.zeros(0, np.int64)
        extra["rows_ptr"] = np.cumsum([0] + [r.size for r in rows]).astype(np.int64)
    return extra


def online_replay(S=None, S_db=None, S_q=None, *, X_db=None, X_q=None,
                  params: Params | None = None, plan: Plan | None = None, backend="opencl",
                  device=None, vector_width=None, progress=None, state=None, save_every=None,
                  **overrides) -> OnlineResult:
    """Replay a recorded run query by query through :class:`Online` (params, plan, backend,
    device, vector_width and the keyword overrides as Online takes them).

    S (M x N, rows = database) with optional S_db (M x M) and S_q (N x N), or descriptors
    X_db (M x d) and X_q (N x d). ``progress(t, answer_column_index, answer, seconds)`` is
    called after each query (answer None while t < lag). Returns an :class:`OnlineResult`
    (with ``candidates=K``: its ``candidate_rows`` and ``to_sparse()``).

    ``state``: a file for the stream's state (prcl/online/state.py, with the answers so far):
    where it exists the replay continues from it (the same inputs and parameters, else an
    InputError naming what differs); it is written every ``save_every`` queries (None: only
    at the end), at the end, and at SIGINT / SIGTERM, which then raise
    prcl.interrupt.Interrupted. The result is bit-identical to an uninterrupted replay's.
    """
    candidates = overrides.pop("candidates", None)
    kwargs = dict(params=params, plan=plan, device=device, candidates=candidates, **overrides)
    if progress is not None and not callable(progress):
        raise InputError("progress must be a callable (t, j, answer, seconds) or None")
    if save_every is not None and (isinstance(save_every, bool) or not isinstance(save_every, int)
                                   or save_every < 1):
        raise InputError(f"save_every must be a count of queries >= 1 or None, got {save_every!r}")
    if save_every is not None and state is None:
        raise InputError("save_every needs state= (the file to save to)")
    t0 = time.perf_counter()
    if X_db is not None or X_q is not None:
        if S is not None or S_db is not None or S_q is not None:
            raise InputError("give S (with S_db, S_q) or X_db and X_q, not both")
        if X_db is None or X_q is None:
            raise InputError("X_db and X_q go together: give both")
        X_q = as_matrix(X_q, "X_q")
        N = X_q.shape[0]
        feed = lambda t: {"x": X_q[t]}                       # noqa: E731
        query_fp = {"X_q": persist.fingerprint(X_q)}
        dbmap = {"X_db": X_db}
    else:
        if S is None:
            raise InputError("S (M x N similarities) is required, or X_db and X_q")
        S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
        query_fp = {"S": persist.fingerprint(S), "S_q": persist.fingerprint(S_q)}
        dbmap = {"S_db": S_db}
    query_fp = json.dumps(query_fp, sort_keys=True)
    extra = None
    if state is not None and os.path.exists(state):
        on, extra = load_state(Online, state, **dbmap, params=params, plan=plan, device=device,
                               overrides=overrides, candidates=candidates)
        if str(extra.get("queries")) != query_fp:
            on.close()
            raise InputError(f"the online state {state} was saved for another query stream "
                             f"(S / S_q or X_q differ)")
    else:
        on = Online(**dbmap, backend=backend, vector_width=vector_width, **kwargs)
    M = on.M if on.M is not None else S.shape[0]
    if X_q is None:
        W = on.plan.window
        feed = lambda t: {"s": S[:, t],                      # noqa: E731
                          "s_q": None if S_q is None else S_q[t, max(0, t - W + 1):t]}
    out = np.empty((M, N), dtype=np.float32)
    lag = on.plan.lag
    crow = [None] * N if on.candidates is not None else None
    if extra is not None:
        n = extra["answers"].shape[1]
        out[:, :n] = extra["answers"]
        if crow is not None:
            ptr = extra["rows_ptr"]
            crow[:n] = [extra["rows"][ptr[j]:ptr[j + 1]] for j in range(n)]

    def save():
        on.save_with(state, _replay_facts(on, out, crow, lag, N, query_fp))

    try:
        with interrupt.deferred():
            for t in range(on.t + 1, N) if not on.ended else ():
                a = on.add(**feed(t))
                if a is not None:
                    out[:, t - lag] = a
                    if crow is not None:
                        crow[t - lag] = on.answer_rows[0]
                if progress is not None:
                    progress(t, t - lag if a is not None else None, a, on.latency[-1])
                signum = interrupt.pending()
                if state is not None and (signum is not None or (
                        save_every is not None and (t + 1) % save_every == 0)):
                    save()
                if signum is not None:
                    raise interrupt.Interrupted(signum, state, "online state")
            if not on.ended:
                for k, col in enumerate(on.flush()):
                    out[:, N - min(lag, N) + k] = col
                    if crow is not None:
                        crow[N - min(lag, N) + k] = on.answer_rows[k]
                if state is not None:
                    save()
        stopped = np.asarray(on.stopped, dtype=bool)
        params = dict(on.params.as_dict(), **on.plan.as_dict())
        return OnlineResult(S=out, iterations=int(np.sum(on.sweeps_total)),
                            converged=bool(stopped.size and stopped.all()),
                            w_seq=on.w_seq, backoffs=on.backoffs, backend=on.backend,
                            device=on.device, seconds=time.perf_counter() - t0, params=params,
                            latency=np.asarray(on.latency, dtype=np.float64),
                            sweeps=np.asarray(on.sweeps_done, dtype=np.int64),
                            converged_queries=int(stopped.sum()), candidate_rows=crow)
    finally:
        on.close()
