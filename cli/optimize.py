"""prcl optimize: ICM on a similarity matrix (or on descriptors), result to .npy / .npz."""
from __future__ import annotations

import json

import click
import numpy as np
import scipy.sparse

import prcl
from prcl import io, pairs
from prcl.errors import InputError
from prcl.icm.indexed import add_seqconv_candidates

from . import checkpoint, options
from .problem import problem_opts, result_facts
from .run_options import parse_candidates, run_opts


def _named(path, what):
    return f"{path}: {what}" if path else what


class Retrieval:
    """--pairs / --matches / --top / --gt: each query's top-K database images after the run."""

    def __init__(self, pairs, matches, top, gt):
        self.pairs, self.matches, self.top, self.gt = pairs, matches, top, gt

    @classmethod
    def checked(cls, pairs, matches, top, gt) -> "Retrieval":
        if pairs is None and matches is None:
            if top is not None:
                raise click.UsageError("--top goes with --pairs or --matches")
            if gt is not None:
                raise click.UsageError("--gt goes with --matches (its correct column)")
        return cls(pairs, matches, 20 if top is None else top, gt)

    @property
    def wanted(self) -> bool:
        return self.pairs is not None or self.matches is not None

    def prepare(self, problem, spec):
        """Names and ground truth, checked before the run: (db names, query names, GThard)."""
        M, N = problem.shape
        if M is None or N is None:            # S is not a matrix: the run says so
            return None, None, None
        db_names, q_names = problem.names
        strict = self.pairs is not None       # a pairs line is split at whitespace
        db_names = pairs.check_names(db_names, M, _named(spec.db_names or spec.db_desc, "database names"),
                                     for_pairs=strict)
        q_names = pairs.check_names(q_names, N, _named(spec.q_names or spec.q_desc, "query names"),
                                    for_pairs=strict)
        GThard = None
        if self.matches is not None:
            if self.gt is not None:                 # dense, or prcl gt's sparse .npz
                GThard, _ = io.load_ground_truth(self.gt)
                label = str(self.gt)
            elif problem.has_gt:
                GThard, _ = io.load_ground_truth(spec.input)
                label = io.label(spec.input, "GThard")
            if GThard is not None and tuple(GThard.shape) != (M, N):
                raise InputError(f"{label}: the ground truth is {GThard.shape[0]} x {GThard.shape[1]} "
                                 f"but S is {M} x {N}")
        return db_names, q_names, GThard

    def write(self, S, db_names, q_names, GThard):
        """S: the dense result, or a candidate run's as scipy.sparse (each query's best
        stored entries; a query with fewer than --top candidates lists what it has)."""
        sparse = scipy.sparse.issparse(S)
        short = pairs.short_queries(S, self.top) if sparse else 0
        what = "stored candidates" if sparse else "database images"
        note = (f"; {short} quer{'ies' if short != 1 else 'y'} with fewer than {self.top} "
                "candidates list what they have" if short else "")
        if self.pairs is not None:
            pairs.write_pairs(self.pairs, S, self.top, db_names, q_names)
            options.info(f"{self.pairs}: the {self.top} best {what} of each of the "
                         f"{S.shape[1]} queries (query_name db_name){note}")
        if self.matches is not None:
            pairs.write_matches(self.matches, S, self.top, db_names, q_names, GThard)
            options.info(f"{self.matches}: query,rank,database,score"
                         + (",correct" if GThard is not None else "") + f" (top {self.top}"
                         + (f" of the {what}" if sparse else "") + f"){note}")


retrieval_opts = options.option_group("retrieval", [
    click.option("--pairs", metavar="TXT", default=None, callback=options.check_output_callback((".txt",)),
                 help="Also write each query's --top best database images after the optimisation as "
                      "hloc's pairs file (query_name db_name per line, best first; names from HDF5 "
                      "descriptors or --db-names / --q-names, else the indices)."),
    click.option("--matches", metavar="CSV", default=None, callback=options.check_output_callback((".csv",)),
                 help="Also write them as a CSV: query,rank,database,score, and correct (1/0) where "
                      "there is ground truth (--gt, or GThard carried by an .npz/.mat INPUT)."),
    click.option("--top", type=click.IntRange(min=1), default=None, metavar="K",
                 help="How many database images per query for --pairs / --matches (ties: the "
                      "lower database index). With --candidates: that many of each query's stored "
                      "candidates, best value first; a query with fewer candidates lists all it "
                      "has (stderr says how many queries). [default: 20]"),
    click.option("--gt", metavar="FILE", type=click.Path(exists=True, dir_okay=False), default=None,
                 help="Ground truth for --matches' correct column (.npz from prcl gt, or GThard "
                      "as prcl eval reads it)."),
], Retrieval.checked)


