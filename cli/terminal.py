"""What a command draws on the terminal: a line rewritten in place on stderr (only on a
terminal, never with -q), ICM's progress line on it, and plain aligned text tables."""
from __future__ import annotations

import math
import sys
import time

import shutil


from .context import get_ctx

# ------------------------------------------------------------------------------ progress


class TerminalLine:
    """One line on stderr (or ``stream``), rewritten in place: enabled only on a terminal and
    not with -q; ``_write`` redraws it, ``close`` clears it. Subclasses decide when and what."""

    def __init__(self, stream=None, enabled=None, width=None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)()) and not get_ctx().quiet
        self.enabled = enabled
        # a line longer than the terminal would wrap, and "\r" would not return over it
        self.columns = width or _terminal_columns()
        self.shown = False

    def _write(self, text: str):
        self.stream.write("\r" + text[:max(self.columns - 1, 10)] + "\x1b[K")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self.shown = False


def _terminal_columns() -> int:
    return shutil.get_terminal_size((100, 24)).columns


class Progress(TerminalLine):
    """A progress line on stderr for the ``progress=`` callback of prcl.optimize.

    Shown only when stderr is a terminal, not with -q, and only once a run has lasted
    ``delay`` seconds; redrawn at most ``rate`` times a second; cleared at the end.
    Shows the iteration (of the current budget), delta (vs. tol) and w_seq.
    """

    def __init__(self, max_iter: int, tol: float, stream=None, enabled=None, delay=1.0,
                 rate=10.0, clock=time.monotonic, width=24):
        super().__init__(stream, enabled)
        self.max_iter, self.tol = max_iter, tol
        self.delay, self.min_gap, self.clock, self.width = delay, 1.0 / rate, clock, width
        self.t0 = clock()
        self.last_draw = -math.inf
        self.budget_start = 0
        self.last_w = None
        self.backoffs = 0

    def __call__(self, iteration: int, delta: float, w_seq: float):
        if self.last_w is not None and w_seq != self.last_w:
            self.backoffs += 1
            self.budget_start = iteration - 1        # the budget restarted after a backoff
        self.last_w = w_seq
        if not self.enabled:
            return
        now = self.clock()
        if now - self.t0 < self.delay or now - self.last_draw < self.min_gap:
            return
        self.last_draw = now
        self._draw(iteration, delta, w_seq)

    def line(self, iteration, delta, w_seq) -> str:
        k = iteration - self.budget_start
        frac = min(max(k / self.max_iter, 0.0), 1.0)
        fill = int(round(frac * self.width))
        bar = "#" * fill + "-" * (self.width - fill)
        back = f"  backoffs {self.backoffs}" if self.backoffs else ""
        return (f"ICM [{bar}] iter {k:>4}/{self.max_iter}  delta {delta:9.3g} (tol {self.tol:g})"
                f"  w_seq {w_seq:g}{back}")

    def _draw(self, iteration, delta, w_seq):
        self._write(self.line(iteration, delta, w_seq))


# ------------------------------------------------------------------------------ tables


def format_table(header, rows, aligns=None) -> str:
    """A plain aligned text table (first column left, the others right)."""
    cells = [list(map(str, header))] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    aligns = aligns or ["<"] + [">"] * (len(header) - 1)
    def fmt(r):
        return "  ".join(f"{c:{a}{w}}" for c, a, w in zip(r, aligns, widths)).rstrip()
    lines = [fmt(cells[0]), "  ".join("-" * w for w in widths)]
    lines += [fmt(r) for r in cells[1:]]
    return "\n".join(lines)
