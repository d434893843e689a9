"""prcl online: replay a recorded run query by query through prcl.Online (SPEC 8)."""
from __future__ import annotations

import math
import time

import click
import numpy as np

import prcl
from prcl import io
from prcl.errors import InputError
from prcl.online.online import CANDIDATE_DEFAULTS

from . import checkpoint, online_graph, options
from .problem import problem_opts, result_facts
from .eval import evaluate as evaluate_matrix, table


class LiveLine(options.TerminalLine):
    """One status line on stderr, redrawn at most ``rate`` times a second: only on a terminal
    and not with -q. Shows the query, its best database match, the score and the latency."""

    def __init__(self, n: int, stream=None, enabled=None, rate=10.0, clock=time.monotonic):
        super().__init__(stream, enabled)
        self.n, self.min_gap, self.clock = n, 1.0 / rate, clock
        self.last = -float("inf")

    @staticmethod
    def line(t, n, j, answer, seconds) -> str:
        head = f"query {t + 1}/{n}"
        if answer is None:
            return f"{head}  (answers start at the lag)  {seconds * 1e3:7.2f} ms"
        i = int(np.argmax(answer))
        return f"{head}  query {j} -> database {i}  score {answer[i]:.3f}  {seconds * 1e3:7.2f} ms"

    def __call__(self, t, j, answer, seconds):
        if not self.enabled:
            return
        now = self.clock()
        if now - self.last < self.min_gap and t + 1 < self.n:
            return
        self.last = now
        self._write(self.line(t, self.n, j, answer, seconds))


#: The online protocol's options (prcl.Online's plan; --centred is Params' causal=False).
PLAN_OPTIONS = [
    click.option("--lag", type=click.IntRange(min=0), default=5, show_default=True, metavar="K",
                 help="Answer query j at the arrival of query j + K."),
    click.option("--window", type=click.IntRange(min=2), default=None, metavar="W",
                 help="Query columns kept (default: enough for the lines of the active columns, >= 2L)."),
    click.option("--active", type=click.IntRange(min=1), default=None, metavar="A",
                 help="Newest columns optimised at each arrival (default: max(lag + 1, L // 2 + 1), "
                      "+ 2 for mul without --candidates)."),
    click.option("--sweeps", type=click.IntRange(min=1), default=None, metavar="N",
                 help="ICM sweeps per arrival after the warm-up (default: 2 for mul, 3 for min)."),
    click.option("--warmup", type=click.IntRange(min=0), default=None, metavar="N",
                 help="First N queries: the whole window optimised to convergence (default: 0 for "
                      "mul, the window for min)."),
    click.option("--start-lines", type=click.Choice(["shift", "truncate"]), default=None,
                 help="Sequence lines of the stream's first columns: shifted forward to keep L "
                      "samples, at most min(lag, L // 2) queries ahead (default), or truncated at "
                      "query 0 (SPEC 3's border rule)."),
    click.option("--calibrate", type=click.Choice(["max", "none"]), default=None,
                 help="Each answer divided by its largest value (default: max; the ranking inside "
                      "a column is unchanged, the columns share one threshold), or as optimised."),
]
#: The run options of online ICM besides the factors (online defaults: 10 sweeps a warm-up
#: arrival, trailing lines).
RUN_OPTIONS = [
    click.option("--max-iter", type=click.IntRange(min=1), default=10, show_default=True, metavar="N",
                 help="Sweep budget of a warm-up arrival (restarts after a divergence backoff)."),
    click.option("--tol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True, metavar="X",
                 help="An arrival stops when max |S - P| < tol."),
    click.option("--centred/--causal", "centred", default=None,
                 help="Centred sequence lines once L // 2 later queries are in, or trailing ones "
                      "(default: trailing; with --candidates and --method mul: centred, "
                      "prcl.online.CANDIDATE_DEFAULTS)."),
    click.option("--enhance", type=click.Choice(["contrast"]), default=None,
                 help="ICM on SeqSLAM's local contrast enhancement of each query column (SPEC 7)."),
]


def _factors(centred, **values) -> dict:
    # causal None: not given (the mode's default, decided in online())
    return options.factor_values(causal=None if centred is None else not centred, **values)


def _plan(warmup, start_lines, calibrate, **values) -> dict:
    # start_lines / calibrate not given: the mode's default (the candidate mode's differs)
    given = {k: v for k, v in (("start_lines", start_lines), ("calibrate", calibrate)) if v is not None}
    return dict(values, warmup="auto" if warmup is None else warmup, **given)


