"""prcl demo: the whole method on packaged real data, with the numbers it gives."""
from __future__ import annotations

import json
import time

import click
import numpy as np

import prcl
from prcl import io
from prcl.errors import InputError
from prcl.eval import metrics
from prcl.eval.plots import plot_matrices, plot_pr_curves

from . import options
from .eval import evaluate, table

DEFAULT_DATASET = "gardenspoint_day_right__night_right"

CREDITS = {
    "gardenspoint": ('Gardens Point Walking: A. Glover, "Day and night with lateral pose change '
                     'datasets", 2014, Zenodo 10.5281/zenodo.4590133'),
    "nordland": ('Nordland: NRK footage, CC BY; N. Sünderhauf, P. Neubert, P. Protzel, "Are we '
                 'there yet? Challenging SeqSLAM on a 3000 km journey across all four seasons", '
                 'ICRA workshop 2013'),
}


def credit(name: str) -> str:
    for prefix, text in CREDITS.items():
        if name.startswith(prefix):
            return text
    return "see prcl/data/README.md"


PLACES = {"gardenspoint": "Gardens Point Walking", "nordland357": "Nordland (every 100th frame)"}


def describe(name: str) -> str:
    """'gardenspoint_day_right__night_right' -> 'Gardens Point Walking, day right (database)
    vs. night right (queries)'."""
    place, _, pair = name.partition("_")
    db, _, q = pair.partition("__")
    if not q:
        return name
    return (f"{PLACES.get(place, place)}, {db.replace('_', ' ')} (database) vs. "
            f"{q.replace('_', ' ')} (queries)")


def _list_datasets(ctx, param, value):
    if not value or ctx.resilient_parsing:
        return
    for name in io.packaged_datasets():
        with np.load(io.packaged_path(name)) as z:
            M, N = z["S"].shape
        mark = "  (default)" if name == DEFAULT_DATASET else ""
        click.echo(f"{name:<40} {M} x {N}{mark}")
    ctx.exit()


@click.command(short_help="Run the method on packaged real data and print the table.")
@click.option("--dataset", default=DEFAULT_DATASET, show_default=True, metavar="NAME",
              type=click.Choice(io.packaged_datasets()),
              help="Packaged pair: " + ", ".join(io.packaged_datasets()) + ".")
@click.option("--list", "list_", is_flag=True, expose_value=False, is_eager=True,
              callback=_list_datasets, help="List the packaged datasets and exit.")
@click.option("--plot", "plot_dir", metavar="DIR", default=None,
              type=click.Path(file_okay=False),
              help="Write pr.png (precision-recall) and matrices.png into DIR (created if missing).")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@options.device_opt
@options.verbosity_opts
@options.handle_errors
def demo(dataset, plot_dir, as_json, device):
    """Optimise a packaged real similarity matrix (default: Gardens Point Walking, day-right
    database vs. night-right queries) and compare raw, SeqConv, the paper's ICM mul+seq and ICM
    min+seq and prcl's defaults by average precision, recall at 100 % precision, recall@1 and
    time."""
    plot_path = options.plot_dir(plot_dir) if plot_dir is not None else None
    handle = options.resolve_device(device)
    path = io.packaged_path(dataset)
    with np.load(path) as z:
        S, S_db, S_q, GThard = z["S"], z["S_db"], z["S_q"], z["GThard"]
        GTsoft = z["GTsoft"] if "GTsoft" in z.files else None
    M, N = S.shape
    if not as_json:
        click.echo(f"dataset: {dataset}: {describe(dataset)}, {M} x {N}")
        click.echo(f"credit:  {credit(dataset)}")
        click.echo(f"device:  {handle.description}")
        click.echo("")
    runs = {"raw": (S, 0.0, None)}
    try:
        t0 = time.perf_counter()
        out = prcl.seqconv(S, device=handle.device)
        runs["SeqConv"] = (out, time.perf_counter() - t0, None)
        # the paper's two configurations (SPEC 5), then prcl's defaults (chosen from the data)
        for name, kw in (("ICM_mul+seq", dict(method="mul", preset="paper")),
                         ("ICM_min+seq", dict(method="min", preset="paper")),
                         ("defaults", {})):
            progress = options.Progress(200, 1e-4)
            t0 = time.perf_counter()
            try:
                with options.reported_warnings():
                    res = prcl.optimize(S, S_db, S_q, device=handle.device, progress=progress,
                                        **kw)
            finally:
                progress.close()
            runs[name] = (res.S, time.perf_counter() - t0, res)
        choice = runs["defaults"][2].choice
    except InputError as e:
        raise options.data_error(e, {"S": str(path)}) from None
    results = []
    for name, (A, seconds, res) in runs.items():
        r = {"method": name, **evaluate(A, GThard, GTsoft, ks=(1,)),
             "seconds": None if res is None and name == "raw" else round(seconds, 3)}
        if res is not None:
            r.update(iterations=res.iterations, converged=res.converged, w_seq=res.w_seq,
                     backoffs=res.backoffs)
            if res.choice is not None:
                r["choice"] = res.choice.as_dict()
        results.append(r)
    if as_json:
        click.echo(json.dumps({"dataset": dataset, "M": M, "N": N, "device": handle.description,
                               "credit": credit(dataset), "results": results}, indent=2))
    else:
        rows = [{"name": r["method"], "AP": r["AP"], "R@100P": r["R@100P"], "R@1": r["R@1"],
                 "time": "-" if r["seconds"] is None else f"{r['seconds']:.2f} s",
                 "iterations": str(r.get("iterations", "-"))} for r in results]
        click.echo(table(rows, name_header="method", extra=("time", "iterations")))
        click.echo("")
        click.echo(f"prcl defaults: {choice.method}, "
                   f"{'dense' if choice.candidates is None else 'K = %d' % choice.candidates}, "
                   f"enhance {choice.enhance or 'none'}, calibrate {choice.calibrate} (chosen from "
                   "the data alone; ICM_mul+seq and ICM_min+seq are the paper's configurations)")
        click.echo("AP: average precision (multi-match, the authors' createPR); R@100P: recall at "
                   "100 % precision;\nR@1: single-best-match recall. Time: wall clock, including "
                   "the OpenCL program builds (cached on disk by PoCL).")
    if plot_path is not None:
        curves = {f"{r['method']} (AP {r['AP']:.3f})": metrics.pr_curve(runs[r["method"]][0], GThard, GTsoft)
                  for r in results}
        pr = plot_pr_curves(curves, plot_path / "pr.png", title=f"{dataset}")
        mats = plot_matrices({name: A for name, (A, _, _) in runs.items()},
                             plot_path / "matrices.png", gt=GThard, title=dataset)
        options.info(f"wrote {pr} and {mats}")
