"""The saved state of a prcl.Online stream (``Online.save`` / ``Online.load``): what a robot
whose process restarts needs to give the answers of the uninterrupted stream, bit for bit.

A state file (prcl.persist's format, kind "online state") holds the resolved Params and Plan,
the mode (backend, candidates K, the row kernels' vector width), the map's name and
fingerprint with its preparation (prcl/online/prepare.py: the range of X_db X_db^T, G), the
Online object's stream position (t, the raw offset, the latencies) and its engine: the
OpenCL window's host bookkeeping and the contents of its device buffers (read back as bytes
and written into freshly allocated buffers on load: no OpenCL object is stored), or the host
engine's attributes (the candidate mode, the float64 reference). Loading checks the map
against the fingerprint and any params / plan given against the saved ones, naming what
differs."""
from __future__ import annotations

import numpy as np

from .. import persist
from ..errors import InputError
from ..params import Params, Plan
from ..reference.online import _RunningRange
from . import ranges
from .candidates import CandidateWindow, resolve_k
from .descriptor_side import DescriptorSide
from .prepare import MapPrep

KIND = "online state"
persist.register(ranges.Range)
persist.register(_RunningRange)

#: The Online object's own state.
ONLINE_HOST = ("t", "use_q", "M", "_off", "latency", "ended", "failed", "_xq")
#: The OpenCL window's host state between arrivals.
WINDOW_HOST = ("t", "na", "nw", "s_rng", "q_rng", "q_sum", "q_n", "n_out", "raw_off", "qraw",
               "cur", "slot", "wbase", "w", "backoffs", "sweeps_done", "sweeps_total", "stopped",
               "use_q_now", "use_far", "far")
#: Its device buffers that live across arrivals (the rest is scratch of one sweep).
WINDOW_BUFFERS = ("ring_p", "ring_raw", "acc", "flags", "snew", "qw", "dbv")
#: Attributes of the host engines (reference, candidate window) that belong to the map or the
#: run's parameters, rebuilt by the constructor.
HOST_STATIC = ("params", "plan", "D", "D0", "W_db", "side")
#: The metadata every state file has.
REQUIRED = ("params", "plan", "knobs", "candidates", "backend", "map", "descriptors", "online",
            "engine")


def _buffers(w) -> list:
    out = [(n, getattr(w, n)) for n in WINDOW_BUFFERS] + [("pa0", w.pa[0]), ("pa1", w.pa[1])]
    if isinstance(w.side, DescriptorSide):
        out.append(("side.xq", w.side.xq))
    return out


def _engine(on):
    """The object that runs the arrivals: the OpenCL window, the host candidate window, the
    float64 reference, or None (not made yet)."""
    if on.backend == "numpy":
        return on._ref
    return on._cand if on.candidates is not None else on._dev


def save_state(on, path, extra: dict | None = None):
    """Write the state of Online ``on`` to ``path`` (atomically), with ``extra`` arrays (name ->
    numpy array: the caller's, e.g. the answers of a replay so far)."""
    if on.closed:
        raise InputError("this Online object is closed: its state is gone")
    if on.failed is not None:
        raise InputError(f"this Online object failed ({on.failed}): there is no state to save")
    arrays = {}
    meta = {"params": persist.encode(on.params.as_dict(), arrays, "params"),
            "plan": persist.encode(on.plan.as_dict(), arrays, "plan"),
            "knobs": persist.encode(on.plan.knobs, arrays, "knobs"),
            "candidates": on.candidates, "backend": on.backend, "map": on.map,
            "descriptors": on.descriptors,
            "online": persist.encode({k: getattr(on, k) for k in ONLINE_HOST if hasattr(on, k)},
                                     arrays, "online")}
    if on.prep is not None:
        pm, pa = on.prep.state()
        meta["prep"] = pm
        arrays.update({f"prep.{k}": v for k, v in pa.items()})
    eng = _engine(on)
    meta["engine"] = None
    if eng is not None and on._dev is eng:
        meta["engine"] = persist.encode({k: getattr(eng, k) for k in WINDOW_HOST if hasattr(eng, k)},
                                        arrays, "engine")
        meta["window"] = {"V": eng.V, "Ms": getattr(eng, "Ms", None)}
        if eng.M is not None:
            cl, q = eng.h.cl, eng.h.queue
            q.finish()
            for name, buf in _buffers(eng):
                host = np.empty(buf.size, dtype=np.uint8)
                cl.enqueue_copy(q, host, buf)
                arrays[f"buf.{name}"] = host
    elif eng is not None:
        meta["engine"] = persist.encode({k: v for k, v in vars(eng).items() if k not in HOST_STATIC},
                                        arrays, "engine")
    elif on._dev is not None:
        meta["window"] = {"V": on._dev.V, "Ms": None}
    for k, v in (extra or {}).items():
        arrays[f"extra.{k}"] = np.asarray(v)
    persist.save(path, KIND, meta, arrays)


