"""Descriptor-space mode: exact ICM from database / query descriptors in O(M N d) per iteration.

Rows are L2-normalised; S = X_db X_q^T, S_db = X_db X_db^T, S_q = X_q X_q^T; then exactly
SPEC.md, i.e. the result equals ``prcl.optimize(S, S_db, S_q, ...)`` within float32 tolerance,
but no M x M or N x N matrix is ever formed (memory grows with M N and (M + N) d only).

The algebra, for one side with descriptors X (n x d), G = X X^T, lo = min G, hi = max G (global,
diagonal included: one blocked pass, never stored), s = hi - lo (lo = 0, s = 1 with
``normalize=False``), g_i = (x_i . x_i - lo) / s, D0 = (G - lo) / s with zero diagonal:

- D0 Y = (X (X^T Y) - lo 1 (1^T Y)) / s - g o Y     (two skinny GEMMs; Y = 1 gives the row sums)
- loop sum = D0 P
- `mul` exclusion: sum_{k!=i} (1 - D_ik) p_kj^2 = (colsum(P^2)_j - p_ij^2) - (D0 P^2)_ij
- `min` exclusion: sum_{k: p_kj > p_ij} (1 - D_ik) = c_ij (1 + lo/s) - (x_i . C_j(c_ij)) / s with
  c_ij = #{k: p_kj > p_ij} and C_j(c) the sum of the descriptors of the c largest entries of
  column j (kernels/lowrank.cl: sort each column, scan it from the top keeping the running sum).
The query side is the same along the rows of P with X_q.

Every rank-one term (the lo corrections, colsum(P^2), 1 + a_db_i + a_q_j) is folded into the
GEMM factors, and so is S_hat itself (norm(X_db X_q^T) has rank d + 1: no S_hat buffer), so each
iteration is (LowRankStepper, the default "panel" layout): two "compress" GEMMs on the whole
mapped P, (X_db^T P, P X_q; `mul`: the same on P^2, written into the num buffer as scratch),
one (mul: two) "expand" GEMM straight into the mapped num / den buffers, and the update kernel
(kernels/update.cl, PRCL_LOWRANK), which adds the elementwise terms -P o (alpha_i + beta_j)
(and -P^2 o (alpha2_i + beta2_j)) in the same pass as the update. Flops per iteration:
16 M N d (mul), 8 M N d + the `min` scans (2 M N d) and sorts (M N log M + M N log N) for `min`.
The earlier "blocks" layout (row blocks of <= 16 MB, elementwise terms in numpy, S_hat in a
buffer, the dense path's update kernel) is kept for comparison: descriptor_stepper(layout=).
"""
from __future__ import annotations

import time

import numpy as np

from ..ann import CandidateLists
from ..auto import configure, finish
from ..baselines.contrast import enhance_buffer
from ..device import get_handle
from ..errors import DeviceMemoryError, InputError
from ..memory import SLACK_FLOATS, available_host_memory, check_memory, device_matrix
from ..params import Params, resolve
from ..validate import as_matrix, check_backend, descriptor_pair, min_max_finite
from . import checkpoint as checkpoints
from .candidates import optimize_descriptors_candidates
from .dense import optimize
from .factors import (GRAM_BLOCK, GRAM_FLOATS, Side, gram_range, reduce_rank,  # noqa: F401
                      shat_factor, shat_scale, similarity_matrix, similarity_range)
from .indexed import optimize_indexed
from .loop import run_stepper
from .lowrank import LowRankReducer
from .update import LowRankStepper, OpenCLStepper, make_stepper


MODES = ("lowrank", "dense")
#: descriptor_stepper(layout=): "panel" (LowRankStepper: whole-matrix GEMMs, S_hat folded in,
#: elementwise terms fused into the update kernel; what optimize_descriptors runs) or "blocks"
#: (the earlier layout, kept for the benchmarks' and tests' comparison).
LAYOUTS = ("panel", "blocks")


def similarities(X_db, X_q):
    """(S, S_db, S_q) of L2-normalised descriptors, float32 (dense, O(M N d + M^2 d + N^2 d))."""
    A, B = descriptor_pair(X_db, X_q)
    return A @ B.T, A @ A.T, B @ B.T


