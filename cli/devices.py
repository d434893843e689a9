"""prcl devices: the OpenCL platforms and devices, with the ids --device takes."""
from __future__ import annotations

import dataclasses
import json
import shlex

import click

import prcl
from prcl.device import loader_restriction, one_driver_env

from . import options


@click.command(short_help="List OpenCL devices and their ids.")
@click.option("--json", "as_json", is_flag=True, help="Print the list (or with --env the variables) as JSON.")
@click.option("--env", "env_for", metavar="ID", default=None,
              help="Print the shell assignments that make a new process load only the OpenCL "
                   "driver of device ID and use it (less memory): "
                   "eval \"$(prcl devices --env ID)\". Checked by listing each driver alone.")
@options.verbosity_opts
@options.handle_errors
def devices(as_json, env_for):
    """List the OpenCL platforms and devices with the ids that --device takes; the default
    (used when --device is not given) is marked with *.

    With --env ID: the environment (OCL_ICD_FILENAMES, OCL_ICD_VENDORS, PRCL_DEVICE) in which a
    new process sees only the OpenCL driver of device ID, where that device has the id in
    PRCL_DEVICE (the ids are renumbered there; undo with
    unset OCL_ICD_FILENAMES OCL_ICD_VENDORS PRCL_DEVICE).
    """
    if env_for is not None:
        env = one_driver_env(env_for)
        if as_json:
            click.echo(json.dumps(env, indent=2))
            return
        dev = next((d for d in prcl.devices() if d.id == env_for), None)
        if dev is not None:
            plat = dev.platform.split("  ")[0] + (")" if "  " in dev.platform else "")
            name = f"{env_for} ({dev.name}, {plat})"
        else:                          # a name substring
            name = repr(env_for)
        click.echo(f"# only the OpenCL driver of device {name}; there it is {env['PRCL_DEVICE']}")
        for k, v in env.items():
            click.echo(f"export {k}={shlex.quote(v)}")
        return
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
    if loader_restriction():
        options.info(f"note: only some OpenCL drivers are offered to this process "
                     f"({loader_restriction()}); unset them to list every installed driver")