def _check_map(meta, S_db, X_db, what):
    """The map to build the Online with (S_db, a MapPrep or None), checked against the saved one."""
    saved = meta["map"]
    kind = None if saved is None else saved["kind"]
    given = "S_db" if S_db is not None else ("X_db" if X_db is not None else None)
    if S_db is not None and X_db is not None:
        raise InputError("give S_db or X_db, not both")
    if kind != given:
        have = {None: "no map", "S_db": "S_db (database similarities)",
                "X_db": "X_db (database descriptors)"}
        raise InputError(f"{what} was saved with {have[kind]}, but {have[given]} was given"
                         + (f": pass {kind}=" if kind else ""))
    if kind == "S_db":
        now = persist.fingerprint(S_db)
        if now != saved["fingerprint"]:
            raise InputError(f"{what} was saved for another S_db ("
                             + "; ".join(persist.differences(saved["fingerprint"], now)) + ")")
        return S_db
    if kind == "X_db":
        prep_arrays = {k[5:]: v for k, v in meta["_arrays"].items() if k.startswith("prep.")}
        if isinstance(X_db, MapPrep):
            if X_db.fingerprint != saved["fingerprint"]:
                raise InputError(f"{what} was saved for another X_db (" + "; ".join(
                    persist.differences(saved["fingerprint"], X_db.fingerprint)) + ")")
            if X_db._gram is None and meta["prep"]["gram"] is not None:
                X_db._gram = tuple(meta["prep"]["gram"])
            if X_db._G is None and "G" in prep_arrays:
                X_db._G = (prep_arrays["G"], prep_arrays["xsum"])
            if X_db._moments is None and "diag" in prep_arrays and "xdot" in prep_arrays:
                m = (prep_arrays["diag"], prep_arrays["xdot"])
                if all(v.shape == (X_db.X.shape[0],) and v.dtype == np.float64 for v in m):
                    X_db._moments = m
            return X_db
        return MapPrep.from_state(X_db, meta["prep"], prep_arrays, what)
    return None


def load_state(cls, path, S_db=None, X_db=None, params=None, plan=None, device=None,
               overrides=None, candidates="saved"):
    """(Online, extra arrays) continued from the state at ``path`` (module docstring);
    ``candidates``, where given, must be the saved mode's K (or None). ``cls``: prcl.Online
    (passed in: this module sits below it)."""
    what = f"the online state {path}"
    meta, arrays = persist.load(path, KIND, "the online state")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise InputError(f"{what} is incomplete: no {', '.join(missing)}")
    meta["_arrays"] = arrays
    try:
        p_saved = Params(**persist.decode(meta["params"], arrays))
        knobs = persist.decode(meta["knobs"], arrays)
        plan_saved = Plan(**persist.decode(meta["plan"], arrays), knobs=knobs)
    except InputError:
        raise
    except (TypeError, KeyError, ValueError) as e:
        raise InputError(f"{what}: its parameters do not fit this prcl ({e})") from None
    K = meta["candidates"]
    if candidates != "saved" and (None if candidates is None else resolve_k(candidates)) != K:
        raise InputError(f"{what} was saved with candidates {K}, not {candidates}")
    if params is not None or plan is not None or overrides:
        p_now, plan_now = cls.resolve(params, plan, K, dict(overrides or {}))
        diff = persist.differences(p_saved.as_dict(), p_now.as_dict()) + persist.differences(
            plan_saved.as_dict(), plan_now.as_dict())
        if diff:
            raise InputError(f"{what} was saved with other parameters: " + "; ".join(diff))
    m = _check_map(meta, S_db, X_db, what)
    win = meta.get("window") or {}
    kw = {"X_db": m} if meta["map"] and meta["map"]["kind"] == "X_db" else {}
    on = cls(m if not kw else None, params=p_saved, plan=plan_saved, candidates=K,
                backend=meta["backend"], device=device, vector_width=win.get("V"), **kw)
    try:
        if on.params != p_saved or on.plan.as_dict() != plan_saved.as_dict():
            raise InputError(f"{what}: its parameters resolve differently in this prcl")
        for k, v in persist.decode(meta["online"], arrays).items():
            setattr(on, k, v)
        _restore_engine(on, meta, arrays, what)
    except InputError:
        on.close()
        raise
    except (TypeError, KeyError, ValueError, AttributeError) as e:
        on.close()
        raise InputError(f"{what} is damaged ({type(e).__name__}: {e})") from None
    except BaseException:
        on.close()
        raise
    extra = {k[6:]: v for k, v in arrays.items() if k.startswith("extra.")}
    return on, extra


def _restore_engine(on, meta, arrays, what):
    if meta["engine"] is None:
        return
    state = persist.decode(meta["engine"], arrays)
    if on.backend == "numpy":
        on._make_ref()
        vars(on._ref).update(state)
        return
    if on.candidates is not None:
        if on._cand is None:
            on._cand = CandidateWindow(on.params, on.plan, on.candidates, on.M)
        vars(on._cand).update(state)
        return
    w = on._dev
    if w.M is None and on.M is not None:
        w.allocate(on.M)
    for k, v in state.items():
        setattr(w, k, v)
    if w.M is None:
        return
    if meta["window"]["Ms"] != w.Ms:
        raise InputError(f"{what}: its rows are {meta['window']['Ms']} floats, this device's "
                         f"{w.Ms}")
    cl, q = w.h.cl, w.h.queue
    for name, buf in _buffers(w):
        host = arrays.get(f"buf.{name}")
        if host is None or host.size != buf.size:
            raise InputError(f"{what}: device buffer {name} is missing or of another size")
        cl.enqueue_copy(q, buf, np.ascontiguousarray(host))
    q.finish()
