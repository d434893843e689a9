"""prcl eval: the authors' metrics (SPEC section 6) for one or more matrices, side by side."""
from __future__ import annotations

import json

import click

from prcl import io, metrics
from prcl.errors import InputError
from prcl.eval.plots import plot_matrices, plot_pr_curves, require_matplotlib

from . import options

KS = (1, 5, 10)


def evaluate(S, GThard, GTsoft=None, ks=KS) -> dict:
    """AP, recall at 100 % precision and recall@K of one matrix (prcl.metrics)."""
    row = {"AP": metrics.average_precision(S, GThard, GTsoft),
           "R@100P": metrics.recall_at_100_precision(S, GThard, GTsoft)}
    for k in ks:
        row[f"R@{k}"] = metrics.recall_at_k(S, GThard, k, GTsoft)
    return row


def table(rows: list, name_header="matrix", extra=()) -> str:
    """rows: dicts with 'name', AP, R@100P, R@K... and optional extra columns (already text)."""
    keys = [k for k in rows[0] if k not in ("name",) + tuple(extra)] if rows else []
    header = [name_header] + keys + list(extra)
    body = [[r["name"]] + [f"{r[k]:.3f}" for k in keys] + [r[e] for e in extra] for r in rows]
    return options.format_table(header, body)


def check_shapes(S, lab, GThard, gt_label):
    if S.ndim == 2 and S.shape != GThard.shape:
        hint = " (transposed? rows must be database images)" if S.shape == GThard.shape[::-1] else ""
        raise InputError(f"{lab}: is {S.shape[0]} x {S.shape[1]} but the ground truth {gt_label} is "
                         f"{GThard.shape[0]} x {GThard.shape[1]}{hint}")


@click.command("eval", short_help="Average precision, R@100P, recall@K of matrices.")
@options.input_path("sims", nargs=-1, required=True)
@click.option("--gt", "gt", required=True, metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Ground truth: .npz/.mat with GThard (and optional GTsoft), or a .npy / .csv "
                   "holding GThard (boolean or 0/1, M x N like the matrices).")
@options.key_option("SIMS file")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@click.option("--plot", "plot", metavar="PNG", default=None, callback=options.check_output_callback((".png",)),
              help="Draw the precision-recall curves to this PNG (needs matplotlib).")
@click.option("--matrix-png", "matrix_png", metavar="PNG", default=None,
              callback=options.check_output_callback((".png",)),
              help="Draw the matrices side by side (and the ground truth) to this PNG.")
@options.verbosity_opts
@options.handle_errors
def eval_cmd(sims, gt, key, as_json, plot, matrix_png):
    """Evaluate the similarity matrices SIMS against the ground truth --gt: average
    precision (multi-match, the authors' createPR), recall at 100 % precision and
    recall@1/5/10, one row per matrix (e.g. raw vs. optimised).

    \b
    Example:
      prcl eval S.npy S_opt.npy --gt gt.npz --plot pr.png
    """
    if plot or matrix_png:
        require_matplotlib()
    GThard, GTsoft = io.load_ground_truth(gt)
    rows, curves, mats = [], {}, {}
    for path in sims:
        S, lab = io.load_array(path, key, ("S",), "--key")
        check_shapes(S, lab, GThard, gt)
        try:
            row = {"name": lab, **evaluate(S, GThard, GTsoft)}
            if plot:
                curves[f"{lab} (AP {row['AP']:.3f})"] = metrics.pr_curve(S, GThard, GTsoft)
        except InputError as e:
            raise options.data_error(e, {"S": lab, "GThard": gt, "GTsoft": gt}) from None
        if matrix_png:
            mats[lab] = S
        rows.append(row)
    if as_json:
        click.echo(json.dumps({"ground_truth": str(gt), "results": rows}, indent=2))
    else:
        click.echo(table(rows))
    if plot:
        plot_pr_curves(curves, plot)
        options.info(f"wrote {plot}", level=0)
    if matrix_png:
        plot_matrices(mats, matrix_png, gt=GThard)
        options.info(f"wrote {matrix_png}", level=0)
