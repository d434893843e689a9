"""prcl eval: the authors' metrics (SPEC section 6) for one or more matrices, side by side."""
from __future__ import annotations

import json

import click

import numpy as np
import scipy.sparse

from prcl import io, metrics
from prcl.errors import InputError
from prcl.eval.ground_truth import DENSE_MAX_CELLS, ground_truth, read_position_pair
from prcl.eval.plots import plot_matrices, plot_pr_curves, require_matplotlib

from . import options

KS = (1, 5, 10)
#: GThard's radius in metres when positions are given (gmberton/VPR-methods-evaluation's 25 m).
DEFAULT_RADIUS = 25.0
#: What R@K divides by, for the line printed beside the numbers ({n}: the count).
RECALL_MEANING = {
    "matched": "R@K: share of the queries with a true match among their K best database images, "
               "over the {n} queries that have a true match (--recall-over matched, the authors' "
               "convention; queries without one are left out)",
    "all": "R@K: share of the queries with a true match among their K best database images, "
           "over all {n} queries (--recall-over all, as gmberton/VPR-methods-evaluation; a query "
           "without a true match counts as a miss)",
}


def evaluate(S, GThard, GTsoft=None, ks=KS, over="matched") -> dict:
    """AP, recall at 100 % precision and recall@K of one matrix (prcl.metrics); over: what
    recall@K divides by (metrics.recall_at_k)."""
    row = {"AP": metrics.average_precision(S, GThard, GTsoft),
           "R@100P": metrics.recall_at_100_precision(S, GThard, GTsoft)}
    for k in ks:
        row[f"R@{k}"] = metrics.recall_at_k(S, GThard, k, GTsoft, over=over)
    return row


def recall_meaning(over, GThard) -> str:
    """The line that says what R@K divides by, with the count of those queries."""
    n = GThard.shape[1] if over == "all" else int(np.count_nonzero(np.asarray(GThard).any(axis=0)))
    return RECALL_MEANING[over].format(n=n)


def parse_recall_at(ctx, param, value):
    """'1,5,10,20' (commas and/or spaces) -> (1, 5, 10, 20): positive integers, sorted, unique."""
    parts = value.replace(",", " ").split()
    try:
        ks = sorted({int(p) for p in parts})
    except ValueError:
        ks = []
    if not ks or ks[0] < 1:
        raise click.BadParameter(f"{value!r} is not a list of positive integers (e.g. 1,5,10,20)",
                                 ctx=ctx, param=param)
    return tuple(ks)


def recall_opts(default="1,5,10"):
    """--recall-at LIST and --recall-over matched|all (the command gets recall_at, recall_over)."""
    def deco(f):
        f = click.option("--recall-over", "recall_over", type=click.Choice(metrics.RECALL_OVER),
                         default="matched", show_default=True,
                         help="What R@K divides by: the queries that have a true match (matched, "
                              "the authors' convention) or all queries (all, as "
                              "gmberton/VPR-methods-evaluation).")(f)
        f = click.option("--recall-at", "recall_at", default=default, show_default=True,
                         metavar="LIST", callback=parse_recall_at,
                         help="The K of recall@K, comma-separated (JSON keys R@1, R@5, ...).")(f)
        return f
    return deco


class PositionGT:
    """--db-pos / --q-pos / --radius / --soft-radius / --utm-zone: ground truth from positions
    (prcl.eval.ground_truth), or nothing where no position file is given."""

    def __init__(self, db_pos, q_pos, radius, soft_radius, utm_zone):
        self.db_pos, self.q_pos, self.soft_radius, self.utm_zone = db_pos, q_pos, soft_radius, utm_zone
        self.radius_given = radius is not None
        self.radius = DEFAULT_RADIUS if radius is None else radius

    @classmethod
    def checked(cls, **values) -> "PositionGT":
        p = cls(**values)
        if (p.db_pos is None) != (p.q_pos is None):
            raise click.UsageError("--db-pos and --q-pos go together: give both")
        if not p.given:
            for name, v in (("--radius", p.radius_given or None), ("--soft-radius", p.soft_radius),
                            ("--utm-zone", p.utm_zone)):
                if v is not None:
                    raise click.UsageError(f"{name} needs --db-pos and --q-pos")
        elif p.soft_radius is not None and p.soft_radius < p.radius:
            raise click.UsageError(f"--soft-radius {p.soft_radius:g} is below --radius "
                                   f"{p.radius:g}: GTsoft holds GThard")
        return p

    @property
    def given(self) -> bool:
        return self.db_pos is not None

    @property
    def label(self) -> str:
        soft = f", soft {self.soft_radius:g} m" if self.soft_radius is not None else ""
        return f"{self.db_pos} x {self.q_pos} ({self.radius:g} m{soft})"

    def load(self):
        """(GThard, GTsoft or None), dense: rows = the database positions, columns = the queries'."""
        db, q = read_position_pair(self.db_pos, self.q_pos, self.utm_zone)
        return ground_truth(db, q, self.radius, self.soft_radius, sparse=False)


