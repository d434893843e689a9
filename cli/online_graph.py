"""prcl online --method opr|vpr (issue 19): the recorded run replayed column by column through
SPEC 10's graph searches (prcl.baselines.OPR / VPR). Each query is answered at its arrival
(best's row then, lag 0; -1 = a non-match, its column all 0) and every add() is timed like
online ICM's; --eval prints it beside its batch run and online ICM (mul, default plan) on the
same stream.

Online ICM's own options (the factors' weights, --lag, --window, --sweeps, ...) given with
--method opr / vpr are a usage error (exit 2), and so are --opr-F/-e/-h/--opr-range with mul /
min: each names a setting the other method does not have. The S_db / S_q of INPUT (or --db /
--q) feed only --eval's ICM row.

The stream: S's columns (INPUT), or from --db-desc / --q-desc each query's cosine
similarities to the database, A @ b_t (rows L2-normalised, float32, as ICM's descriptor mode),
computed inside the timed step. VPR's hash vote takes the descriptors themselves: those files,
or D_db / D_q of an .npz / .mat INPUT (as prcl compare reads them).
"""
from __future__ import annotations

import math
import time

import click
import numpy as np
from click.core import ParameterSource

import prcl
from prcl import io
from prcl.baselines import OPR, VPR, opr, vpr
from prcl.baselines.opr import OPR_E, OPR_F, OPR_H
from prcl.baselines.vpr import check_descriptors
from prcl.errors import InputError
from prcl.validate import l2_normalize_rows
from prcl.online import latency_stats
from prcl.validate import as_matrix, min_max_finite

from . import options
from .eval import evaluate as evaluate_matrix, table

GRAPH_METHODS = ("opr", "vpr")
#: The descriptor arrays of an .npz / .mat INPUT that --method vpr reads (prcl compare's).
DESC_KEYS = ("D_db", "D_q")

METHOD_OPT = click.option(
    "--method", type=click.Choice(["mul", "min", *GRAPH_METHODS]), default="mul", show_default=True,
    help="Online ICM's exclusion factor: product (mul) or the paper's min form; or a graph search "
         "answering each query at its arrival (SPEC 10): opr, or vpr (OPR with relocalization: "
         "needs descriptors, --db-desc / --q-desc or D_db / D_q in INPUT).")


def _names(opts) -> list:
    """The parameter names of click option decorators."""
    probe = lambda: None                     # noqa: E731
    for opt in opts:
        probe = opt(probe)
    return [p.name for p in probe.__click_params__]


def factor_options(opts) -> list:
    """The shared FACTOR_OPTIONS with --method replaced by online's (mul, min, opr, vpr)."""
    return [METHOD_OPT if _names([o]) == ["method"] else o for o in opts]


GRAPH_OPTIONS = [
    click.option("--opr-F", "opr_F", type=click.IntRange(min=1), default=OPR_F, show_default=True,
                 metavar="F", help="opr / vpr: fan-out, the rows a path may move per query."),
    click.option("--opr-e", "opr_e", type=click.FloatRange(min=0.0), default=OPR_E,
                 show_default=True, metavar="X", help="opr / vpr: expansion rate."),
    click.option("--opr-h", "opr_h", type=click.FloatRange(min=0.0), default=OPR_H,
                 show_default=True, metavar="X", help="opr / vpr: non-match cost (c = 1 / ŝ > h)."),
    click.option("--opr-range", "opr_range", type=(float, float), default=None, metavar="LO HI",
                 help="opr / vpr: ŝ = (s - LO) / (HI - LO), unclipped (S's own min / max: the "
                      "batch search's costs). Default: the running min / max of the values seen "
                      "so far, each column normalised at its arrival."),
]


def graph_values(opr_F, opr_e, opr_h, opr_range) -> dict:
    if opr_range is not None and not (all(map(math.isfinite, opr_range)) and opr_range[1] > opr_range[0]):
        raise click.BadParameter(f"{opr_range[0]:g} {opr_range[1]:g}: LO and HI must be finite, "
                                 "LO < HI", param_hint="'--opr-range'")
    return dict(F=opr_F, e=opr_e, h=opr_h, s_range=opr_range)


