"""SIGINT / SIGTERM at a safe point: the long loops (the ICM host loop with a checkpoint,
an online replay with a state file) run inside :func:`deferred`, where the two signals only
record their number; the loop calls :func:`pending` between iterations (queries), writes
its last checkpoint there and raises :class:`Interrupted`. Outside such a region (and in
threads other than the main one, where Python cannot install handlers) the signals act as
usual. The command line turns Interrupted (and KeyboardInterrupt) into one line and exit
code 128 + the signal's number (130 / 143)."""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_state = {"depth": 0, "pending": None, "old": {}}


class Interrupted(KeyboardInterrupt):
    """A run stopped by SIGINT / SIGTERM at a safe point; ``resume``: the file its last
    checkpoint (or online state) went to, or None."""

    def __init__(self, signum: int, resume=None, what: str = "checkpoint"):
        self.signum, self.resume, self.what = int(signum), resume, what
        name = signal.Signals(self.signum).name
        where = f"; the {what} is {resume}" if resume is not None else ""
        super().__init__(f"interrupted by {name}{where}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _record(signum, frame):
    _state["pending"] = signum


@contextmanager
def deferred():
    """SIGINT / SIGTERM inside are recorded for :func:`pending`, not raised (main thread)."""
    main = threading.current_thread() is threading.main_thread()
    if main and _state["depth"] == 0:
        _state["old"] = {s: signal.signal(s, _record) for s in SIGNALS}
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if main and _state["depth"] == 0:
            for s, h in _state["old"].items():
                signal.signal(s, h)
            _state["old"] = {}
            signum, _state["pending"] = _state["pending"], None
            if signum is not None:          # not taken up by the loop: raise it now
                raise Interrupted(signum)


def pending():
    """The number of a signal recorded inside :func:`deferred` (and forget it), or None."""
    signum, _state["pending"] = _state["pending"], None
    return signum
