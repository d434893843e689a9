"""prcl optimize: ICM on a similarity matrix (or on descriptors), result to .npy / .npz."""
from __future__ import annotations

import click

import prcl
from prcl import io
from prcl.errors import InputError

from . import options


@click.command(short_help="Optimise a similarity matrix with ICM.")
@options.problem_opts()
@options.factor_opts
@click.option("--max-iter", type=click.IntRange(min=1), default=200, show_default=True, metavar="N",
              help="Iteration budget (restarts after a divergence backoff).")
@click.option("--tol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True, metavar="X",
              help="Stop when max |S - P| < tol.")
@options.causal_opt
@click.option("--enhance", type=click.Choice(["contrast", "seqslam"]), default=None,
              help="ICM on an enhanced S (SPEC 7): SeqSLAM's local contrast enhancement "
                   "norm(-DD), or SeqSLAM's output norm(seqslam(S)) (then consider --no-seq).")
@click.option("--on-stall", type=click.Choice(["stop", "backoff"]), default="stop", show_default=True,
              help="When the budget runs out unconverged: stop (SPEC 4), or back off w_seq as "
                   "for a divergence and restart (never down to w_seq 0).")
@click.option("--accelerate", is_flag=True,
              help="Chebyshev-accelerated iterates (mul only): the same fixed point and stopping "
                   "rule as SPEC 4, fewer iterations (one more M x N buffer).")
@click.option("--storage", type=click.Choice(["float", "half"]), default="float", show_default=True,
              help="Device storage of the normalised S_db / S_q: float32, or half precision "
                   "(half their memory; the sums are computed by the OpenCL kernels then).")
@options.device_opt
@options.verbosity_opts
@options.handle_errors
def optimize(input, output, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc, method,
             no_seq, w_seq, w_loop_db, w_excl_db, w_loop_q, w_excl_q, max_iter, tol, causal, L,
             seq_target, no_normalize, enhance, on_stall, accelerate, storage, device):
    """Optimise the similarity matrix INPUT (rows = database, columns = queries) with ICM.

    INPUT is .npy, .npz (arrays S, S_db, S_q; one file can carry all three), .mat or
    .csv/.txt. Or give descriptors with --db-desc / --q-desc instead of INPUT.

    \b
    Examples:
      prcl optimize S.npy --db S_db.npy --q S_q.npy -o S_opt.npy
      prcl optimize data.npz --method min -o result.npz
      prcl optimize --db-desc D_db.npy --q-desc D_q.npy -o S_opt.npz
    """
    options.check_problem(input, db, q, key, no_db, no_q, db_desc, q_desc)
    handle = options.resolve_device(device)
    problem = options.load_problem(input, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc)
    params = dict(options.factor_params(method, no_seq, w_seq, w_loop_db, w_excl_db, w_loop_q,
                                        w_excl_q, L, seq_target, no_normalize),
                  max_iter=max_iter, tol=tol, causal=causal, enhance=enhance, on_stall=on_stall,
                  storage=storage, accelerate=accelerate)
    call = prcl.optimize_descriptors if problem.descriptors else prcl.optimize
    run = lambda progress: call(**problem.inputs, device=handle.device, progress=progress,  # noqa: E731
                                **params)
    files, sources = problem.files, problem.sources

    progress = options.Progress(max_iter, tol)
    try:
        with options.reported_warnings(files):
            result = run(progress)
    except InputError as e:
        raise options.data_error(e, files) from None
    finally:
        progress.close()

    facts = options.result_facts(result, sources)
    io.save_matrix(output, result.S, facts)       # .npy outputs carry S only
    M, N = result.S.shape
    state = (f"converged (delta {result.delta:.3g} < tol {tol:g})" if result.converged
             else f"NOT converged (delta {result.delta:.3g} >= tol {tol:g}; raise --max-iter)")
    options.info(f"{output}: {M} x {N}, {result.iterations} iterations, {state}, "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff{'s' if result.backoffs != 1 else ''}, "
                 f"{result.seconds:.2f} s on {result.device}")
