"""The iterations on the device (phase 3): CandidateStepper uploads a Problem (its memory checked
up front), and each step launches the prep, each side's sums (pair weights or descriptors) and
the update with the lines and delta, for prcl.icm.loop.run_icm to drive.
"""
from __future__ import annotations

import time

import numpy as np

from ...errors import DeviceMemoryError, InputError
from ...memory import available_host_memory, host_buffer
from ...params import Params
from .defines import KERNEL_FILE, line_defines, line_positions
from .problem import Problem, SideData
from .split import initial_order, lowrank_call, split_bytes

#: Work-items (segments) per work-group of prcl_cand_lowrank on CPU devices.
LOWRANK_GROUP = 1



def stepper_bytes(prob: Problem, params: Params) -> int:
    """Device bytes of a candidate run's buffers (CandidateStepper): per node the iterate, the
    update, y (y2), the constants, the sums, the line sums and references, and each side."""
    nnz = prob.nnz
    words = 11 + bool(params.accelerate) + (params.method == "mul")
    if params.seq:
        pr, _, pos, _ = line_positions(params.L, params.causal)
        words += pos.shape[0] + pr.size
    total = 4 * nnz * words
    for side in prob.sides:
        count = int(side.segptr[-1])
        total += 4 * (side.segptr.size + 3 * count)
        if side.kind == "pairs":
            total += 4 * int(side.wptr[-1]) + 8 * side.wptr.size + 4 * 3 * count
        else:
            total += side.X.nbytes + 4 * side.X.shape[0] + split_bytes(side)
    return total


def check_stepper_memory(handle, prob: Problem, params: Params) -> int:
    """Fail up front, naming the bytes, where the candidate run's buffers exceed the device's
    memory (or, on CPU devices, whose buffers are host memory, the available host memory)."""
    need = stepper_bytes(prob, params)
    dev, gib = handle.device, 2.0 ** 30
    if need > handle.limits.global_mem:
        raise DeviceMemoryError(f"candidate ICM with {prob.nnz} candidates needs {need / gib:.2f} GiB "
                                f"of device memory but {dev.name} has {handle.limits.global_mem / gib:.2f} "
                                "GiB: use fewer candidates")
    avail = available_host_memory() if handle.unified else None
    if avail is not None and need > avail:
        raise DeviceMemoryError(f"candidate ICM with {prob.nnz} candidates needs {need / gib:.2f} GiB "
                                f"of host memory (device buffers on {dev.name}) but only "
                                f"{avail / gib:.2f} GiB is available: use fewer candidates")
    return need


