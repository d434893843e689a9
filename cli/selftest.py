"""prcl selftest: every kernel path on one device against the float64 reference (prcl.selftest)."""
from __future__ import annotations

import json

import click

from prcl import selftest as lib

from . import options


@click.command(short_help="Check every kernel path on a device against the float64 reference.")
@options.device_opt
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--size", type=click.Choice(list(lib.SIZES)), default=None,
              help="Problem size: small (41 x 33) or tiny (17 x 13; the default on Oclgrind).")
@click.option("--path", "paths", multiple=True, metavar="NAME",
              help="Run only this path (repeatable); names as the table prints them.")
@options.verbosity_opts
@options.handle_errors
def selftest(device, as_json, size, paths):
    """Build every kernel on the device, run each path (dense mul / min on both reduce paths,
    causal, half storage, enhance, accelerate, descriptors, candidates, SeqConv, the
    baselines, online) on a small random problem against the float64 reference, and print one
    row per path: max abs error, pass / fail, milliseconds; then the device's limits.

    Exits 1 if any path fails. Emulate a smaller device with PRCL_LIMITS, e.g.
    PRCL_LIMITS=wg=64,local=16K,alloc=128M,unified=0 prcl selftest.
    """
    options.resolve_device(device)
    quiet = as_json or options.get_ctx().verbosity < 0

    def progress(row):
        if not quiet:
            options.info(f"{row.path}: {'pass' if row.ok else 'FAIL'} ({row.ms:.0f} ms)", level=1)
    report = lib.run(device, size=size, only=list(paths) or None, progress=progress)
    if as_json:
        click.echo(json.dumps(report.as_dict(), indent=2))
    else:
        click.echo(report.table())
    if not report.ok:
        raise click.ClickException(f"{sum(not r.ok for r in report.rows)} path(s) failed on "
                                   f"{report.device}")
