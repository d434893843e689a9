"""prcl.optimize: dense ICM on an M x N similarity matrix (SPEC.md sections 1-5), on the
device (the update of prcl.icm.update after the sums of prcl.icm.reduce) or as the float64
reference (backend="numpy")."""
from __future__ import annotations

import time
import warnings

import numpy as np

from ..auto import configure, finish
from ..baselines.contrast import enhance_buffer
from ..device import get_handle
from ..errors import InputError
from ..memory import SLACK_FLOATS, borrow_matrix, borrowable, check_memory, device_matrix
from ..params import Params, resolve
from ..reference import icm as reference
from ..reference.baselines import enhanced
from ..validate import (AsymmetryWarning, check_backend, check_inputs, min_max_finite,
                        normalization, warn_if_asymmetric)
from .candidates import optimize_candidates
from . import checkpoint as checkpoints
from .loop import Result, run_stepper
from .reduce import PATHS, DenseReducer
from .update import OpenCLStepper


def optimize(S, S_db=None, S_q=None, params: Params | None = None, *, backend="opencl",
             device=None, progress=None, path=None, candidates="auto", preset="auto",
             checkpoint=None, checkpoint_every=checkpoints.EVERY, resume=False,
             checkpoint_files=None, **overrides) -> Result:
    """Optimise the M x N similarity matrix S (rows = database, columns = queries) with ICM.

    S_db (M x M) and S_q (N x N) add their loop and exclusion factors; either may be None.
    ``params`` (a :class:`prcl.Params`, or None for SPEC 5's defaults) with keyword
    ``overrides`` of its fields (method, seq, w_seq, w_loop_db, w_excl_db, w_loop_q, w_excl_q,
    max_iter, tol, normalize, seq_target, causal, L, enhance, on_stall, storage, accelerate)
    sets the run; see SPEC.md for every rule. Returns a :class:`Result`.
    ``backend``: "opencl" (the device) or "numpy" (the float64 reference). ``path`` picks how
    the OpenCL backend computes the intra-set sums: ``"opencl"`` (kernels only), ``"blas"``
    (host BLAS on mapped buffers for the GEMM-shaped sums; CPU devices) or None
    (``PRCL_REDUCE_PATH``, else blas for `mul` on CPU devices, opencl otherwise: what measured
    faster). ``accelerate=True``: Chebyshev-accelerated iterates (prcl/icm/accelerate.py), SPEC
    4's stopping rule and fixed point, fewer iterations (one more M x N buffer on the device).
    ``candidates``: candidate ICM (SPEC 9; prcl/icm/candidates/): a count K (True: the
    default K), or an N x K' integer array of database rows per query (-1 for none); returns a
    :class:`prcl.SparseResult` and never forms an M x N buffer. None: dense. "auto" (default):
    dense or K = 25 by size (prcl.auto.DENSE_WORK).

    ``preset="auto"`` (default): where no Params object is given, the method, the enhancement
    and the calibration (SPEC 11) that the caller does not set are chosen from the data alone
    (prcl/auto.py); the choice and its reasons are in ``result.choice``. ``preset="paper"``:
    the paper's literal configuration (SPEC 5: `mul`, raw S, uncalibrated, dense).

    ``checkpoint``: a file the run's state is saved to every ``checkpoint_every`` seconds and
    at SIGINT / SIGTERM (prcl.interrupt.Interrupted then); ``resume=True`` continues from it
    where it exists, bit-identical to the uninterrupted run (prcl/icm/checkpoint.py);
    ``checkpoint_files``: the input files, whose sizes and mtimes join its fingerprint.
    Candidate runs save their lists and the streaming pass's sums with it (never run twice).
    """
    overrides, candidates, choice = configure(_shape(S), params, overrides, candidates, preset)
    params = resolve(params, overrides)
    if candidates is not None:
        return finish(optimize_candidates(S, S_db, S_q, candidates, params, backend=backend,
                                          device=device, progress=progress,
                                          checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                                          resume=resume, checkpoint_files=checkpoint_files),
                      choice, params)
    check_backend(backend, progress)
    if path is not None and path not in PATHS:
        raise InputError(f"path must be one of {', '.join(PATHS)} or None, got {path!r}")
    if backend == "numpy" and params.storage == "half":
        raise InputError("storage='half' is how the OpenCL device holds S_db / S_q; the numpy "
                         "backend (the float64 reference) has no half storage")
    S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
    t0 = time.perf_counter()
    for A, name in ((S_db, "S_db"), (S_q, "S_q")):
        if A is not None:
            warn_if_asymmetric(A, name, stacklevel=3)
    ck = lambda dev: checkpoints.make(                          # noqa: E731
        checkpoint, checkpoint_every, resume, mode="dense", inputs={"S": S, "S_db": S_db, "S_q": S_q},
        params=params, backend=backend, device=dev, files=checkpoint_files, path=path)
    if backend == "numpy":
        ck = ck("numpy")
        stepper = _numpy_stepper(S, S_db, S_q, params)
        return finish(run_stepper(stepper, params, progress, backend, "numpy", t0, ck), choice,
                      params)
    ck = ck(get_handle(device).description if checkpoint is not None else "")
    stepper = opencl_stepper(S, S_db, S_q, params, device, path=path)
    return finish(run_stepper(stepper, params, progress, backend,
                              f"{stepper.h.description}; {stepper.reducer_description}", t0, ck),
                  choice, params)