def save_sparse(path, result, facts) -> None:
    """A candidate run's SparseResult as a scipy sparse .npz (scipy.sparse.load_npz reads it:
    data, indices, indptr, format 'csc', shape), with the facts beside it as save_matrix writes
    them (each a 0-d array, and facts_json)."""
    io.check_output(path, (".npz",))
    C = result.to_scipy()
    arrays = {"data": C.data, "indices": C.indices, "indptr": C.indptr, "format": np.array("csc"),
              "shape": np.array(C.shape)}
    for k, v in facts.items():
        arrays[f"fact_{k}"] = np.array(v if isinstance(v, (bool, int, float)) else str(v))
    arrays["facts_json"] = np.array(json.dumps(facts, sort_keys=True, default=str))
    io.write_atomic(path, lambda f: np.savez(f, **arrays))


def index_candidates(inputs, K, index, params, device):
    """--index: prcl.ann's lists and ranges, with SeqConv's K best rows of the pool (seq)."""
    timings = {}
    lists = prcl.ann.candidate_lists(inputs["X_db"], inputs["X_q"], K, index=index,
                                     timings=timings)
    if params.seq:
        lists = add_seqconv_candidates(inputs["X_db"], inputs["X_q"], lists, K, L=params.L,
                                       causal=params.causal, device=device)
    options.info(f"candidates from the {index} index: {lists.N} x {lists.K} rows, S in "
                 f"[{lists.s_range[0]:.4g}, {lists.s_range[1]:.4g}] "
                 f"({sum(timings.values()):.1f} s)")
    return lists


@click.command(short_help="Optimise a similarity matrix with ICM.")
@problem_opts()
@options.output_opt()
@run_opts
@retrieval_opts
@click.option("--candidates", default=None, metavar="K|auto|none", callback=parse_candidates,
              help="Candidate ICM (SPEC 9): only each query's K best database images by S and by "
                   "SeqConv(S) are optimised, the others stay fixed; no M x N buffer. OUT must be "
                   ".npz: a scipy sparse matrix (scipy.sparse.load_npz) of the candidates' values "
                   "(prcl eval reads it). --pairs / --matches rank each query's candidates only. "
                   "none: dense ICM. [default: auto: dense up to about 3700 x 3700 (from "
                   "descriptors 5000 x 5000), else K = 25; dense with --paper]")
@click.option("--index", "index", type=click.Choice(["exact", "ivf", "hnsw", "auto"]), default=None,
              help="With --candidates and descriptors: take each query's K candidates from a "
                   "nearest-neighbour index (prcl.ann: exact = blocked GEMM; ivf / hnsw = faiss, "
                   "pip install 'prcl[ann]'; auto = exact up to 4e9 pairs) together with the "
                   "normalisation ranges it finds, add SeqConv's K best rows from the pool its "
                   "lists span (with seq), and run the pass-free path: no M x N pass (10^6 images). "
                   "An approximate index may miss neighbours and narrow the ranges.")