@click.command("online", short_help="Replay a recorded run query by query (online ICM).")
@problem_opts(q_desc_help="Query descriptors (N x d), replayed one by one; needs --db-desc.")
@options.output_opt()
@options.option_group("factors", online_graph.factor_options(options.FACTOR_OPTIONS) + RUN_OPTIONS,
                      _factors)
@options.option_group("plan", PLAN_OPTIONS, _plan)
@options.option_group("graph", online_graph.GRAPH_OPTIONS, online_graph.graph_values)
@click.option("--eval", "evaluate", is_flag=True,
              help="Print the online AP beside batch ICM's (centred and causal, same factors and "
                   "--enhance) and the raw S's; needs ground truth (GThard, optional GTsoft) in "
                   "INPUT or --gt. With --method opr / vpr: beside its batch run and online ICM (mul).")
@click.option("--gt", "gt", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Ground truth for --eval (default: GThard / GTsoft of an .npz/.mat INPUT): as "
                   "prcl eval --gt reads it (prcl gt's .npz, dense or sparse; .npz/.mat with "
                   "GThard; .npy/.csv).")
@click.option("--candidates", type=click.IntRange(min=1), default=None, metavar="K",
              help="Candidate ICM (SPEC 9) per arriving query: only each window column's K best "
                   "rows by S_hat and by its online SeqConv are optimised, every other node stays "
                   "at S_hat (prcl.Online(candidates=K): one or two passes over the database per "
                   "query, on the host). OUT's columns hold the non-candidates at the column's "
                   "lowest candidate value; --eval scores the candidates only (SPEC 9) beside "
                   "batch candidate ICM.")
@options.option_group("resume", checkpoint.STATE_OPTIONS, checkpoint.state_values)
@options.device_opt
@options.verbosity_opts
@checkpoint.interruptible
@options.handle_errors
def online(problem, output, factors, plan, graph, evaluate, gt, candidates, resume, device):
    """Replay the recorded run INPUT (rows = database, columns = queries) query by query
    through online ICM (SPEC 8): query t sees only queries 0..t, the answer for query j is
    given at the arrival of query j + lag and never changes. Writes the online matrix (the
    answers, column by column) with the latency statistics in its facts (.npz).

    INPUT is .npy, .npz (S, S_db, S_q, optional GThard / GTsoft), .mat or .csv/.txt; or
    descriptors with --db-desc / --q-desc. A live line (query, best match, score, latency)
    is shown on a terminal.

    --method opr / vpr replays the run through SPEC 10's graph search instead (on the host,
    each query answered at its arrival: lag 0). Its settings are --opr-F/-e/-h/--opr-range;
    online ICM's own options (--lag, the weights, ...) are a usage error with it.

    \b
    Examples:
      prcl online data.npz --lag 5 -o online.npz --eval
      prcl online S.npy --db S_db.npy --q S_q.npy --method min -o online.npz
      prcl online --db-desc D_db.npy --q-desc D_q.npy -o online.npz
      prcl online data.npz --method opr -o opr.npz --eval
      prcl online data.npz --state run.prcl --save-every 100 -o online.npz

    --state FILE keeps the stream's state (and the answers so far) in FILE: an interrupted
    replay (Ctrl-C, SIGTERM, a crash) run again with the same command continues from it, with
    the answers of an uninterrupted replay.
    """
    if evaluate and gt is None and problem.descriptors:
        raise click.UsageError("--eval needs ground truth: --gt FILE (with --db-desc / --q-desc)")
    graph_search = online_graph.check_usage(factors["method"], problem,
                                            options.FACTOR_OPTIONS + RUN_OPTIONS + PLAN_OPTIONS)
    handle = options.resolve_device(device) if evaluate or not graph_search else None
    input_file = problem.input
    problem = problem.load()
    if evaluate and gt is None and not problem.has_gt:
        raise click.UsageError(f"--eval needs ground truth: {input_file} has no GThard (give --gt FILE)")
    files = dict(problem.files)
    GThard = GTsoft = None
    if evaluate:                    # read and checked before the replay and before any output
        gt_file = gt if gt is not None else input_file
        GThard, GTsoft = io.load_ground_truth(gt_file, dense=True)   # also prcl gt's sparse .npz
        files.update(GThard=gt_file, GTsoft=gt_file)
        M, N = problem.shape
        if M is not None and N is not None and GThard.shape != (M, N):
            hint = " (transposed? rows must be database images)" if GThard.shape == (N, M) else ""
            raise InputError(f"the ground truth {gt_file} is {GThard.shape[0]} x {GThard.shape[1]} "
                             f"but the run is {M} x {N} (database x queries){hint}")
    if graph_search:
        if candidates is not None:
            raise click.UsageError(f"--candidates is online ICM's (SPEC 9); --method "
                                   f"{factors['method']} answers one match per query")
        if resume:
            raise click.UsageError(f"--state is online ICM's; --method {factors['method']} has "
                                   "no state to save")
        return online_graph.run(problem, input_file, output, factors["method"], graph, GThard,
                                GTsoft, handle, files)

    params = {k: v for k, v in factors.items() if k != "causal"}
    causal = factors["causal"]
    if causal is None:              # not given: trailing lines, or the candidate mode's default
        causal = (CANDIDATE_DEFAULTS[params["method"]].get("causal", True)
                  if candidates is not None else True)
    plan = dict(plan, causal=causal)

    live = LiveLine(problem.shape[1] or 0)
    try:
        with options.reported_warnings(files):
            extra = {} if candidates is None else {"candidates": candidates}
            result = prcl.online_replay(**problem.inputs, device=handle.device, progress=live,
                                        **params, **plan, **extra, **resume)
    except InputError as e:
        raise options.data_error(e, files) from None
    finally:
        live.close()

    stats = prcl.online.latency_stats(result.latency, warmup=result.params["warmup"])
    facts = result_facts(result, problem.sources)
    facts.update({f"latency_{k}": v for k, v in stats.items()})
    facts["queries"] = int(result.S.shape[1])
    if candidates is not None:
        facts.update(candidates=int(candidates), nnz=int(result.to_sparse().nnz))
    io.save_matrix(output, result.S, facts)
    M, N = result.S.shape
    stored = "" if candidates is None else f" ({facts['nnz']} candidates, K = {candidates})"
    options.info(f"{output}: {M} x {N} online matrix (lag {result.params['lag']}){stored}, "
                 f"latency median {stats['median'] * 1e3:.2f} ms, p95 {stats['p95'] * 1e3:.2f}, "
                 f"p99 {stats['p99'] * 1e3:.2f}, max {stats['max'] * 1e3:.2f} ms"
                 + ("" if math.isnan(stats["warmup_max"]) else
                    f" (warm-up queries up to {stats['warmup_max'] * 1e3:.2f} ms)") + "; "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff"
                 f"{'s' if result.backoffs != 1 else ''}, on {result.device}")
    if evaluate:
        _evaluate(result, problem, params, GThard, GTsoft, handle, files, candidates)


