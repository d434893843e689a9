"""The click options shared by the prcl commands (rasterio's rio/options.py style): -v / -q,
-o OUT checked before any work, --key, --L, --device, INPUT, the ICM factors
(``FACTOR_OPTIONS``) and ``option_group``, which hands a command one argument per group; and
--plot DIR. The command boundary's helpers (``info``, ``handle_errors`` ...: cli/context.py) and
the terminal's (``Progress``, ``format_table``: cli/terminal.py) are re-exported here, so
``from cli import options`` finds them as before; the problem a command reads is
cli/problem.py."""
from __future__ import annotations

import functools

from pathlib import Path

import click

from prcl.device import get_handle
from prcl.errors import PrclError
from prcl.eval.plots import require_matplotlib
from prcl.io import check_output

from .context import (Context, attribute, cli_words, data_error, get_ctx, handle_errors,  # noqa: F401
                      info, reported_warnings)
from .terminal import Progress, TerminalLine, format_table  # noqa: F401

# ------------------------------------------------------------------------------ options

def option_group(name: str, opts, build):
    """Click options that reach the command as ONE argument: the decorator adds ``opts`` and
    hands the command ``name=build(**their values)`` instead of the values one by one (so a
    command's function takes about ten parameters). build may raise click's usage errors;
    a PrclError it raises (an invalid parameter) becomes a one-line error like handle_errors'."""
    probe = lambda: None                     # noqa: E731  the options' parameter names
    for opt in opts:
        probe = opt(probe)
    keys = [p.name for p in probe.__click_params__]

    def deco(f):
        @functools.wraps(f)
        def wrapper(*args, **kwargs):
            values = {k: kwargs.pop(k) for k in keys}
            try:
                kwargs[name] = build(**values)
            except PrclError as e:
                raise click.ClickException(cli_words(str(e))) from None
            return f(*args, **kwargs)
        wrapper.__click_params__ = list(getattr(f, "__click_params__", []))
        for opt in reversed(opts):
            wrapper = opt(wrapper)
        return wrapper
    return deco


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
    return get_handle(device)


#: --method, --no-seq, the five weights, --L, --seq-target, --no-normalize: the factors
#: (shared by optimize, online and the candidates' options).
FACTOR_OPTIONS = [
    click.option("--method", type=click.Choice(["mul", "min"]), default="mul", show_default=True,
                 help="Exclusion factor: product (mul) or the paper's min form."),
    click.option("--no-seq", is_flag=True, help="Leave out the sequence factor."),
    nonneg("--w-seq", "Sequence weight (default 0.5 for mul, 0.2 for min)."),
    nonneg("--w-loop-db", "Database loop-closure weight.", 1.0),
    nonneg("--w-excl-db", "Database exclusion weight.", 20.0),
    nonneg("--w-loop-q", "Query loop-closure weight.", 1.0),
    nonneg("--w-excl-q", "Query exclusion weight.", 20.0),
    L_opt,
    click.option("--seq-target", type=click.Choice(["sum", "mean"]), default="sum",
                 show_default=True, help="Sequence target of the seq factor: line sum (SPEC) or mean."),
    click.option("--no-normalize", is_flag=True,
                 help="Use the inputs as given (they must already be in [0, 1])."),
]


def factor_values(method, no_seq, w_seq, w_loop_db, w_excl_db, w_loop_q, w_excl_q, L, seq_target,
                  no_normalize, **rest) -> dict:
    """Params fields from FACTOR_OPTIONS' values (and any other option named as a field)."""
    return dict(method=method, seq=not no_seq, w_seq=w_seq, w_loop_db=w_loop_db,
                w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q, L=L,
                seq_target=seq_target, normalize=not no_normalize, **rest)


# ------------------------------------------------------------------------------ --plot DIR


def plot_dir(path):
    """Check (and create) a --plot DIR before any work (matplotlib present, the folder
    writable); usage errors name the option. Returns it as a Path."""
    require_matplotlib()
    p = Path(path)
    if not p.exists():
        if not p.parent.is_dir():
            raise click.BadParameter(f"{path}: its parent folder {str(p.parent)!r} does not exist",
                                     param_hint="'--plot'")
        try:
            p.mkdir()
        except OSError as e:
            raise click.BadParameter(f"{path}: cannot create the folder ({e.strerror})",
                                     param_hint="'--plot'") from None
    try:
        check_output(p / "pr.png", (".png",))                 # writable, before any work
    except PrclError as e:
        raise click.BadParameter(str(e), param_hint="'--plot'") from None
    return p