@options.option_group("ckpt", checkpoint.CHECKPOINT_OPTIONS, checkpoint.checkpoint_values)
@options.device_opt
@options.verbosity_opts
@checkpoint.interruptible
@options.handle_errors
def optimize(problem, output, run, retrieval, candidates, index, ckpt, device):
    """Optimise the similarity matrix INPUT (rows = database, columns = queries) with ICM.

    INPUT is .npy, .npz (arrays S, S_db, S_q; one file can carry all three), .mat or
    .csv/.txt. Or give descriptors with --db-desc / --q-desc instead of INPUT.

    \b
    Examples:
      prcl optimize S.npy --db S_db.npy --q S_q.npy -o S_opt.npy
      prcl optimize data.npz --method min -o result.npz
      prcl optimize --db-desc D_db.npy --q-desc D_q.npy -o S_opt.npz
      prcl optimize --db-desc feats.h5 --db-prefix db/ --q-desc feats.h5 --q-prefix query/ \\
          -o S_opt.npz --pairs pairs.txt --top 20
      prcl optimize --db-desc D_db.npy --q-desc D_q.npy --candidates 25 -o S_cand.npz \\
          --pairs pairs.txt --top 10
      prcl optimize S.npy --db S_db.npy --q S_q.npy -o S_opt.npy --checkpoint run.ckpt --resume

    --checkpoint FILE saves the run every --checkpoint-every seconds and at Ctrl-C / SIGTERM;
    the same command with --resume continues it (bit-identical to an uninterrupted run; a
    candidate run's lists and one-time sums are in the checkpoint: the pass is not run again).
    """
    npz = str(output).lower().endswith(".npz")
    if isinstance(candidates, int) and not npz:
        raise click.UsageError("--candidates writes a scipy sparse matrix: OUT must be .npz")
    if index is not None and not isinstance(candidates, int):
        raise click.UsageError("--index picks the candidates of candidate ICM: give --candidates K")
    handle = options.resolve_device(device)
    descriptors = problem.descriptors
    if index is not None and not descriptors:
        raise click.UsageError("--index searches descriptors: give --db-desc / --q-desc (with a "
                               "similarity matrix, --candidates K alone finds the candidates exactly)")
    spec, problem = problem, problem.load()
    params = run.params
    M, N = problem.shape
    if candidates == "auto" and M is not None and N is not None:
        if run.dense(M, N, descriptors):
            candidates = None
        elif not npz:
            raise click.UsageError(f"at {M} x {N} the defaults run candidate ICM (SPEC 9), which "
                                   "writes a scipy sparse matrix: OUT must be .npz (or give "
                                   "--candidates none for dense ICM)")
    if retrieval.wanted:
        db_names, q_names, GThard = retrieval.prepare(problem, spec)
    call = prcl.optimize_descriptors if descriptors else prcl.optimize
    extra = {"candidates": candidates}
    if index is not None:
        try:
            extra["candidates"] = checkpoint.index_lists(
                ckpt, lambda: index_candidates(problem.inputs, candidates, index, params,
                                               handle.device))
        except InputError as e:
            raise options.data_error(e, problem.files) from None
    if ckpt:
        extra.update(ckpt, checkpoint_files=checkpoint.input_files(spec))
    keywords = run.keywords()
    job = lambda progress: call(**problem.inputs, device=handle.device,  # noqa: E731
                                progress=progress, **keywords, **extra)
    files, sources = problem.files, problem.sources

    progress = options.Progress(params.max_iter, params.tol)
    try:
        with options.reported_warnings(files):
            result = job(progress)
    except InputError as e:
        raise options.data_error(e, files) from None
    finally:
        progress.close()

    if result.choice is not None:
        options.info(result.choice.line())
    facts = result_facts(result, sources)
    sparse = hasattr(result, "indptr")
    if sparse:
        facts.update(candidates=int(result.K if result.K is not None else -1), nnz=int(result.nnz))
        save_sparse(output, result, facts)
        M, N = result.shape
    else:
        io.save_matrix(output, result.S, facts)       # .npy outputs carry S only
        M, N = result.S.shape
    tol = params.tol
    state = (f"converged (delta {result.delta:.3g} < tol {tol:g})" if result.converged
             else f"NOT converged (delta {result.delta:.3g} >= tol {tol:g}; "
                  f"{unconverged_hint(sparse, params.method, params.accelerate)})")
    stored = f" ({result.nnz} candidates stored, K = {result.K})" if sparse else ""
    options.info(f"{output}: {M} x {N}{stored}, {result.iterations} iterations, {state}, "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff{'s' if result.backoffs != 1 else ''}, "
                 f"{result.seconds:.2f} s on {result.device}")
    if retrieval.wanted:                # a candidate run: its stored entries only (SPEC 9)
        retrieval.write(result.to_scipy() if sparse else result.S, db_names, q_names, GThard)


def unconverged_hint(sparse: bool, method: str, accelerate: bool) -> str:
    """What to do about an unconverged run. Candidate `mul` on a large map is slow by nature
    (docs/candidates.md, "Candidate `mul` at scale": 3,388 SPEC 4 iterations at 3 x 10^4,
    557 with accelerate), so a larger budget is not the only answer there."""
    if sparse and method == "mul":
        more = "" if accelerate else " or add --accelerate"
        return (f"raise --max-iter{more}: candidate mul needs hundreds to thousands of "
                "iterations on large maps, docs/candidates.md; --method min converges in tens")
    return "raise --max-iter"
