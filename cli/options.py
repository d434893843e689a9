"""Options and helpers shared by the prcl commands (rasterio's rio/options.py style)."""
from __future__ import annotations

import contextlib
import functools
import math
import re
import sys
import time
import warnings

import shutil
from pathlib import Path

import click
import numpy as np

import prcl
from prcl import io
from prcl.device import get_handle
from prcl.errors import InputError, PrclError
from prcl.hdf5 import GLOBAL_DESCRIPTOR, read_descriptors
from prcl.pairs import read_names
from prcl.eval.plots import require_matplotlib
from prcl.io import check_output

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


# ------------------------------------------------------------------------------ the problem
# INPUT (+ --db / --q) or --db-desc / --q-desc, and the ICM factors: the options and the
# loading shared by `optimize` and `online`.


def problem_opts(q_desc_help="Query descriptors (N x d) instead of INPUT; needs --db-desc."):
    """INPUT and the options naming S, S_db, S_q or the descriptors: the command gets
    ``problem``, a :class:`ProblemSpec` whose usage was checked (check_problem) before any
    work; ``problem.load()`` reads the arrays (after the device is resolved)."""
    return option_group("problem", [
        input_path("input", required=False),
        click.option("--db", "db", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Intra-database similarities S_db (M x M). Default: S_db of an "
                          ".npz/.mat INPUT."),
        click.option("--q", "q", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Intra-query similarities S_q (N x N). Default: S_q of an .npz/.mat INPUT."),
        key_opt,
        click.option("--db-key", metavar="NAME", default=None,
                     help="Array in an .npz/.mat --db or --db-desc (default: S_db, resp. D_db / X_db); "
                          "in an HDF5 --db-desc the dataset of each image (default: global_descriptor)."),
        click.option("--q-key", metavar="NAME", default=None,
                     help="Array in an .npz/.mat --q or --q-desc (default: S_q, resp. D_q / X_q)."),
        click.option("--no-db", is_flag=True, help="Ignore an S_db carried by INPUT (no database factors)."),
        click.option("--no-q", is_flag=True, help="Ignore an S_q carried by INPUT (no query factors)."),
        click.option("--db-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Database descriptors (M x d) instead of INPUT; needs --q-desc. An .h5 / "
                          ".hdf5 file is read in hloc's layout (see --db-prefix, --db-names)."),
        click.option("--q-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help=q_desc_help),
        click.option("--db-prefix", metavar="PREFIX", default=None,
                     help="HDF5 --db-desc (hloc's layout: one group per image, dataset "
                          "global_descriptor): the images whose name starts with PREFIX (e.g. db/), "
                          "sorted by name."),
        click.option("--q-prefix", metavar="PREFIX", default=None,
                     help="HDF5 --q-desc: the images whose name starts with PREFIX (e.g. query/)."),
        click.option("--db-names", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="List file of database image names, one a line: with an HDF5 --db-desc "
                          "the images and their order; otherwise the names of S's rows (for "
                          "--pairs / --matches)."),
        click.option("--q-names", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="List file of query image names (as --db-names, for S's columns)."),
    ], ProblemSpec.checked)


#: Descriptor files read as HDF5 (prcl.hdf5, hloc's layout).
HDF5_EXTENSIONS = (".h5", ".hdf5")


def is_hdf5(path) -> bool:
    return path is not None and Path(path).suffix.lower() in HDF5_EXTENSIONS


class ProblemSpec:
    """What problem_opts named: INPUT (+ --db / --q / keys) or --db-desc / --q-desc (+ HDF5
    prefixes), and the image names (--db-names / --q-names)."""

    def __init__(self, input, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc,
                 db_prefix=None, q_prefix=None, db_names=None, q_names=None):
        self.input, self.db, self.q, self.key, self.db_key, self.q_key = input, db, q, key, db_key, q_key
        self.no_db, self.no_q, self.db_desc, self.q_desc = no_db, no_q, db_desc, q_desc
        self.db_prefix, self.q_prefix, self.db_names, self.q_names = db_prefix, q_prefix, db_names, q_names

    @classmethod
    def checked(cls, **values) -> "ProblemSpec":
        spec = cls(**values)
        check_problem(spec.input, spec.db, spec.q, spec.key, spec.no_db, spec.no_q, spec.db_desc,
                      spec.q_desc)
        check_names_usage(spec.db_desc, spec.db_prefix, spec.db_names, "--db")
        check_names_usage(spec.q_desc, spec.q_prefix, spec.q_names, "--q")
        return spec

    @property
    def descriptors(self) -> bool:
        return self.db_desc is not None

    def load(self) -> "Problem":
        return load_problem(self.input, self.db, self.q, self.key, self.db_key, self.q_key,
                            self.no_db, self.no_q, self.db_desc, self.q_desc, self.db_prefix,
                            self.q_prefix, self.db_names, self.q_names)


def check_names_usage(desc, prefix, names, side):
    """--db-prefix needs an HDF5 --db-desc, and goes without --db-names (likewise --q-)."""
    if prefix is not None and not is_hdf5(desc):
        raise click.UsageError(f"{side}-prefix picks images of an HDF5 {side}-desc "
                               f"({', '.join(HDF5_EXTENSIONS)})")
    if prefix is not None and names is not None:
        raise click.UsageError(f"give either {side}-prefix or {side}-names, not both")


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


class Problem:
    """What load_problem read: ``inputs`` (S, S_db, S_q or X_db, X_q: the keyword arguments
    of the library call), ``files`` (array name -> label, for error messages), ``sources``
    (the facts' source_* entries), ``shape`` (M, N as far as known) and ``has_gt`` (the
    INPUT bundle carries GThard)."""

    def __init__(self, inputs, files, sources, shape, has_gt=False, names=(None, None)):
        self.inputs, self.files, self.sources, self.shape, self.has_gt = inputs, files, sources, shape, has_gt
        self.names = names              # (database names, query names): lists of str, or None

    @property
    def descriptors(self) -> bool:
        return "X_db" in self.inputs


def _side(path, key, name, hint, bundle, input_file, disabled):
    """S_db / S_q: the given file, else the array of that name in INPUT's bundle."""
    if path is not None:
        return io.load_array(path, key, (name,), hint)
    if key is not None:
        if disabled or bundle is None:
            raise click.UsageError(f"{hint} needs {hint[:-4]} FILE or an .npz/.mat INPUT that carries it")
        return io.pick_array(bundle, input_file, key, (name,), hint)
    if disabled or bundle is None or name not in bundle:
        return None, None
    return bundle[name], io.label(input_file, name)


def _rows(A) -> int | None:
    return int(np.shape(A)[0]) if np.ndim(A) == 2 else None


def check_problem(input, db, q, key, no_db, no_q, db_desc, q_desc):
    """Usage errors of problem_opts' combination, before any work (device, files)."""
    desc_mode = db_desc is not None or q_desc is not None
    if desc_mode:
        if db_desc is None or q_desc is None:
            raise click.UsageError("--db-desc and --q-desc go together: give both")
        if input is not None or db is not None or q is not None or key is not None:
            raise click.UsageError("give either INPUT (with --db/--q) or --db-desc/--q-desc, not both")
    elif input is None:
        raise click.UsageError("missing INPUT (or --db-desc and --q-desc)")
    if no_db and db is not None:
        raise click.UsageError("--db and --no-db contradict each other")
    if no_q and q is not None:
        raise click.UsageError("--q and --no-q contradict each other")


def _descriptors(path, key, prefix, names_file, default_keys, hint):
    """(X, label, names) of --db-desc / --q-desc: HDF5 in hloc's layout (prcl.hdf5; names
    from the file), else an array file (names from the list file, if any)."""
    if is_hdf5(path):
        with reported_warnings():
            X, names = read_descriptors(path, prefix or "", names_file, key or GLOBAL_DESCRIPTOR)
        return X, (f"{path}[{prefix}]" if prefix else str(path)), names
    X, lab = io.load_array(path, key, default_keys, hint)
    return X, lab, (read_names(names_file) if names_file is not None else None)


def _check_count(names, count, names_file, what):
    if names is not None and count is not None and len(names) != count:
        raise InputError(f"{names_file}: {len(names)} names for {count} {what}")
    return names


def load_problem(input, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc, db_prefix=None,
                 q_prefix=None, db_names=None, q_names=None) -> Problem:
    """Read the arrays that problem_opts name (checked by check_problem; an .npz / .mat INPUT
    opened once) and the image names (HDF5 descriptors, or --db-names / --q-names)."""
    if db_desc is not None:
        X_db, lab_db, n_db = _descriptors(db_desc, db_key, db_prefix, db_names, ("D_db", "X_db"),
                                          "--db-key")
        X_q, lab_q, n_q = _descriptors(q_desc, q_key, q_prefix, q_names, ("D_q", "X_q"), "--q-key")
        shape = (_rows(X_db), _rows(X_q))
        names = (_check_count(n_db, shape[0], db_names, "database descriptors (rows of --db-desc)"),
                 _check_count(n_q, shape[1], q_names, "query descriptors (rows of --q-desc)"))
        return Problem(dict(X_db=X_db, X_q=X_q), {"X_db": lab_db, "X_q": lab_q, "S": f"{lab_db} x {lab_q}"},
                       {"db_desc": lab_db, "q_desc": lab_q}, shape, names=names)
    bundle = io.open_bundle(input)              # .npz / .mat: opened once, arrays read once
    if bundle is not None:
        S, lab_s = io.pick_array(bundle, input, key, ("S",), "--key")
    else:
        S, lab_s = io.load_array(input, key, ("S",), "--key")
    try:
        S_db, lab_db = _side(db, db_key, "S_db", "--db-key", bundle, input, no_db)
        S_q, lab_q = _side(q, q_key, "S_q", "--q-key", bundle, input, no_q)
        has_gt = bundle is not None and ("GThard" in bundle or "GT" in bundle)
    finally:
        if bundle is not None:
            bundle.close()                      # every array it holds has been read
    shape = tuple(int(x) for x in np.shape(S)) if np.ndim(S) == 2 else (None, None)
    info(f"S: {lab_s}" + (f", S_db: {lab_db}" if lab_db else ", no S_db")
         + (f", S_q: {lab_q}" if lab_q else ", no S_q"), level=1)
    names = (_check_count(read_names(db_names) if db_names else None, shape[0], db_names,
                          f"database images (rows of {lab_s})"),
             _check_count(read_names(q_names) if q_names else None, shape[1], q_names,
                          f"query images (columns of {lab_s})"))
    return Problem(dict(S=S, S_db=S_db, S_q=S_q), {"S": lab_s, "S_db": lab_db, "S_q": lab_q},
                   {"input": lab_s, "db": lab_db or "", "q": lab_q or ""}, shape, has_gt, names)


def result_facts(result, sources: dict) -> dict:
    """The facts written beside S in an .npz output."""
    facts = {
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "w_seq": float(result.w_seq),
        "backoffs": int(result.backoffs),
        "delta": float(result.delta),
        "seconds": float(result.seconds),
        "device": str(result.device),
        "backend": str(result.backend),
        "prcl_version": prcl.__version__,
    }
    for k, v in (result.params or {}).items():
        facts[f"param_{k}"] = v
    choice = getattr(result, "choice", None)
    if choice is not None:                     # what the defaults chose, and why
        facts["choice"] = choice.line()
    for k, v in sources.items():
        facts[f"source_{k}"] = v
    return facts
