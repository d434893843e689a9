"""prcl compare: ICM beside the sequence baselines (SPEC 7, 10) on datasets, the paper's Table III.

Rows are datasets, columns methods; one table of AP, then R@100P and R@1, the best of each
row marked with '*', an average row. A method a dataset cannot feed (delta without S_db / S_q
or descriptors) is skipped for it with a one-line note, and so is a method that fails on it
(out of device memory, a divergence): the other methods and datasets still run and print; a
malformed file is a one-line error before any method runs.
"""
from __future__ import annotations

import csv
import functools
import io as _io
import json
import math
import re
import time
from pathlib import Path

import click
import numpy as np

from prcl import io
from prcl.errors import InputError, PrclError
from prcl.eval import metrics
from prcl.eval.plots import plot_pr_curves
from prcl.validate import as_matrix, min_max_finite

from . import checkpoint, options
from .eval import check_shapes, evaluate, position_gt_opts, recall_meaning, recall_opts
from .compare_methods import ALIASES, CANDIDATE_METHODS, METHODS, Dataset, Skip, parse_methods

METRICS = ("AP", "R@100P", "R@1")
METRIC_TITLES = {"AP": "average precision (multi-match, the authors' createPR)",
                 "R@100P": "recall at 100 % precision", "R@1": "single-best-match recall@1"}


def metric_names(recall_at=(1,)) -> tuple:
    """AP, R@100P and one R@K per K: the tables' metrics."""
    return ("AP", "R@100P") + tuple(f"R@{k}" for k in recall_at)
DATASET_EXTENSIONS = (".npz", ".mat")


# ------------------------------------------------------------------------------ datasets

def _check_matrix(A, lab):
    A = as_matrix(A, lab)            # messages start with the file[array] label
    min_max_finite(A, lab)
    return A


def load_dataset(path, name=None, gt=None) -> Dataset:
    """A dataset file (.npz / .mat): S and GThard (+ GTsoft, S_db, S_q, D_db, D_q), checked up
    front (shapes, values); InputError naming the file otherwise. gt: (GThard, GTsoft, label)
    from elsewhere (positions), used instead of the file's (which then needs none)."""
    path = str(path)
    ext = Path(path).suffix.lower()
    if ext not in DATASET_EXTENSIONS:
        raise InputError(f"{path}: a dataset is an .npz or .mat file holding S and GThard "
                         f"(got {ext or 'no extension'})")
    with io.open_bundle(path) as bundle:          # every array is read before it closes
        keys = list(bundle)
        for k in ("S",) if gt is not None else ("S", "GThard"):
            if k not in bundle:
                raise InputError(f"{path}: no array named {k!r} (keys present: "
                                 f"{', '.join(sorted(keys)) or 'none'}); a dataset needs S and GThard")
        arrays = {k: bundle[k] for k in ("S", "S_db", "S_q", "D_db", "D_q") if k in bundle}
    S = _check_matrix(arrays["S"], io.label(path, "S"))
    if gt is not None:
        GThard, GTsoft, gt_label = gt
    else:
        GThard, GTsoft = io.load_ground_truth(path, dense=True)     # the metrics' arrays
        gt_label = io.label(path, "GThard")
    M, N = S.shape
    check_shapes(S, io.label(path, "S"), GThard, gt_label)
    if not GThard.any():
        raise InputError(f"{gt_label}: has no true match (precision and recall "
                         "are undefined)")
    d = Dataset(name or Path(path).stem, path, S, GThard, GTsoft)
    d.labels = {"S": io.label(path, "S")}
    for k, want in (("S_db", (M, M)), ("S_q", (N, N))):
        if k in arrays:
            A = _check_matrix(arrays[k], io.label(path, k))
            if A.shape != want:
                raise InputError(f"{io.label(path, k)}: must be {want[0]} x {want[1]} (S is {M} x {N}), "
                                 f"got {A.shape[0]} x {A.shape[1]}")
            setattr(d, k, A)
            d.labels[k] = io.label(path, k)
    descs = {k: _check_matrix(arrays[k], io.label(path, k)) for k in ("D_db", "D_q") if k in arrays}
    if len(descs) == 2:
        D_db, D_q = descs["D_db"], descs["D_q"]
        if D_db.shape[0] != M or D_q.shape[0] != N or D_db.shape[1] != D_q.shape[1]:
            raise InputError(f"{path}: descriptors D_db {D_db.shape[0]} x {D_db.shape[1]} and D_q "
                             f"{D_q.shape[0]} x {D_q.shape[1]} do not fit S ({M} x {N}: M x d and "
                             "N x d)")
        d.D_db, d.D_q = D_db, D_q
    return d


