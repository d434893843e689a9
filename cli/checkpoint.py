"""The command line's interrupting and resuming: the options --checkpoint / --checkpoint-every /
--resume (prcl optimize) and --state / --save-every (prcl online), and :func:`interruptible`,
which makes SIGINT and SIGTERM end a command with one line on stderr saying where to resume
from, no partial output (every output is written atomically) and exit code 130 / 143."""
from __future__ import annotations

import functools
import os
import signal

import click

import prcl
from prcl import persist
from prcl.interrupt import Interrupted

CHECKPOINT_OPTIONS = [
    click.option("--checkpoint", "checkpoint", metavar="FILE", default=None,
                 type=click.Path(dir_okay=False),
                 help="Save the run's state to FILE every --checkpoint-every seconds and when "
                      "interrupted (SIGINT / SIGTERM): continue it with --resume (dense, "
                      "descriptor and candidate runs; with --index the index's lists are kept "
                      "in FILE.lists, so a resume does not search again)."),
    click.option("--checkpoint-every", type=click.FloatRange(min=0.0), default=60.0,
                 show_default=True, metavar="SECONDS",
                 help="Seconds between checkpoints (at least 50 times a save's own seconds: "
                      "saving costs at most 2 % of the run; 0: before every iteration)."),
    click.option("--resume", is_flag=True,
                 help="Continue from --checkpoint FILE where it exists (the same inputs and "
                      "parameters, else an error naming what differs): the result is "
                      "bit-identical to an uninterrupted run's."),
]


def checkpoint_values(checkpoint, checkpoint_every, resume) -> dict:
    if resume and checkpoint is None:
        raise click.UsageError("--resume continues from a checkpoint: give --checkpoint FILE")
    if checkpoint is None:
        return {}
    return {"checkpoint": checkpoint, "checkpoint_every": checkpoint_every, "resume": resume}


LISTS_KIND = "index lists"


def index_lists(ckpt: dict, search):
    """--index's CandidateLists: with --checkpoint FILE they are kept in FILE.lists (written
    once, atomically, after the search), and --resume reads them from there instead of
    searching again (the checkpoint's fingerprint then checks them against the run)."""
    path = ckpt["checkpoint"] + ".lists" if ckpt else None
    if path and ckpt.get("resume") and os.path.exists(path):
        meta, arrays = persist.load(path, LISTS_KIND, "the index's lists")
        return prcl.CandidateLists(arrays["rows"], meta["s_range"], meta["db_range"],
                                   meta["q_range"], M=meta["M"])
    lists = search()
    if path:
        persist.save(path, LISTS_KIND, {"s_range": lists.s_range, "db_range": lists.db_range,
                                        "q_range": lists.q_range, "M": lists.M},
                     {"rows": lists.rows})
    return lists


STATE_OPTIONS = [
    click.option("--state", "state", metavar="FILE", default=None,
                 type=click.Path(dir_okay=False),
                 help="The stream's state (prcl.Online.save, with the answers so far): continued "
                      "from FILE where it exists, saved every --save-every queries, at the end "
                      "and when interrupted (SIGINT / SIGTERM)."),
    click.option("--save-every", type=click.IntRange(min=1), default=None, metavar="N",
                 help="With --state: save it every N queries (default: only at the end and "
                      "when interrupted)."),
]


def state_values(state, save_every) -> dict:
    if save_every is not None and state is None:
        raise click.UsageError("--save-every needs --state FILE")
    return {} if state is None else {"state": state, "save_every": save_every}


def input_files(spec) -> list:
    """The input files a problem_opts spec names (their sizes and mtimes join a checkpoint's
    fingerprint)."""
    return sorted({str(getattr(spec, a)) for a in ("input", "db", "q", "db_desc", "q_desc")
                   if getattr(spec, a, None) is not None})


def _raise(signum, frame):
    raise Interrupted(signum)


def interruptible(func):
    """SIGINT / SIGTERM during the command: one line naming the checkpoint to resume from
    (prcl.interrupt.Interrupted's, where the run had one) and exit 128 + the signal number."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        old = {s: signal.signal(s, _raise) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            return func(*args, **kwargs)
        except KeyboardInterrupt as e:      # Interrupted is one
            signum = e.signum if isinstance(e, Interrupted) else signal.SIGINT
            name = signal.Signals(signum).name
            resume = getattr(e, "resume", None)
            if resume is None:
                where = "no output written, nothing to resume from"
            elif getattr(e, "what", "") == "online state":
                where = f"no output written; the stream's state is in {resume}: run the same " \
                        "command again to continue"
            else:
                where = f"no output written; the last checkpoint is {resume}: run the same " \
                        "command with --resume to continue"
            click.echo(f"Interrupted by {name}: {where}", err=True)
            raise SystemExit(128 + int(signum)) from None
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    return wrapper
