"""prcl devices: the OpenCL platforms and devices, with the ids --device takes."""
from __future__ import annotations

import dataclasses
import json

import click

import prcl

from . import options


@click.command(short_help="List OpenCL devices and their ids.")
@click.option("--json", "as_json", is_flag=True, help="Print the list as JSON.")
@options.verbosity_opts
@options.handle_errors
def devices(as_json):
    """List the OpenCL platforms and devices with the ids that --device takes; the default
    (used when --device is not given) is marked with *."""
    devs = prcl.devices()
    if as_json:
        click.echo(json.dumps([dataclasses.asdict(d) for d in devs], indent=2))
        return
    verbose = options.get_ctx().verbosity >= 1
    platform = None
    for d in devs:
        if d.platform != platform:
            platform = d.platform
            text = platform if verbose else platform.split("  ")[0] + (")" if "  " in platform else "")
            click.echo(f"platform {d.id.split(':')[0]}: {text}")
        mark = "*" if d.default else " "
        line = f" {mark} {d.id:<5} {d.type:<5} {d.name}"
        if verbose:
            line += (f"  ({d.compute_units} compute units, {d.global_mem / 2**30:.1f} GiB, "
                     f"max buffer {d.max_alloc / 2**30:.1f} GiB, {d.version})")
        click.echo(line)
    if any(d.default for d in devs):
        click.echo("* default: used when --device is not given (override with --device ID or $PRCL_DEVICE)")
