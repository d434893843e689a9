"""The ICM host loop (SPEC.md section 4) and the OpenCL backend behind it.

Every matrix stays on the device between iterations; one float (max |S - P|) is read back
per iteration. The loop itself is shared by the OpenCL and the numpy backends.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import DivergenceError, InputError, DeviceMemoryError
from .accelerate import Chebyshev
from .params import DIVERGENCE_THRESHOLD, Params, backoff, make_params
from .reduce import (PATHS, DenseReducer, SLACK_FLOATS, borrow_matrix, borrowable, device_matrix,
                     empty_matrix, map_matrix, unmap_matrix)
from .seqconv import KERNEL_FILE as SEQ_FILE, seq_defines
from .validate import AsymmetryWarning, check_inputs, normalization, warn_if_asymmetric

UPDATE_FILE = "update.cl"
#: Consecutive nodes per work-item of the update kernel on CPU devices (one float vector).
UPDATE_VEC = 8
BACKENDS = ("opencl", "numpy")


@dataclass
class Result:
    """What prcl.optimize returns."""
    S: np.ndarray               # float32 M x N, the optimised similarities
    iterations: int             # total iterations run, over all attempts
    converged: bool
    w_seq: float                # final sequence weight after backoffs (0.0 with seq off)
    backoffs: int               # number of divergence backoffs
    delta: float = math.nan     # max |S - P| of the last iteration
    backend: str = ""
    device: str = ""
    seconds: float = 0.0
    params: dict = field(default_factory=dict)

    def __repr__(self):
        return (f"Result(S={self.S.shape[0]}x{self.S.shape[1]}, iterations={self.iterations}, "
                f"converged={self.converged}, w_seq={self.w_seq}, backoffs={self.backoffs}, "
                f"delta={self.delta:.3g}, device={self.device!r})")


def run_icm(stepper, params: Params, progress=None):
    """SPEC 4, literally. Returns (iterations, converged, w, backoffs, delta).

    With ``params.on_stall == "backoff"`` a budget that runs out unconverged is treated like
    a divergence (w_seq backed off, the iterate reset to S_hat, the budget restarted), as long
    as the backed-off w_seq stays > 0: a stall never removes the sequence factor (measured on
    the packaged data, benchmarks/on_stall.py: `min` stalled at w_seq 0.1 with AP 0.984 and
    0.998, and fell to AP 0.08 at w_seq 0). The default ``"stop"`` is SPEC 4.

    With ``params.accelerate`` the next iterate is the Chebyshev combination of prcl/accelerate.py
    (stepper.extrapolate) instead of S; delta is still that of the plain update S = F(P) and the
    run stops on SPEC's rule with that S. A divergence while extrapolated iterates were used
    restarts the same w_seq from S_hat with plain steps, so backoffs are decided by SPEC's own
    iterates.
    """
    w = params.w_seq if params.seq else 0.0
    iterations = backoffs = budget = 0
    converged = False
    delta = math.nan
    fresh = (lambda: Chebyshev()) if params.accelerate else (lambda: None)
    acc = fresh()
    stepper.reset()
    while True:
        while budget < params.max_iter:
            delta = stepper.step(w)
            iterations += 1
            budget += 1
            if progress is not None:
                progress(iterations, delta, w)
            # NaN / inf count as divergence (the kernels turn a non-finite node into delta = inf).
            diverged = not (delta <= DIVERGENCE_THRESHOLD)
            if diverged and acc is not None and acc.extrapolated:
                acc = None                      # accelerate: this w_seq again, plain, from S_hat
                stepper.reset()
                budget = 0
                continue
            if diverged and w > 0:
                w = backoff(w)
                backoffs += 1
                stepper.reset()
                budget = 0
                acc = fresh()
                continue
            if not math.isfinite(delta):
                raise DivergenceError(f"the iterate became non-finite at iteration {iterations} with "
                                      f"w_seq = {w} and nothing left to back off; check the inputs "
                                      "(normalize=False needs S_db, S_q in [0, 1])")
            # the last update of a budget is kept as it is (the result is an update, as in SPEC)
            last = delta < params.tol or budget >= params.max_iter
            omega = 1.0 if acc is None or last else acc.next_omega(delta)
            if omega == 1.0:
                stepper.commit()
            else:
                stepper.extrapolate(omega)
            if delta < params.tol:
                converged = True
                break
        if converged or params.on_stall != "backoff" or backoff(w) <= 0:
            return iterations, converged, w, backoffs, delta
        w = backoff(w)                  # stalled: back off as for a divergence, restart
        backoffs += 1
        stepper.reset()
        budget = 0
        acc = fresh()


def update_defines(params, cols: int, **switches) -> dict:
    """The -D switches of kernels/update.cl (with kernels/seqconv.cl): cols nodes per
    work-item, the sequence geometry of params, and the kernel's own switches."""
    defines = {"PRCL_UPDATE_VEC": cols, **switches}
    if cols > 1:
        defines["PRCL_SEQ_VEC"] = cols
    defines.update(seq_defines(params.L, params.seq_target == "mean", params.causal))
    return defines