def unique_names(paths) -> list:
    """Row labels: file stems, or the paths where two stems are equal."""
    stems = [Path(p).stem for p in paths]
    return [s if stems.count(s) == 1 else str(p) for s, p in zip(stems, paths)]


# ------------------------------------------------------------------------------ progress

class StatusLine(options.TerminalLine):
    """One line on stderr, rewritten in place: what runs now (terminal only, never with -q)."""

    def __init__(self, stream=None, enabled=None, clock=time.monotonic, rate=10.0, width=None):
        super().__init__(stream, enabled, width)
        self.clock, self.min_gap = clock, 1.0 / rate
        self.last = -math.inf
        self.text = ""

    def show(self, text: str, force=True):
        self.text = text
        if not self.enabled:
            return
        now = self.clock()
        if not force and now - self.last < self.min_gap:
            return
        self.last = now
        self._write(text)

    def icm_progress(self, prefix):
        """A progress= callback for prcl.optimize: the prefix plus iteration, delta, w_seq."""
        def progress(iteration, delta, w_seq):
            self.show(f"{prefix}  iter {iteration}  delta {delta:.3g}  w_seq {w_seq:g}", force=False)
        return progress


# ------------------------------------------------------------------------------ tables

def _fmt(x) -> str:
    return f"{x:.3f}"


def metric_table(metric, datasets, methods, results) -> str:
    """datasets x methods for one metric, best per row marked '*', an average row."""
    header = [metric] + [m + " " for m in methods]      # over the numbers, not their marks
    body = []
    columns = {m: [] for m in methods}
    for d in datasets:
        row = results[d.name]
        vals = {m: row[m][metric] for m in methods if m in row}
        for m, v in vals.items():
            columns[m].append(v)
        body.append([d.name] + _cells(methods, vals))
    if len(datasets) > 1:
        avg = {m: float(np.mean(v)) for m, v in columns.items() if v}
        body.append(["average"] + _cells(methods, avg))
    return options.format_table(header, body)


def _cells(methods, vals: dict) -> list:
    """Formatted cells; the best of the row (as printed) gets '*', the others a space."""
    best = max((_fmt(v) for v in vals.values()), key=float, default=None)
    out = []
    for m in methods:
        if m not in vals:
            out.append("- ")
        else:
            text = _fmt(vals[m])
            out.append(text + ("*" if text == best else " "))
    return out


def averages(datasets, methods, results, names=METRICS) -> dict:
    out = {}
    for m in methods:
        rows = [results[d.name][m] for d in datasets if m in results[d.name]]
        if rows:
            out[m] = {k: float(np.mean([r[k] for r in rows])) for k in names}
            out[m]["datasets"] = len(rows)
    return out


def csv_text(datasets, methods, results, names=METRICS) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["dataset", "method"] + list(names) + ["seconds"])
    for d in datasets:
        for m in methods:
            r = results[d.name].get(m)
            if r is not None:
                w.writerow([d.name, m] + [f"{r[k]:.6f}" for k in names] + [f"{r['seconds']:.4f}"])
    return buf.getvalue()


# ------------------------------------------------------------------------------ the command