def _evaluate(result, problem, params, GThard, GTsoft, handle, files, candidates=None):
    """Online AP beside batch ICM (centred, causal; the same factors, enhancement and
    calibration) and the raw S (cli/eval.py's table)."""
    # batch ICM with its own iteration budget (the online --max-iter is the warm-up's)
    # the online answers' calibration (Plan.calibrate) for the batch rows too: the same scale
    params = {k: v for k, v in params.items() if k != "max_iter"}
    params["calibrate"] = result.params.get("calibrate", "none")
    call = prcl.optimize_descriptors if problem.descriptors else prcl.optimize
    rows = []
    try:
        if not problem.descriptors:
            rows.append({"name": "raw S", **evaluate_matrix(problem.inputs["S"], GThard, GTsoft)})
        with options.reported_warnings(files):
            for causal, name in ((False, "centred"), (True, "causal")):
                batch = call(**problem.inputs, device=handle.device, causal=causal,
                             candidates=None, **params)
                rows.append({"name": f"batch ICM ({name})", **evaluate_matrix(batch.S, GThard, GTsoft)})
            if candidates is not None:
                batch = call(**problem.inputs, device=handle.device, causal=False,
                             candidates=candidates, **params)
                rows.append({"name": f"batch candidate ICM (centred, K = {candidates})",
                             **evaluate_matrix(batch, GThard, GTsoft)})
        online_S = result.S if candidates is None else result.to_sparse()
        rows.append({"name": f"online {'candidate ' if candidates is not None else ''}ICM "
                             f"(lag {result.params['lag']})",
                     **evaluate_matrix(online_S, GThard, GTsoft)})
    except InputError as e:
        raise options.data_error(e, files) from None
    click.echo(table(rows))
    ap = {r["name"]: r["AP"] for r in rows}
    on = rows[-1]
    click.echo(f"{on['name']}: AP {on['AP']:.3f}; batch centred {ap['batch ICM (centred)']:.3f} "
               f"(gap {on['AP'] - ap['batch ICM (centred)']:+.3f}), batch causal "
               f"{ap['batch ICM (causal)']:.3f} (gap {on['AP'] - ap['batch ICM (causal)']:+.3f})")