position_gt_opts = options.option_group("positions", [
    click.option("--db-pos", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                 help="Ground truth from positions instead of --gt: database positions (CSV "
                      "easting,northing or lat,lon, or @UTM_east@UTM_north@ names; see prcl gt)."),
    click.option("--q-pos", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                 help="Query positions (with --db-pos)."),
    click.option("--radius", type=click.FloatRange(min=0.0), default=None, metavar="M",
                 help=f"With positions: GThard within M metres [default: {DEFAULT_RADIUS:g}]."),
    click.option("--soft-radius", type=click.FloatRange(min=0.0), default=None, metavar="M",
                 help="With positions: GTsoft within M metres (>= --radius)."),
    click.option("--utm-zone", metavar="ZONE", default=None,
                 help="With lat,lon positions: the UTM zone (default: the first database point's)."),
], PositionGT.checked)


def read_gt(gt, positions):
    """(GThard, GTsoft, label) from --gt FILE (dense or prcl gt's sparse .npz, made dense: the
    metrics take boolean M x N arrays) or from the positions; exactly one of them is given (a
    usage error otherwise)."""
    if gt is not None and positions.given:
        raise click.UsageError("give the ground truth either as --gt FILE or as --db-pos/--q-pos, "
                               "not both")
    if gt is None and not positions.given:
        raise click.UsageError("Missing option '--gt' (or --db-pos and --q-pos).")
    if positions.given:
        GThard, GTsoft = positions.load()
        return GThard, GTsoft, positions.label
    GThard, GTsoft = io.load_ground_truth(gt, dense=True)
    return GThard, GTsoft, str(gt)


def table(rows: list, name_header="matrix", extra=()) -> str:
    """rows: dicts with 'name', AP, R@100P, R@K... and optional extra columns (already text)."""
    keys = [k for k in rows[0] if k not in ("name",) + tuple(extra)] if rows else []
    header = [name_header] + keys + list(extra)
    body = [[r["name"]] + [f"{r[k]:.3f}" for k in keys] + [r[e] for e in extra] for r in rows]
    return options.format_table(header, body)


def picture(S, lab):
    """What --matrix-png draws of S: S itself, or a sparse result made dense for the picture
    only (SPEC 9: entries not stored hold the lowest stored value); InputError above
    DENSE_MAX_CELLS cells, where such a picture would not fit."""
    if not scipy.sparse.issparse(S):
        return S
    M, N = S.shape
    if M * N > DENSE_MAX_CELLS:
        raise InputError(f"{lab}: --matrix-png cannot draw a sparse {M} x {N} result (above "
                         f"{DENSE_MAX_CELLS:.0e} cells); leave --matrix-png out")
    C = scipy.sparse.csc_matrix(S, copy=True)
    C.sum_duplicates()
    low = float(C.data.min()) if C.nnz else 0.0
    D = np.full(S.shape, low, dtype=np.float32)
    D[C.indices, np.repeat(np.arange(N), np.diff(C.indptr))] = C.data
    return D


def check_shapes(S, lab, GThard, gt_label):
    if S.ndim == 2 and S.shape != GThard.shape:
        hint = " (transposed? rows must be database images)" if S.shape == GThard.shape[::-1] else ""
        raise InputError(f"{lab}: is {S.shape[0]} x {S.shape[1]} but the ground truth {gt_label} is "
                         f"{GThard.shape[0]} x {GThard.shape[1]}{hint}")


