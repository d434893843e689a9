"""The ``prcl`` command: one click group, one module per command (cli/<command>.py)."""
from __future__ import annotations

import click

import prcl

from . import options
from .compare import compare
from .demo import demo
from .devices import devices
from .eval import eval_cmd
from .gt import gt
from .online import online
from .optimize import optimize
from .selftest import selftest
from .seqconv import seqconv


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@options.verbose_opt
@options.quiet_opt
@click.version_option(prcl.__version__, "--version", prog_name="prcl",
                      message="%(prog)s %(version)s")
@click.pass_context
def cli(ctx, verbose, quiet):
    """ICM graph optimization of place-recognition similarity matrices (OpenCL).

    Rows are database images, columns are queries, higher = more similar.
    Start with `prcl demo`.
    """
    ctx.obj = options.Context(verbose - quiet)


for _command in (optimize, seqconv, eval_cmd, demo, devices, compare, online, gt, selftest):
    cli.add_command(_command)


def main(argv=None):
    """Console-script entry point (``prcl = prcl.cli.main:main``)."""
    return cli.main(args=argv, prog_name="prcl")


if __name__ == "__main__":  # pragma: no cover
    main()
