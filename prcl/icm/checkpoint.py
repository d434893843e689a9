"""Checkpoints of a batch ICM run (``prcl.optimize(..., checkpoint=PATH, resume=True)``): the
host loop's state (w_seq, the backoff, iteration and budget counts, the last delta, the
Chebyshev history of accelerate) and the stepper's (its iterate, the iterate before it where
the update needs it, a pending extrapolation: stepper.get_state / set_state), saved every
``checkpoint_every`` seconds between iterations and at SIGINT / SIGTERM (prcl.interrupt), in
prcl.persist's atomic format with a fingerprint of the run: the mode, the inputs' shapes,
dtypes and sampled values, the parameters, the backend and device. A resumed run continues
from the saved iteration and gives the uninterrupted run's result bit for bit; a checkpoint of
another run is refused with an error naming what differs. A candidate run's checkpoints also
hold its Problem (the candidate lists, S_hat at them and every one-time sum of the streaming
pass: Checkpoint.payload), so that a resume never runs the pass again."""
from __future__ import annotations

import contextlib
import os
import time

from .. import persist
from ..errors import InputError
from .accelerate import Chebyshev
from .loop import LOOP_STATE

KIND = "checkpoint"
#: Seconds between checkpoints by default.
EVERY = 60.0
#: The interval is at least this many times the last save's duration (a 3 GB save of 8 s:
#: 400 s apart), so that checkpoints cost at most 2 % of a run.
SAVE_SHARE = 50.0
persist.register(Chebyshev)

class Checkpoint:
    """Where a run saves (``path``), how often (``every`` seconds, stretched to SAVE_SHARE
    times a save's duration where saves are slow; 0: between every two iterations) and whether it continues from an existing file (``resume``); ``fingerprint``:
    the run's identity (:func:`fingerprint`). ``saves`` / ``seconds`` count the writes."""

    def __init__(self, path, every=EVERY, resume=False, fingerprint=None, clock=time.monotonic):
        self.path, self.every, self.resume = os.fspath(path), float(every), bool(resume)
        self.fingerprint = fingerprint or {}
        self.clock = clock
        self.last = clock()
        self.saves, self.seconds, self.last_save = 0, 0.0, 0.0
        self.what = f"the checkpoint {self.path}"
        #: objects saved with every checkpoint (a candidate run's Problem: the lists and the
        #: streaming pass's sums), read back by :meth:`saved_payload`
        self.payload = {}
        self._file = None

    def exists(self) -> bool:
        """resume and a checkpoint file to resume from."""
        return self.resume and os.path.exists(self.path)

    def _read(self):
        if self._file is None:
            meta, arrays = persist.load(self.path, KIND, "the checkpoint")
            diff = persist.differences(meta.get("fingerprint", {}), self.fingerprint)
            if diff:
                raise InputError(f"{self.what} is of another run: " + "; ".join(diff))
            self._file = meta, arrays
        return self._file

    def saved_payload(self) -> dict:
        """The payload the checkpoint file holds ({} without one)."""
        meta, arrays = self._read()
        try:
            return persist.decode(meta.get("payload", {"__d__": {}}), arrays)
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{self.what} is damaged ({type(e).__name__}: {e})") from None

    def check(self):
        """With resume and an existing file: refuse a checkpoint of another run (its metadata
        only is read here, before the run's buffers exist)."""
        if not (self.resume and os.path.exists(self.path)):
            return
        meta, _ = persist.load(self.path, KIND, "the checkpoint", arrays=False)
        diff = persist.differences(meta.get("fingerprint", {}), self.fingerprint)
        if diff:
            raise InputError(f"{self.what} is of another run: " + "; ".join(diff))

    def restore(self, stepper):
        """The saved loop state (dict of LOOP_STATE) after loading the stepper's, or None
        (start afresh: no resume, or no file yet)."""
        if not self.exists():
            return None
        meta, arrays = self._read()
        self._file = None                   # its memory goes with the stepper's upload
        try:
            small = persist.decode(meta["stepper"], arrays)
            loop = persist.decode(meta["loop"], arrays)
            loop = {k: loop[k] for k in LOOP_STATE}
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{self.what} is damaged ({type(e).__name__}: {e})") from None
        stepper.set_state(small, {k[8:]: v for k, v in arrays.items() if k.startswith("stepper.")})
        self.last = self.clock()
        return loop

    def due(self) -> bool:
        """``every`` seconds since the last save, and (every > 0) at least SAVE_SHARE times the
        last save's own seconds: saving never takes more than 1 / SAVE_SHARE of the run."""
        gap = self.every if self.every == 0 else max(self.every, SAVE_SHARE * self.last_save)
        return self.clock() - self.last >= gap

    def save(self, loop: dict, stepper):
        """Write the loop state and the stepper's (atomically)."""
        t = time.perf_counter()
        arrays = {}
        view = getattr(stepper, "state_view", None)
        with view() if view is not None else contextlib.nullcontext(stepper.get_state()) as (
                small, big):
            meta = {"fingerprint": self.fingerprint, "loop": persist.encode(loop, arrays, "loop"),
                    "stepper": persist.encode(small, arrays, "small"),
                    "payload": persist.encode(self.payload, arrays, "payload")}
            arrays.update({f"stepper.{k}": v for k, v in big.items()})
            persist.save(self.path, KIND, meta, arrays)
        self.saves += 1
        self.last_save = time.perf_counter() - t
        self.seconds += self.last_save
        self.last = self.clock()


def fingerprint(mode: str, inputs: dict, params, backend: str, device: str = "",
                **more) -> dict:
    """The identity of a run: mode, each input's persist.fingerprint, the parameters (as
    dict), the backend and device, and ``more`` (e.g. files: persist.file_facts)."""
    out = {"mode": mode, "inputs": {k: persist.fingerprint(v) for k, v in inputs.items()},
           "params": params.as_dict(), "backend": backend,
           "device": device}
    out.update(more)
    return out


def refuse(checkpoint, what: str):
    """InputError where a run that takes no checkpoint was given one."""
    if checkpoint is not None:
        raise InputError(f"checkpoint= is not supported for {what}")


def make(checkpoint, checkpoint_every, resume, *, mode, inputs, params, backend, device="",
         files=None, **more) -> Checkpoint | None:
    """The Checkpoint of a run's keywords (None without ``checkpoint``), checked against an
    existing file where ``resume``; InputError for bad keywords."""
    if checkpoint is None:
        if resume:
            raise InputError("resume=True continues from a checkpoint: give checkpoint=PATH")
        return None
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, (int, float)) \
            or not checkpoint_every >= 0:
        raise InputError(f"checkpoint_every must be seconds >= 0, got {checkpoint_every!r}")
    if os.path.isdir(checkpoint):
        raise InputError(f"checkpoint {checkpoint} is a folder; give a file name")
    folder = os.path.dirname(os.path.abspath(checkpoint))
    if not os.path.isdir(folder):
        raise InputError(f"checkpoint {checkpoint}: the folder {folder} does not exist")
    if files:
        more["files"] = persist.file_facts(files)
    ck = Checkpoint(checkpoint, checkpoint_every, resume,
                    fingerprint(mode, inputs, params, backend, device, **more))
    ck.check()
    return ck