def _given(names) -> list:
    """The options among names given on the command line (not left at their defaults)."""
    ctx = click.get_current_context()
    defaults = (None, ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP)
    return [p.opts[0] for p in ctx.command.params
            if p.name in names and ctx.get_parameter_source(p.name) not in defaults]


def check_usage(method, spec, icm_opts) -> bool:
    """Usage errors before any work; True for a graph method. icm_opts: online ICM's options
    (an error with opr / vpr, --method aside); --opr-* are an error with mul / min; vpr needs
    descriptors (--db-desc / --q-desc, or an .npz / .mat INPUT carrying D_db and D_q)."""
    graph = method in GRAPH_METHODS
    if not graph:
        bad = _given(_names(GRAPH_OPTIONS))
        if bad:
            raise click.UsageError(f"{', '.join(bad)}: for --method opr / vpr only (not {method})")
        return False
    bad = _given(set(_names(icm_opts)) - {"method"})
    if bad:
        raise click.UsageError(f"{', '.join(bad)}: online ICM's, not --method {method}'s (it "
                               "answers each query at its arrival; see --opr-F/-e/-h/--opr-range)")
    if method == "vpr" and not spec.descriptors:
        bundle = io.open_bundle(spec.input)
        try:
            have = bundle is not None and all(k in bundle for k in DESC_KEYS)
        finally:
            if bundle is not None:
                bundle.close()
        if not have:
            raise click.UsageError(f"--method vpr needs descriptors: --db-desc / --q-desc, or an "
                                   f".npz / .mat INPUT with D_db and D_q ({spec.input} has none)")
    return True


class GraphLine(options.TerminalLine):
    """The live line of a graph replay: query, its answer (row and ŝ, or no match), latency."""

    def __init__(self, n: int, stream=None, enabled=None, rate=10.0, clock=time.monotonic):
        super().__init__(stream, enabled)
        self.n, self.min_gap, self.clock = n, 1.0 / rate, clock
        self.last = -math.inf

    @staticmethod
    def line(t, n, row, value, seconds) -> str:
        what = "no match" if row < 0 else f"database {row}  score {value:.3f}"
        return f"query {t + 1}/{n} -> {what}  {seconds * 1e3:7.2f} ms"

    def __call__(self, t, row, value, seconds):
        now = self.clock()
        if self.enabled and (now - self.last >= self.min_gap or t + 1 == self.n):
            self.last = now
            self._write(self.line(t, self.n, row, value, seconds))


class Stream:
    """The run as a graph search sees it: M, N, column(t) (S's, or A @ b_t), the descriptors
    for VPR (X_db, X_q: raw) and the full S for --eval (matrix())."""

    def __init__(self, problem, input_file, method, files):
        self.X_db = self.X_q = None
        if problem.descriptors:
            X_db, X_q = problem.inputs["X_db"], problem.inputs["X_q"]
            self.A, self.B = l2_normalize_rows(X_db, "X_db"), l2_normalize_rows(X_q, "X_q")
            if self.A.shape[1] != self.B.shape[1]:
                raise InputError(f"X_db and X_q must have the same descriptor length, got "
                                 f"{self.A.shape[1]} and {self.B.shape[1]}")
            self.S = None
            self.M, self.N = self.A.shape[0], self.B.shape[0]
            if method == "vpr":
                self.X_db, self.X_q = X_db, X_q
            return
        self.S = as_matrix(problem.inputs["S"], "S")
        min_max_finite(self.S, "S")
        self.M, self.N = self.S.shape
        if method == "vpr":
            with io.open_bundle(input_file) as bundle:
                X_db, X_q = (np.asarray(bundle[k]) for k in DESC_KEYS)
            files.update(X_db=io.label(input_file, "D_db"), X_q=io.label(input_file, "D_q"))
            self.X_db = check_descriptors(X_db, "X_db", self.M, "database")
            self.X_q = check_descriptors(X_q, "X_q", self.N, "query", self.X_db.shape[1])

    def column(self, t):
        return self.A @ self.B[t] if self.S is None else self.S[:, t]

    def matrix(self):
        return self.A @ self.B.T if self.S is None else self.S


