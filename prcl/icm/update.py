"""The synchronous ICM update on the device (kernels/update.cl): :class:`OpenCLStepper` holds
S_hat, the iterate P, S and den of one run and launches the update kernel after the reducer
(prcl.icm.reduce, prcl.icm.lowrank) has written num / den."""
from __future__ import annotations

import contextlib

import time

import numpy as np

from ..errors import InputError
from ..memory import SLACK_FLOATS, device_matrix, empty_matrix, map_matrix, unmap_matrix
from ..params import Params
from ..seqlines import seq_defines
from .loop import Result, run_stepper


UPDATE_FILE = "update.cl"


#: Consecutive nodes per work-item of the update kernel on CPU devices (one float vector).
UPDATE_VEC = 8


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

    def __init__(self, handle, S_hat, reducer, params: Params, shape=None, shat_norm=None,
                 cols=None):
        """S_hat: the normalised M x N matrix (uploaded here), or a device buffer of it made
        by prcl.reduce.device_matrix (then ``shape`` is required; the stepper takes it over).
        shat_norm: (S, lo, scale) where the buffer S_hat is the caller's float32 M x N array S
        itself (prcl.reduce.borrow_matrix: no slack after it): S_hat = (S - lo) * scale, in
        float32, computed where it is read; reset() then fills P from S on the host.
        cols: consecutive nodes per work-item of the update kernel (default UPDATE_VEC on CPU
        devices, 1 on GPUs; tests build the other forms)."""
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
            self.cols = (UPDATE_VEC if handle.is_cpu else 1) if cols is None else cols
            defines = update_defines(params, self.cols, PRCL_HAS_SUMS=int(reducer.has_sums))
            # M, N, P, S_hat, num, den, w_seq, out, delta_bits, scratch
            self.update = handle.launcher(UPDATE_FILE, "prcl_update", defines, "iibbbbfbbb",
                                          want=64 if handle.is_cpu else 256, local_bytes_per_item=4)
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
        self.update((-(-self.N // self.cols), self.M), self.M, self.N, self.P, self.shat,
                    self.S if sums else self.shat, self.den if sums else self.shat, w_seq, self.S,
                    self.delta_bits, cl.LocalMemory(4 * self.update.local))
        cl.enqueue_copy(q, self._host_bits, self.delta_bits)      # blocking: one scalar
        return float(self._host_bits.view(np.float32)[0])

    def commit(self):
        if self.H is not None:          # accelerate: keep the iterate before P
            self.H, self.P, self.S = self.P, self.S, self.H
        else:
            self.P, self.S = self.S, self.P

    def _build_extrapolate(self, defines):
        if self.params.accelerate:
            # n, omega, S, H
            self.extrap = self.h.launcher(UPDATE_FILE, "prcl_extrapolate",
                                          {**defines, "PRCL_ACCELERATE": 1}, "lfbb",
                                          want=64 if self.h.is_cpu else 256)

    def extrapolate(self, omega: float):
        """accelerate: the next iterate is omega S + (1 - omega) H (H: the iterate before P),
        computed in H's buffer; P becomes the iterate before it."""
        n = self.M * self.N
        self.extrap((n,), n, omega, self.S, self.H)
        self.H, self.P = self.P, self.H

    # -- checkpoints (prcl/icm/checkpoint.py) ------------------------------------------------
    def _state_buffers(self) -> list:
        """The buffers a checkpoint holds: the iterate P and (accelerate) H, the iterate before."""
        return ["P"] + (["H"] if self.H is not None else [])

    def get_state(self):
        """(small values, arrays) that set_state takes to continue exactly: the whole bytes of
        the state buffers (their slack included)."""
        out = {}
        for name in self._state_buffers():
            buf = getattr(self, name)
            out[name] = np.empty(buf.size, dtype=np.uint8)
            self.h.cl.enqueue_copy(self.h.queue, out[name], buf)
        return self._small_state(), out

    @contextlib.contextmanager
    def state_view(self):
        """get_state's (small, arrays) without copies where the device's buffers are host
        memory (CPU devices: mapped for reading, released after the block)."""
        if not self.h.is_cpu:
            yield self.get_state()
            return
        cl, q = self.h.cl, self.h.queue
        views = {}
        try:
            for name in self._state_buffers():
                buf = getattr(self, name)
                views[name], _ = cl.enqueue_map_buffer(q, buf, cl.map_flags.READ, 0, (buf.size,),
                                                       np.uint8)
            yield self._small_state(), views
        finally:
            for v in views.values():
                v.base.release(q)
            q.finish()

    def _small_state(self) -> dict:
        return {}

    def set_state(self, small, arrays):
        for name in self._state_buffers():
            buf, host = getattr(self, name), arrays.get(name)
            if host is None or host.size != buf.size:
                raise InputError(f"the checkpoint's buffer {name} is missing or of another size")
            self.h.cl.enqueue_copy(self.h.queue, buf, host)
        self.h.queue.finish()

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



class LowRankStepper(OpenCLStepper):
    """The device state of a descriptor-mode run (panel layout): P, S (num's GEMM part, then
    s in place), den, and with accelerate=True H (the iterate before P); S_hat is a term of
    the num GEMM (reducer.shat_factor), or a buffer of its own where enhance= made it (or a
    rank-reduced database side keeps it from being) low-rank. Three M x N buffers (four with
    accelerate, +1 for a stored S_hat). The update kernel is kernels/update.cl's
    prcl_update_lowrank (the elementwise terms of the algebra fused into the update)."""

    #: consecutive nodes per work-item of the update kernel on CPU devices
    vec = 16

    def __init__(self, handle, reducer, params, shat=None, cols=None):
        cl = handle.cl
        self.h, self.params, self.reducer = handle, params, reducer
        self.P = self.S = self.den = self.delta_bits = self.shat = self.H = None
        self.vecs = []
        self.M, self.N = M, N = reducer.M, reducer.N
        self.timings = reducer.timings
        try:
            self.P = empty_matrix(handle, M, N)
            self.S = empty_matrix(handle, M, N)
            self.den = empty_matrix(handle, M, N)
            self.H = empty_matrix(handle, M, N) if params.accelerate else None
            self.delta_bits = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4)
            ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
            for v in reducer.vectors():
                if v is None:
                    v = np.zeros(1, dtype=np.float32)
                padded = np.zeros(v.size + SLACK_FLOATS, dtype=np.float32)
                padded[:v.size] = v
                self.vecs.append(cl.Buffer(handle.context, ro, hostbuf=padded))
            self.cols = (self.vec if handle.is_cpu else 1) if cols is None else cols
            defines = update_defines(params, self.cols, PRCL_HAS_SUMS=1,
                                     PRCL_LOWRANK=2 if params.method == "mul" else 1,
                                     PRCL_LOWRANK_SHAT=int(shat is not None))
            # M, N, P, S_hat, num, den, a, b, a2, b2, w_seq, delta_bits, scratch
            self.update = handle.launcher(UPDATE_FILE, "prcl_update_lowrank", defines,
                                          "iibbbbbbbbfbb", want=64 if handle.is_cpu else 256,
                                          local_bytes_per_item=4)
            self._build_extrapolate(defines)
        except BaseException:
            self._release_buffers()
            raise
        self.shat = shat
        self._host_bits = np.zeros(1, dtype=np.int32)
        # accelerate, mul: the extrapolation waits for the next step, fused with the square
        self._fused_extrap = bool(params.accelerate and hasattr(reducer, "k_extrap_square"))
        self._pending = None

    @staticmethod
    def nbytes(M, N, accelerate=False, stored_shat=False) -> int:
        return 4 * (M * N + SLACK_FLOATS) * (3 + bool(accelerate) + bool(stored_shat))

    def reset(self):
        self._pending = None
        if self.shat is not None:
            super().reset()
        else:
            self.reducer.write_shat(self.P)

    def _materialize(self):
        """The pending extrapolated iterate into P's buffer (and its square into S)."""
        if self._pending is not None:
            t = time.perf_counter()
            self.reducer.extrapolate_square(self._pending, self.S, self.P)
            self._pending = None
            self.reducer._tick("extrapolate", t)
            return True
        return False

    def step(self, w_seq: float) -> float:
        cl, q = self.h.cl, self.h.queue
        squared = self._materialize()
        self.reducer(self.P, self.shat, self.S, self.den, squared=squared)
        t = time.perf_counter()
        cl.enqueue_fill_buffer(q, self.delta_bits, np.int32(0), 0, 4)
        a, b, a2, b2 = self.vecs
        self.update((-(-self.N // self.cols), self.M), self.M, self.N, self.P,
                    self.shat if self.shat is not None else self.P, self.S, self.den,
                    a, b, a2, b2, w_seq, self.delta_bits, cl.LocalMemory(4 * self.update.local))
        cl.enqueue_copy(q, self._host_bits, self.delta_bits)      # blocking: one scalar
        self.reducer._tick("update", t)
        return float(self._host_bits.view(np.float32)[0])

    def extrapolate(self, omega: float):
        if self._fused_extrap:     # omega S + (1 - omega) H goes into H's buffer at the next step
            self._pending = float(omega)
            self.H, self.P = self.P, self.H
            return
        t = time.perf_counter()
        super().extrapolate(omega)
        self.h.queue.finish()
        self.reducer._tick("extrapolate", t)

    def commit(self):
        self._materialize()
        super().commit()

    def load(self, P):
        self._pending = None
        super().load(P)

    def _state_buffers(self) -> list:
        # a pending extrapolation reads S (the last update) at the next step
        return super()._state_buffers() + (["S"] if self._pending is not None else [])

    def _small_state(self) -> dict:
        return {"pending": self._pending}

    def set_state(self, small, arrays):
        self._pending = small["pending"]
        super().set_state(small, arrays)

    def read(self, which: str = "P") -> np.ndarray:
        self._materialize()             # S is scratch after an extrapolation
        return super().read(which)

    def _release_buffers(self):
        super()._release_buffers()
        for buf in self.vecs:
            buf.release()
        self.vecs = []


def make_stepper(handle, S_hat, make_reducer, params, shape=None, cols=None) -> "OpenCLStepper":
    reducer = make_reducer()
    try:
        return OpenCLStepper(handle, S_hat, reducer, params, shape=shape, cols=cols)
    except BaseException:
        reducer.release()
        raise


def run_opencl(handle, S_hat32, make_reducer, params, progress, t0) -> Result:
    """Run SPEC 4 on the device with the reducer that make_reducer() builds (dense or other)."""
    stepper = make_stepper(handle, S_hat32, make_reducer, params)
    return run_stepper(stepper, params, progress, "opencl", handle.description, t0)