def _check_pair(A, B):
    M, N = A.shape[0], B.shape[0]
    if M < 2:
        raise InputError(f"X_db needs M >= 2 descriptors (the database factors divide by M - 1), got {M}")
    if N < 2:
        raise InputError(f"X_q needs N >= 2 descriptors (the query factors divide by N - 1), got {N}")
    return M, N




def estimate_bytes(M, N, d, method="mul", accelerate=False, stored_shat=False,
                   layout="panel") -> dict:
    """Memory of one descriptor-mode run: device (the stepper's M x N float32 buffers + the
    `min` key chunk and descriptors) and host (factors and block temporaries), in bytes.
    Panel layout: 3 M x N buffers (+1 with accelerate, +1 for a stored S_hat); blocks: 4."""
    red = LowRankReducer.nbytes(M, N, d, method)
    if layout == "blocks":
        stepper = OpenCLStepper.nbytes(M, N, True)
    else:
        stepper = 4 * (M * N + SLACK_FLOATS) * (3 + bool(accelerate) + bool(stored_shat))
        stepper += 4 * 4 * (max(M, N) + SLACK_FLOATS)
    return {"device": stepper + red["device"],
            "host": red["host"] + 4 * (M + N) * d + 4 * (d + 1) * N,
            "flops_per_iteration": (16 if method == "mul" else 10) * M * N * d}


def _check_memory(handle, M, N, d, method, accelerate=False, stored_shat=False, layout="panel"):
    """Fail up front, naming the bytes, when a descriptor-mode run cannot fit the device (or,
    on CPU devices, whose buffers live in host memory, the host); never quadratic in M or N."""
    est = estimate_bytes(M, N, d, method, accelerate, stored_shat, layout)
    if layout == "blocks":
        check_memory(handle, M, N, LowRankReducer.nbytes(M, N, d, method)["device"],
                     host_extra=est["host"])
        return est
    dev, gib = handle.device, 2.0 ** 30
    biggest = 4 * (M * N + SLACK_FLOATS)
    if biggest > handle.limits.max_alloc:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs single buffers of {biggest / gib:.2f} GiB but {dev.name} "
            f"allows at most {handle.limits.max_alloc / gib:.2f} GiB per buffer")
    if est["device"] > handle.limits.global_mem:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {est['device'] / gib:.2f} GiB of device memory but {dev.name} "
            f"has {handle.limits.global_mem / gib:.2f} GiB")
    # host: the factors (+ the device buffers on a CPU device; + the host S_hat while a stored
    # one is uploaded)
    host = est["host"] + (est["device"] if handle.unified else 0) + (biggest if stored_shat else 0)
    avail = available_host_memory()
    if avail is not None and host > avail:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {host / gib:.2f} GiB of host memory "
            f"({'device buffers in host memory on ' + dev.name + ' plus ' if handle.unified else ''}"
            f"factors) but only {avail / gib:.2f} GiB is available")
    return est