def replay(stream, method, F, e, h, s_range, progress=None):
    """(search, per-query seconds): each query's column (its dot products from descriptors
    included in the time) through the search's add()."""
    search = VPR(stream.X_db, F, e, h, s_range) if method == "vpr" else OPR(stream.M, F, e, h, s_range)
    latency = np.empty(stream.N, dtype=np.float64)
    for t in range(stream.N):
        col = None if stream.S is None else np.ascontiguousarray(stream.S[:, t])
        t0 = time.perf_counter()
        s = stream.column(t) if col is None else col
        row = search.add(s) if method == "opr" else search.add(s, stream.X_q[t])
        latency[t] = time.perf_counter() - t0
        if progress is not None:
            progress(t, row, search.answer_values[-1], latency[t])
    return search, latency


def run(problem, input_file, output, method, graph, GThard, GTsoft, handle, files):
    """prcl online --method opr|vpr after online.py's checks and loading (GThard None: no
    --eval): replay, write the online matrix with its latency facts, then --eval's table."""
    try:
        stream = Stream(problem, input_file, method, files)
        live = GraphLine(stream.N)
        t0 = time.perf_counter()
        try:
            search, latency = replay(stream, method, progress=live, **graph)
        finally:
            live.close()
    except InputError as err:
        raise options.data_error(err, files) from None
    seconds = time.perf_counter() - t0
    S_online = search.online_matrix()
    stats = latency_stats(latency)
    answers = np.asarray(search.answers)
    lo_hi = graph["s_range"]
    facts = {"method": method, "seconds": seconds, "device": "host", "backend": "host",
             "prcl_version": prcl.__version__, "queries": stream.N,
             "matches": int((answers >= 0).sum()), "expanded": int(search.expanded),
             "param_method": method, "param_lag": 0, "param_F": graph["F"], "param_e": graph["e"],
             "param_h": graph["h"],
             "param_s_range": "running" if lo_hi is None else f"{lo_hi[0]:g} {lo_hi[1]:g}"}
    if method == "vpr":
        facts["relocalizations"] = len(search.lost)
    facts.update({f"source_{k}": v for k, v in problem.sources.items()})
    facts.update({f"latency_{k}": v for k, v in stats.items()})
    io.save_matrix(output, S_online, facts)
    options.info(f"{output}: {stream.M} x {stream.N} online matrix of {method.upper()} (answers at "
                 f"arrival), {facts['matches']} matches, latency median {stats['median'] * 1e3:.3f} ms,"
                 f" p95 {stats['p95'] * 1e3:.3f}, p99 {stats['p99'] * 1e3:.3f}, max "
                 f"{stats['max'] * 1e3:.3f} ms"
                 + (f", {facts['relocalizations']} relocalizations" if method == "vpr" else "")
                 + "; on the host")
    if GThard is not None:
        _evaluate(problem, stream, method, graph, S_online, GThard, GTsoft, handle, files)


def _evaluate(problem, stream, method, graph, S_online, GThard, GTsoft, handle, files):
    """raw S, the graph search online (at arrival) and batch (best's path after the last
    query, on S's own range), online ICM (mul, default plan: answers at its lag)."""
    name = method.upper()
    S = stream.matrix()
    F, e, h = graph["F"], graph["e"], graph["h"]
    try:
        batch = (opr(S, F, e, h) if method == "opr" else vpr(S, stream.X_db, stream.X_q, F, e, h))
        with options.reported_warnings(files):
            icm = prcl.online_replay(**problem.inputs, device=handle.device, method="mul")
        rows = [{"name": "raw S" + (" (cosine)" if stream.S is None else ""),
                 **evaluate_matrix(S, GThard, GTsoft)},
                {"name": f"online {name} (at arrival)", **evaluate_matrix(S_online, GThard, GTsoft)},
                {"name": f"batch {name} (path after the last query)",
                 **evaluate_matrix(batch, GThard, GTsoft)},
                {"name": f"online ICM (mul, at lag {icm.params['lag']})",
                 **evaluate_matrix(icm.S, GThard, GTsoft)}]
    except InputError as err:
        raise options.data_error(err, files) from None
    click.echo(table(rows))
