"""prcl optimize: ICM on a similarity matrix (or on descriptors), result to .npy / .npz."""
from __future__ import annotations

import click

import prcl
from prcl import io
from prcl.errors import InputError

from . import options


@click.command(short_help="Optimise a similarity matrix with ICM.")
@options.problem_opts()
@options.output_opt()
@options.params_opts
@options.device_opt
@options.verbosity_opts
@options.handle_errors
def optimize(problem, output, params, device):
    """Optimise the similarity matrix INPUT (rows = database, columns = queries) with ICM.

    INPUT is .npy, .npz (arrays S, S_db, S_q; one file can carry all three), .mat or
    .csv/.txt. Or give descriptors with --db-desc / --q-desc instead of INPUT.

    \b
    Examples:
      prcl optimize S.npy --db S_db.npy --q S_q.npy -o S_opt.npy
      prcl optimize data.npz --method min -o result.npz
      prcl optimize --db-desc D_db.npy --q-desc D_q.npy -o S_opt.npz
    """
    handle = options.resolve_device(device)
    descriptors = problem.descriptors
    problem = problem.load()
    call = prcl.optimize_descriptors if descriptors else prcl.optimize
    run = lambda progress: call(**problem.inputs, params=params, device=handle.device,  # noqa: E731
                                progress=progress)
    files, sources = problem.files, problem.sources

    progress = options.Progress(params.max_iter, params.tol)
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
    tol = params.tol
    state = (f"converged (delta {result.delta:.3g} < tol {tol:g})" if result.converged
             else f"NOT converged (delta {result.delta:.3g} >= tol {tol:g}; raise --max-iter)")
    options.info(f"{output}: {M} x {N}, {result.iterations} iterations, {state}, "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff{'s' if result.backoffs != 1 else ''}, "
                 f"{result.seconds:.2f} s on {result.device}")