def _shape(A):
    """(M, N) of a 2-D input, (0, 0) for anything else (check_inputs then names the problem)."""
    try:
        shape = np.shape(A)
    except (TypeError, ValueError):     # ragged lists: check_inputs says what is wrong
        return 0, 0
    return shape if len(shape) == 2 else (0, 0)


def opencl_stepper(S, S_db, S_q, params: Params, device=None, path=None,
                   cols=None) -> "OpenCLStepper":
    """The device state of a dense run on checked inputs (see check_inputs), iterate = S_hat;
    cols: the update kernel's nodes per work-item (OpenCLStepper)."""
    handle = get_handle(device)
    M, N = S.shape
    history = 4 * (M * N + SLACK_FLOATS) if params.accelerate else 0     # accelerate's H buffer
    check_memory(handle, M, N, DenseReducer.nbytes(M, N, S_db is not None, S_q is not None,
                                                   params.storage) + history,
                 largest_side=max(M * M if S_db is not None else 0, N * N if S_q is not None else 0))
    lo, scale = normalization(S, "S", params.normalize)
    # CPU devices, float32 S, intra-set sums: no S_hat copy; the kernels normalise S on the fly
    borrowed = (borrow_matrix(handle, S) if params.enhance is None and borrowable(handle, S)
                and (S_db is not None or S_q is not None) else None)
    norm = None if borrowed is None else (lo, 1.0 if scale is None else scale)
    shat = borrowed if borrowed is not None else device_matrix(handle, S, lo=lo, scale=scale)
    if params.enhance is not None:     # SPEC 7: norm(-DD) / norm(seqslam(S)), in device memory
        shat = enhance_buffer(handle, shat, M, N, params.enhance, params.L, params.causal)
    reducer = None
    try:
        with warnings.catch_warnings():        # optimize() has reported asymmetry once already
            warnings.simplefilter("ignore", AsymmetryWarning)
            reducer = DenseReducer(handle, M, N, S_db, S_q, params, path=path, shat_norm=norm)
        # a borrowed S_hat has no slack: the stepper knows it from the start (reset reads S)
        return OpenCLStepper(handle, shat, reducer, params, shape=(M, N),
                             shat_norm=None if norm is None else (S, norm[0], norm[1]), cols=cols)
    except BaseException:
        if reducer is not None:
            reducer.release()
        shat.release()
        raise


def _numpy_stepper(S, S_db, S_q, params):

    def prep(A, name):
        if A is None:
            return None
        min_max_finite(A, name)
        return reference.normalize(A, name) if params.normalize else np.asarray(A, dtype=np.float64)

    if params.enhance is not None:      # SPEC 7: the enhanced S_hat (normalised by definition)
        min_max_finite(S, "S")
        S_hat = enhanced(S, params.enhance, params.L, params.causal)
    else:
        S_hat = prep(S, "S")
    return reference.ReferenceStepper(S_hat, prep(S_db, "S_db"), prep(S_q, "S_q"), params)