@click.command(short_help="ICM beside SeqSLAM, Delta, ABLE, OPR, VPR, MCN, SeqConv: the paper's table.")
@click.argument("data", nargs=-1, type=click.Path(exists=True, dir_okay=False))
@click.option("--methods", "methods", default="all", show_default=True, metavar="LIST",
              callback=parse_methods,
              help="Comma-separated methods: " + ", ".join(METHODS) + ".")
@click.option("--packaged", is_flag=True, help="Also run every packaged dataset (prcl demo --list).")
@click.option("--json", "as_json", is_flag=True,
              help="Print the numbers (and seconds per method) as JSON on stdout instead of tables.")
@click.option("--csv", "csv_path", metavar="FILE", default=None,
              callback=options.check_output_callback((".csv",)),
              help="Also write dataset,method,AP,R@100P,R@1,seconds to FILE (atomically).")
@click.option("--plot", "plot_dir", metavar="DIR", default=None, type=click.Path(file_okay=False),
              help="Write one precision-recall PNG per dataset into DIR (needs matplotlib).")
@recall_opts(default="1")
@position_gt_opts
@click.option("--candidates", type=click.IntRange(min=1), default=None, metavar="K",
              help="Add the columns icm-mul/cand and icm-min/cand: candidate ICM (SPEC 9) with K "
                   "candidates per query (also the K of those methods named in --methods; "
                   "default K 25).")