class OpenCLStepper:
    """Device state of one run: S_hat, the iterate P, S and den (and the reducer).

    With intra-set factors the reducer writes num into S's buffer and the update overwrites
    it with s in place; P and S swap on commit. Four M x N buffers (three without sums).
    """

    def __init__(self, handle, S_hat, reducer, params: Params, shape=None, shat_norm=None):
        """S_hat: the normalised M x N matrix (uploaded here), or a device buffer of it made
        by prcl.reduce.device_matrix (then ``shape`` is required; the stepper takes it over).
        shat_norm: (S, lo, scale) where the buffer S_hat is the caller's float32 M x N array S
        itself (prcl.reduce.borrow_matrix: no slack after it): S_hat = (S - lo) * scale, in
        float32, computed where it is read; reset() then fills P from S on the host."""
        cl = handle.cl
        self.h, self.params, self.reducer = handle, params, reducer
        self.P = self.S = self.den = self.delta_bits = self.shat = self.H = None
        own = isinstance(S_hat, np.ndarray)
        self.M, self.N = M, N = S_hat.shape if own else shape
        if shat_norm is not None:
            S, lo, scale = shat_norm
            if own or not (isinstance(S, np.ndarray) and S.dtype == np.float32 and S.shape == (M, N)):
                raise InputError("shat_norm needs a borrowed S_hat buffer and its float32 "
                                 f"{M} x {N} array")
            self.shat_norm = (S, np.float32(lo), np.float32(scale))
        elif not own and S_hat.size < 4 * M * N:
            raise InputError(f"the S_hat buffer holds {S_hat.size} bytes, less than {M} x {N} floats")
        try:
            self.shat = device_matrix(handle, S_hat) if own else None
            self.P = empty_matrix(handle, M, N)
            self.S = empty_matrix(handle, M, N)            # num, then s
            self.den = empty_matrix(handle, M, N) if reducer.has_sums else None
            self.H = empty_matrix(handle, M, N) if params.accelerate else None   # x_{t-1}
            self.delta_bits = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4)
            self.cols = UPDATE_VEC if handle.is_cpu else 1
            defines = update_defines(params, self.cols, PRCL_HAS_SUMS=int(reducer.has_sums))
            self.update = handle.kernel([SEQ_FILE, UPDATE_FILE], "prcl_update", defines)
            self.l0 = handle.local_size(self.update, 64 if handle.is_cpu else 256,
                                        local_bytes_per_item=4)
            self._build_extrapolate(defines)
        except BaseException:
            self._release_buffers()
            raise
        if not own:
            self.shat = S_hat
        self._host_bits = np.zeros(1, dtype=np.int32)

    @staticmethod
    def nbytes(M, N, has_sums) -> int:
        return 4 * (M * N + SLACK_FLOATS) * (3 + bool(has_sums))

    @property
    def reducer_description(self) -> str:
        if not self.reducer.has_sums:
            return "no intra-set factors"
        return getattr(self.reducer, "description", type(self.reducer).__name__)

    #: (S, lo, scale) where self.shat is the caller's float32 S itself (prcl.reduce.borrow_matrix,
    #: CPU devices): S_hat = (S - lo) * scale in float32, computed where it is read. Set only
    #: by the constructor.
    shat_norm = None

    def reset(self):
        if self.shat_norm is not None:
            S, lo, scale = self.shat_norm
            view = map_matrix(self.h, self.P, self.M, self.N, read=False)
            try:
                np.subtract(S, lo, out=view)
                np.multiply(view, scale, out=view)
            finally:
                unmap_matrix(self.h, view)
            return
        # the slack too where S_hat has it (device_matrix); never past the buffer's end
        nbytes = min(4 * (self.M * self.N + SLACK_FLOATS), self.shat.size)
        self.h.cl.enqueue_copy(self.h.queue, self.P, self.shat, byte_count=nbytes)

    def step(self, w_seq: float) -> float:
        cl, q = self.h.cl, self.h.queue
        sums = self.reducer.has_sums
        if sums:
            self.reducer(self.P, self.shat, self.S, self.den)
        cl.enqueue_fill_buffer(q, self.delta_bits, np.int32(0), 0, 4)
        width = -(-self.N // self.cols)
        self.update(q, (-(-width // self.l0) * self.l0, self.M), (self.l0, 1),
                    np.int32(self.M), np.int32(self.N), self.P, self.shat,
                    self.S if sums else self.shat, self.den if sums else self.shat,
                    np.float32(w_seq), self.S, self.delta_bits, cl.LocalMemory(4 * self.l0))
        cl.enqueue_copy(q, self._host_bits, self.delta_bits)      # blocking: one scalar
        return float(self._host_bits.view(np.float32)[0])

    def commit(self):
        if self.H is not None:          # accelerate: keep the iterate before P
            self.H, self.P, self.S = self.P, self.S, self.H
        else:
            self.P, self.S = self.S, self.P

    def _build_extrapolate(self, defines):
        if self.params.accelerate:
            self.extrap = self.h.kernel([SEQ_FILE, UPDATE_FILE], "prcl_extrapolate",
                                        {**defines, "PRCL_ACCELERATE": 1})
            self.l_extrap = self.h.local_size(self.extrap, 64 if self.h.is_cpu else 256)

    def extrapolate(self, omega: float):
        """accelerate: the next iterate is omega S + (1 - omega) H (H: the iterate before P),
        computed in H's buffer; P becomes the iterate before it."""
        n, ls = self.M * self.N, self.l_extrap
        self.extrap(self.h.queue, (-(-n // ls) * ls,), (ls,), np.int64(n), np.float32(omega),
                    self.S, self.H)
        self.H, self.P = self.P, self.H

    def load(self, P):
        """Set the iterate to a given M x N matrix (tests; warm starts)."""
        P = np.ascontiguousarray(P, dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, self.P, P)

    def read(self, which: str = "P") -> np.ndarray:
        """Copy the iterate P or the last, uncommitted update S back to the host."""
        out = np.empty((self.M, self.N), dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, out, getattr(self, which))
        return out

    def result(self) -> np.ndarray:
        """The final iterate P, copied out at the end of a run: everything else is released
        first, so that the copy does not add to the peak memory (on CPU devices every buffer
        is host memory). The stepper cannot step after this; close() releases P."""
        self.reducer.release()
        for name in ("shat", "S", "den", "H"):
            buf = getattr(self, name, None)
            if buf is not None:
                buf.release()
                setattr(self, name, None)
        return self.read("P")

    def _release_buffers(self):
        for name in ("shat", "P", "S", "den", "delta_bits", "H"):
            buf = getattr(self, name, None)
            if buf is not None:
                buf.release()
                setattr(self, name, None)

    def close(self):
        self._release_buffers()
        self.reducer.release()


def available_host_memory():
    """Bytes of host memory available now (MemAvailable), or None where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(handle, M, N, reducer_bytes, largest_side=0, host_available=None, host_extra=0):
    """Fail up front, naming the bytes, when a run cannot fit the device (or, for CPU devices,
    whose buffers live in host memory, the host). Returns the device bytes needed."""
    dev = handle.device
    gib = 2.0 ** 30
    total = OpenCLStepper.nbytes(M, N, reducer_bytes > 0) + reducer_bytes
    biggest = 4 * (max(M * N, largest_side) + SLACK_FLOATS)
    if biggest > dev.max_mem_alloc_size:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs single buffers of {biggest / gib:.2f} GiB but {dev.name} "
            f"allows at most {dev.max_mem_alloc_size / gib:.2f} GiB per buffer")
    if total > dev.global_mem_size:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {total / gib:.2f} GiB of device memory but {dev.name} has "
            f"{dev.global_mem_size / gib:.2f} GiB")
    # host side: the float32 conversions made while uploading (+ the buffers on a CPU device)
    host = 4 * M * N + biggest + host_extra + (total if handle.is_cpu else 0)
    avail = available_host_memory() if host_available is None else host_available
    if avail is not None and host > avail:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {host / gib:.2f} GiB of host memory "
            f"({'device buffers in host memory on ' + dev.name + ' plus ' if handle.is_cpu else ''}"
            f"upload conversions) but only {avail / gib:.2f} GiB is available")
    return total


def optimize(S, S_db=None, S_q=None, *, method="mul", seq=True, w_seq=None, w_loop_db=1.0,
             w_excl_db=20.0, w_loop_q=1.0, w_excl_q=20.0, max_iter=200, tol=1e-4,
             normalize=True, seq_target="sum", causal=False, L=11, backend="opencl",
             device=None, progress=None, path=None, enhance=None, on_stall="stop",
             storage="float", accelerate=False) -> Result:
    """Optimise the M x N similarity matrix S (rows = database, columns = queries) with ICM.

    S_db (M x M) and S_q (N x N) add their loop and exclusion factors; either may be None.
    See SPEC.md for every rule; returns a :class:`Result`. ``path`` picks how the OpenCL
    backend computes the intra-set sums: ``"opencl"`` (kernels only), ``"blas"`` (host BLAS on
    mapped buffers for the GEMM-shaped sums; CPU devices) or None (``PRCL_REDUCE_PATH``, else
    blas for `mul` on CPU devices, opencl otherwise: what measured faster).
    ``accelerate=True``: Chebyshev-accelerated iterates (prcl/accelerate.py), SPEC 4's stopping
    rule and fixed point, fewer iterations (one more M x N buffer on the device).
    """
    params = make_params(method=method, seq=seq, w_seq=w_seq, w_loop_db=w_loop_db,
                         w_excl_db=w_excl_db, w_loop_q=w_loop_q, w_excl_q=w_excl_q,
                         max_iter=max_iter, tol=tol, normalize=normalize,
                         seq_target=seq_target, causal=causal, L=L, enhance=enhance,
                         on_stall=on_stall, storage=storage, accelerate=accelerate)
    check_backend(backend, progress, path)
    if backend == "numpy" and params.storage == "half":
        raise InputError("storage='half' is how the OpenCL device holds S_db / S_q; the numpy "
                         "backend (the float64 reference) has no half storage")
    S, S_db, S_q, M, N = check_inputs(S, S_db, S_q)
    t0 = time.perf_counter()
    for A, name in ((S_db, "S_db"), (S_q, "S_q")):
        if A is not None:
            warn_if_asymmetric(A, name, stacklevel=3)
    if backend == "numpy":
        stepper = _numpy_stepper(S, S_db, S_q, params)
        return run_stepper(stepper, params, progress, backend, "numpy", t0)
    stepper = opencl_stepper(S, S_db, S_q, params, device, path=path)
    return run_stepper(stepper, params, progress, backend,
                       f"{stepper.h.description}; {stepper.reducer_description}", t0)


def opencl_stepper(S, S_db, S_q, params: Params, device=None, path=None) -> "OpenCLStepper":
    """The device state of a dense run on checked inputs (see check_inputs), iterate = S_hat."""
    from .device import get_handle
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
        from .baselines import enhance_buffer
        shat = enhance_buffer(handle, shat, M, N, params.enhance, params.L, params.causal)
    reducer = None
    try:
        with warnings.catch_warnings():        # optimize() has reported asymmetry once already
            warnings.simplefilter("ignore", AsymmetryWarning)
            reducer = DenseReducer(handle, M, N, S_db, S_q, params, path=path, shat_norm=norm)
        # a borrowed S_hat has no slack: the stepper knows it from the start (reset reads S)
        return OpenCLStepper(handle, shat, reducer, params, shape=(M, N),
                             shat_norm=None if norm is None else (S, norm[0], norm[1]))
    except BaseException:
        if reducer is not None:
            reducer.release()
        shat.release()
        raise


def check_backend(backend, progress, path=None):
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if path is not None and path not in PATHS:
        raise InputError(f"path must be one of {', '.join(PATHS)} or None, got {path!r}")
    if progress is not None and not callable(progress):
        raise InputError("progress must be a callable (iteration, delta, w_seq) or None")


def make_stepper(handle, S_hat, make_reducer, params, shape=None) -> "OpenCLStepper":
    reducer = make_reducer()
    try:
        return OpenCLStepper(handle, S_hat, reducer, params, shape=shape)
    except BaseException:
        reducer.release()
        raise


def run_opencl(handle, S_hat32, make_reducer, params, progress, t0) -> Result:
    """Run SPEC 4 on the device with the reducer that make_reducer() builds (dense or other)."""
    stepper = make_stepper(handle, S_hat32, make_reducer, params)
    return run_stepper(stepper, params, progress, "opencl", handle.description, t0)


def run_stepper(stepper, params, progress, backend, device_name, t0) -> Result:
    try:
        iterations, converged, w, backoffs, delta = run_icm(stepper, params, progress)
        out = stepper.result()
    finally:
        stepper.close()
    return Result(S=out, iterations=iterations, converged=converged, w_seq=w, backoffs=backoffs,
                  delta=delta, backend=backend, device=device_name,
                  seconds=time.perf_counter() - t0, params=params.as_dict())


def _numpy_stepper(S, S_db, S_q, params):
    from . import reference
    from .validate import min_max_finite

    def prep(A, name):
        if A is None:
            return None
        min_max_finite(A, name)
        return reference.normalize(A, name) if params.normalize else np.asarray(A, dtype=np.float64)

    if params.enhance is not None:      # SPEC 7: the enhanced S_hat (normalised by definition)
        min_max_finite(S, "S")
        S_hat = reference.enhanced(S, params.enhance, params.L, params.causal)
    else:
        S_hat = prep(S, "S")
    return reference.ReferenceStepper(S_hat, prep(S_db, "S_db"), prep(S_q, "S_q"), params)
