"""prcl seqconv: the standalone sequence method (SeqConv, SPEC section 3)."""
from __future__ import annotations

import time

import click

import prcl
from prcl import io
from prcl.errors import InputError

from . import options


@click.command(short_help="Sequence matching alone (SeqConv).")
@options.input_path("input")
@options.output_opt()
@options.key_opt
@options.L_opt
@options.causal_opt
@options.device_opt
@options.verbosity_opts
@options.handle_errors
def seqconv(input, output, key, L, causal, device):
    """SeqConv of the similarity matrix INPUT: for every entry, the best mean similarity
    along short straight sequence lines (slopes 0.8 .. 1.2, length --L), as in the paper's
    Table III. INPUT is used as given (no normalisation).

    \b
    Example:
      prcl seqconv S.npy -o S_seq.npy
    """
    handle = options.resolve_device(device)
    S, lab = io.load_array(input, key, ("S",), "--key")
    t0 = time.perf_counter()
    try:
        with options.reported_warnings({"S": lab}):
            out = prcl.seqconv(S, L=L, causal=causal, device=handle.device)
    except InputError as e:
        raise options.data_error(e, {"S": lab}) from None
    seconds = time.perf_counter() - t0
    facts = {"method": "seqconv", "param_L": L, "param_causal": bool(causal), "seconds": seconds,
             "device": handle.description, "prcl_version": prcl.__version__, "source_input": lab}
    io.save_matrix(output, out, facts)       # .npy outputs carry S only
    M, N = out.shape
    options.info(f"{output}: {M} x {N} SeqConv (L = {L}{', causal' if causal else ''}), "
                 f"{seconds:.2f} s on {handle.description}")
