"""Options and helpers shared by the prcl commands (rasterio's rio/options.py style)."""
from __future__ import annotations

import contextlib
import functools
import math
import re
import sys
import time
import warnings

import click

import prcl
from prcl.errors import PrclError

# ------------------------------------------------------------------------------ context


class Context:
    """What the group hands to its commands: the verbosity (-v/-q)."""

    def __init__(self, verbosity: int = 0):
        self.verbosity = verbosity

    @property
    def quiet(self) -> bool:
        return self.verbosity < 0


def get_ctx() -> Context:
    ctx = click.get_current_context()
    obj = ctx.find_object(Context)
    return obj if obj is not None else Context(0)


def info(message: str, level: int = 0):
    """Print a status line on stderr unless the verbosity is below level (-q is -1)."""
    if get_ctx().verbosity >= level:
        click.echo(message, err=True)


# ------------------------------------------------------------------------------ errors

#: Argument names that prcl's messages start with, to find the file at fault.
_NAMES = r"S_db|S_q|S|X_db|X_q|GThard|GTsoft"
_LEAD = re.compile(rf"^({_NAMES})(?: and ({_NAMES}))?\b")


def attribute(message: str, files: dict) -> str:
    """Prefix a prcl message with the file(s) it is about.

    files maps prcl's argument names (S, S_db, ...) to file labels; the message's leading
    argument name (or "A and B") picks them. Messages about no known argument pass through.
    """
    m = _LEAD.match(message)
    if not m:
        return message
    labels = [files[n] for n in m.groups() if n and files.get(n)]
    labels = list(dict.fromkeys(labels))
    return f"{', '.join(labels)}: {message}" if labels else message


#: Library wording -> command-line wording.
_CLI_WORDS = (
    ("pass S_db=None", "leave out S_db (no --db, or --no-db)"),
    ("pass S_q=None", "leave out S_q (no --q, or --no-q)"),
    ("normalize=False", "--no-normalize"),
)


def cli_words(message: str) -> str:
    for lib, cli in _CLI_WORDS:
        message = message.replace(lib, cli)
    return message


def data_error(err: BaseException, files: dict | None = None) -> click.ClickException:
    return click.ClickException(cli_words(attribute(str(err), files or {})))


def handle_errors(func):
    """Turn library errors into one-line ClickExceptions (exit 1) at the command boundary.

    Commands raise PrclError (already naming the file where one is at fault); MemoryError
    becomes a line too. Click's own usage errors keep exit code 2.
    """
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except click.ClickException:
            raise
        except PrclError as e:
            raise click.ClickException(cli_words(str(e))) from None
        except MemoryError as e:
            raise click.ClickException(f"out of memory{': ' + str(e) if str(e) else ''}") from None
        except OSError as e:          # disk full, I/O errors while writing the output
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            raise click.ClickException(f"{where}{e.strerror or e}") from None
    return wrapper


@contextlib.contextmanager
def reported_warnings(files: dict | None = None):
    """Collect warnings raised inside and print them as one line each on stderr: prcl's own
    (e.g. an asymmetric S_db, with its file) unless -q; anything else only with -v."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            seen = set()
            verbosity = get_ctx().verbosity
            for w in caught:
                text = attribute(str(w.message), files or {})
                if text in seen:
                    continue
                seen.add(text)
                ours = (getattr(w.category, "__module__", "") or "").startswith("prcl")
                if (ours and verbosity >= 0) or verbosity >= 1:
                    click.echo(f"warning: {text}", err=True)


# ------------------------------------------------------------------------------ options

verbose_opt = click.option("--verbose", "-v", count=True, help="More output on stderr (repeatable).")
quiet_opt = click.option("--quiet", "-q", count=True, help="Less output: no summary, no progress bar.")


def _adjust(sign):
    def callback(ctx, param, value):
        if value:
            obj = ctx.find_object(Context)
            if obj is None:
                obj = ctx.ensure_object(Context)
            obj.verbosity += sign * value
    return callback


def verbosity_opts(f):
    """-v/-q on a command as well (``prcl demo -q`` = ``prcl -q demo``)."""
    f = click.option("--verbose", "-v", count=True, expose_value=False, callback=_adjust(+1),
                     help="More output on stderr.")(f)
    f = click.option("--quiet", "-q", count=True, expose_value=False, callback=_adjust(-1),
                     help="Less output on stderr.")(f)
    return f


def output_opt(exts=(".npy", ".npz"), required=True):
    return click.option(
        "--output", "-o", "output", required=required, metavar="OUT",
        type=click.Path(dir_okay=False, writable=False, resolve_path=False),
        callback=check_output_callback(exts),
        help=f"Output file ({' or '.join(exts)}); written atomically (temporary file, then rename).")


def check_output_callback(exts):
    def callback(ctx, param, value):
        if value is None:
            return value
        from prcl.io import check_output
        try:
            check_output(value, exts)
        except PrclError as e:
            raise click.BadParameter(str(e), ctx=ctx, param=param) from None
        return value
    return callback


device_opt = click.option(
    "--device", "-d", metavar="ID", default=None,
    help="OpenCL device: an id from `prcl devices` (e.g. 0:0) or a name part ('nvidia', "
         "'portable:cpu'). Default: $PRCL_DEVICE, $PYOPENCL_CTX, else the best device.")

def key_option(what="INPUT"):
    return click.option("--key", metavar="NAME", default=None,
                        help=f"Array to read from an .npz/.mat {what} (default: S).")


key_opt = key_option()


def _odd(ctx, param, value):
    if value % 2 == 0:
        raise click.BadParameter(f"{value} is even; the sequence length must be odd", ctx=ctx,
                                 param_hint="'--L'")
    return value


L_opt = click.option("--L", "-L", "L", type=click.IntRange(min=1), default=11, show_default=True,
                     metavar="N", callback=_odd,
                     help="Sequence length (odd).")
causal_opt = click.option("--causal", is_flag=True,
                          help="Causal sequence window (past queries only, for online use).")


def nonneg(name, help_text, default=None):
    return click.option(name, type=click.FloatRange(min=0.0), default=default, metavar="X",
                         show_default=default is not None, help=help_text)


def input_path(name="input", required=True, nargs=1):
    return click.argument(name, required=required, nargs=nargs,
                          type=click.Path(exists=True, dir_okay=False))


def resolve_device(device):
    """The Handle for --device, resolved before any work; DeviceError names the choices."""
    from prcl.device import get_handle
    return get_handle(device)


# ------------------------------------------------------------------------------ progress


class Progress:
    """A progress line on stderr for the ``progress=`` callback of prcl.optimize.

    Shown only when stderr is a terminal, not with -q, and only once a run has lasted
    ``delay`` seconds; redrawn at most ``rate`` times a second; cleared at the end.
    Shows the iteration (of the current budget), delta (vs. tol) and w_seq.
    """

    def __init__(self, max_iter: int, tol: float, stream=None, enabled=None, delay=1.0,
                 rate=10.0, clock=time.monotonic, width=24):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)()) and not get_ctx().quiet
        self.enabled = enabled
        self.max_iter, self.tol = max_iter, tol
        self.delay, self.min_gap, self.clock, self.width = delay, 1.0 / rate, clock, width
        self.t0 = clock()
        self.last_draw = -math.inf
        self.budget_start = 0
        self.last_w = None
        self.shown = False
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
        self.stream.write("\r" + self.line(iteration, delta, w_seq) + "\x1b[K")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self.shown = False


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
