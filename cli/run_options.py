"""The options of one batch ICM run (``prcl optimize``): the factors, the run's knobs and the
defaults' choices (issue 26). Options the user does not give are left to prcl's defaults
(prcl/auto.py: the method, the enhancement and the calibration chosen from the data, dense or
candidates by size); ``--paper`` is the paper's literal configuration instead. The command
gets one :class:`BatchRun`: the library keywords of the run and the resolved Params."""
from __future__ import annotations

import click

import prcl
from prcl.auto import dense_fits

from .options import FACTOR_OPTIONS, causal_opt, factor_values, option_group

#: --method with no default: the defaults choose it (prcl.auto.AUTO_METHOD).
METHOD_OPTION = click.option(
    "--method", type=click.Choice(["mul", "min"]), default=None,
    help="Exclusion factor: product (mul) or the paper's min form. [default: chosen from the data "
         "(min); mul with --paper]")

RUN_OPTIONS = [
    click.option("--max-iter", type=click.IntRange(min=1), default=200, show_default=True,
                 metavar="N", help="Iteration budget (restarts after a divergence backoff)."),
    click.option("--tol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True,
                 metavar="X", help="Stop when max |S - P| < tol."),
    causal_opt,
    click.option("--enhance", type=click.Choice(["none", "contrast", "seqslam"]), default=None,
                 help="ICM on an enhanced S (SPEC 7): SeqSLAM's local contrast enhancement "
                      "norm(-DD), or SeqSLAM's output norm(seqslam(S)) (then consider --no-seq); "
                      "none: S itself. [default: chosen from the data (none)]"),
    click.option("--calibrate", type=click.Choice(["max", "none"]), default=None,
                 help="SPEC 11: divide each query's column of the result by its largest value "
                      "(max), or keep the result as optimised (none). [default: chosen from the "
                      "answer: max, or none where the columns' maxima split into two groups, "
                      "as when queries leave the map; none with --paper]"),
    click.option("--paper", is_flag=True,
                 help="The paper's literal configuration (SPEC 5: mul, S itself, uncalibrated, "
                      "dense) where no option says otherwise: for reproductions."),
    click.option("--on-stall", type=click.Choice(["stop", "backoff"]), default="stop",
                 show_default=True,
                 help="When the budget runs out unconverged: stop (SPEC 4), or back off w_seq as "
                      "for a divergence and restart (never down to w_seq 0)."),
    click.option("--accelerate", is_flag=True,
                 help="Chebyshev-accelerated iterates (mul only): the same fixed point and "
                      "stopping rule as SPEC 4, fewer iterations (one more M x N buffer)."),
    click.option("--storage", type=click.Choice(["float", "half"]), default="float",
                 show_default=True,
                 help="Device storage of the normalised S_db / S_q: float32, or half precision "
                      "(half their memory; the sums are computed by the OpenCL kernels then)."),
]


class BatchRun:
    """One run's configuration: ``fields`` (the Params fields the user set, or that have no
    data-driven default), ``preset`` ("auto" or "paper") and ``params`` (the Params the run
    would have with the fields left to the defaults at their literal values: for max_iter,
    tol, seq, L, causal)."""

    def __init__(self, fields: dict, preset: str):
        self.fields, self.preset = fields, preset
        self.params = prcl.Params(**fields)          # validated once, here

    def keywords(self) -> dict:
        """The library call's keywords (prcl.optimize / optimize_descriptors)."""
        return dict(preset=self.preset, **self.fields)

    def dense(self, M: int, N: int, descriptors: bool) -> bool:
        """Whether candidates="auto" gives a dense run for an M x N problem."""
        return self.preset == "paper" or dense_fits(M, N, descriptors)[0]


def batch_run(paper, calibrate, enhance, method, **values) -> BatchRun:
    fields = factor_values(method=method, **values)
    if method is None:
        fields.pop("method")
    if enhance is not None:
        fields["enhance"] = None if enhance == "none" else enhance
    if calibrate is not None:
        fields["calibrate"] = calibrate
    return BatchRun(fields, "paper" if paper else "auto")


def run_opts(f):
    """FACTOR_OPTIONS (--method without a default) + RUN_OPTIONS: the command gets ``run``."""
    factors = [METHOD_OPTION] + FACTOR_OPTIONS[1:]
    return option_group("run", factors + RUN_OPTIONS, batch_run)(f)


def parse_candidates(ctx, param, value):
    """--candidates: auto (by size), none (dense) or a count K >= 1."""
    if value is None:
        return "auto"
    text = str(value).strip().lower()
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        K = int(text)
    except ValueError:
        raise click.BadParameter(f"{value!r} is not auto, none or a count K >= 1", ctx=ctx,
                                 param=param) from None
    if K < 1:
        raise click.BadParameter(f"K must be >= 1, got {K}", ctx=ctx, param=param)
    return K
