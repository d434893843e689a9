"""The entry points of candidate ICM (SPEC 9): check the inputs, build the problem (dense_inputs
or descriptor_inputs) and run it on the device (stepper), or for backend="numpy" run the float64
masked-dense reference (prcl.reference.candidates); either way return a SparseResult.
"""
from __future__ import annotations

import time
import warnings

import numpy as np

from ...device import get_handle
from ...errors import InputError
from ...eval.sparse import SparseResult
from ...params import Params
from ...reference import icm as reference
from ...reference.baselines import enhanced
from ...reference.candidates import (CandidateReferenceStepper, candidate_mask, lists_mask,
                                     resolve_candidates)
from ...validate import (AsymmetryWarning, check_backend, check_inputs, descriptor_pair,
                         min_max_finite, warn_if_asymmetric)
from ... import persist
from .. import checkpoint as checkpoints
from ..loop import run_icm
from .dense_inputs import build_dense
from .descriptor_inputs import build_descriptors
from .problem import Problem, SideData
from .stepper import CandidateStepper

persist.register(Problem)           # a checkpoint stores them by their attributes
persist.register(SideData)


def optimize_candidates(S, S_db, S_q, candidates, params: Params, *, backend="opencl",
                        device=None, progress=None, checkpoint=None,
                        checkpoint_every=checkpoints.EVERY, resume=False,
                        checkpoint_files=None) -> SparseResult:
    """SPEC 9 on dense inputs (prcl.optimize(..., candidates=...) dispatches here); the
    checkpoint keywords as prcl.optimize takes them (OpenCL backend)."""
    check_backend(backend, progress)
    _check_params(params)
    S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
    kind, value = resolve_candidates(candidates, M, N)
    t0 = time.perf_counter()
    for A, name in ((S_db, "S_db"), (S_q, "S_q")):
        if A is not None:
            warn_if_asymmetric(A, name, stacklevel=4)
    if backend == "numpy":
        checkpoints.refuse(checkpoint, "the float64 reference of candidate ICM")
        return _reference_run(S, S_db, S_q, kind, value, params, progress, t0)
    handle = get_handle(device)
    ck = _checkpoint(checkpoint, checkpoint_every, resume, checkpoint_files, "candidates",
                     {"S": S, "S_db": S_db, "S_q": S_q}, params, handle, kind, value)
    prob = _saved_problem(ck)
    if prob is None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AsymmetryWarning)
            prob = build_dense(handle, S, S_db, S_q, kind, value, params)
    return _device_run(handle, prob, params, progress, t0, ck)


def optimize_descriptors_candidates(X_db, X_q, candidates, params: Params, *, backend="opencl",
                                    device=None, progress=None, mode="lowrank", checkpoint=None,
                                    checkpoint_every=checkpoints.EVERY, resume=False,
                                    checkpoint_files=None) -> SparseResult:
    """SPEC 9 from descriptors X_db (M x d), X_q (N x d), rows L2-normalised: S = X_db X_q^T,
    S_db = X_db X_db^T, S_q = X_q X_q^T, never formed (prcl.optimize_descriptors dispatches
    here). mode="dense" (and backend="numpy") forms them and runs the dense-input path."""
    check_backend(backend, progress)
    _check_params(params)
    if mode not in ("lowrank", "dense"):
        raise InputError(f"mode must be one of lowrank, dense, got {mode!r}")
    A, B = descriptor_pair(X_db, X_q, min_rows=2)
    M, N = A.shape[0], B.shape[0]
    ck = dict(checkpoint=checkpoint, checkpoint_every=checkpoint_every, resume=resume,
              checkpoint_files=checkpoint_files)
    if mode == "dense" or backend == "numpy":
        return optimize_candidates(A @ B.T, A @ A.T, B @ B.T, candidates, params, backend=backend,
                                   device=device, progress=progress, **ck)
    kind, value = resolve_candidates(candidates, M, N)
    t0 = time.perf_counter()
    handle = get_handle(device)
    ck = _checkpoint(checkpoint, checkpoint_every, resume, checkpoint_files,
                     "candidates-descriptors", {"X_db": X_db, "X_q": X_q}, params, handle, kind,
                     value)
    prob = _saved_problem(ck)
    if prob is None:
        prob = build_descriptors(handle, A, B, kind, value, params)
    return _device_run(handle, prob, params, progress, t0, ck)