@click.command("eval", short_help="Average precision, R@100P, recall@K of matrices.")
@options.input_path("sims", nargs=-1, required=True)
@click.option("--gt", "gt", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Ground truth: .npz/.mat with GThard (and optional GTsoft; prcl gt writes one, "
                   "dense or sparse), "
                   "or a .npy / .csv holding GThard (boolean or 0/1, M x N like the matrices). "
                   "Or give positions: --db-pos / --q-pos.")
@position_gt_opts
@recall_opts()
@options.key_option("SIMS file")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@click.option("--plot", "plot", metavar="PNG", default=None, callback=options.check_output_callback((".png",)),
              help="Draw the precision-recall curves to this PNG (needs matplotlib).")
@click.option("--matrix-png", "matrix_png", metavar="PNG", default=None,
              callback=options.check_output_callback((".png",)),
              help="Draw the matrices side by side (and the ground truth) to this PNG (a sparse "
                   "result with its unstored entries at the lowest stored value, up to 1e8 cells).")
@options.verbosity_opts
@options.handle_errors
def eval_cmd(sims, gt, positions, recall_at, recall_over, key, as_json, plot, matrix_png):
    """Evaluate the similarity matrices SIMS against the ground truth --gt (or positions,
    --db-pos / --q-pos within --radius metres): average precision (multi-match, the authors'
    createPR), recall at 100 % precision and recall@K (--recall-at, default 1,5,10), one row
    per matrix (e.g. raw vs. optimised). --recall-over says what R@K divides by: the queries
    with a true match (matched, the default) or all queries (all).

    A SIMS .npz in scipy's sparse layout (prcl optimize --candidates K writes one) is scored
    as stored, by SPEC 9: the thresholds run over the stored values, an entry not stored is
    never retrieved (it still counts among GThard's positives); recall@K ranks each query's
    stored entries only. --gt also reads prcl gt's sparse .npz.

    \b
    Examples:
      prcl eval S.npy S_opt.npy --gt gt.npz --plot pr.png
      prcl eval S.npy S_cand.npz --gt gt.npz --recall-at 1,5,10,20
      prcl eval S_opt.npz --db-pos DB.csv --q-pos Q.csv --recall-at 1,5,10,20 --recall-over all
    """
    if plot or matrix_png:
        require_matplotlib()
    GThard, GTsoft, gt = read_gt(gt, positions)
    rows, curves, mats, stored = [], {}, {}, {}
    for path in sims:
        S, lab = io.load_similarity(path, key, ("S",), "--key")     # scipy.sparse: as stored
        check_shapes(S, lab, GThard, gt)
        if scipy.sparse.issparse(S):
            stored[lab] = int(S.nnz)
            options.info(f"{lab}: sparse, {S.nnz} of {S.shape[0]} x {S.shape[1]} entries stored; "
                         "scored by SPEC 9 (an entry not stored is never retrieved)", level=0)
        if matrix_png:
            mats[lab] = picture(S, lab)
        try:
            row = {"name": lab, **evaluate(S, GThard, GTsoft, recall_at, recall_over)}
            if plot:
                curves[f"{lab} (AP {row['AP']:.3f})"] = metrics.pr_curve(S, GThard, GTsoft)
        except InputError as e:
            raise options.data_error(e, {"S": lab, "GThard": gt, "GTsoft": gt}) from None
        rows.append(row)
    meaning = recall_meaning(recall_over, GThard)
    if as_json:
        click.echo(json.dumps({"ground_truth": str(gt), "recall_over": recall_over,
                               "recall_meaning": meaning, "queries": int(GThard.shape[1]),
                               "queries_matched": int(np.count_nonzero(GThard.any(axis=0))),
                               "results": [dict(r, stored=stored[r["name"]]) if r["name"] in stored
                                           else r for r in rows]}, indent=2))
    else:
        click.echo(table(rows))
        options.info(meaning)
    if plot:
        plot_pr_curves(curves, plot)
        options.info(f"wrote {plot}", level=0)
    if matrix_png:
        plot_matrices(mats, matrix_png, gt=GThard)
        options.info(f"wrote {matrix_png}", level=0)