@options.device_opt
@options.verbosity_opts
@checkpoint.interruptible
@options.handle_errors
def compare(data, methods, packaged, as_json, csv_path, plot_dir, recall_at, recall_over, positions,
            candidates, device):
    """Run the methods on every dataset DATA (.npz / .mat with S, GThard, optional GTsoft,
    S_db, S_q, descriptors D_db / D_q) and print AP, R@100P and R@1 tables: rows are
    datasets, columns methods, '*' the best of a row, and (with two or more datasets) the
    average over the datasets.

    \b
    Methods (ICM with the paper's defaults):
      raw               S itself
      seqconv           SeqConv, the mean along sequence lines (SPEC 3)
      seqslam           SeqSLAM as OpenSeqSLAM: contrast enhancement, its trajectories
      seqslam/centred   SeqSLAM with SeqConv's centred lines (prcl's variant)
      delta             Delta descriptors (needs S_db, S_q or D_db, D_q)
      able (diagonal)   ABLE: mean along the diagonal over the last 11 frames
      opr               OPR: one match per query by a lazy graph search
      vpr               VPR: OPR with relocalization (needs D_db, D_q)
      mcn               MCN: minicolumn network, seed 0 (needs D_db, D_q)
      icm-mul, icm-min  ICM with seq on
      icm-*+contrast    ICM with seq on, on SeqSLAM's contrast-enhanced S
      icm-min/seqslam   ICM min with seq off, on SeqSLAM's output
      icm-*/cand        candidate ICM (SPEC 9), K per query (--candidates K adds them)

    --recall-at 1,5,10 adds an R@K table per K; --recall-over says what R@K divides by
    (the queries with a true match, or all). With --db-pos / --q-pos (one DATA file, which
    then needs only S) the ground truth comes from positions, as in prcl eval.

    \b
    Examples:
      prcl compare --packaged
      prcl compare data.npz --methods raw,seqslam,icm-min --csv table.csv
      prcl compare S.npz --db-pos DB.csv --q-pos Q.csv --recall-at 1,5 --recall-over all
    """
    if not data and not packaged:
        raise click.UsageError("give dataset files (DATA...) or --packaged")
    if positions.given and (len(data) != 1 or packaged):
        raise click.UsageError("--db-pos/--q-pos give the ground truth of one dataset: give "
                               "exactly one DATA file (and no --packaged)")
    if candidates is not None:
        methods = list(methods) + [m for m in CANDIDATE_METHODS if m not in methods]
    names_m = metric_names(recall_at)
    plot_path = options.plot_dir(plot_dir) if plot_dir is not None else None
    handle = options.resolve_device(device)
    paths = [str(p) for p in data]
    names = unique_names(paths)
    if packaged:
        for n in io.packaged_datasets():
            paths.append(str(io.packaged_path(n)))
            names.append(n)
    gt = None
    if positions.given:
        gt = (*positions.load(), positions.label)
    datasets = [load_dataset(p, n, gt) for p, n in zip(paths, names)]     # every file checked first

    results, notes, curves = {}, [], {}
    status = StatusLine()
    total = len(datasets) * len(methods)
    k = 0
    try:
        for d in datasets:
            results[d.name] = {}
            curves[d.name] = {}
            for m in methods:
                k += 1
                prefix = f"[{k}/{total}] {d.name} {d.shape[0]} x {d.shape[1]}: {m}"
                status.show(prefix + " ...")
                if m in CANDIDATE_METHODS:
                    func = CANDIDATE_METHODS[m][0]
                    if candidates is not None:
                        func = functools.partial(func, K=candidates)
                else:
                    func = METHODS[ALIASES.get(m, m)][0]
                t0 = time.perf_counter()
                try:
                    with options.reported_warnings(d.labels):
                        out, extra = func(d, handle.device, status.icm_progress(prefix))
                except Skip as e:
                    notes.append(f"{m} skipped on {d.name}: {e}")
                    continue
                except InputError as e:
                    notes.append(f"{m} skipped on {d.name}: {options.cli_words(str(e))}")
                    continue
                except (PrclError, MemoryError) as e:     # device memory, divergence, build...
                    what = options.cli_words(" ".join(str(e).split()))      # one line
                    if not isinstance(e, PrclError):
                        what = "out of memory" + (f": {what}" if what else "")
                    notes.append(f"{m} failed on {d.name}: {what or type(e).__name__}")
                    continue
                seconds = time.perf_counter() - t0
                row = evaluate(out, d.GThard, d.GTsoft, ks=recall_at, over=recall_over)
                row.update(seconds=seconds, **extra)
                results[d.name][m] = row
                if plot_path is not None:
                    curves[d.name][f"{m} (AP {row['AP']:.3f})"] = metrics.pr_curve(out, d.GThard, d.GTsoft)
                options.info(f"{d.name}: {m}: AP {row['AP']:.3f} in {seconds:.2f} s", level=1)
    finally:
        status.close()

    if as_json:
        click.echo(json.dumps({
            "device": handle.description, "methods": methods,
            "datasets": [{"name": d.name, "path": d.path, "M": d.shape[0], "N": d.shape[1],
                          "results": results[d.name]} for d in datasets],
            "average": averages(datasets, methods, results, names_m), "notes": notes,
            "recall_over": recall_over}, indent=2))
    else:
        for i, metric in enumerate(names_m):
            if i:
                click.echo("")
            click.echo(metric_table(metric, datasets, methods, results))
        click.echo("")
        for line in notes:
            click.echo(f"note: {line}")
        avg = averages(datasets, methods, results, names_m)
        partial = [m for m, a in avg.items() if a["datasets"] < len(datasets)]
        if partial and len(datasets) > 1:
            click.echo(f"note: the average of {', '.join(partial)} is over the datasets it ran on")
        click.echo("*: best of the row. " + "; ".join(f"{k}: {METRIC_TITLES[k]}" for k in METRICS[:2])
                   + ";\n" + f"R@1: {METRIC_TITLES['R@1']}. Methods: prcl compare --help.")
        if recall_at != (1,) or recall_over != "matched":
            for d in datasets:
                click.echo(f"{d.name}: " + recall_meaning(recall_over, d.GThard))
        click.echo(f"device: {handle.description}")
    if csv_path is not None:
        text = csv_text(datasets, methods, results, names_m)
        io.write_atomic(csv_path, lambda f: f.write(text.encode()))
        options.info(f"wrote {csv_path}")
    if plot_path is not None:
        for d in datasets:
            target = plot_path / (re.sub(r"[^\w.-]+", "_", d.name) + ".png")
            plot_pr_curves(curves[d.name], target, title=d.name)
            options.info(f"wrote {target}")
