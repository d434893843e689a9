"""prcl online: replay a recorded run query by query through prcl.Online (SPEC 8)."""
from __future__ import annotations

import sys
import time

import click
import numpy as np

from prcl import io
from prcl.errors import InputError

from . import options
from .optimize import _side, result_facts


class LiveLine:
    """One status line on stderr, redrawn at most ``rate`` times a second: only on a terminal
    and not with -q. Shows the query, its best database match, the score and the latency."""

    def __init__(self, n: int, stream=None, enabled=None, rate=10.0, clock=time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)()) and not options.get_ctx().quiet
        self.enabled, self.n, self.min_gap, self.clock = enabled, n, 1.0 / rate, clock
        self.last = -float("inf")
        self.shown = False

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
        self.stream.write("\r" + self.line(t, self.n, j, answer, seconds) + "\x1b[K")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self.shown = False


@click.command("online", short_help="Replay a recorded run query by query (online ICM).")
@options.input_path("input", required=False)
@options.output_opt()
@click.option("--db", "db", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Intra-database similarities S_db (M x M). Default: S_db of an .npz/.mat INPUT.")
@click.option("--q", "q", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Intra-query similarities S_q (N x N). Default: S_q of an .npz/.mat INPUT.")
@options.key_opt
@click.option("--db-key", metavar="NAME", default=None,
              help="Array in an .npz/.mat --db or --db-desc (default: S_db, resp. D_db / X_db).")
@click.option("--q-key", metavar="NAME", default=None,
              help="Array in an .npz/.mat --q or --q-desc (default: S_q, resp. D_q / X_q).")
@click.option("--no-db", is_flag=True, help="Ignore an S_db carried by INPUT (no database factors).")
@click.option("--no-q", is_flag=True, help="Ignore an S_q carried by INPUT (no query factors).")
@click.option("--db-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Database descriptors (M x d) instead of INPUT; needs --q-desc.")
@click.option("--q-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Query descriptors (N x d), replayed one by one; needs --db-desc.")
@click.option("--lag", type=click.IntRange(min=0), default=5, show_default=True, metavar="K",
              help="Answer query j at the arrival of query j + K.")
@click.option("--window", type=click.IntRange(min=2), default=None, metavar="W",
              help="Query columns kept (default: enough for the lines of the active columns, >= 2L).")
@click.option("--active", type=click.IntRange(min=1), default=None, metavar="A",
              help="Newest columns optimised at each arrival (default: max(lag + 1, L // 2 + 1)).")
@click.option("--sweeps", type=click.IntRange(min=1), default=None, metavar="N",
              help="ICM sweeps per arrival after the warm-up (default: 2 for mul, 3 for min).")
@click.option("--warmup", type=click.IntRange(min=0), default=None, metavar="N",
              help="First N queries: the whole window optimised to convergence (default: 0 for "
                   "mul, the window for min).")
@click.option("--method", type=click.Choice(["mul", "min"]), default="mul", show_default=True,
              help="Exclusion factor: product (mul) or the paper's min form.")
@click.option("--no-seq", is_flag=True, help="Leave out the sequence factor.")
@options.nonneg("--w-seq", "Sequence weight (default 0.5 for mul, 0.2 for min).")
@options.nonneg("--w-loop-db", "Database loop-closure weight.", 1.0)
@options.nonneg("--w-excl-db", "Database exclusion weight.", 20.0)
@options.nonneg("--w-loop-q", "Query loop-closure weight.", 1.0)
@options.nonneg("--w-excl-q", "Query exclusion weight.", 20.0)
@click.option("--max-iter", type=click.IntRange(min=1), default=10, show_default=True, metavar="N",
              help="Sweep budget of a warm-up arrival (restarts after a divergence backoff).")
@click.option("--tol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True, metavar="X",
              help="An arrival stops when max |S - P| < tol.")
@click.option("--centred", is_flag=True,
              help="Centred sequence lines once L // 2 later queries are in (default: trailing).")
@options.L_opt
@click.option("--seq-target", type=click.Choice(["sum", "mean"]), default="sum", show_default=True,
              help="Sequence target of the seq factor: line sum (SPEC) or mean.")
@click.option("--no-normalize", is_flag=True,
              help="Use the inputs as given (they must already be in [0, 1]).")
@click.option("--enhance", type=click.Choice(["contrast"]), default=None,
              help="ICM on SeqSLAM's local contrast enhancement of each query column (SPEC 7).")
@click.option("--eval", "evaluate", is_flag=True,
              help="Print the online AP beside batch ICM's (centred and causal) and the raw S's; "
                   "needs ground truth (GThard, optional GTsoft) in INPUT or --gt.")
@click.option("--gt", "gt", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Ground truth for --eval (default: GThard / GTsoft of an .npz/.mat INPUT).")
@options.device_opt
@options.verbosity_opts
@options.handle_errors
def online(input, output, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc, lag, window,
           active, sweeps, warmup, method, no_seq, w_seq, w_loop_db, w_excl_db, w_loop_q,
           w_excl_q, max_iter, tol, centred, L, seq_target, no_normalize, enhance, evaluate, gt,
           device):
    """Replay the recorded run INPUT (rows = database, columns = queries) query by query
    through online ICM (SPEC 8): query t sees only queries 0..t, the answer for query j is
    given at the arrival of query j + lag and never changes. Writes the online matrix (the
    answers, column by column) with the latency statistics in its facts (.npz).

    INPUT is .npy, .npz (S, S_db, S_q, optional GThard / GTsoft), .mat or .csv/.txt; or
    descriptors with --db-desc / --q-desc. A live line (query, best match, score, latency)
    is shown on a terminal.

    \b
    Examples:
      prcl online data.npz --lag 5 -o online.npz --eval
      prcl online S.npy --db S_db.npy --q S_q.npy --method min -o online.npz
      prcl online --db-desc D_db.npy --q-desc D_q.npy -o online.npz
    """
    import prcl
    desc_mode = db_desc is not None or q_desc is not None
    if desc_mode:
        if db_desc is None or q_desc is None:
            raise click.UsageError("--db-desc and --q-desc go together: give both")
        if input is not None or db is not None or q is not None or key is not None:
            raise click.UsageError("give either INPUT (with --db/--q) or --db-desc/--q-desc, not both")
    elif input is None:
        raise click.UsageError("missing INPUT (or --db-desc and --q-desc)")
    if no_db and db is not None:
        raise click.UsageError("--db and --no-db contradict each other")
    if no_q and q is not None:
        raise click.UsageError("--q and --no-q contradict each other")
    if evaluate and gt is None and desc_mode:
        raise click.UsageError("--eval needs ground truth: --gt FILE (with --db-desc / --q-desc)")

    handle = options.resolve_device(device)
    params = dict(method=method, seq=not no_seq, w_seq=w_seq, w_loop_db=w_loop_db,
                  w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q, max_iter=max_iter,
                  tol=tol, normalize=not no_normalize, seq_target=seq_target, L=L)
    plan = dict(lag=lag, window=window, active=active, sweeps=sweeps,
                warmup="auto" if warmup is None else warmup, causal=not centred, enhance=enhance)

    GThard = GTsoft = None
    if desc_mode:
        X_db, lab_db = io.load_array(db_desc, db_key, ("D_db", "X_db"), "--db-key")
        X_q, lab_q = io.load_array(q_desc, q_key, ("D_q", "X_q"), "--q-key")
        files = {"X_db": lab_db, "X_q": lab_q, "S": f"{lab_db} x {lab_q}"}
        sources = {"db_desc": lab_db, "q_desc": lab_q}
        inputs = dict(X_db=X_db, X_q=X_q)
        n = int(np.shape(X_q)[0]) if np.ndim(X_q) == 2 else 0
    else:
        bundle = io.open_bundle(input)
        if bundle is not None:
            S, lab_s = io.pick_array(bundle, input, key, ("S",), "--key")
        else:
            S, lab_s = io.load_array(input, key, ("S",), "--key")
        try:
            S_db, lab_db = _side(db, db_key, "S_db", "--db-key", bundle, input, no_db)
            S_q, lab_q = _side(q, q_key, "S_q", "--q-key", bundle, input, no_q)
            if evaluate and gt is None:
                if bundle is None or ("GThard" not in bundle and "GT" not in bundle):
                    raise click.UsageError(f"--eval needs ground truth: {input} has no GThard "
                                           "(give --gt FILE)")
        finally:
            if bundle is not None:
                bundle.close()
        files = {"S": lab_s, "S_db": lab_db, "S_q": lab_q}
        sources = {"input": lab_s, "db": lab_db or "", "q": lab_q or ""}
        inputs = dict(S=S, S_db=S_db, S_q=S_q)
        n = int(np.shape(S)[1]) if np.ndim(S) == 2 else 0
        options.info(f"S: {lab_s}" + (f", S_db: {lab_db}" if lab_db else ", no S_db")
                     + (f", S_q: {lab_q}" if lab_q else ", no S_q"), level=1)
    if evaluate:
        GThard, GTsoft = io.load_ground_truth(gt if gt is not None else input)
        files.update(GThard=gt or input, GTsoft=gt or input)

    live = LiveLine(n)
    try:
        with options.reported_warnings(files):
            result = prcl.online_replay(**inputs, device=handle.device, progress=live,
                                        **params, **plan)
    except InputError as e:
        raise options.data_error(e, files) from None
    finally:
        live.close()

    stats = prcl.online.latency_stats(result.latency)
    facts = result_facts(result, sources)
    facts.update({f"latency_{k}": v for k, v in stats.items()})
    facts["queries"] = int(result.S.shape[1])
    io.save_matrix(output, result.S, facts)
    M, N = result.S.shape
    options.info(f"{output}: {M} x {N} online matrix (lag {result.params['lag']}), "
                 f"latency median {stats['median'] * 1e3:.2f} ms, p95 {stats['p95'] * 1e3:.2f}, "
                 f"p99 {stats['p99'] * 1e3:.2f}, max {stats['max'] * 1e3:.2f} ms; "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff"
                 f"{'s' if result.backoffs != 1 else ''}, on {result.device}")
    if evaluate:
        _evaluate(result, inputs, params, GThard, GTsoft, handle, files)


def _evaluate(result, inputs, params, GThard, GTsoft, handle, files):
    """Online AP beside batch ICM (centred, causal) and the raw S (cli/eval.py's table)."""
    import prcl
    from .eval import check_shapes, evaluate, table
    check_shapes(result.S, "the online matrix", GThard, "ground truth")
    # batch ICM with its own iteration budget (the online --max-iter is the warm-up's)
    params = {k: v for k, v in params.items() if k != "max_iter"}
    rows = []
    try:
        if "X_db" in inputs:
            run = lambda causal: prcl.optimize_descriptors(inputs["X_db"], inputs["X_q"],   # noqa: E731
                                                          device=handle.device, causal=causal, **params)
            raw = None
        else:
            run = lambda causal: prcl.optimize(inputs["S"], inputs["S_db"], inputs["S_q"],   # noqa: E731
                                               device=handle.device, causal=causal, **params)
            raw = inputs["S"]
        if raw is not None:
            rows.append({"name": "raw S", **evaluate(raw, GThard, GTsoft)})
        with options.reported_warnings(files):
            rows.append({"name": "batch ICM (centred)", **evaluate(run(False).S, GThard, GTsoft)})
            rows.append({"name": "batch ICM (causal)", **evaluate(run(True).S, GThard, GTsoft)})
        rows.append({"name": f"online ICM (lag {result.params['lag']})",
                     **evaluate(result.S, GThard, GTsoft)})
    except InputError as e:
        raise options.data_error(e, files) from None
    click.echo(table(rows))
