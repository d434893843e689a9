"""The command boundary shared by every prcl command: the verbosity the group hands down
(-v / -q, ``info``), and the one-line errors: a prcl error or warning is attributed to the file
at fault, worded with the command line's option names, and shown as a click error with no
traceback (``handle_errors``, ``reported_warnings``)."""
from __future__ import annotations

import contextlib
import functools
import re
import warnings

import click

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