def optimize_descriptors(X_db, X_q, params: Params | None = None, *, backend="opencl",
                         device=None, progress=None, mode="lowrank", candidates="auto",
                         preset="auto", checkpoint=None, checkpoint_every=checkpoints.EVERY,
                         resume=False, checkpoint_files=None, **overrides):
    """ICM on the descriptors X_db (M x d, database) and X_q (N x d, queries).

    Rows are L2-normalised; the result equals ``prcl.optimize(S, S_db, S_q)`` on their cosine
    similarities (SPEC.md) within float32 tolerance. ``mode="lowrank"`` (default) never forms
    S_db or S_q: O(M N d) work and O(M N + (M + N) d) memory per iteration. ``mode="dense"``
    builds the three similarity matrices and calls prcl.optimize (also what backend="numpy"
    does: the float64 reference). ``params`` / ``overrides``: as in prcl.optimize.
    ``candidates``: candidate ICM (SPEC 9) as in prcl.optimize: one streaming pass of GEMM
    blocks, no M x N buffer; returns a :class:`prcl.SparseResult`. A
    :class:`prcl.ann.CandidateLists` (lists with normalisation ranges, e.g. from
    prcl.ann.candidate_lists' nearest-neighbour index) runs the pass-free path
    (prcl.icm.indexed): no M x N pass where its ranges are given.
    ``checkpoint``, ``checkpoint_every``, ``resume``, ``checkpoint_files``: as in
    prcl.optimize (dense and low-rank runs).
    """
    shape = (_rows(X_db), _rows(X_q))
    overrides, candidates, choice = configure(shape, params, overrides, candidates, preset,
                                              descriptors=True)
    params = resolve(params, overrides)
    ck = dict(checkpoint=checkpoint, checkpoint_every=checkpoint_every, resume=resume,
              checkpoint_files=checkpoint_files)
    if isinstance(candidates, CandidateLists):
        return finish(optimize_indexed(X_db, X_q, candidates, params, backend=backend,
                                       device=device, progress=progress, **ck), choice, params)
    if candidates is not None:
        return finish(optimize_descriptors_candidates(X_db, X_q, candidates, params,
                                                      backend=backend, device=device,
                                                      progress=progress, mode=mode, **ck),
                      choice, params)
    check_backend(backend, progress)
    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if params.storage == "half" and mode == "lowrank" and backend == "opencl":
        raise InputError("storage='half' holds S_db / S_q in half precision; descriptor mode "
                         "holds neither (only X_db, X_q): use storage='float', or mode='dense'")
    A, B = descriptor_pair(X_db, X_q)
    M, N = _check_pair(A, B)
    if mode == "dense" or backend == "numpy":
        S, S_db, S_q = A @ B.T, A @ A.T, B @ B.T
        del A, B
        # optimize calibrates as params says; the defaults' choice is made here
        return finish(optimize(S, S_db, S_q, params.replace(calibrate="none"), backend=backend,
                               device=device, progress=progress, candidates=None, **ck),
                      choice, params)
    t0 = time.perf_counter()
    handle = get_handle(device)
    ck = checkpoints.make(checkpoint, checkpoint_every, resume, mode="descriptors",
                          inputs={"X_db": X_db, "X_q": X_q}, params=params, backend=backend,
                          device=handle.description, files=checkpoint_files)
    stepper = descriptor_stepper(handle, A, B, params)
    del A, B
    return finish(run_stepper(stepper, params, progress, "opencl", handle.description, t0, ck),
                  choice, params)


def _rows(X) -> int:
    """The row count of a 2-D input, 0 for anything else (descriptor_pair names the problem)."""
    try:
        shape = np.shape(X)
    except (TypeError, ValueError):      # ragged lists: descriptor_pair says what is wrong
        return 0
    return int(shape[0]) if len(shape) == 2 else 0


def descriptor_stepper(handle, A, B, params, layout: str = "panel", square: str = "opencl",
                       cols: int | None = None):
    """The device state of a descriptor-mode run on row-normalised descriptors A (M x d), B
    (N x d): LowRankStepper ("panel", optimize_descriptors) or the dense path's stepper on a
    LowRankReducer ("blocks", kept for comparison); square: LowRankReducer's option; cols:
    the update kernel's nodes per work-item (default: the stepper's)."""
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    M, N = A.shape[0], B.shape[0]
    # S_hat is a term of the num GEMM unless it is not low-rank on [X_db, 1]: enhanced, or
    # the database side runs on its rank-reduced factor (d > M)
    stored = layout == "blocks" or params.enhance is not None or A.shape[1] > M
    _check_memory(handle, M, N, A.shape[1], params.method, params.accelerate, stored, layout)
    db = Side(A, "X_db", params.w_loop_db, params.w_excl_db, params.normalize)
    q = Side(B, "X_q", params.w_loop_q, params.w_excl_q, params.normalize)
    shat = factor = None
    if stored:     # upload S_hat first: its host copy is gone before the other buffers exist
        shat = device_matrix(handle, similarity_matrix(A, B, params.normalize))
        if params.enhance is not None:   # SPEC 7: norm(-DD) / norm(seqslam(S)), in device memory
            shat = enhance_buffer(handle, shat, M, N, params.enhance, params.L, params.causal)
    else:
        factor = shat_factor(A, B, params.normalize)
    try:
        if layout == "blocks":
            return make_stepper(handle, shat, lambda: LowRankReducer(handle, db, q, params,
                                                                     square=square),
                                params, shape=(M, N), cols=cols)
        reducer = LowRankReducer(handle, db, q, params, fused=True, shat_factor=factor,
                                 square=square)
        try:
            return LowRankStepper(handle, reducer, params, shat=shat, cols=cols)
        except BaseException:
            reducer.release()
            raise
    except BaseException:
        if shat is not None:
            shat.release()
        raise
