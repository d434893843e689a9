"""prcl optimize: ICM on a similarity matrix (or on descriptors), result to .npy / .npz."""
from __future__ import annotations

import click

import prcl
from prcl import io
from prcl.errors import InputError

from . import options


@click.command(short_help="Optimise a similarity matrix with ICM.")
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
              help="Query descriptors (N x d) instead of INPUT; needs --db-desc.")
@click.option("--method", type=click.Choice(["mul", "min"]), default="mul", show_default=True,
              help="Exclusion factor: product (mul) or the paper's min form.")
@click.option("--no-seq", is_flag=True, help="Leave out the sequence factor.")
@options.nonneg("--w-seq", "Sequence weight (default 0.5 for mul, 0.2 for min).")
@options.nonneg("--w-loop-db", "Database loop-closure weight.", 1.0)
@options.nonneg("--w-excl-db", "Database exclusion weight.", 20.0)
@options.nonneg("--w-loop-q", "Query loop-closure weight.", 1.0)
@options.nonneg("--w-excl-q", "Query exclusion weight.", 20.0)
@click.option("--max-iter", type=click.IntRange(min=1), default=200, show_default=True, metavar="N",
              help="Iteration budget (restarts after a divergence backoff).")
@click.option("--tol", type=click.FloatRange(min=0.0), default=1e-4, show_default=True, metavar="X",
              help="Stop when max |S - P| < tol.")
@options.causal_opt
@options.L_opt
@click.option("--seq-target", type=click.Choice(["sum", "mean"]), default="sum", show_default=True,
              help="Sequence target of the seq factor: line sum (SPEC) or mean.")
@click.option("--no-normalize", is_flag=True,
              help="Use the inputs as given (they must already be in [0, 1]).")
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

    handle = options.resolve_device(device)
    params = dict(method=method, seq=not no_seq, w_seq=w_seq, w_loop_db=w_loop_db,
                  w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q, max_iter=max_iter,
                  tol=tol, normalize=not no_normalize, seq_target=seq_target, causal=causal, L=L,
                  enhance=enhance, on_stall=on_stall, storage=storage, accelerate=accelerate)

    if desc_mode:
        X_db, lab_db = io.load_array(db_desc, db_key, ("D_db", "X_db"), "--db-key")
        X_q, lab_q = io.load_array(q_desc, q_key, ("D_q", "X_q"), "--q-key")
        files = {"X_db": lab_db, "X_q": lab_q, "S": f"{lab_db} x {lab_q}"}
        sources = {"db_desc": lab_db, "q_desc": lab_q}
        run = lambda progress: prcl.optimize_descriptors(X_db, X_q, device=handle.device,
                                                         progress=progress, **params)
    else:
        bundle = io.open_bundle(input)          # .npz / .mat: opened once, arrays read once
        if bundle is not None:
            S, lab_s = io.pick_array(bundle, input, key, ("S",), "--key")
        else:
            S, lab_s = io.load_array(input, key, ("S",), "--key")
        try:
            S_db, lab_db = _side(db, db_key, "S_db", "--db-key", bundle, input, no_db)
            S_q, lab_q = _side(q, q_key, "S_q", "--q-key", bundle, input, no_q)
        finally:
            if bundle is not None:
                bundle.close()                  # every array it holds has been read
        files = {"S": lab_s, "S_db": lab_db, "S_q": lab_q}
        sources = {"input": lab_s, "db": lab_db or "", "q": lab_q or ""}
        run = lambda progress: prcl.optimize(S, S_db, S_q, device=handle.device,
                                             progress=progress, **params)
        options.info(f"S: {lab_s}" + (f", S_db: {lab_db}" if lab_db else ", no S_db")
                     + (f", S_q: {lab_q}" if lab_q else ", no S_q"), level=1)

    progress = options.Progress(max_iter, tol)
    try:
        with options.reported_warnings(files):
            result = run(progress)
    except InputError as e:
        raise options.data_error(e, files) from None
    finally:
        progress.close()

    facts = result_facts(result, sources)
    io.save_matrix(output, result.S, facts)       # .npy outputs carry S only
    M, N = result.S.shape
    state = (f"converged (delta {result.delta:.3g} < tol {tol:g})" if result.converged
             else f"NOT converged (delta {result.delta:.3g} >= tol {tol:g}; raise --max-iter)")
    options.info(f"{output}: {M} x {N}, {result.iterations} iterations, {state}, "
                 f"w_seq {result.w_seq:g}, {result.backoffs} backoff{'s' if result.backoffs != 1 else ''}, "
                 f"{result.seconds:.2f} s on {result.device}")


def _side(path, key, name, hint, bundle, input_path, disabled):
    """S_db / S_q: the given file, else the array of that name in INPUT's bundle."""
    if path is not None:
        A, lab = io.load_array(path, key, (name,), hint)
        return A, lab
    if key is not None:
        if disabled or bundle is None:
            raise click.UsageError(f"{hint} needs {hint[:-4]} FILE or an .npz/.mat INPUT that carries it")
        return io.pick_array(bundle, input_path, key, (name,), hint)
    if disabled or bundle is None or name not in bundle:
        return None, None
    return bundle[name], io.label(input_path, name)


def result_facts(result, sources: dict) -> dict:
    """The facts written beside S in an .npz output."""
    facts = {
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "w_seq": float(result.w_seq),
        "backoffs": int(result.backoffs),
        "delta": float(result.delta),
        "seconds": float(result.seconds),
        "device": str(result.device),
        "backend": str(result.backend),
        "prcl_version": prcl.__version__,
    }
    for k, v in (result.params or {}).items():
        facts[f"param_{k}"] = v
    for k, v in sources.items():
        facts[f"source_{k}"] = v
    return facts