class CandidateStepper:
    """The device state of a candidate run (the loop of prcl.icm.loop.run_icm drives it): the
    nnz candidates' iterate P, the update S, y / y2, the per-node constants and the sides."""

    def __init__(self, handle, prob: Problem, params: Params):
        self.h, self.prob, self.params = handle, prob, params
        cl = handle.cl
        self.nnz = nnz = prob.nnz
        self.seconds = 0.0
        self._bufs = []
        self.mul = params.method == "mul"
        self.seq = bool(params.seq)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

        self._host = {}                 # the host arrays under USE_HOST_PTR buffers (kept alive)

        def make(a=None, n=0, writable=False):
            """A buffer holding a (or n floats of scratch): on host_buffer's page-aligned
            array where the device takes one, else the driver's own allocation."""
            backed = host_buffer(handle, a, n, writable)
            if backed is not None:
                buf, host = backed
                self._host[buf.int_ptr] = host
            elif a is not None:
                flags = (cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR) if writable else ro
                buf = cl.Buffer(handle.context, flags, hostbuf=a)
            else:
                buf = cl.Buffer(handle.context, cl.mem_flags.READ_WRITE, 4 * max(1, n))
            self._bufs.append(buf)
            return buf

        def upload(a, dtype, writable=False):
            a = np.ascontiguousarray(a, dtype=dtype).ravel()
            return make(a if a.size else np.zeros(1, dtype=dtype), writable=writable)

        def scratch(n):
            return make(n=n, writable=True)

        check_stepper_memory(handle, prob, params)
        try:
            self.shat = upload(prob.shat, np.float32)
            self.P, self.S = scratch(nnz), scratch(nnz)
            self.H = scratch(nnz) if params.accelerate else None
            self.y = scratch(nnz)
            self.y2 = scratch(nnz) if self.mul else self.y
            self.nbase = upload(prob.nbase, np.float32)
            self.dbase = upload(prob.dbase, np.float32)
            self.rows = upload(prob.rows, np.int32)
            self.cols = upload(prob.cols, np.int32)
            self.indptr = upload(prob.indptr, np.int32)
            self.delta_bits = scratch(1)
            sides = prob.sides
            self.sums = bool(sides)
            self.acc_num = scratch(nnz) if self.sums else self.nbase
            self.acc_den = scratch(nnz) if self.sums else self.dbase
            base = {"PRCL_CAND_ITER": 1, "PRCL_CAND_MUL": int(self.mul),
                    "PRCL_CAND_SUMS": int(self.sums),
                    "PRCL_CAND_MEAN": int(params.seq_target == "mean")}
            if self.seq:
                base.update(line_defines(params.L, params.causal))
                self.lsum = upload(prob.lsum, np.float32)
                self.refs = scratch(nnz * base["PRCL_CAND_U"])
                if nnz:
                    refs = handle.launcher(KERNEL_FILE, "prcl_cand_refs", base, "iiibbbb")
                    refs((nnz,), nnz, prob.M, prob.N, self.rows, self.cols, self.indptr, self.refs)
            else:
                self.lsum = self.refs = self.nbase
            self.k_prep = handle.launcher(KERNEL_FILE, "prcl_cand_prep", base, "ibbbb")
            self.k_update = handle.launcher(KERNEL_FILE, "prcl_cand_update", base,
                                            "iiibbbbbbbbbbfbbb", want=64 if handle.is_cpu else 256,
                                            local_bytes_per_item=4)
            if params.accelerate:
                self.k_extrap = handle.launcher(KERNEL_FILE, "prcl_cand_extrapolate", base, "ifbb")
            self.side_calls = []
            self.orders = []                # the lowrank sides' member orders (kept across steps)
            # the first side over a node writes its sums, later ones add: the database side
            # covers every node; the query side's parts cover disjoint rows
            for k, side in enumerate(sides):
                first = k == 0 or (prob.db is None)
                self.side_calls.append(self._side(side, base, first, upload))
        except BaseException:
            self.close()
            raise
        self._host_bits = np.zeros(1, dtype=np.int32)

    def _side(self, side: SideData, base, first, upload):
        """The launch of one side's sums (its buffers uploaded, pair weights made on the device
        from the descriptors where the side has no host W)."""
        h, cl = self.h, self.h.cl
        identity = side.members is None
        defines = {**base, "PRCL_CAND_FIRST": int(first), "PRCL_CAND_IDENTITY": int(identity),
                   "PRCL_CAND_LOOP": int(side.c_loop > 0), "PRCL_CAND_EXCL": int(side.c_excl > 0)}
        count = int(side.segptr[-1])
        nseg = side.segptr.size - 1
        segptr = upload(side.segptr, np.int32)
        members = upload(side.members if not identity else np.zeros(1), np.int32)
        if side.kind == "pairs":
            seg = (self.cols if identity else
                   upload(np.repeat(np.arange(nseg), side.sizes), np.int32))
            wptr = upload(side.wptr, np.int64)
            if side.W is not None:
                W = upload(side.W, np.float32)
            else:                           # from the side's descriptors, on the device
                W = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, int(side.wptr[-1])))
                self._bufs.append(W)
                uidx = upload(side.uidx, np.int32)
                X = upload(side.X, np.float32)
                kw = h.launcher(KERNEL_FILE, "prcl_cand_pairw", {"PRCL_SETUP_DV": side.dv},
                                "ibbbbbffb")
                if count:
                    kw((count,), count, seg, segptr, wptr, uidx, X, np.float32(side.lo),
                       np.float32(1.0 / side.s), W)
                    h.queue.finish()
                for buf in (uidx, X):       # only the weights stay
                    self._bufs.remove(buf)
                    self._host.pop(buf.int_ptr, None)
                    buf.release()
            k = h.launcher(KERNEL_FILE, "prcl_cand_pairs", defines, "ibbbbbbbbffbb")
            consts = (np.float32(side.c_loop), np.float32(side.c_excl))
            if identity:
                return lambda: k((count,), count, seg, segptr, wptr, W, members, self.P, self.y,
                                 self.y2, *consts, self.acc_num, self.acc_den)
            pq = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count))
            yq = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count))
            y2q = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, count)) if self.mul else yq
            self._bufs += [pq, yq] + ([y2q] if self.mul else [])
            kg = h.launcher(KERNEL_FILE, "prcl_cand_gather", defines, "ibbbbbbb")

            def call():
                kg((count,), count, members, self.P, self.y, self.y2, pq, yq, y2q)
                k((count,), count, seg, segptr, wptr, W, members, pq, yq, y2q, *consts,
                  self.acc_num, self.acc_den)
            return call
        defines["PRCL_DV"] = side.dv
        minx = side.c_excl > 0 and not self.mul       # `min` scans its segments sorted by p
        order = upload(initial_order(side, self.prob.shat) if minx else np.arange(count),
                       np.int32, writable=True)
        self.orders.append(order)
        return lowrank_call(self, side, defines, upload, segptr, members, order,
                            LOWRANK_GROUP if h.is_cpu else 64)

    def reset(self):
        if self.nnz:
            self.h.cl.enqueue_copy(self.h.queue, self.P, self.shat, byte_count=4 * self.nnz)

    def step(self, w_seq: float) -> float:
        if self.nnz == 0:
            return 0.0
        t = time.perf_counter()
        cl, q = self.h.cl, self.h.queue
        n = self.nnz
        self.k_prep((n,), n, self.P, self.shat, self.y, self.y2)
        for call in self.side_calls:
            call()
        cl.enqueue_fill_buffer(q, self.delta_bits, np.int32(0), 0, 4)
        local = self.k_update.local
        self.k_update((n,), n, self.prob.M, self.prob.N, self.rows, self.cols, self.P, self.y,
                      self.nbase, self.dbase, self.acc_num, self.acc_den, self.lsum, self.refs,
                      np.float32(w_seq if self.seq else 0.0), self.S, self.delta_bits,
                      cl.LocalMemory(4 * local))
        cl.enqueue_copy(q, self._host_bits, self.delta_bits)
        self.seconds += time.perf_counter() - t
        return float(self._host_bits.view(np.float32)[0])

    def commit(self):
        if self.H is not None:
            self.H, self.P, self.S = self.P, self.S, self.H
        else:
            self.P, self.S = self.S, self.P

    def extrapolate(self, omega: float):
        """accelerate: the next iterate omega S + (1 - omega) H in H's buffer."""
        if self.nnz:
            self.k_extrap((self.nnz,), self.nnz, np.float32(omega), self.S, self.H)
        self.H, self.P = self.P, self.H

    # -- checkpoints (prcl/icm/checkpoint.py) --------------------------------------------------
    def _state_buffers(self) -> list:
        """(name, buffer) of what a checkpoint holds: the iterate P, accelerate's H, and the
        lowrank sides' member orders (each step starts from the last one)."""
        out = [("P", self.P)] + ([("H", self.H)] if self.H is not None else [])
        return out + [(f"order{k}", b) for k, b in enumerate(self.orders)]

    def get_state(self):
        out = {}
        for name, buf in self._state_buffers():
            out[name] = np.empty(buf.size, dtype=np.uint8)
            self.h.cl.enqueue_copy(self.h.queue, out[name], buf)
        return {}, out

    def set_state(self, small, arrays):
        for name, buf in self._state_buffers():
            host = arrays.get(name)
            if host is None or host.size != buf.size:
                raise InputError(f"the checkpoint's buffer {name} is missing or of another size")
            self.h.cl.enqueue_copy(self.h.queue, buf, host)
        self.h.queue.finish()

    def read(self, which="P") -> np.ndarray:
        out = np.empty(max(1, self.nnz), dtype=np.float32)
        if self.nnz:
            self.h.cl.enqueue_copy(self.h.queue, out, getattr(self, which))
        return out[:self.nnz]

    def result(self):
        return self.prob.indptr, self.prob.rows, self.read("P")

    def close(self):
        for buf in self._bufs:
            buf.release()
        self._bufs = []
        self._host = {}