def _checkpoint(path, every, resume, files, mode, inputs, params, handle, kind, value):
    """The run's Checkpoint (None without a path): the candidates (K, or the given lists'
    fingerprint) join its fingerprint."""
    cand = {"K": int(value)} if kind == "k" else {"lists": persist.fingerprint(value)}
    return checkpoints.make(path, every, resume, mode=mode, inputs=inputs, params=params,
                            backend="opencl", device=handle.description, files=files,
                            candidates=cand)


def _saved_problem(ck):
    """The Problem of the checkpoint to resume from (the lists and the pass's sums: the pass is
    not run again), or None."""
    if ck is None or not ck.exists():
        return None
    prob = ck.saved_payload().get("problem")
    if not isinstance(prob, Problem):
        raise InputError(f"{ck.what} holds no candidate problem")
    return prob


def _check_params(params: Params):
    if params.storage == "half":
        raise InputError("storage='half' is how the dense path holds S_db / S_q on the device; "
                         "candidate ICM stores per-candidate weights in float32: use "
                         "storage='float'")


def _sparse_result(shape, arrays, run, backend, device, params, t0, K, timings=None):
    iterations, converged, w, backoffs, delta = run
    indptr, rows, values = arrays
    return SparseResult(shape=shape, indptr=indptr, rows=rows, values=values,
                        iterations=iterations, converged=converged, w_seq=w, backoffs=backoffs,
                        delta=delta, backend=backend, device=device,
                        seconds=time.perf_counter() - t0, params=params.as_dict(),
                        timings=dict(timings or {}), K=K)


def _reference_run(S, S_db, S_q, kind, value, params, progress, t0) -> SparseResult:
    """backend="numpy": the float64 reference (masked dense, prcl.reference.candidates)."""

    def prep(X, name):
        if X is None:
            return None
        min_max_finite(X, name)
        return reference.normalize(X, name) if params.normalize else np.asarray(X, dtype=np.float64)

    if params.enhance is not None:
        min_max_finite(S, "S")
        S_hat = enhanced(S, params.enhance, params.L, params.causal)
    else:
        S_hat = prep(S, "S")
    M = S_hat.shape[0]
    mask = (candidate_mask(S_hat, value, params.L, params.causal) if kind == "k"
            else lists_mask(value, M))
    stepper = CandidateReferenceStepper(S_hat, prep(S_db, "S_db"), prep(S_q, "S_q"), mask, params)
    try:
        run = run_icm(stepper, params, progress)
        arrays = stepper.result()
    finally:
        stepper.close()
    return _sparse_result(S_hat.shape, arrays, run, "numpy", stepper.name, params, t0,
                          value if kind == "k" else None)


def run_problem(handle, prob, params, progress=None, t0=None) -> SparseResult:
    """Run a built Problem (build_dense / build_descriptors) on the device."""
    return _device_run(handle, prob, params, progress, time.perf_counter() if t0 is None else t0)


def _device_run(handle, prob, params, progress, t0, checkpoint=None) -> SparseResult:
    stepper = CandidateStepper(handle, prob, params)
    if checkpoint is not None:
        checkpoint.payload = {"problem": prob}
    try:
        run = run_icm(stepper, params, progress, checkpoint)
        arrays = stepper.result()
    finally:
        stepper.close()
    timings = dict(prob.timings)
    timings["iterations"] = stepper.seconds
    return _sparse_result((prob.M, prob.N), arrays, run, "opencl",
                          f"{handle.description}; candidates ({prob.describe()})", params, t0,
                          prob.K, timings)
